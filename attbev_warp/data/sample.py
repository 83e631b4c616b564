"""The real nuScenes frame bundled with the package (nuScenes, Motional, CC BY-NC-SA 4.0: see bundled/ATTRIBUTION.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from attbev_warp.data.infos import CAMERAS, InfoPklDataset, collate  # CAMERAS re-exported: BEVFusion's order

SAMPLE_DIR = Path(__file__).parent / "bundled" / "nuscenes"
SAMPLE_TOKEN = "ca9a282c9e77460f8360f564131a8af5"
LIDAR_FILE = SAMPLE_DIR / "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
INFO_FILE = SAMPLE_DIR / "n015-2018-07-24-11-22-45+0800.pkl"
__all__ = ["CAMERAS", "INFO_FILE", "LIDAR_FILE", "SAMPLE_DIR", "SAMPLE_TOKEN", "load_points", "sample_batch"]


def load_points() -> np.ndarray:
    """The LIDAR_TOP sweep: float32 [34688, 5] as (x, y, z, intensity, ring index), LiDAR frame, metres."""
    return np.fromfile(LIDAR_FILE, dtype=np.float32).reshape(-1, 5)


def sample_batch(image_size=(256, 704), device="cpu") -> dict:
    """The bundled frame as a one-sample detector batch (see :class:`~attbev_warp.data.infos.InfoPklDataset`)."""
    return collate([InfoPklDataset(INFO_FILE, SAMPLE_DIR, image_size)[0]], device)
