"""Training-time augmentations of BEVFusion (mmdet3d ``projects/BEVFusion``), in numpy, with an explicit RNG.

Every random function takes a ``numpy.random.Generator`` and draws from nothing else, so a seed reproduces a
sample exactly. Each random function has an explicit-arguments twin that draws nothing
(:func:`image_aug_matrix` / :func:`apply_image_aug`, :func:`rot_scale_trans`, :func:`flip_3d`).

Camera images (``ImageAug3D``), done per camera while loading, before normalisation:
    PIL resize to ``(int(W * resize), int(H * resize))`` (BICUBIC), crop ``(x0, y0, x1, y1)``, optional
    left-right flip, then PIL ``rotate(rotate_deg)`` (counter-clockwise on screen, about the crop centre,
    NEAREST, black fill; a resize below fW / W gives a crop reaching past the right edge, padded black, as
    in BEVFusion). The 4x4 ``img_aug_matrix`` maps an original pixel ``(u, v)`` to the augmented
    pixel in its top-left 2x2 block and rows 0-1 of column 3; it is the identity elsewhere, so the depth
    column passes through. At test time it is ``[[s, 0, 0, -x0], [0, s, 0, -y0], [0, 0, 1, 0], [0, 0, 0, 1]]``
    (:func:`attbev_warp.data.infos.load_camera_image`). The view transform undoes it on the frustum
    (spec §2.2 get_geometry step 1-2) and applies it to projected LiDAR points (depth map step 4).

LiDAR (``BEVFusionGlobalRotScaleTrans``, ``BEVFusionRandomFlip3D``, ``PointShuffle``), on the sample dict:
    ``points`` and ``gt_boxes`` move into the augmented LiDAR frame, and the 4x4 ``lidar_aug_matrix``
    (original LiDAR frame -> augmented frame) is left-multiplied by each step's matrix. The camera matrices
    (``lidar2image``, ``camera2lidar``, ...) stay those of the original frame: the model applies
    ``lidar_aug_matrix`` to the frustum geometry (get_geometry step 5) and undoes it before projecting
    points into the images (depth map step 2), so nothing else may be changed here.

Boxes are ``[K, 9]`` ``(x, y, z_bottom, dx, dy, dz, yaw, vx, vy)`` in mmdet3d's ``LiDARInstance3DBoxes``
convention (yaw counter-clockwise about +z from +x). Yaw is updated exactly as mmdet3d does and is not
wrapped (a vertical flip gives ``pi - yaw``); BEVFusion's ``ObjectRangeFilter`` wraps it later.

Functions return a new dict (a shallow copy of the input with new arrays for what changed); the caller's
arrays are never written to. Points and boxes keep their dtype; the arithmetic is done in float64.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from PIL import Image

# ImageAug3D settings of BEVFusion's lidar-cam config (keyword arguments of :func:`sample_image_aug`).
TRAIN_IMAGE_AUG = dict(resize_lim=(0.38, 0.55), bot_pct_lim=(0.0, 0.0), rot_lim=(-5.4, 5.4), rand_flip=True, train=True)
TEST_IMAGE_AUG = dict(resize_lim=(0.48, 0.48), bot_pct_lim=(0.0, 0.0), rot_lim=(0.0, 0.0), rand_flip=False, train=False)


# --------------------------------------------------------------------------------------------------
# Camera images (ImageAug3D)
# --------------------------------------------------------------------------------------------------


class ImageAugParams(NamedTuple):
    """One camera's image augmentation: scale factor, crop box (x0, y0, x1, y1) in the resized image,
    left-right flip, rotation in degrees (counter-clockwise on screen)."""

    resize: float
    crop: tuple[int, int, int, int]
    flip: bool
    rotate_deg: float


def sample_image_aug(
    rng: np.random.Generator,
    raw_size,
    final_dim=(256, 704),
    resize_lim=(0.38, 0.55),
    bot_pct_lim=(0.0, 0.0),
    rot_lim=(-5.4, 5.4),
    rand_flip: bool = True,
    train: bool = True,
) -> ImageAugParams:
    """Draw ``ImageAug3D``'s parameters for one image of ``raw_size = (W, H)``; ``final_dim = (fH, fW)``.

    Train: resize ~ U(resize_lim), a crop whose bottom sits ``U(bot_pct_lim)`` of the resized height above
    the bottom edge, x0 ~ U(0, newW - fW), flip with p 0.5 (if ``rand_flip``), rotation ~ U(rot_lim).
    Test: resize = mean(resize_lim), the same crop at mean(bot_pct_lim) centred horizontally, no flip or
    rotation; with :data:`TEST_IMAGE_AUG` that is BEVFusion's test pipeline (0.48, crop (32, 176, 736, 432)
    for 1600x900). Draws are made in BEVFusion's order (resize, bottom, x0, flip, rotation).
    """
    W, H = raw_size
    fH, fW = final_dim
    if train:
        resize = float(rng.uniform(*resize_lim))
        newW, newH = int(W * resize), int(H * resize)
        crop_h = int((1 - rng.uniform(*bot_pct_lim)) * newH) - fH
        crop_w = int(rng.uniform(0, max(0, newW - fW)))
        flip = bool(rand_flip and rng.integers(2))  # BEVFusion draws the flip only when rand_flip is set
        rotate = float(rng.uniform(*rot_lim))
    else:
        resize = float(np.mean(resize_lim))
        newW, newH = int(W * resize), int(H * resize)
        crop_h = int((1 - np.mean(bot_pct_lim)) * newH) - fH
        crop_w = int(max(0, newW - fW) / 2)
        flip, rotate = False, 0.0
    return ImageAugParams(resize, (crop_w, crop_h, crop_w + fW, crop_h + fH), flip, rotate)


def image_aug_matrix(params: ImageAugParams) -> np.ndarray:
    """float64 [4, 4] img_aug matrix of ``params``: original pixel (u, v, d, 1) -> augmented (u', v', d, 1).

    Composed as BEVFusion's post_rot / post_tran: scale, minus the crop origin, the flip (u -> fW - u),
    then the rotation about the crop centre.
    """
    x0, y0, x1, y1 = params.crop
    fW, fH = x1 - x0, y1 - y0
    rot = params.resize * np.eye(2)
    tran = -np.array([x0, y0], dtype=np.float64)
    if params.flip:
        a, b = np.array([[-1.0, 0.0], [0.0, 1.0]]), np.array([fW, 0.0])
        rot, tran = a @ rot, a @ tran + b
    # Image y points down, so PIL's counter-clockwise rotation by theta is [[c, s], [-s, c]] in (u, v).
    theta = params.rotate_deg / 180 * np.pi
    a = np.array([[np.cos(theta), np.sin(theta)], [-np.sin(theta), np.cos(theta)]])
    centre = np.array([fW, fH], dtype=np.float64) / 2
    b = a @ -centre + centre
    rot, tran = a @ rot, a @ tran + b
    m = np.eye(4)
    m[:2, :2], m[:2, 3] = rot, tran
    return m


def apply_image_aug(img: Image.Image, params: ImageAugParams) -> tuple[Image.Image, np.ndarray]:
    """Augment one PIL image (any size W x H): (augmented image of the crop's size, float64 [4, 4] img_aug)."""
    from PIL import Image

    w, h = img.size
    # BEVFusion's resize_dims truncate (int), and the matrix keeps the drawn factor, not newW / W.
    out = img.resize((int(w * params.resize), int(h * params.resize)), Image.BICUBIC)  # PIL's default for RGB
    out = out.crop(params.crop)
    if params.flip:
        out = out.transpose(Image.FLIP_LEFT_RIGHT)
    out = out.rotate(params.rotate_deg, Image.NEAREST)  # PIL's default filter, as BEVFusion calls it
    return out, image_aug_matrix(params)


def load_augmented_camera_image(
    path: str | Path, rng: np.random.Generator, image_size=(256, 704), **aug
) -> tuple[np.ndarray, np.ndarray]:
    """One camera image through ImageAug3D and BEVFusion's normalisation: (float32 [3, H, W], float64 [4, 4]).

    The training counterpart of :func:`attbev_warp.data.infos.load_camera_image`; ``aug`` are keyword
    arguments of :func:`sample_image_aug` (its defaults are :data:`TRAIN_IMAGE_AUG`; pass
    ``**TEST_IMAGE_AUG`` for the test pipeline). Each camera draws its own parameters, as in BEVFusion.
    """
    from PIL import Image

    from attbev_warp.data.infos import normalise

    img = Image.open(path).convert("RGB")
    params = sample_image_aug(rng, img.size, tuple(image_size), **aug)
    img, matrix = apply_image_aug(img, params)
    return normalise(img), matrix


# --------------------------------------------------------------------------------------------------
# LiDAR points and boxes (BEVFusionGlobalRotScaleTrans, BEVFusionRandomFlip3D, PointShuffle)
# --------------------------------------------------------------------------------------------------


def _with_matrix(sample: dict, step: np.ndarray) -> np.ndarray:
    """The sample's lidar_aug_matrix (identity when absent) after ``step``: ``step @ old``."""
    return step @ np.asarray(sample.get("lidar_aug_matrix", np.eye(4)), dtype=np.float64)


def rot_scale_trans(sample: dict, angle: float, scale: float, translation) -> dict:
    """Rotate by ``angle`` (radians, about +z), translate by ``translation`` (3,), then scale by ``scale``.

    Points: ``p' = scale * (R p + t)`` on columns 0-2 of ``points`` [N, C] (other columns kept). Boxes [K, 7+]:
    centres likewise (the bottom centre's z too), dx, dy, dz times scale, yaw + angle, velocity (columns 7+)
    rotated and times scale (mmdet3d scales it too). ``lidar_aug_matrix`` becomes
    ``[[scale R, scale t], [0, 1]] @ old``.
    """
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    t = np.asarray(translation, dtype=np.float64).reshape(3)
    out = dict(sample)
    if "points" in sample:
        pts = sample["points"]
        new = pts.copy()
        new[:, :3] = scale * (pts[:, :3].astype(np.float64) @ rot.T + t)
        out["points"] = new
    if "gt_boxes" in sample:
        boxes = sample["gt_boxes"]
        b = boxes.astype(np.float64)  # a copy
        b[:, :3] = scale * (b[:, :3] @ rot.T + t)
        b[:, 3:6] *= scale
        b[:, 6] += angle
        if b.shape[1] >= 9:
            b[:, 7:9] = scale * (b[:, 7:9] @ rot[:2, :2].T)  # a velocity is a vector: no translation
        out["gt_boxes"] = b.astype(boxes.dtype)
    step = np.eye(4)
    step[:3, :3], step[:3, 3] = scale * rot, scale * t
    out["lidar_aug_matrix"] = _with_matrix(sample, step)
    return out


def global_rot_scale_trans(
    sample: dict,
    rng: np.random.Generator,
    rot_range=(-math.pi / 4, math.pi / 4),
    scale_range=(0.9, 1.1),
    translation_std=0.5,
) -> dict:
    """``BEVFusionGlobalRotScaleTrans``: angle ~ U(rot_range), scale ~ U(scale_range), translation ~
    N(0, translation_std) per axis (a scalar or 3 values), applied in the order R -> T -> S
    (:func:`rot_scale_trans`). Draws in mmdet3d's order: angle, scale, translation."""
    angle = float(rng.uniform(*rot_range))
    scale = float(rng.uniform(*scale_range))
    translation = rng.normal(0.0, np.broadcast_to(np.asarray(translation_std, dtype=np.float64), (3,)))
    return rot_scale_trans(sample, angle, scale, translation)


def flip_3d(sample: dict, horizontal: bool, vertical: bool) -> dict:
    """Flip in the BEV plane: horizontal first (y -> -y: yaw -> -yaw, vy -> -vy), then vertical
    (x -> -x: yaw -> pi - yaw, vx -> -vx). ``lidar_aug_matrix`` is left-multiplied by
    diag(1, -1, 1, 1) and/or diag(-1, 1, 1, 1)."""
    out = dict(sample)
    pts = sample.get("points")
    boxes = sample.get("gt_boxes")
    new_pts = None if pts is None else pts.copy()
    b = None if boxes is None else boxes.astype(np.float64)
    diag = np.ones(4)
    if horizontal:
        diag[1] = -diag[1]
        if new_pts is not None:
            new_pts[:, 1] = -new_pts[:, 1]
        if b is not None:
            b[:, 1], b[:, 6] = -b[:, 1], -b[:, 6]
            b[:, 8:9] = -b[:, 8:9]  # vy, where the boxes carry velocity
    if vertical:
        diag[0] = -diag[0]
        if new_pts is not None:
            new_pts[:, 0] = -new_pts[:, 0]
        if b is not None:
            b[:, 0], b[:, 6] = -b[:, 0], np.pi - b[:, 6]
            b[:, 7:8] = -b[:, 7:8]  # vx
    if new_pts is not None:
        out["points"] = new_pts
    if b is not None:
        out["gt_boxes"] = b.astype(boxes.dtype)
    out["lidar_aug_matrix"] = _with_matrix(sample, np.diag(diag))
    return out


def random_flip_3d(sample: dict, rng: np.random.Generator, p_horizontal: float = 0.5, p_vertical: float = 0.5) -> dict:
    """``BEVFusionRandomFlip3D``: :func:`flip_3d` with each flip drawn independently (horizontal first)."""
    horizontal = bool(rng.random() < p_horizontal)
    vertical = bool(rng.random() < p_vertical)
    return flip_3d(sample, horizontal, vertical)


def shuffle_points(sample: dict, rng: np.random.Generator) -> dict:
    """``PointShuffle``: the rows of ``points`` in a random order (all columns move together)."""
    out = dict(sample)
    if "points" in sample:
        out["points"] = sample["points"][rng.permutation(len(sample["points"]))]
    return out


def augment_lidar(
    sample: dict,
    rng: np.random.Generator,
    rot_range=(-math.pi / 4, math.pi / 4),
    scale_range=(0.9, 1.1),
    translation_std=0.5,
    p_horizontal: float = 0.5,
    p_vertical: float = 0.5,
    shuffle: bool = True,
) -> dict:
    """BEVFusion's LiDAR training augmentations in its pipeline order: :func:`global_rot_scale_trans`,
    :func:`random_flip_3d`, then :func:`shuffle_points`. (The range and class filters that BEVFusion runs
    between the flip and the shuffle are not done here.)"""
    out = global_rot_scale_trans(sample, rng, rot_range, scale_range, translation_std)
    out = random_flip_3d(out, rng, p_horizontal, p_vertical)
    return shuffle_points(out, rng) if shuffle else out


def filter_to_range(sample: dict, point_cloud_range) -> dict:
    """BEVFusion's PointsRangeFilter and ObjectRangeFilter: points with lo <= xyz < hi, boxes whose centre
    lies strictly inside the BEV range (x, y), their yaw wrapped into [-pi, pi) (mmdet3d's limit_yaw)."""
    lo, hi = np.asarray(point_cloud_range[:3]), np.asarray(point_cloud_range[3:])
    xyz = sample["points"][:, :3]
    keep_pts = ((xyz >= lo) & (xyz < hi)).all(1)
    boxes = sample["gt_boxes"]
    keep = (boxes[:, 0] > lo[0]) & (boxes[:, 1] > lo[1]) & (boxes[:, 0] < hi[0]) & (boxes[:, 1] < hi[1])
    boxes = boxes[keep].copy()
    boxes[:, 6] = boxes[:, 6] - np.floor(boxes[:, 6] / (2 * np.pi) + 0.5) * 2 * np.pi
    return {**sample, "points": sample["points"][keep_pts], "gt_boxes": boxes, "gt_labels": sample["gt_labels"][keep]}


def augment_train(sample: dict, rng: np.random.Generator, point_cloud_range) -> dict:
    """The LiDAR side of BEVFusion's training pipeline on a loaded sample: :func:`augment_lidar`, then
    :func:`filter_to_range` (the images are augmented while loading: :func:`load_augmented_camera_image`)."""
    return filter_to_range(augment_lidar(sample, rng), point_cloud_range)
