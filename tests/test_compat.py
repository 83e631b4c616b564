import pytest
import torch

from attbev_warp import ops
from attbev_warp.compat import bevfusion, mmcv
from attbev_warp.testing import BEVFUSION_RANGE, BEVFUSION_VOXEL_SIZE, random_cloud, real_frame_points

VS, PCR = (2.0, 2.0, 1.0), (-20.0, -20.0, -5.0, 20.0, 20.0, 3.0)


def mmcv_dynamic_scatter(feats, coors, reduce):
    """mmcv 2.x semantics: rows with a negative entry -> -1 bucket, unique(dim=0) sorted, drop the -1 bucket."""
    clean = torch.where((coors < 0).any(1, keepdim=True), -1, coors)
    out_coors, inverse = torch.unique(clean, dim=0, return_inverse=True)
    if len(out_coors) and out_coors[0, 0] == -1:
        out_coors, inverse = out_coors[1:], inverse - 1
    return ops.dynamic_scatter_reference(feats, inverse, len(out_coors), reduce), out_coors.int()


def test_hard_voxelization_coordinate_orders(device):
    pts = random_cloud(2000, seed=1, extent=25, device=device)
    voxels, zyx, num = mmcv.Voxelization(VS, PCR, max_num_points=5, max_voxels=300)(pts)
    voxels_b, xyz, num_b = bevfusion.Voxelization(VS, PCR, max_num_points=5, max_voxels=300)(pts)
    want = ops.hard_voxelize(pts, VS, PCR, 5, 300)
    assert torch.equal(xyz, want.coords) and torch.equal(zyx, want.coords.flip(1))
    assert torch.equal(voxels, want.voxels) and torch.equal(voxels_b, voxels) and torch.equal(num, want.num_points)
    assert zyx.dtype == torch.int32 and num.dtype == torch.int32
    assert torch.equal(mmcv.voxelization(pts, VS, PCR, 5, 300)[1], zyx)
    assert torch.equal(bevfusion.voxelization(pts, VS, PCR, 5, 300)[1], xyz)


def test_max_voxels_train_test_pair():
    pts = random_cloud(3000, seed=2, extent=25)
    layer = mmcv.Voxelization(VS, PCR, max_num_points=3, max_voxels=(50, 80))
    assert layer.train()(pts)[0].shape[0] == 50
    assert layer.eval()(pts)[0].shape[0] == 80
    assert layer.grid_size.tolist() == [20, 20, 8] and layer.pcd_shape == [1, 20, 20]


def test_dynamic_mode_per_point_coords(device):
    pts = random_cloud(1000, seed=3, extent=25, device=device)
    for layer in (mmcv.Voxelization(VS, PCR, max_num_points=-1), mmcv.Voxelization(VS, PCR, 5, max_voxels=-1)):
        coors = layer(pts)
        assert coors.shape == (1000, 3) and coors.dtype == torch.int32
        cells = torch.floor((pts[:, :3] - torch.tensor(PCR[:3], device=device)) / torch.tensor(VS, device=device))
        inside = ((cells >= 0) & (cells < torch.tensor([20, 20, 8], device=device))).all(1)
        assert torch.equal(coors[inside], cells[inside].int().flip(1))
        assert (coors[~inside] == -1).all() and (~inside).any()
    xyz = bevfusion.Voxelization(VS, PCR, max_num_points=-1)(pts)
    assert torch.equal(xyz, coors.flip(1))


def test_repr_names_config():
    text = repr(bevfusion.Voxelization(BEVFUSION_VOXEL_SIZE, BEVFUSION_RANGE, 10, (120000, 160000)))
    for part in ("Voxelization(", "voxel_size=[0.075, 0.075, 0.2]", "max_num_points=10", "(120000, 160000)", "'xyz'"):
        assert part in text
    assert "average_points=True" in repr(mmcv.DynamicScatter(VS, PCR, True))


@pytest.mark.parametrize("reduce", ["max", "sum", "mean"])
def test_dynamic_scatter_matches_mmcv_semantics(device, reduce):
    pts = random_cloud(3000, seed=4, extent=25, device=device)
    coors = mmcv.Voxelization(VS, PCR, max_num_points=-1)(pts)
    got, got_coors = mmcv.dynamic_scatter(pts, coors, reduce)
    want, want_coors = mmcv_dynamic_scatter(pts, coors, reduce)
    assert torch.equal(got_coors, want_coors)
    torch.testing.assert_close(got, want)


def test_dynamic_scatter_module_batched_and_grad(device):
    pts = real_frame_points(device)[:5000].clone()
    coors = bevfusion.Voxelization(BEVFUSION_VOXEL_SIZE, BEVFUSION_RANGE, max_num_points=-1)(pts)
    batch = (torch.arange(5000, device=device) >= 2500).int()[:, None]
    coors4 = torch.cat([batch, coors], 1)
    coors4[coors[:, 0] < 0] = -1
    feats = pts.clone().requires_grad_(True)
    for average in (True, False):
        got, got_coors = mmcv.DynamicScatter(BEVFUSION_VOXEL_SIZE, BEVFUSION_RANGE, average)(feats, coors4)
        want, want_coors = mmcv_dynamic_scatter(pts, coors4, "mean" if average else "max")
        assert torch.equal(got_coors, want_coors) and got_coors.shape[1] == 4
        torch.testing.assert_close(got.detach(), want)
    got.sum().backward()
    g = feats.grad  # max: each voxel channel's gradient reaches exactly one point, whole (a mean would split it)
    assert ((g == 0) | (g == 1)).all() and int((g == 1).sum()) == got.numel()


def test_dynamic_scatter_bad_input():
    with pytest.raises(ValueError, match="coors must be"):
        mmcv.dynamic_scatter(torch.zeros(4, 2), torch.zeros(3, 3, dtype=torch.int32))
    with pytest.raises(TypeError, match="coors must have dtype"):
        mmcv.dynamic_scatter(torch.zeros(4, 2), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="max_voxels must be an int or a"):
        mmcv.Voxelization(VS, PCR, 5, max_voxels=(1, 2, 3))
    with pytest.raises(ValueError, match="H must be > 0"):
        bevfusion.bev_pool(torch.zeros(2, 3), torch.zeros(2, 4, dtype=torch.int32), 1, 1, -2, 2)


def test_bevfusion_bev_pool_matches_mmdet3d_semantics(device):
    from attbev_warp.compat.bevfusion import bev_pool

    gen = torch.Generator().manual_seed(7)
    n, c, b, d, h, w = 5000, 6, 2, 3, 20, 30
    feats = torch.randn((n, c), generator=gen, dtype=torch.float64).to(device).requires_grad_(True)
    coords = torch.stack([torch.randint(0, h, (n,), generator=gen), torch.randint(0, w, (n,), generator=gen),
                          torch.randint(0, d, (n,), generator=gen), torch.randint(0, b, (n,), generator=gen)], 1).to(device)
    out = bev_pool(feats, coords, b, d, h, w)
    want = torch.zeros((b, d, h, w, c), dtype=feats.dtype, device=device)
    want.index_put_((coords[:, 3], coords[:, 2], coords[:, 0], coords[:, 1]), feats.detach(), accumulate=True)
    assert out.shape == (b, c, d, h, w)
    torch.testing.assert_close(out, want.permute(0, 4, 1, 2, 3))
    out.square().sum().backward()
    cell = out.detach().permute(0, 2, 3, 4, 1)[coords[:, 3], coords[:, 2], coords[:, 0], coords[:, 1]]
    torch.testing.assert_close(feats.grad, 2 * cell)


def test_bevdet_bev_pool_v2_matches_reference(device):
    from attbev_warp.compat.bevdet import bev_pool_v2
    from attbev_warp.ops import camera

    from test_camera import BOUNDS, SMALL, pool_inputs, random_rig

    geometry = camera.frustum_geometry_reference(*random_rig(2, 2), **SMALL).to(device)
    b, n, d, fh, fw, _ = geometry.shape
    depth, feats = pool_inputs(geometry, c=5, device=device)
    feat = feats.permute(0, 1, 3, 4, 2).contiguous()  # BEVDet keeps [B, N, fH, fW, C]
    # BEVDet's voxel_pooling_prepare_v2, with its (B, Z, Y, X) grid.
    lo, size = torch.tensor([-20.0, -20.0, -10.0], device=device), torch.tensor([1.0, 1.0, 20.0], device=device)
    cell = ((geometry.reshape(-1, 3) - lo) / size).floor().long()
    gx, gy, gz = 40, 40, 1
    ranks_depth = torch.arange(depth.numel(), device=device)
    ranks_feat = (torch.arange(b * n, device=device)[:, None, None] * fh * fw
                  + torch.arange(fh * fw, device=device)[None, None, :]).expand(b * n, d, fh * fw).reshape(-1)
    batch = torch.arange(b, device=device).repeat_interleave(n * d * fh * fw)
    kept = ((cell >= 0) & (cell < torch.tensor([gx, gy, gz], device=device))).all(1)
    ranks_bev = ((batch * gz + cell[:, 2]) * gy + cell[:, 1]) * gx + cell[:, 0]
    ranks_depth, ranks_feat, ranks_bev = ranks_depth[kept], ranks_feat[kept], ranks_bev[kept]
    order = ranks_bev.argsort()
    ranks_depth, ranks_feat, ranks_bev = ranks_depth[order], ranks_feat[order], ranks_bev[order]
    heads = torch.ones_like(ranks_bev, dtype=torch.bool)
    heads[1:] = ranks_bev[1:] != ranks_bev[:-1]
    starts = heads.nonzero().squeeze(1)
    lengths = torch.diff(starts, append=torch.tensor([len(ranks_bev)], device=device))
    depth.requires_grad_(True)
    feat.requires_grad_(True)
    out = bev_pool_v2(depth, feat, ranks_depth.int(), ranks_feat.int(), ranks_bev.int(), (b, gz, gy, gx, 5),
                      starts.int(), lengths.int())
    ref_xy = camera.bev_pool_reference(depth, feat.permute(0, 1, 4, 2, 3), geometry, **BOUNDS)  # [B, C, X, Y]
    want = ref_xy.view(b, 1, 5, gx, gy).permute(0, 2, 1, 4, 3)  # -> [B, C, Z, Y, X]
    assert out.shape == (b, 5, 1, gy, gx)
    torch.testing.assert_close(out, want)
    g = torch.randn_like(out)
    got_grads = torch.autograd.grad(out, (depth, feat), g)
    want_grads = torch.autograd.grad(want, (depth, feat), g)
    for a, w in zip(got_grads, want_grads):
        torch.testing.assert_close(a, w)


def test_bevdet_bev_pool_v2_rejects_indices_outside_their_tensors():
    """BEVDet's kernel reads and writes past its buffers for these; the twin raises, naming what is wrong."""
    from attbev_warp.compat.bevdet import bev_pool_v2

    depth, feat = torch.rand(1, 1, 2, 2, 2), torch.rand(1, 1, 2, 2, 4)  # D = 2, 2 x 2 pixels, C = 4
    i32 = lambda *v: torch.tensor(v, dtype=torch.int32)  # noqa: E731
    good = dict(ranks_depth=i32(0, 1, 2, 7), ranks_feat=i32(0, 1, 2, 3), ranks_bev=i32(0, 0, 3, 3),
                interval_starts=i32(0, 2), interval_lengths=i32(2, 2))
    call = lambda **kw: bev_pool_v2(depth, feat, bev_feat_shape=(1, 1, 2, 2, 4), **{**good, **kw})  # noqa: E731
    out = call()
    assert out.shape == (1, 4, 1, 2, 2)
    torch.testing.assert_close(out[0, :, 0, 0, 0], depth.view(-1)[0] * feat.view(4, 4)[0] + depth.view(-1)[1] * feat.view(4, 4)[1])
    for kw, match in (
        (dict(ranks_feat=i32(0, 1, 2, 4)), r"ranks_feat must lie in \[0, 4\)"),
        (dict(ranks_depth=i32(0, 1, 2, 8)), r"ranks_depth must lie in \[0, 8\)"),
        (dict(ranks_depth=i32(0, 1, 2, -3)), r"ranks_depth must lie in \[0, 8\)"),
        (dict(ranks_bev=i32(0, 0, 4, 4)), r"ranks_bev must lie in \[0, 4\)"),
        (dict(interval_lengths=i32(2, 5)), r"intervals .* lie in \[0, K = 4\)"),
        (dict(interval_lengths=i32(2, 0)), r"intervals .* non-empty"),
        (dict(ranks_bev=i32(0, 0, 3)), "ranks_bev must have the K = 4 entries"),
        (dict(interval_lengths=i32(2, 2, 0)), "interval_lengths must match"),
    ):
        with pytest.raises(ValueError, match=match):
            call(**kw)
    with pytest.raises(ValueError, match="bev_feat_shape must be 5 positive ints"):
        bev_pool_v2(depth, feat, bev_feat_shape=(1, 2, 2, 4), **good)
    with pytest.raises(ValueError, match="B = 2 must be depth's batch size 1"):
        bev_pool_v2(depth, feat, bev_feat_shape=(2, 1, 2, 2, 4), **good)
