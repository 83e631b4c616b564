import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from attbev_warp import ops
from attbev_warp.testing import BEVFUSION_RANGE, BEVFUSION_VOXEL_SIZE, random_cloud, real_frame_points, sweeps_cloud


def mmcv_serial(points, voxel_size, pcr, max_points, max_voxels):
    """mmcv's deterministic hard voxelization written as its serial pass over the points (the spec)."""
    lo, size = torch.tensor(pcr[:3]), torch.tensor(voxel_size, dtype=torch.float32)
    grid = torch.round((torch.tensor(pcr[3:]) - lo) / size).long().tolist()
    voxel_of, voxels, coords, counts = {}, [], [], []
    for p in points.cpu():
        cell = torch.floor((p[:3].float() - lo) / size)
        if not all(0 <= c < g for c, g in zip(cell.tolist(), grid)):
            continue
        key = tuple(int(c) for c in cell)
        if key not in voxel_of:
            if len(voxels) >= max_voxels:
                continue
            voxel_of[key] = len(voxels)
            voxels.append(torch.zeros((max_points, len(p)), dtype=points.dtype))
            coords.append(key)
            counts.append(0)
        v = voxel_of[key]
        if counts[v] < max_points:
            voxels[v][counts[v]] = p
            counts[v] += 1
    m = len(voxels)
    return ops.HardVoxels(
        torch.stack(voxels) if m else torch.zeros((0, max_points, points.shape[1]), dtype=points.dtype),
        torch.tensor(coords, dtype=torch.int32).reshape(m, 3),
        torch.tensor(counts, dtype=torch.int32),
    )


def assert_hard_equal(got, want):
    for name in ("voxels", "coords", "num_points"):
        g, w = getattr(got, name), getattr(want, name)
        assert g.dtype == w.dtype and g.shape == w.shape, name
        torch.testing.assert_close(g.cpu(), w.cpu(), rtol=0, atol=0, msg=name)


@pytest.mark.parametrize("n, max_points, max_voxels", [(1, 1, 1), (500, 3, 40), (3000, 5, 100000), (3000, 2, 17)])
def test_matches_serial_spec_and_reference(device, n, max_points, max_voxels):
    pts = random_cloud(n, channels=4, extent=12.0, seed=n + max_voxels, device=device)
    vs, pcr = (2.0, 2.0, 2.0), (-10.0, -10.0, -5.0, 10.0, 10.0, 3.0)
    want = mmcv_serial(pts, vs, pcr, max_points, max_voxels)
    assert_hard_equal(ops.hard_voxelize(pts, vs, pcr, max_points, max_voxels), want)
    assert_hard_equal(ops.hard_voxelize_reference(pts, vs, pcr, max_points, max_voxels), want)


def test_real_frame_bevfusion_config(device):
    pts = real_frame_points(device)
    got = ops.hard_voxelize(pts, BEVFUSION_VOXEL_SIZE, BEVFUSION_RANGE, 10, 160000)
    assert_hard_equal(got, ops.hard_voxelize_reference(pts, BEVFUSION_VOXEL_SIZE, BEVFUSION_RANGE, 10, 160000))
    assert got.num_points.max() <= 10 and got.num_points.min() >= 1


def test_real_frame_prefix_matches_serial_spec(device):
    pts = real_frame_points(device)[:4000]
    assert_hard_equal(ops.hard_voxelize(pts, BEVFUSION_VOXEL_SIZE, BEVFUSION_RANGE, 10, 1500),
                      mmcv_serial(pts, BEVFUSION_VOXEL_SIZE, BEVFUSION_RANGE, 10, 1500))


def test_sweeps_cap_voxels_and_points(device):
    pts = sweeps_cloud(3, device)  # sweeps overlap, so many voxels exceed max_points
    got = ops.hard_voxelize(pts, BEVFUSION_VOXEL_SIZE, BEVFUSION_RANGE, 2, 30000)
    assert got.voxels.shape[0] == 30000 and int(got.num_points.max()) == 2
    assert_hard_equal(got, ops.hard_voxelize_reference(pts, BEVFUSION_VOXEL_SIZE, BEVFUSION_RANGE, 2, 30000))


@pytest.mark.parametrize("dtype", [torch.float16, torch.float64])
def test_dtypes(device, dtype):
    pts = random_cloud(800, seed=1, device=device, dtype=dtype)
    vs, pcr = (4.0, 4.0, 2.0), (-40.0, -40.0, -5.0, 40.0, 40.0, 3.0)
    got = ops.hard_voxelize(pts, vs, pcr, 4, 300)
    assert got.voxels.dtype == dtype
    assert_hard_equal(got, ops.hard_voxelize_reference(pts, vs, pcr, 4, 300))


def test_empty_nan_and_out_of_range(device):
    vs, pcr = (1.0, 1.0, 1.0), (0.0, 0.0, 0.0, 4.0, 4.0, 4.0)
    empty = ops.hard_voxelize(torch.empty((0, 5), device=device), vs, pcr, 3, 10)
    assert empty.voxels.shape == (0, 3, 5) and empty.coords.shape == (0, 3) and empty.num_points.shape == (0,)
    pts = torch.tensor([[math.nan, 1, 1], [1.5, 1.5, 1.5], [math.inf, 0, 0], [9, 9, 9], [1.2, 1.1, 1.9]], device=device)
    got = ops.hard_voxelize(pts, vs, pcr, 3, 10)
    assert got.coords.tolist() == [[1, 1, 1]] and got.num_points.tolist() == [2]
    assert got.voxels[0, :2].tolist() == [pts[1].tolist(), pts[4].tolist()]
    assert not got.voxels[0, 2].any()


def test_does_not_touch_inputs(device):
    pts = random_cloud(300, device=device)
    before = pts.clone()
    ops.hard_voxelize(pts, (2.0, 2.0, 2.0), (-10.0, -10.0, -5.0, 10.0, 10.0, 3.0), 3, 50)
    assert torch.equal(pts, before)


def test_bad_input():
    pts = torch.zeros(5, 4)
    with pytest.raises(ValueError, match="max_points must be > 0"):
        ops.hard_voxelize(pts, [1, 1, 1], [0, 0, 0, 2, 2, 2], 0, 10)
    with pytest.raises(TypeError, match="max_voxels must be an int"):
        ops.hard_voxelize(pts, [1, 1, 1], [0, 0, 0, 2, 2, 2], 3, 10.0)
    with pytest.raises(ValueError, match="voxel_size"):
        ops.hard_voxelize(pts, [1, -1, 1], [0, 0, 0, 2, 2, 2], 3, 10)
    with pytest.raises(TypeError, match="points must have dtype"):
        ops.hard_voxelize(pts.long(), [1, 1, 1], [0, 0, 0, 2, 2, 2], 3, 10)
    with pytest.raises(ValueError, match="cannot pack"):  # 4e6 ** 3 cells: keys past the sort's 62 bits
        ops.hard_voxelize(pts, [1e-6] * 3, [0, 0, 0, 4, 4, 4], 5, 10)


@settings(max_examples=30, deadline=None)
@given(
    n=st.integers(0, 300),
    max_points=st.integers(1, 6),
    max_voxels=st.integers(1, 200),
    size=st.floats(0.5, 6.0),
    seed=st.integers(0, 2**16),
)
def test_property_matches_serial_spec(n, max_points, max_voxels, size, seed):
    pts = random_cloud(n, channels=4, extent=15.0, seed=seed)
    vs, pcr = (size, size, size / 2), (-12.0, -12.0, -4.0, 12.0, 12.0, 3.0)
    assert_hard_equal(ops.hard_voxelize(pts, vs, pcr, max_points, max_voxels),
                      mmcv_serial(pts, vs, pcr, max_points, max_voxels))


def test_opcheck(device):
    pts = random_cloud(300, device=device)
    torch.library.opcheck(torch.ops.attbev.hard_voxelize, (pts, [2.0, 2.0, 2.0], [-10.0, -10.0, -5.0, 10.0, 10.0, 3.0], 3, 40))
