"""Points -> voxels benchmarks: a nuScenes-size 10-sweep cloud built from the bundled real frame."""

from __future__ import annotations

import torch

from attbev_warp import ops
from attbev_warp.bench.harness import Case
from attbev_warp.testing import BEVFUSION_RANGE, BEVFUSION_VOXEL_SIZE, real_frame_points, sweeps_cloud

VS, PCR = BEVFUSION_VOXEL_SIZE, BEVFUSION_RANGE


def _voxelize_mean(points: torch.Tensor):
    v = ops.voxelize(points, VS, PCR)
    return ops.dynamic_scatter(points, v.point2voxel, v.coords.shape[0], "mean"), v.coords


def _voxelize_mean_reference(points: torch.Tensor):
    v = ops.voxelize_reference(points, VS, PCR)
    return ops.dynamic_scatter_reference(points, v.point2voxel, v.coords.shape[0], "mean"), v.coords


def cases(device: torch.device) -> list[Case]:
    frame = real_frame_points(device)
    cloud = sweeps_cloud(10, device)
    n = f"{cloud.shape[0] // 1000}k pts"
    p2v = ops.voxelize(cloud, VS, PCR).point2voxel
    m = int(p2v.max()) + 1
    feats = cloud.clone().requires_grad_(True)

    def max_fwd_bwd(scatter):
        return lambda: scatter(feats, p2v, m, "max").sum().backward()

    return [
        Case("voxelize+dynamic_mean", f"1 sweep, {frame.shape[0] // 1000}k pts",
             lambda: _voxelize_mean(frame), lambda: _voxelize_mean_reference(frame)),
        Case("voxelize+dynamic_mean", f"10 sweeps, {n}", lambda: _voxelize_mean(cloud), lambda: _voxelize_mean_reference(cloud)),
        Case("voxelize", f"10 sweeps, {n}", lambda: ops.voxelize(cloud, VS, PCR), lambda: ops.voxelize_reference(cloud, VS, PCR)),
        Case("voxelize(ordered=False)", f"10 sweeps, {n}", lambda: ops.voxelize(cloud, VS, PCR, ordered=False), None),
        Case("dynamic_scatter mean", f"{n}, C=5, M={m // 1000}k", lambda: ops.dynamic_scatter(cloud, p2v, m, "mean"),
             lambda: ops.dynamic_scatter_reference(cloud, p2v, m, "mean")),
        Case("dynamic_scatter max f+b", f"{n}, C=5, M={m // 1000}k", max_fwd_bwd(ops.dynamic_scatter),
             max_fwd_bwd(ops.dynamic_scatter_reference)),
        Case("hard_voxelize 10p/160k", f"10 sweeps, {n}", lambda: ops.hard_voxelize(cloud, VS, PCR, 10, 160000),
             lambda: ops.hard_voxelize_reference(cloud, VS, PCR, 10, 160000)),
    ]
