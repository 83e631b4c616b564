"""The real nuScenes frame bundled with the package (nuScenes, Motional, CC BY-NC-SA 4.0: see bundled/ATTRIBUTION.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

SAMPLE_DIR = Path(__file__).parent / "bundled" / "nuscenes"
SAMPLE_TOKEN = "ca9a282c9e77460f8360f564131a8af5"
LIDAR_FILE = SAMPLE_DIR / "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
INFO_FILE = SAMPLE_DIR / "n015-2018-07-24-11-22-45+0800.pkl"
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")


def load_points() -> np.ndarray:
    """The LIDAR_TOP sweep: float32 [34688, 5] as (x, y, z, intensity, ring index), LiDAR frame, metres."""
    return np.fromfile(LIDAR_FILE, dtype=np.float32).reshape(-1, 5)


def camera_image(camera: str) -> Path:
    """Path of the 1600x900 JPEG of ``camera`` (one of :data:`CAMERAS`)."""
    if camera not in CAMERAS:
        raise ValueError(f"camera must be one of {CAMERAS}, got {camera!r}")
    (path,) = SAMPLE_DIR.glob(f"*__{camera}__*.jpg")
    return path


# BEVFusion's image normalisation (RGB, ImageNet statistics in 0..255).
IMAGE_MEAN = (123.675, 116.28, 103.53)
IMAGE_STD = (58.395, 57.12, 57.375)


def sample_batch(image_size=(256, 704), device="cpu") -> dict:
    """The bundled frame as a one-sample detector batch, with BEVFusion's test-time image pipeline.

    Images: resize by 0.48 * W / 704 (bicubic), bottom crop centred horizontally (BEVFusion's
    (32, 176, 736, 432) crop at 704 x 256), normalise. Points: the key frame with its 5th column
    (the time lag) set to 0. Calibration from the info file (see ``attbev_warp.data.infos``).
    """
    import torch
    from PIL import Image

    from attbev_warp.data import infos

    h, w = image_size
    scale = 0.48 * w / 704
    info = infos.load_info_pkl(INFO_FILE)["data_list"][0]
    rig = infos.camera_rig(info, CAMERAS)
    images, augs = [], []
    for cam in CAMERAS:
        img = Image.open(camera_image(cam)).convert("RGB")
        rw, rh = round(img.width * scale), round(img.height * scale)
        x0, y0 = (rw - w) // 2, rh - h
        img = img.resize((rw, rh), Image.BICUBIC).crop((x0, y0, x0 + w, y0 + h))
        images.append(np.asarray(img, dtype=np.float32))
        augs.append([[scale, 0, 0, -x0], [0, scale, 0, -y0], [0, 0, 1, 0], [0, 0, 0, 1]])
    imgs = (torch.from_numpy(np.stack(images)) - torch.tensor(IMAGE_MEAN)) / torch.tensor(IMAGE_STD)
    points = torch.from_numpy(load_points().copy())
    points[:, 4] = 0.0
    f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32, device=device)[None]  # noqa: E731
    return {
        "points": [points.to(device)],
        "images": imgs.permute(0, 3, 1, 2)[None].contiguous().to(device),
        "lidar2image": f32(rig["lidar2image"]),
        "camera_intrinsics": f32(rig["cam2img"]),
        "camera2lidar": f32(rig["cam2lidar"]),
        "img_aug_matrix": f32(augs),
        "lidar_aug_matrix": torch.eye(4, device=device)[None],
        "token": SAMPLE_TOKEN,
    }
