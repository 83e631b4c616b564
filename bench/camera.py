"""Camera view-transform benchmarks: BEVFusion nuScenes shapes (B=1, 6 cams, D=118, 32x88, C=80, 360x360)."""

from __future__ import annotations

import torch

from attbev_warp.bench.harness import Case
from attbev_warp.ops import camera
from attbev_warp.testing import real_rig, sweeps_cloud

C = 80


def _bev_pool_v2_style(depth, feats, plan):
    """BEVPoolv2 in torch: gather the kept points' depth x feature (K x C) and index_add them."""
    b, gz, gx, gy = plan.bev_shape
    x = feats.permute(0, 1, 3, 4, 2).reshape(-1, feats.shape[2])[plan.ranks_feat.long()]
    x = x * depth.reshape(-1)[plan.ranks_depth.long(), None]
    out = x.new_zeros((b * gz * gx * gy, x.shape[1])).index_add_(0, plan.ranks_bev.long(), x)
    return out.view(b, gz, gx, gy, -1).permute(0, 1, 4, 2, 3).reshape(b, -1, gx, gy)


def cases(device: torch.device) -> list[Case]:
    rig = real_rig(device)
    geom_args = (rig["cam2lidar"], rig["camera_intrinsics"], rig["img_aug"], rig["lidar_aug"])
    geometry = camera.frustum_geometry(*geom_args)
    plan = camera.bev_pool_plan(geometry)
    gen = torch.Generator(device=device).manual_seed(0)
    depth = torch.rand((1, 6, 118, 32, 88), generator=gen, device=device).softmax(2).requires_grad_(True)
    feats = torch.rand((1, 6, C, 32, 88), generator=gen, device=device).requires_grad_(True)
    points = [sweeps_cloud(10, device)]

    _, gz, gx, gy = plan.bev_shape
    grad = torch.ones((1, gz * C, gx, gy), device=device)  # the BEV output's gradient, made once for every call
    # ... in the storage of the output it belongs to (as a conv's backward hands it over): bev_pool's is
    # channels_last, the reference's NCHW; a gradient in the other storage costs the op a 41 MB transposing copy
    grad_cl = grad.contiguous(memory_format=torch.channels_last)

    def fwd_bwd(fn, grad):
        """The op's forward and backward: the input gradients are returned (torch.autograd.grad), as when they flow
        on to the depth net, not accumulated into ``.grad`` (a 41 MB fill and two adds a call that are the
        harness's, not the op's)."""
        def run():
            return torch.autograd.grad(fn(), (depth, feats), grad)
        return run

    size = "6x118x32x88, C=80, 360^2"
    depth_h, feats_h = depth.detach().half(), feats.detach().half()
    feats_cl = feats.detach().permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)
    plane_major = [plan.ranks_depth, plan.ranks_feat, plan.pool, plan.pixel_groups, list(plan.bev_shape), gx * gy]
    return [
        # The (c, x, y)-plane writes of the earlier layout against the cell-major (channels_last) rows of now.
        Case("bev_pool fwd cell-major out (vs C-plane writes)", size, lambda: camera.bev_pool(depth.detach(), feats.detach(), plan),
             lambda: camera._pool(depth.detach(), feats.detach(), *plane_major)),
        Case("bev_pool fwd channels-last feats (vs v2-style)", size,
             lambda: camera.bev_pool(depth.detach(), feats_cl, plan), lambda: _bev_pool_v2_style(depth.detach(), feats_cl, plan)),
        Case("frustum_geometry", "6 cams, 118x32x88", lambda: camera.frustum_geometry(*geom_args),
             lambda: camera.frustum_geometry_reference(*geom_args)),
        Case("bev_pool_plan", f"{geometry[..., 0].numel() // 1000}k frustum pts", lambda: camera.bev_pool_plan(geometry), None),
        Case("bev_pool fwd", size, lambda: camera.bev_pool(depth.detach(), feats.detach(), plan),
             lambda: camera.bev_pool_reference(depth.detach(), feats.detach(), geometry)),
        Case("bev_pool fwd (vs v2-style)", size, lambda: camera.bev_pool(depth.detach(), feats.detach(), plan),
             lambda: _bev_pool_v2_style(depth.detach(), feats.detach(), plan)),
        # Under autocast the depth net hands over half tensors: read as they are (half the bytes), summed in float32.
        Case("bev_pool fwd fp16 inputs (vs fp32)", size, lambda: camera.bev_pool(depth_h, feats_h, plan),
             lambda: camera.bev_pool(depth.detach(), feats.detach(), plan)),
        Case("bev_pool fwd+bwd", size, fwd_bwd(lambda: camera.bev_pool(depth, feats, plan), grad_cl),
             fwd_bwd(lambda: camera.bev_pool_reference(depth, feats, geometry), grad)),
        Case("points_to_depth", f"{points[0].shape[0] // 1000}k pts x 6 cams",
             lambda: camera.points_to_depth(points, rig["lidar2image"], rig["img_aug"], rig["lidar_aug"]),
             lambda: camera.points_to_depth_reference(points, rig["lidar2image"], rig["img_aug"], rig["lidar_aug"])),
    ]
