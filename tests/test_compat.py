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
    assert feats.grad.sum() == got.numel()  # max: each voxel channel's gradient reaches exactly one point


def test_dynamic_scatter_bad_input():
    with pytest.raises(ValueError, match="coors must be"):
        mmcv.dynamic_scatter(torch.zeros(4, 2), torch.zeros(3, 3, dtype=torch.int32))
    with pytest.raises(TypeError, match="coors must have dtype"):
        mmcv.dynamic_scatter(torch.zeros(4, 2), torch.zeros(4, 3))
