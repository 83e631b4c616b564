"""Per-stage timing of the full detector on the bundled real frame (voxelization included), random weights."""

from __future__ import annotations

import torch

from attbev_warp.bench.harness import Case
from attbev_warp.data import sample
from attbev_warp.models import build_model


def cases(device: torch.device, preset: str = "attbev") -> list[Case]:
    torch.manual_seed(0)
    model = build_model(preset).eval().to(device)
    batch = sample.sample_batch(model.cfg.image_size, device)
    images, points = batch["images"], batch["points"]
    calib = [batch[k] for k in ("lidar2image", "camera_intrinsics", "camera2lidar", "img_aug_matrix", "lidar_aug_matrix")]
    with torch.no_grad():
        cam = model.img_neck(model.img_backbone(images.flatten(0, 1)))[0]
        cam = cam.view(1, 6, *cam.shape[1:])
        cam_bev = model.view_transform(cam, points, *calib)
        feats, coords = model.pts_voxel_encoder(points)
        lidar_bev = model.pts_middle_encoder(feats, coords, 1)
        fused = model.fusion_layer([cam_bev, lidar_bev])
        neck = model.pts_neck(model.pts_backbone(fused))

    def stage(fn):
        def run():
            with torch.no_grad():
                fn()
        return run

    return [
        Case(f"{preset}: voxelize + VFE", f"{points[0].shape[0] // 1000}k pts", stage(lambda: model.pts_voxel_encoder(points)), None),
        Case(f"{preset}: sparse encoder", f"{coords.shape[0] // 1000}k voxels", stage(lambda: model.pts_middle_encoder(feats, coords, 1)), None),
        Case(f"{preset}: Swin-T + FPN", "6x3x256x704", stage(lambda: model.img_neck(model.img_backbone(images.flatten(0, 1)))), None),
        Case(f"{preset}: view transform", "6x256x32x88", stage(lambda: model.view_transform(cam, points, *calib)), None),
        Case(f"{preset}: fuser", "80+256 -> 256, 180^2", stage(lambda: model.fusion_layer([cam_bev, lidar_bev])), None),
        Case(f"{preset}: SECOND + FPN", "256 -> 512, 180^2", stage(lambda: model.pts_neck(model.pts_backbone(fused))), None),
        Case(f"{preset}: head + decode", "200 queries", stage(lambda: model.bbox_head.decode(model.bbox_head(neck))), None),
        Case(f"{preset}: whole predict", "1 frame", lambda: model.predict(batch), None),
    ]
