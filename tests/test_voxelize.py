import math

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from attbev_warp import ops
from attbev_warp.testing import BEVFUSION_RANGE, BEVFUSION_VOXEL_SIZE, random_cloud, real_frame_points

VS, PCR = (1.0, 1.0, 0.5), (-40.0, -40.0, -5.0, 40.0, 40.0, 3.0)


def assert_voxels_equal(got, want):
    for name in ("coords", "point2voxel", "num_points"):
        g, w = getattr(got, name), getattr(want, name)
        assert g.dtype == w.dtype, name
        torch.testing.assert_close(g.cpu(), w.cpu(), rtol=0, atol=0, msg=name)


def assert_same_partition(got, want):
    """Unordered result: the same voxels and the same point grouping, voxels numbered by first point."""
    first = torch.full((got.coords.shape[0],), got.point2voxel.shape[0], dtype=torch.int64, device=got.coords.device)
    kept = got.point2voxel >= 0
    idx = torch.arange(len(kept), device=kept.device)[kept]
    first = first.scatter_reduce(0, got.point2voxel[kept], idx, "amin")
    assert bool((first[1:] > first[:-1]).all()), "voxels are not in order of first appearance"
    order = torch.argsort(got.coords[:, 0].long() * 2**40 + got.coords[:, 1].long() * 2**26
                          + got.coords[:, 2].long() * 2**12 + got.coords[:, 3].long())
    rank = torch.empty_like(order)
    rank[order] = torch.arange(len(order), device=order.device)
    p2v = torch.where(got.point2voxel >= 0, rank[got.point2voxel.clamp(min=0)], -1)
    assert_voxels_equal(ops.Voxels(got.coords[order], p2v, got.num_points[order]), want)


@pytest.mark.parametrize("n", [1, 17, 1000, 20000])
@pytest.mark.parametrize("batch_size", [None, 3])
def test_matches_reference(device, n, batch_size):
    pts = random_cloud(n, seed=n, extent=45.0, device=device)
    b = None if batch_size is None else torch.randint(0, batch_size, (n,), generator=torch.Generator().manual_seed(1)).to(device)
    want = ops.voxelize_reference(pts, VS, PCR, b)
    assert_voxels_equal(ops.voxelize(pts, VS, PCR, b), want)
    assert_same_partition(ops.voxelize(pts, VS, PCR, b, ordered=False), want)


def test_real_frame(device):
    pts = real_frame_points(device)
    got = ops.voxelize(pts, BEVFUSION_VOXEL_SIZE, BEVFUSION_RANGE)
    assert_voxels_equal(got, ops.voxelize_reference(pts, BEVFUSION_VOXEL_SIZE, BEVFUSION_RANGE))
    kept = got.point2voxel >= 0
    # The frame has 32,330 points strictly inside the range; the half-open grid keeps the same here.
    assert int(kept.sum()) == 32330
    assert int(got.num_points.sum()) == 32330
    assert got.coords[:, 1:].min() >= 0
    assert (got.coords[:, 1:].max(0).values < torch.tensor([1440, 1440, 40], device=device)).all()


def test_unordered_is_first_appearance(device):
    pts = torch.tensor([[5.5, 0, 0], [1.5, 0, 0], [5.6, 0, 0], [3.5, 0, 0]], device=device)
    got = ops.voxelize(pts, [1, 1, 1], [0, -1, -1, 10, 1, 1], ordered=False)
    assert got.coords[:, 1].tolist() == [5, 1, 3]
    assert got.point2voxel.tolist() == [0, 1, 0, 2]


def test_boundaries_and_non_finite(device):
    nan, inf = math.nan, math.inf
    pts = torch.tensor(
        [[0.0, 0.0, 0.0],  # min corner: kept
         [2.0, 0.5, 0.5],  # x == max: dropped (half-open)
         [1.999, 1.999, 1.999],  # kept, last cell
         [-1e-7, 0.5, 0.5],  # just below min: dropped (floor, not truncation)
         [nan, 0.5, 0.5], [inf, 0.5, 0.5], [0.5, -inf, 0.5], [1e30, 0.5, 0.5]],
        device=device)
    got = ops.voxelize(pts, [1, 1, 1], [0, 0, 0, 2, 2, 2])
    assert got.point2voxel.tolist() == [0, -1, 1, -1, -1, -1, -1, -1]
    assert got.coords.tolist() == [[0, 0, 0, 0], [0, 1, 1, 1]]


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float64])
def test_other_float_dtypes(device, dtype):
    pts = random_cloud(500, seed=3, device=device, dtype=dtype)
    assert_voxels_equal(ops.voxelize(pts, VS, PCR), ops.voxelize_reference(pts, VS, PCR))


def test_empty_and_all_out_of_range(device):
    for pts in (torch.empty((0, 4), device=device), torch.full((10, 4), 500.0, device=device)):
        got = ops.voxelize(pts, VS, PCR)
        assert got.coords.shape == (0, 4) and got.coords.dtype == torch.int32
        assert got.num_points.shape == (0,) and got.num_points.dtype == torch.int32
        assert got.point2voxel.dtype == torch.int64 and (got.point2voxel == -1).all()
        assert got.point2voxel.shape == (pts.shape[0],)


def test_does_not_touch_inputs(device):
    pts = random_cloud(300, device=device).requires_grad_(True)
    b = torch.zeros(300, dtype=torch.int64, device=device)
    before = pts.detach().clone(), b.clone()
    ops.voxelize(pts, VS, PCR, b)
    assert torch.equal(pts.detach(), before[0]) and torch.equal(b, before[1])
    assert pts.grad is None  # wrapping for Warp must not allocate a gradient


def test_non_contiguous_points(device):
    pts = random_cloud(400, channels=6, device=device)
    view = pts[::2, 1:]  # strided rows, offset columns
    assert_voxels_equal(ops.voxelize(view, VS, PCR), ops.voxelize_reference(view.contiguous(), VS, PCR))


@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        (dict(voxel_size=[0, 1, 1]), ValueError, "voxel_size"),
        (dict(voxel_size=[1, 1]), ValueError, "voxel_size must have 3"),
        (dict(point_cloud_range=[0, 0, 0, 0, 1, 1]), ValueError, "min < max"),
        (dict(point_cloud_range=[0, 0, 0, 1, 1, math.inf]), ValueError, "finite"),
        (dict(voxel_size=[10, 10, 10]), ValueError, "larger than"),
        (dict(points=torch.zeros(5, 2)), ValueError, "C >= 3"),
        (dict(points=torch.zeros(5, 3, dtype=torch.int32)), TypeError, "points must have dtype"),
        (dict(points=torch.zeros(5)), ValueError, "2 dimensions"),
        (dict(points=[[0, 0, 0]]), TypeError, "torch.Tensor"),
        (dict(batch_index=torch.zeros(4, dtype=torch.int64)), ValueError, "batch_index must be"),
        (dict(batch_index=torch.zeros(5)), TypeError, "batch_index must have dtype"),
        (dict(batch_index=torch.zeros(5, dtype=torch.int64, device="meta")), ValueError, "must be on cpu"),
        (dict(batch_index=torch.tensor([0, 1, -1, 0, 0])), ValueError, ">= 0"),
        (dict(batch_index=torch.full((5,), 2**31)), ValueError, "batch_index must be < 2"),  # int32 coords
        (dict(voxel_size="abc"), TypeError, "voxel_size must be a sequence of 3 numbers"),
        (dict(voxel_size=[1e-3, 1e-3, 1e-3], point_cloud_range=[0, 0, 0, 2000, 2000, 2000]), ValueError, "cannot pack"),
    ],
)
def test_bad_input(kwargs, exc, match):
    args = dict(points=torch.zeros(5, 4), voxel_size=[1, 1, 1], point_cloud_range=[0, 0, 0, 2, 2, 2])
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        ops.voxelize(args.pop("points"), **args)


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(0, 400),
    batch_size=st.integers(1, 4),
    size=st.tuples(*[st.floats(0.05, 3.0)] * 3),
    lo=st.tuples(*[st.floats(-20, 0)] * 3),
    extent=st.tuples(*[st.floats(0.5, 30)] * 3),
    seed=st.integers(0, 2**16),
)
@example(n=0, batch_size=1, size=(1.0, 2.9999999999999996, 1.0), lo=(0.0, 0.0, 0.0), extent=(1.0, 1.5, 1.0), seed=0)
def test_property_matches_reference(n, batch_size, size, lo, extent, seed):
    pcr = [*lo, *(l + e for l, e in zip(lo, extent))]
    # the op's cell counts, in float32 as mmcv's (float64 may round 0.5000000001 up where float32 has 0.5, even: 0)
    if np.any(np.round((np.float32(pcr[3:]) - np.float32(pcr[:3])) / np.float32(size)) < 1):
        return  # a voxel larger than the range is rejected, tested above
    pts = random_cloud(n, channels=3, extent=25.0, seed=seed)
    b = torch.randint(0, batch_size, (n,), generator=torch.Generator().manual_seed(seed))
    assert_voxels_equal(ops.voxelize(pts, size, pcr, b), ops.voxelize_reference(pts, size, pcr, b))


def test_unique_keys(device):
    keys = torch.randint(-3, 50, (2000,), generator=torch.Generator().manual_seed(0)).to(device)
    got, want = ops.unique_keys(keys), ops.unique_keys_reference(keys)
    for g, w in zip(got, want):
        torch.testing.assert_close(g.cpu(), w.cpu(), rtol=0, atol=0)
    big = torch.tensor([2**61 + 5, 7, 2**61 + 5, -1], device=device)
    assert ops.unique_keys(big).keys.tolist() == [7, 2**61 + 5]
    assert ops.unique_keys(torch.empty(0, dtype=torch.int64)).counts.shape == (0,)
    with pytest.raises(TypeError, match="keys must have dtype"):
        ops.unique_keys(keys.int())


def test_opcheck(device):
    pts = random_cloud(300, device=device)
    b = torch.randint(0, 2, (300,), device=device)
    torch.library.opcheck(torch.ops.attbev.voxelize, (pts, b, list(VS), list(PCR), True))
    torch.library.opcheck(torch.ops.attbev.voxelize, (pts, None, list(VS), list(PCR), False))
    torch.library.opcheck(torch.ops.attbev.unique_keys, (torch.randint(-1, 9, (50,), device=device), True))
