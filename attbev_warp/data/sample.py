"""The real nuScenes frame bundled with the package (nuScenes, Motional, CC BY-NC-SA 4.0: see bundled/ATTRIBUTION.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from attbev_warp.data.infos import CAMERAS  # noqa: F401 - re-exported: the six cameras in BEVFusion order

SAMPLE_DIR = Path(__file__).parent / "bundled" / "nuscenes"
SAMPLE_TOKEN = "ca9a282c9e77460f8360f564131a8af5"
LIDAR_FILE = SAMPLE_DIR / "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
INFO_FILE = SAMPLE_DIR / "n015-2018-07-24-11-22-45+0800.pkl"


def load_points() -> np.ndarray:
    """The LIDAR_TOP sweep: float32 [34688, 5] as (x, y, z, intensity, ring index), LiDAR frame, metres."""
    return np.fromfile(LIDAR_FILE, dtype=np.float32).reshape(-1, 5)


def camera_image(camera: str) -> Path:
    """Path of the 1600x900 JPEG of ``camera`` (one of :data:`CAMERAS`)."""
    if camera not in CAMERAS:
        raise ValueError(f"camera must be one of {CAMERAS}, got {camera!r}")
    (path,) = SAMPLE_DIR.glob(f"*__{camera}__*.jpg")
    return path


def sample_batch(image_size=(256, 704), device="cpu") -> dict:
    """The bundled frame as a one-sample detector batch (see :class:`~attbev_warp.data.infos.InfoPklDataset`)."""
    from attbev_warp.data.infos import InfoPklDataset, collate

    return collate([InfoPklDataset(INFO_FILE, SAMPLE_DIR, image_size)[0]], device)
