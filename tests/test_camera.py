import math

import numpy as np
import pytest
import torch

from conftest import requires_cuda

from attbev_warp.data import infos, sample
from attbev_warp.ops import camera
from attbev_warp.testing import real_frame_points, real_rig

SMALL = dict(image_size=(128, 352), feature_size=(8, 22), dbound=(1.0, 30.0, 2.0))
BOUNDS = dict(xbound=(-20.0, 20.0, 1.0), ybound=(-20.0, 20.0, 1.0), zbound=(-10.0, 10.0, 20.0))


def random_rig(b, n, dtype=torch.float64, seed=0):
    """B samples of N cameras on a ring, looking outwards, with image and LiDAR augmentations."""
    gen = torch.Generator().manual_seed(seed)
    c2l = torch.eye(4, dtype=dtype).repeat(b, n, 1, 1)
    for i in range(b):
        for j in range(n):
            a = 2 * math.pi * j / n + float(torch.rand((), generator=gen)) * 0.3
            c2l[i, j, :3, :3] = torch.tensor(
                [[math.sin(a), 0, math.cos(a)], [-math.cos(a), 0, math.sin(a)], [0, -1, 0]], dtype=dtype)
            c2l[i, j, :3, 3] = torch.rand(3, generator=gen, dtype=dtype) + torch.tensor([0, 0, 1.0], dtype=dtype)
    k = torch.tensor([[300.0, 0, 176], [0, 300, 64], [0, 0, 1]], dtype=dtype).repeat(b, n, 1, 1)
    img_aug = torch.eye(4, dtype=dtype).repeat(b, n, 1, 1)
    img_aug[..., 0, 0] = img_aug[..., 1, 1] = 0.5
    img_aug[..., 0, 3], img_aug[..., 1, 3] = -8.0, -4.0
    img_aug[:, 1:, :2, :2] = torch.tensor([[0.0, -0.5], [0.5, 0.0]], dtype=dtype)  # a rotated camera too
    lidar_aug = torch.eye(4, dtype=dtype).repeat(b, 1, 1)
    lidar_aug[-1, :3, :3] = torch.tensor([[0.8, -0.6, 0], [0.6, 0.8, 0], [0, 0, 1]], dtype=dtype) * 1.05
    lidar_aug[-1, :3, 3] = torch.tensor([1.0, -2.0, 0.3], dtype=dtype)
    return c2l, k, img_aug, lidar_aug


def pool_inputs(geometry, c=4, dtype=torch.float64, device="cpu", seed=1):
    b, n, d, fh, fw, _ = geometry.shape
    gen = torch.Generator().manual_seed(seed)
    depth = torch.rand((b, n, d, fh, fw), generator=gen, dtype=dtype).to(device)
    feats = torch.randn((b, n, c, fh, fw), generator=gen, dtype=dtype).to(device)
    return depth, feats


@pytest.mark.parametrize("b, n", [(1, 1), (2, 3)])
def test_frustum_geometry_matches_reference(device, b, n):
    rig = [t.to(device) for t in random_rig(b, n)]
    got = camera.frustum_geometry(*rig, **SMALL)
    want = camera.frustum_geometry_reference(*rig, **SMALL)
    assert got.shape == (b, n, 15, 8, 22, 3) and got.dtype == torch.float32
    torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=2e-4)
    # 3x3 intrinsics are accepted as well as 4x4.
    torch.testing.assert_close(camera.frustum_geometry(rig[0], rig[1][..., :3, :3], *rig[2:], **SMALL), got)


def test_singular_camera_matrices_give_nan_points_that_the_plan_drops(device):
    cam2lidar, k, img_aug, lidar_aug = (t.to(device) for t in random_rig(1, 3))
    k, img_aug = k.clone(), img_aug.clone()
    k[0, 1, 0] = 0.0  # camera 1: K with a zero row
    img_aug[0, 2, 1, :3] = 0.0  # camera 2: an image-aug rotation with a zero row
    geometry = camera.frustum_geometry(cam2lidar, k, img_aug, lidar_aug, **SMALL)
    finite = torch.isfinite(geometry).all(-1)
    assert finite[0, 0].all() and not finite[0, 1].any() and not finite[0, 2].any()
    plan = camera.bev_pool_plan(geometry, **BOUNDS)
    per_camera = 15 * 8 * 22
    assert plan.ranks_depth.numel() > 0 and bool((plan.ranks_depth < per_camera).all())  # camera 0's points only


def test_frustum_values_are_bevfusions():
    us, vs, ds = camera.frustum_values((256, 704), (32, 88), (1.0, 60.0, 0.5))
    assert len(ds) == 118 and ds[0] == 1.0 and ds[-1] == 59.5
    assert us[0] == 0 and us[-1] == 703 and vs[-1] == 255 and abs(float(us[1]) - 703 / 87) < 1e-4


def test_schedule_cuts_runs_into_chunks(device):
    i32 = dict(dtype=torch.int32, device=device)
    starts, lengths, dests = (torch.tensor(v, **i32) for v in ([0, 3, 4, 11], [3, 1, 7, 2], [5, 6, 7, 8]))
    s = camera.schedule(starts, lengths, dests, chunk=3)
    assert s.chunk_start.tolist() == [0, 3, 4, 7, 10, 11]
    assert s.chunk_length.tolist() == [3, 1, 3, 3, 1, 2]
    assert s.chunk_dest.tolist() == [5, 6, -1, -2, -3, 8]  # the 7-point run: slots 0, 1, 2
    assert (s.run_slot.tolist(), s.run_slots.tolist(), s.run_dest.tolist(), s.slots) == ([0], [3], [7], 3)
    assert not s.complete
    full = camera.schedule(starts, lengths, dests, chunk=3, destinations=10)  # dests 0-4 and 9 get empty chunks
    assert full.complete and full.chunk_dest.tolist() == [5, 6, -1, -2, -3, 8, 0, 1, 2, 3, 4, 9]
    assert full.chunk_length.tolist()[6:] == [0] * 6
    assert [t.tolist() for t in full[3:6]] == [t.tolist() for t in s[3:6]] and full.slots == s.slots
    ordered = camera.schedule(starts, lengths, dests, chunk=3, order=torch.tensor([2, 0, 2, 1], **i32))
    assert ordered.chunk_start.tolist() == [3, 11, 0, 4, 7, 10]  # by order, stably: runs 1, 3, 0, 2
    assert ordered.chunk_dest.tolist() == [6, 8, 5, -1, -2, -3]
    assert [t.tolist() for t in ordered[3:6]] == [t.tolist() for t in s[3:6]]
    empty = camera.schedule(starts[:0], lengths[:0], dests[:0], chunk=3)
    assert empty.chunk_start.numel() == 0 and empty.slots == 0
    nothing = camera.schedule(starts[:0], lengths[:0], dests[:0], chunk=3, destinations=3)  # every destination empty
    assert nothing.chunk_dest.tolist() == [0, 1, 2] and nothing.chunk_length.tolist() == [0, 0, 0]
    with pytest.raises(ValueError, match="chunk must be >= 1"):
        camera.schedule(starts, lengths, dests, chunk=0)


def test_ray_order_is_camera_column_depth_bin():
    shape = (2, 2, 3, 2, 4)  # B, N, D, fH, fW
    bn, d, _, w = torch.meshgrid(*(torch.arange(k) for k in (4, 3, 2, 4)), indexing="ij")
    want = ((bn * 4 + w) * 3 + d).reshape(-1)
    points = torch.arange(math.prod(shape))
    assert camera.ray_order(points, points, shape).tolist() == want.tolist()
    assert camera.ray_order(points.flip(0), torch.tensor([5, 0]), shape).tolist() == want.flip(0)[[5, 0]].tolist()


@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("b, n, chunk, c", [(1, 2, 2, 4), (2, 3, 2, 8), (2, 3, camera.DEFAULT_CHUNK, 24)])
def test_bev_pool_matches_lifted_reference(device, b, n, chunk, exact, c, monkeypatch):
    """C = 4 / 8 / 24: one, two and six 4-vectors of channels per feats row."""
    rig = random_rig(b, n)
    geometry = camera.frustum_geometry_reference(*rig, **SMALL).to(device)
    plan = camera.bev_pool_plan(geometry, **BOUNDS, exact_bevfusion=exact, chunk=chunk)
    if chunk == 2:  # cells of several chunks (summed through slots) and of one
        assert plan.pool.slots > 0 and (plan.pool.chunk_dest >= 0).any()
    depth, feats = pool_inputs(geometry, c=c, device=device)
    # The schedule writes every cell (zeros where no point lands), so the op allocates its output unfilled: make
    # unfilled float buffers NaN, and a cell the kernels skip shows.
    assert plan.pool.complete
    new_empty = torch.Tensor.new_empty

    def nan_filled(self, *args, **kwargs):
        t = new_empty(self, *args, **kwargs)
        return t.fill_(float("nan")) if t.is_floating_point() else t

    monkeypatch.setattr(torch.Tensor, "new_empty", nan_filled)
    got = camera.bev_pool(depth, feats, plan)
    monkeypatch.undo()
    want = camera.bev_pool_reference(depth, feats, geometry, **BOUNDS, exact_bevfusion=exact)
    assert got.shape == (b, c, 40, 40) and got.is_contiguous(memory_format=torch.channels_last)  # one z cell
    torch.testing.assert_close(got, want)
    # Some frustum points fall outside the grid, some inside: the case is not trivial.
    assert 0 < plan.ranks_depth.shape[0] < depth.numel()


@pytest.mark.parametrize("c", [5, 16])
def test_bev_pool_z_layout_and_channels_last(device, c):
    rig = random_rig(1, 2)
    geometry = camera.frustum_geometry_reference(*rig, **SMALL).to(device)
    bounds = dict(BOUNDS, zbound=(-6.0, 6.0, 4.0))  # Z = 3: channel = z * C + c
    plan = camera.bev_pool_plan(geometry, **bounds)
    depth, feats = pool_inputs(geometry, c=c, device=device)
    want = camera.bev_pool_reference(depth, feats, geometry, **bounds)
    assert want.shape == (1, 3 * c, 40, 40)
    torch.testing.assert_close(camera.bev_pool(depth, feats, plan), want)
    channels_last = feats.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)
    torch.testing.assert_close(camera.bev_pool(depth, channels_last, plan), want)
    every_other = [k for z in range(3) for k in range(z * c, z * c + c, 2)]
    torch.testing.assert_close(camera.bev_pool(depth, feats[:, :, ::2], plan), want[:, every_other])


def sum_segments(depth, feats, plan):
    """The BEV (cell-major rows [cells, C], float64) of a plan's segments summed with torch: each segment's rows of
    its line, then each cell of several segments its slots in order, zeros for the empty cells."""
    b, n, d, fh, fw = plan.depth_shape
    seg = plan.segments
    cols = torch.repeat_interleave(torch.arange(b * n * fw), torch.diff(seg.column_ends.long(), prepend=torch.zeros(1)).long())
    bin_, first, end, dest = seg.segments.long().unbind(1)
    dep = depth.double().reshape(b * n, d, fh, fw)
    fea = feats.double().reshape(b * n, -1, fh, fw)
    sums = torch.zeros(cols.shape[0], feats.shape[2], dtype=torch.float64)
    for v in range(fh):
        on = (first <= v) & (v < end)
        cam, u = cols[on] // fw, cols[on] % fw
        sums[on] += dep[cam, bin_[on], v, u].unsqueeze(1) * fea[cam, :, v, u]
    cells = math.prod(plan.bev_shape)
    out = torch.full((cells, feats.shape[2]), math.nan, dtype=torch.float64)
    out[dest[dest >= 0]] = sums[dest >= 0]
    slots = torch.full((seg.slots, feats.shape[2]), math.nan, dtype=torch.float64)
    slots[-1 - dest[dest < 0]] = sums[dest < 0]
    for first_slot, count, cell in zip(*(t.tolist() for t in (seg.finish_slot, seg.finish_slots, seg.finish_cell))):
        out[cell] = slots[first_slot:first_slot + count].sum(0)
    out[seg.empty_cells.long()] = 0.0
    return out


@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("b, n, feature_size", [(1, 2, (8, 22)), (2, 3, (8, 22)), (2, 2, (40, 6))])
def test_plan_segments_sum_to_the_pool(b, n, feature_size, exact):
    """The plan's segments (the CUDA forward's work list) cover every kept point once: rows [first, end) of one
    line in one cell, every cell of several segments summed from consecutive
    slots, every other cell empty; summed with torch they give the reference pool (here, so CPU-only CI checks the
    plan the GPU runs)."""
    size = dict(SMALL, feature_size=feature_size)
    geometry = camera.frustum_geometry_reference(*random_rig(b, n), **size)
    plan = camera.bev_pool_plan(geometry, **BOUNDS, exact_bevfusion=exact)
    seg = plan.segments
    _, _, d, fh, fw = plan.depth_shape
    bin_, first, end, dest = seg.segments.long().unbind(1)
    assert ((0 <= bin_) & (bin_ < d) & (0 <= first) & (first < end) & (end <= fh)).all()
    assert seg.column_ends.shape == (b * n * fw,) and int(seg.column_ends[-1]) == seg.segments.shape[0]
    assert int((end - first).sum()) == plan.ranks_depth.shape[0]  # each kept point in one segment
    assert seg.slots == int(seg.finish_slots.sum()) == int((dest < 0).sum()) > 0 and (dest >= 0).any()
    assert torch.equal(seg.finish_slot, torch.cumsum(seg.finish_slots, 0, dtype=torch.int32) - seg.finish_slots)
    assert torch.equal(torch.sort(-1 - dest[dest < 0]).values, torch.arange(seg.slots))
    assert (seg.finish_slots > 1).all() and torch.equal(torch.sort(seg.finish_cell).values, seg.finish_cell)
    used = torch.cat([dest[dest >= 0], seg.finish_cell.long()])
    assert torch.equal(torch.sort(used).values, plan.interval_cells.long())  # every non-empty cell once
    assert seg.empty_cells.shape[0] + plan.interval_cells.shape[0] == math.prod(plan.bev_shape)
    depth, feats = pool_inputs(geometry, c=5)
    want = camera.bev_pool_reference(depth, feats, geometry, **BOUNDS, exact_bevfusion=exact)
    got = sum_segments(depth, feats, plan).view(b, 40, 40, 5).permute(0, 3, 1, 2)
    torch.testing.assert_close(got, want)


@requires_cuda
@pytest.mark.parametrize("dtype, c, layout", [
    (torch.float32, 80, "channels-first"), (torch.float32, 80, "channels-last"), (torch.float32, 4, "channels-first"),
    (torch.float32, 12, "every other"), (torch.float32, 132, "channels-first"), (torch.float32, 256, "channels-last"),
    (torch.float16, 80, "channels-first"), (torch.bfloat16, 24, "channels-last"), (torch.float32, 8, "batch-major"),
])
def test_bev_pool_segment_forward_on_cuda(dtype, c, layout, monkeypatch):
    """On CUDA, cell-major rows of whole 4-vectors take the segment forward (kernels/frustum.py bev_pool_segments):
    4 to 256 channels (passes of 80), feats in any strides read in place (channels-first, channels-last, every other
    channel, cameras before samples). Against the float64 reference, run to run bit for bit, and close to the chunk
    loop (other sums in another order); float32 outputs within 1e-5."""
    dev = torch.device("cuda")
    geometry = camera.frustum_geometry_reference(*random_rig(2, 3), **SMALL).to(dev)
    plan = camera.bev_pool_plan(geometry, **BOUNDS)
    depth, feats = (t.to(dtype) for t in pool_inputs(geometry, c=2 * c if layout == "every other" else c, device=dev))
    feats = {"channels-first": feats, "channels-last": feats.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3),
             "every other": feats[:, :, ::2], "batch-major": feats.transpose(0, 1).contiguous().transpose(0, 1)}[layout]
    assert camera._segmented(depth, feats, 1)
    got = camera.bev_pool(depth, feats, plan)
    assert torch.equal(got, camera.bev_pool(depth, feats, plan))
    want = camera.bev_pool_reference(depth.double(), feats.double(), geometry, **BOUNDS)
    tol = {torch.float32: dict(rtol=1e-5, atol=1e-5), torch.float16: dict(rtol=2e-3, atol=1e-3),
           torch.bfloat16: dict(rtol=1e-2, atol=1e-2)}
    torch.testing.assert_close(got.double(), want, **tol[dtype])
    monkeypatch.setattr(camera, "_segmented", lambda *args: False)
    torch.testing.assert_close(got, camera.bev_pool(depth, feats, plan), **tol[dtype])


@requires_cuda
@pytest.mark.parametrize("b, n, fw", [(1, 3, 21), (2, 1, 23), (1, 1, 1), (1, 2, 3)])
def test_bev_pool_segment_forward_any_number_of_columns(b, n, fw):
    """The segment forward's blocks take columns 4 to an SM (block k: column (k % q) * 4 + k // q, q = ceil(columns
    / 4)), its launch a multiple of 4 blocks: column counts that are not (63, 46, 1, 6) still sum every column once
    and zero every empty cell, against the float64 reference."""
    dev = torch.device("cuda")
    geometry = camera.frustum_geometry_reference(*random_rig(b, n), **dict(SMALL, feature_size=(8, fw))).to(dev)
    plan = camera.bev_pool_plan(geometry, **BOUNDS)
    depth, feats = pool_inputs(geometry, c=8, dtype=torch.float32, device=dev)
    assert camera._segmented(depth, feats, 1)
    got = camera.bev_pool(depth, feats, plan)
    want = camera.bev_pool_reference(depth.double(), feats.double(), geometry, **BOUNDS)
    assert int((want != 0).any(1).sum()) > 0
    torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-5)


@requires_cuda
def test_bev_pool_segment_forward_keeps_a_non_finite_feature_to_its_cells():
    """The segment forward sums only a segment's own rows (the warp's other rows are masked, not multiplied by 0):
    a NaN feature pixel reaches exactly the cells its points reach, as in the reference; the rest is unchanged."""
    dev = torch.device("cuda")
    geometry = camera.frustum_geometry_reference(*random_rig(1, 2), **SMALL).to(dev)
    plan = camera.bev_pool_plan(geometry, **BOUNDS)
    depth, feats = pool_inputs(geometry, c=8, dtype=torch.float32, device=dev)
    bad = feats.clone()
    bad[0, 1, :, 4, 10] = math.nan
    got = camera.bev_pool(depth, bad, plan)
    want = camera.bev_pool_reference(depth.double(), bad.double(), geometry, **BOUNDS)
    assert 0 < int(want.isnan().any(1).sum()) == int(got.isnan().any(1).sum())
    torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-5, equal_nan=True)


@requires_cuda
def test_bev_pool_takes_the_chunk_loop_where_segments_do_not_fit():
    """More than SEGMENT_ROWS feature rows, channels that are not whole 4-vectors, or a column's features beyond
    the shared tile: the chunk loop, still against the reference."""
    dev = torch.device("cuda")
    for feature_size, c in (((40, 6), 8), ((8, 22), 6), ((32, 4), 260)):
        geometry = camera.frustum_geometry_reference(*random_rig(1, 2), **dict(SMALL, feature_size=feature_size)).to(dev)
        plan = camera.bev_pool_plan(geometry, **BOUNDS)
        depth, feats = pool_inputs(geometry, c=c, dtype=torch.float32, device=dev)
        assert not camera._segmented(depth, feats, 1)
        want = camera.bev_pool_reference(depth.double(), feats.double(), geometry, **BOUNDS)
        torch.testing.assert_close(camera.bev_pool(depth, feats, plan).double(), want, rtol=1e-5, atol=1e-5)


@requires_cuda
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("shape", [(1, 6, 80, 32, 88), (2, 3, 5, 7, 9), (1, 1, 33, 1, 65)])
def test_channels_last_transpose_on_cuda(dtype, shape):
    """Contiguous CUDA feats go channels-last by the tiled transpose: whole and partial 32 x 32 tiles, several planes;
    the values are torch's copy's, the gradient passes through unchanged."""
    feats = torch.randn(shape, generator=torch.Generator().manual_seed(2)).to(dtype).cuda().requires_grad_(True)
    rows = camera._channels_last(feats)
    assert "channels_last" in type(rows.grad_fn).__name__  # the op's, not torch's copy (a PermuteBackward)
    assert rows.permute(0, 1, 3, 4, 2).is_contiguous() and torch.equal(rows, feats)
    grad = torch.randn(shape, generator=torch.Generator().manual_seed(3)).to(dtype).cuda()
    (got,) = torch.autograd.grad(rows, feats, grad)
    assert torch.equal(got, grad)
    torch.library.opcheck(camera._channels_last_op, (feats.detach(),))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_bev_pool_reads_misaligned_feats(device, dtype):
    """Channels-last feats at an odd storage offset (dense, but its 4-channel vectors are not aligned for the
    kernels' one-instruction loads) are copied, not read misaligned: the same result."""
    rig = random_rig(1, 2)
    geometry = camera.frustum_geometry_reference(*rig, **SMALL).to(device)
    plan = camera.bev_pool_plan(geometry, **BOUNDS)
    depth, feats = (t.to(dtype) for t in pool_inputs(geometry, c=8, device=device))
    rows = feats.permute(0, 1, 3, 4, 2)
    storage = torch.empty(rows.numel() + 1, dtype=dtype, device=device)
    shifted = storage[1:].view(rows.shape).copy_(rows).permute(0, 1, 4, 2, 3)  # channels-last, one element off
    assert shifted.data_ptr() % 8 and torch.equal(shifted, feats)
    assert torch.equal(camera.bev_pool(depth, shifted, plan), camera.bev_pool(depth, feats, plan))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_bev_pool_half_inputs(device, dtype):
    """Half inputs are read as they are and summed in float32: exactly the float32 pool of their float32 values,
    rounded once; the backward is the float32 one, rounded."""
    rig = random_rig(1, 2)
    geometry = camera.frustum_geometry_reference(*rig, **SMALL).to(device)
    plan = camera.bev_pool_plan(geometry, **BOUNDS, chunk=2)  # runs of several chunks: float32 partial sums
    depth, feats = (t.to(dtype).requires_grad_(True) for t in pool_inputs(geometry, c=8, device=device))
    wide = [t.detach().float().requires_grad_(True) for t in (depth, feats)]
    got, want = camera.bev_pool(depth, feats, plan), camera.bev_pool(*wide, plan)
    assert got.dtype == dtype and torch.equal(got, want.to(dtype))
    grad = torch.randn(got.shape, device=device).to(dtype)
    got.backward(grad)
    want.backward(grad.float())
    assert torch.equal(depth.grad, wide[0].grad.to(dtype)) and torch.equal(feats.grad, wide[1].grad.to(dtype))


def test_bevfusion_truncation_quirk():
    """.long() truncates toward zero: a point just below the lower bound lands in cell 0 only when exact."""
    geometry = torch.tensor([-20.5, 0.2, 0.0]).view(1, 1, 1, 1, 1, 3)
    assert camera.bev_pool_plan(geometry, **BOUNDS).ranks_depth.numel() == 0
    exact = camera.bev_pool_plan(geometry, **BOUNDS, exact_bevfusion=True)
    assert exact.ranks_bev.tolist() == [0 * 40 + 20]


def test_bev_pool_gradcheck(device):
    rig = random_rig(2, 2, seed=3)
    geometry = camera.frustum_geometry_reference(*rig, image_size=(32, 64), feature_size=(3, 5), dbound=(1.0, 25.0, 4.0))
    bounds = dict(xbound=(-20.0, 20.0, 8.0), ybound=(-20.0, 20.0, 8.0), zbound=(-10.0, 10.0, 20.0))
    plan = camera.bev_pool_plan(geometry.to(device), **bounds, chunk=2)
    assert plan.pool.slots > 0
    depth, feats = pool_inputs(geometry, c=3, device=device)
    depth.requires_grad_(True)
    feats.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda d, f: camera.bev_pool(d, f, plan), (depth, feats))


@pytest.mark.parametrize("chunk, c", [(3, 6), (camera.DEFAULT_CHUNK, 6), (camera.DEFAULT_CHUNK, 132)])
def test_bev_pool_backward_matches_reference_and_is_deterministic(device, chunk, c):
    """c = 6: padded 4-vector rows; on CUDA c = 132 (more than a warp's 32 lanes of 4) takes the two-kernel backward."""
    rig = random_rig(1, 3, seed=4)
    geometry = camera.frustum_geometry_reference(*rig, **SMALL).to(device)
    plan = camera.bev_pool_plan(geometry, **BOUNDS, chunk=chunk)
    depth, feats = pool_inputs(geometry, c=c, dtype=torch.float32, device=device)
    depth.requires_grad_(True)
    feats.requires_grad_(True)
    grad = torch.randn(camera.bev_pool(depth, feats, plan).shape, generator=torch.Generator().manual_seed(5)).to(device)
    grads = []
    for _ in range(2):
        out = camera.bev_pool(depth, feats, plan)
        grads.append(torch.autograd.grad(out, (depth, feats), grad))
    assert all(torch.equal(a, b) for a, b in zip(*grads))
    ref = camera.bev_pool_reference(depth, feats, geometry, **BOUNDS)
    want = torch.autograd.grad(ref, (depth, feats), grad)
    for g, w in zip(grads[0], want):
        torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("feature_size", [(8, 22), (40, 6)])
def test_bev_pool_any_geometry(device, feature_size):
    """Frustum points at random spots around a coarse grid (over half out of range), not on rays: every cell holds
    points of many pixels and depth bins, in several chunks, and a pixel's points scatter over the cells. Forward
    and backward against the reference."""
    gen = torch.Generator().manual_seed(7)
    fh, fw = feature_size
    geometry = (torch.rand((2, 2, 5, fh, fw, 3), generator=gen, dtype=torch.float64) * 36 - 18) * torch.tensor([1, 1, 0.5])
    geometry = geometry.to(device)
    bounds = dict(xbound=(-12.0, 12.0, 8.0), ybound=(-12.0, 12.0, 8.0), zbound=(-10.0, 10.0, 20.0))
    plan = camera.bev_pool_plan(geometry, **bounds)
    assert plan.pool.slots > 0 and 0 < plan.ranks_depth.shape[0] < geometry[..., 0].numel()
    depth, feats = pool_inputs(geometry, c=9, device=device)
    depth.requires_grad_(True)
    feats.requires_grad_(True)
    got = camera.bev_pool(depth, feats, plan)
    want = camera.bev_pool_reference(depth, feats, geometry, **bounds)
    torch.testing.assert_close(got, want)
    grad = torch.randn(got.shape, generator=gen, dtype=torch.float64).to(device)
    for g, w in zip(torch.autograd.grad(got, (depth, feats), grad), torch.autograd.grad(want, (depth, feats), grad)):
        torch.testing.assert_close(g, w)


def test_all_points_out_of_range_and_non_finite(device):
    geometry = torch.full((1, 1, 2, 2, 2, 3), 500.0, device=device)
    geometry[0, 0, 0, 0, 0] = torch.tensor([math.nan, 0.0, 0.0])
    geometry[0, 0, 0, 0, 1] = torch.tensor([0.0, math.inf, 0.0])
    plan = camera.bev_pool_plan(geometry, **BOUNDS)
    assert plan.ranks_depth.numel() == 0 and plan.interval_starts.numel() == 0
    depth, feats = pool_inputs(geometry, c=2, device=device)
    assert not camera.bev_pool(depth, feats, plan).any()


def test_bev_pool_bad_input(device):
    rig = random_rig(1, 2)
    geometry = camera.frustum_geometry_reference(*rig, **SMALL).to(device)
    plan = camera.bev_pool_plan(geometry, **BOUNDS)
    depth, feats = pool_inputs(geometry, device=device)
    with pytest.raises(ValueError, match="depth must be"):
        camera.bev_pool(depth[:, :, :-1], feats, plan)
    with pytest.raises(ValueError, match="feats must be"):
        camera.bev_pool(depth, feats[..., :-1], plan)
    with pytest.raises(ValueError, match="with C >= 1"):
        camera.bev_pool(depth, feats[:, :, :0], plan)
    with pytest.raises(TypeError, match="plan must be a BEVPoolPlan"):
        camera.bev_pool(depth, feats, tuple(plan))
    with pytest.raises(ValueError, match="plan is on"):
        camera.bev_pool(depth, feats, plan.to("meta"))
    with pytest.raises(ValueError, match="xbound"):
        camera.bev_pool_plan(geometry, xbound=(5, -5, 1))
    with pytest.raises(ValueError, match="geometry must be"):
        camera.bev_pool_plan(geometry[..., :2])
    with pytest.raises(ValueError, match="img_aug must have shape"):
        camera.frustum_geometry(*rig[:2], rig[2][:, :1], rig[3])
    with pytest.raises(ValueError, match="xbound must be finite"):
        camera.bev_pool_plan(geometry, xbound=(float("-inf"), 10, 1))
    for kw, match in ((dict(dbound=(5, 1, 1)), "dbound must be"), (dict(dbound=(1, 5, 0)), "dbound must be"),
                      (dict(dbound=(1.0, 5.0)), "dbound must have 3 numbers"),
                      (dict(feature_size=(-1, 8)), r"feature_size\[0\] must be > 0"),
                      (dict(image_size=(16.5, 32)), r"image_size\[0\] must be an int")):
        with pytest.raises((ValueError, TypeError), match=match):
            camera.frustum_geometry(*rig, **kw)


def test_plan_moves_between_devices(device):
    geometry = camera.frustum_geometry_reference(*random_rig(1, 1), **SMALL)
    plan = camera.bev_pool_plan(geometry, **BOUNDS)
    moved = plan.to(device)
    tensors = lambda p: [*p[:10], *p.pool[:6], *p.segments[:6]]  # noqa: E731
    assert moved.device.type == device.type and all(torch.equal(a.cpu(), b) for a, b in zip(tensors(moved), tensors(plan)))
    assert moved.pool.slots == plan.pool.slots and moved.segments.slots == plan.segments.slots
    # built on the device, the same plan
    built = camera.bev_pool_plan(geometry.to(device), **BOUNDS)
    assert all(torch.equal(a.cpu(), b) for a, b in zip(tensors(built), tensors(plan)))
    assert moved.bev_shape == plan.bev_shape == (1, 1, 40, 40)


def test_points_to_depth_matches_reference(device):
    rig = [t.float().to(device) for t in random_rig(2, 3)]
    k4 = torch.eye(4, device=device).repeat(2, 3, 1, 1)
    k4[..., :3, :3] = rig[1]
    lidar2image = k4 @ torch.linalg.inv(rig[0])
    gen = torch.Generator().manual_seed(5)
    points = [(torch.randn(3000, 5, generator=gen) * 8).to(device), (torch.randn(500, 4, generator=gen) * 8).to(device)]
    before = [p.clone() for p in points]
    got = camera.points_to_depth(points, lidar2image, rig[2], rig[3], (128, 352))
    want = camera.points_to_depth_reference(points, lidar2image, rig[2], rig[3], (128, 352))
    assert got.shape == (2, 3, 1, 128, 352)
    torch.testing.assert_close(got, want)
    assert int((got > 0).sum()) > 100 and (got >= 0).all()
    assert all(torch.equal(a, b) for a, b in zip(points, before))
    empty = camera.points_to_depth([points[0][:0], points[1][:0]], lidar2image, rig[2], rig[3], (128, 352))
    assert not empty.any()


def test_points_to_depth_bad_input():
    eye4 = torch.eye(4).expand(1, 2, 4, 4)
    pts = [torch.zeros(5, 3)]
    with pytest.raises(TypeError, match="sequence of B tensors"):
        camera.points_to_depth(pts[0], eye4, eye4, torch.eye(4)[None])
    with pytest.raises(ValueError, match="B = 1 clouds"):
        camera.points_to_depth(pts * 2, eye4, eye4, torch.eye(4)[None])
    with pytest.raises(ValueError, match="img_aug must have shape"):
        camera.points_to_depth(pts, eye4, eye4[:, :1], torch.eye(4)[None])
    with pytest.raises(ValueError, match="C >= 3"):
        camera.points_to_depth([torch.zeros(5, 2)], eye4, eye4, torch.eye(4)[None])
    with pytest.raises(ValueError, match=r"image_size\[0\] must be > 0"):
        camera.points_to_depth(pts, eye4, eye4, torch.eye(4)[None], (-4, 32))
    with pytest.raises(TypeError, match="points\\[0\\] must have dtype"):
        camera.points_to_depth([torch.zeros(5, 3, dtype=torch.int64)], eye4, eye4, torch.eye(4)[None])


def test_points_to_depth_nearest_wins():
    lidar2image = torch.eye(4).view(1, 1, 4, 4)  # camera frame = LiDAR frame, unit intrinsics
    pts = torch.tensor([[2.0, 2.0, 4.0], [1.0, 1.0, 2.0], [3.0, 3.0, 6.0], [1.0, 1.0, -2.0]])
    depth = camera.points_to_depth([pts], lidar2image, torch.eye(4).view(1, 1, 4, 4), torch.eye(4).view(1, 4, 4), (4, 4))
    assert depth[0, 0, 0, 0, 0] == 2.0 and int((depth > 0).sum()) == 1  # behind the camera: dropped
    singular = torch.diag(torch.tensor([1.0, 1.0, 0.0, 1.0])).view(1, 4, 4)  # flattens z: no inverse
    ahead = lidar2image.clone()
    ahead[..., 2, 3] = 1.0  # the LiDAR origin 1 m in front of the camera
    depth = camera.points_to_depth([pts], ahead, torch.eye(4).view(1, 1, 4, 4), singular, (4, 4))
    assert not depth.any()  # every point NaN, none kept (wp.inverse's zeros would put them all at the origin)


def test_real_frame_depth_map_and_gt_centres(device):
    """On the bundled frame's real calibration: 3-5k points per camera, and GT centres hit center_2d."""
    rig = real_rig(device)
    points = [real_frame_points(device)]
    full_res = torch.eye(4, device=device).expand(1, 6, 4, 4)  # the 1600 x 900 images, no augmentation
    depth = camera.points_to_depth(points, rig["lidar2image"], full_res, rig["lidar_aug"], (900, 1600))
    per_camera = (depth > 0).flatten(2).sum(2)[0]
    assert ((per_camera >= 3000) & (per_camera <= 5000)).all(), per_camera.tolist()
    # BEVFusion's test crop (resize 0.48, 704 x 256, top rows cut) keeps fewer: 2.4k to 4k here.
    cropped = camera.points_to_depth(points, rig["lidar2image"], rig["img_aug"], rig["lidar_aug"])
    per_camera = (cropped > 0).flatten(2).sum(2)[0]
    assert ((per_camera >= 2000) & (per_camera <= 4500)).all(), per_camera.tolist()
    torch.testing.assert_close(cropped, camera.points_to_depth_reference(points, rig["lidar2image"], rig["img_aug"], rig["lidar_aug"]))
    info = infos.load_info_pkl(sample.INFO_FILE)["data_list"][0]
    lidar2image = rig["lidar2image"][0].double().cpu()
    checked = 0
    for n, cam in enumerate(sample.CAMERAS):
        lidar2cam = torch.tensor(np.asarray(info["images"][cam]["lidar2cam"]), dtype=torch.float64)
        for inst in info["cam_instances"][cam]:
            # center_2d is the image of the box centre (x, y, z) of bbox_3d in the camera frame.
            centre_cam = torch.tensor([*inst["bbox_3d"][:3], 1.0], dtype=torch.float64)
            centre_lidar = torch.linalg.inv(lidar2cam) @ centre_cam
            q = lidar2image[n] @ centre_lidar
            uv = q[:2] / q[2]
            assert torch.allclose(uv, torch.tensor(inst["center_2d"], dtype=torch.float64), atol=0.5), (cam, uv)
            checked += 1
    assert checked >= 10


def test_opcheck(device):
    rig = [t.float().to(device) for t in random_rig(1, 2)]
    args = camera._rig_matrices(*rig)
    us, vs, ds = camera.frustum_values(SMALL["image_size"], SMALL["feature_size"], SMALL["dbound"], device)
    torch.library.opcheck(torch.ops.attbev.frustum_geometry, (us, vs, ds, *args))
    geometry = camera.frustum_geometry(*rig, **SMALL)
    lo, size, counts = camera._bev_grid(BOUNDS["xbound"], BOUNDS["ybound"], BOUNDS["zbound"])
    torch.library.opcheck(torch.ops.attbev.bev_pool_plan, (geometry, lo, size, counts, False))
    plan = camera.bev_pool_plan(geometry, **BOUNDS, chunk=2)
    depth, feats = pool_inputs(geometry, dtype=torch.float32, device=device)
    depth.requires_grad_(True)
    feats.requires_grad_(True)
    feats_cl = camera._channels_last(feats.detach()).requires_grad_(True)
    assert plan.pool.complete  # every cell has a chunk: no zero fill
    for complete in (True, False):
        for out_inner in (40 * 40, 1):  # C planes; cell-major rows
            torch.library.opcheck(
                torch.ops.attbev.bev_pool,
                (depth, feats_cl, *plan[:2], *plan.pool[:6], plan.pool.slots, complete,
                 *plan.pixel_groups, list(plan.bev_shape), out_inner),
            )
    torch.library.opcheck(  # the segment forward's op (CUDA; it runs on the CPU too, for this check only)
        torch.ops.attbev.bev_pool_segments,
        (depth, feats, *plan.segments[:6], plan.segments.slots, *plan.pixel_groups, list(plan.bev_shape)),
    ) if device.type == "cuda" else None
    out = camera.bev_pool(depth, feats, plan)
    torch.library.opcheck(
        torch.ops.attbev.bev_pool_backward,
        (torch.randn_like(out), depth.detach(), feats_cl.detach(), *plan.pixel_groups, 40 * 40),
    )
    clouds = [torch.randn(200, 5, device=device) * 10, torch.randn(50, 4, device=device) * 10]
    eye = torch.eye(4, device=device)
    torch.library.opcheck(
        torch.ops.attbev.points_to_depth,
        (clouds, eye.expand(2, 4, 4).contiguous(), eye.expand(4, 4, 4).contiguous(), eye.expand(4, 4, 4).contiguous(),
         2, 16, 16),
    )


def test_compile_fullgraph_camera_family():
    rig = [t.float() for t in random_rig(1, 2)]
    geometry = camera.frustum_geometry(*rig, **SMALL)
    plan = camera.bev_pool_plan(geometry, **BOUNDS)
    depth, feats = pool_inputs(geometry, dtype=torch.float32)

    def view_transform(d, f):
        return camera.bev_pool(d.softmax(2), f, plan).relu()

    compiled = torch.compile(view_transform, fullgraph=True)
    torch.testing.assert_close(compiled(depth, feats), view_transform(depth, feats))
    geo = torch.compile(lambda *r: camera.frustum_geometry(*r, **SMALL), fullgraph=True)
    torch.testing.assert_close(geo(*rig), geometry)


def test_view_transform_ops_under_autocast(device):
    """Autocast turns matmuls half precision; the matrices that feed the kernels must stay float32."""
    rig = [t.float().to(device) for t in random_rig(1, 2)]
    want = camera.frustum_geometry(*rig, **SMALL)
    points = [torch.randn(300, 4, device=device) * 10]
    lidar2image = torch.eye(4, device=device).expand(1, 2, 4, 4).contiguous()
    depth = camera.points_to_depth(points, lidar2image, rig[2], rig[3], (32, 64))
    dtype = torch.bfloat16 if device.type == "cpu" else torch.float16
    with torch.autocast(device.type, dtype=dtype):
        assert torch.equal(camera.frustum_geometry(*rig, **SMALL), want)
        assert torch.equal(camera.points_to_depth(points, lidar2image, rig[2], rig[3], (32, 64)), depth)
    with pytest.raises(TypeError, match="must be float32"):
        camera._frustum_geometry_op(*camera.frustum_values(SMALL["image_size"], SMALL["feature_size"], SMALL["dbound"], device),
                                    *(t.half() for t in camera._rig_matrices(*rig)))


def test_empty_batch_gives_empty_plan_and_output():
    geometry = torch.zeros(0, 2, 4, 3, 5, 3)  # B = 0
    plan = camera.bev_pool_plan(geometry, **BOUNDS)
    assert plan.ranks_depth.numel() == 0 and plan.bev_shape == (0, 1, 40, 40)
    out = camera.bev_pool(torch.rand(0, 2, 4, 3, 5), torch.rand(0, 2, 6, 3, 5), plan)
    assert out.shape == (0, 6, 40, 40)
