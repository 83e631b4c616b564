import torch

from attbev_warp import ops
from attbev_warp.nn import DynamicSimpleVFE, HardSimpleVFE
from attbev_warp.testing import BEVFUSION_RANGE, BEVFUSION_VOXEL_SIZE, real_frame_points, sweeps_cloud

VS, PCR = BEVFUSION_VOXEL_SIZE, BEVFUSION_RANGE


def test_dynamic_vfe_batch(device):
    a, b = real_frame_points(device), sweeps_cloud(2, device)[30000:]
    vfe = DynamicSimpleVFE(VS, PCR)
    feats, coords = vfe([a, b])
    assert coords.dtype == torch.int32 and coords.shape[1] == 4 and feats.shape == (coords.shape[0], 5)
    for i, cloud in enumerate((a, b)):
        single_feats, single_coords = vfe(cloud)
        sel = coords[:, 0] == i
        assert torch.equal(coords[sel][:, 1:], single_coords[:, 1:])
        torch.testing.assert_close(feats[sel], single_feats)
    v = ops.voxelize_reference(a, VS, PCR)
    torch.testing.assert_close(vfe(a)[0], ops.dynamic_scatter_reference(a, v.point2voxel, v.coords.shape[0], "mean"))
    assert "voxel_size=[0.075, 0.075, 0.2]" in repr(vfe)


def test_hard_vfe_mean_of_first_points(device):
    a = sweeps_cloud(3, device)
    vfe = HardSimpleVFE(VS, PCR, max_points=10, max_voxels=(1000, 70000), num_features=4).eval()
    feats, coords = vfe([a, a[:5000]])
    hv = ops.hard_voxelize(a, VS, PCR, 10, 70000)
    m = hv.coords.shape[0]
    assert torch.equal(coords[:m, 1:], hv.coords) and (coords[:m, 0] == 0).all() and (coords[m:, 0] == 1).all()
    want = torch.stack([hv.voxels[i, : hv.num_points[i], :4].mean(0) for i in range(0, m, 97)])
    torch.testing.assert_close(feats[:m:97], want)
    assert vfe.train()(a)[0].shape == (1000, 4)
