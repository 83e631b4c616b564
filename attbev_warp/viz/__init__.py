"""Pictures of a sample and its detections: a bird's-eye view and the six cameras with projected boxes.

Boxes are the detector's ``[K, 9]`` rows (x, y, z_bottom, dx, dy, dz, yaw, vx, vy) in the LiDAR
frame. Images are the network inputs (normalised ``[6, 3, H, W]``), so the projection is the
detector's own chain: ``img_aug @ lidar2image``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from attbev_warp.data.infos import CAMERAS, IMAGE_MEAN, IMAGE_STD

CLASS_COLOURS = ("#e6194b", "#f58231", "#ffe119", "#bfef45", "#3cb44b", "#42d4f4", "#4363d8", "#911eb4",
                 "#f032e6", "#a9a9a9")  # BEVFusion's class order
GT_COLOUR = "#00ff00"


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """[K, 8, 3] corners: the bottom face (counter-clockwise from +x +y), then the top face."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 9)
    x, y, z, dx, dy, dz, yaw = (boxes[:, i] for i in range(7))
    sx = np.array([1, -1, -1, 1]) * 0.5
    sy = np.array([1, 1, -1, -1]) * 0.5
    lx, ly = dx[:, None] * sx, dy[:, None] * sy  # [K, 4] in the box frame
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    px, py = x[:, None] + c * lx - s * ly, y[:, None] + s * lx + c * ly
    bottom = np.stack([px, py, np.repeat(z[:, None], 4, 1)], -1)
    top = bottom + np.stack([np.zeros_like(px), np.zeros_like(px), np.repeat(dz[:, None], 4, 1)], -1)
    return np.concatenate([bottom, top], 1)


def _shown(scores: np.ndarray, top: int) -> np.ndarray:
    return np.argsort(-scores)[:top]


def draw_bev(
    path: str | Path,
    points: np.ndarray,
    boxes: np.ndarray,
    scores: np.ndarray,
    labels: np.ndarray,
    gt_boxes: np.ndarray | None = None,
    title: str = "",
    extent: float = 54.0,
    top: int = 50,
) -> None:
    """A bird's-eye PNG: x up, y left (the LiDAR frame seen from above), points grey, GT green, the ``top``
    highest-scoring detections in class colours."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 8), dpi=100)
    pts = np.asarray(points)[:, :2]
    keep = (np.abs(pts) < extent).all(1)
    ax.scatter(-pts[keep, 1], pts[keep, 0], s=0.2, c="#808080", linewidths=0)
    def outline(box, colour, width):
        ring = np.vstack([box, box[:1]])
        ax.plot(-ring[:, 1], ring[:, 0], color=colour, linewidth=width)

    if gt_boxes is not None and len(gt_boxes):
        for box in box_corners(gt_boxes)[:, :4]:
            outline(box, GT_COLOUR, 1.6)
    shown = _shown(np.asarray(scores), top)
    for box, i in zip(box_corners(np.asarray(boxes)[shown])[:, :4], shown):
        outline(box, CLASS_COLOURS[int(labels[i]) % len(CLASS_COLOURS)], 1.0)
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_xlabel("-y (m)")
    ax.set_ylabel("x (m)")
    ax.set_title(title.replace(" - ", "\n"), fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))


def project(corners: np.ndarray, lidar2image: np.ndarray, img_aug: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels [K, 8, 2] of LiDAR-frame corners in one camera's network input, and [K, 8] in front of it."""
    homo = np.concatenate([corners, np.ones((*corners.shape[:2], 1))], -1)
    cam = homo @ np.asarray(lidar2image, dtype=np.float64).T
    depth = cam[..., 2]
    uv = cam[..., :2] / np.clip(depth, 1e-5, None)[..., None]
    aug = np.asarray(img_aug, dtype=np.float64)
    pix = np.concatenate([uv, np.ones_like(depth)[..., None]], -1) @ aug[:3, :3].T + aug[:3, 3]
    return pix[..., :2], depth > 0.1


def camera_mosaic(
    path: str | Path,
    images: np.ndarray,
    lidar2image: np.ndarray,
    img_aug: np.ndarray,
    boxes: np.ndarray,
    scores: np.ndarray,
    labels: np.ndarray,
    gt_boxes: np.ndarray | None = None,
    title: str = "",
    top: int = 50,
    names: Sequence[str] = CAMERAS,
) -> None:
    """The six network-input images in a 2 x 3 grid with the ``top`` detections' boxes and the GT (green)
    projected, under a title bar."""
    from PIL import Image, ImageDraw

    images = np.asarray(images)
    n, _, h, w = images.shape
    rgb = np.clip(images.transpose(0, 2, 3, 1) * IMAGE_STD + IMAGE_MEAN, 0, 255).astype(np.uint8)
    bar = 22
    canvas = Image.new("RGB", (3 * w, 2 * h + bar), "black")
    shown = _shown(np.asarray(scores), top)
    gt = np.zeros((0, 9)) if gt_boxes is None else np.asarray(gt_boxes).reshape(-1, 9)
    corners = box_corners(np.concatenate([gt, np.asarray(boxes)[shown]]))
    colours = [GT_COLOUR] * len(gt) + [CLASS_COLOURS[int(labels[i]) % len(CLASS_COLOURS)] for i in shown]
    for cam in range(n):
        tile = Image.fromarray(rgb[cam])
        draw = ImageDraw.Draw(tile)
        pix, front = project(corners, lidar2image[cam], img_aug[cam])
        for k, colour in enumerate(colours):
            if not front[k].all():
                continue
            for a, b in EDGES:
                draw.line([tuple(pix[k, a]), tuple(pix[k, b])], fill=colour, width=1)
        draw.text((4, 4), names[cam] if cam < len(names) else str(cam), fill="white")
        canvas.paste(tile, ((cam % 3) * w, bar + (cam // 3) * h))
    ImageDraw.Draw(canvas).text((6, 5), title, fill="white")
    canvas.save(path)
