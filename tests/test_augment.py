"""BEVFusion's training augmentations: image params/matrices against the test pipeline and painted pixels,
LiDAR points and boxes against lidar_aug_matrix."""

import copy
import math

import numpy as np
import pytest
from PIL import Image

from attbev_warp.data import infos
from attbev_warp.data.augment import (
    TEST_IMAGE_AUG,
    ImageAugParams,
    apply_image_aug,
    augment_lidar,
    flip_3d,
    global_rot_scale_trans,
    image_aug_matrix,
    load_augmented_camera_image,
    random_flip_3d,
    rot_scale_trans,
    sample_image_aug,
    shuffle_points,
)

RAW = (1600, 900)  # nuScenes camera (W, H)
FINAL = (256, 704)  # (fH, fW)


# --------------------------------------------------------------------------------------------------
# images
# --------------------------------------------------------------------------------------------------


def test_test_mode_is_bevfusions_test_pipeline(tmp_path):
    params = sample_image_aug(np.random.default_rng(0), RAW, FINAL, **TEST_IMAGE_AUG)
    scale, x0, y0 = infos.test_time_image_aug(*RAW, FINAL)
    assert params == ImageAugParams(0.48, (32, 176, 736, 432), False, 0.0)  # mean((0.48, 0.48)), as BEVFusion
    assert params.crop == (x0, y0, x0 + 704, y0 + 256) and params.resize == pytest.approx(scale, abs=1e-12)

    # Same pixels and the same matrix as infos.load_camera_image on a 1600x900 image.
    path = tmp_path / "cam.png"
    Image.fromarray(np.random.default_rng(1).integers(0, 256, (900, 1600, 3), dtype=np.uint8)).save(path)
    ref_pixels, ref_matrix = infos.load_camera_image(path, FINAL)
    pixels, matrix = load_augmented_camera_image(path, np.random.default_rng(2), FINAL, **TEST_IMAGE_AUG)
    # infos computes the scale as 0.48 * 704 / 704 (one ulp below 0.48), hence allclose.
    np.testing.assert_allclose(matrix, np.asarray(ref_matrix, dtype=np.float64), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(pixels, ref_pixels)
    assert pixels.shape == (3, 256, 704) and pixels.dtype == np.float32
    _, matrix = apply_image_aug(Image.open(path), params)
    np.testing.assert_array_equal(matrix, [[0.48, 0, 0, -32], [0, 0.48, 0, -176], [0, 0, 1, 0], [0, 0, 0, 1]])


def test_train_params_follow_imageaug3d():
    rng = np.random.default_rng(3)
    draws = [sample_image_aug(rng, RAW, FINAL) for _ in range(200)]
    for p in draws:
        new_w, new_h = int(RAW[0] * p.resize), int(RAW[1] * p.resize)
        x0, y0, x1, y1 = p.crop
        assert 0.38 <= p.resize <= 0.55 and -5.4 <= p.rotate_deg <= 5.4
        assert (x1 - x0, y1 - y0) == (704, 256)
        assert y1 == new_h  # bot_pct_lim (0, 0): a bottom crop
        assert 0 <= x0 <= max(0, new_w - 704)
    assert {p.flip for p in draws} == {False, True}
    assert not any(p.flip for p in (sample_image_aug(rng, RAW, FINAL, rand_flip=False) for _ in range(50)))
    # Reproducible from the seed alone.
    again = np.random.default_rng(3)
    assert [sample_image_aug(again, RAW, FINAL) for _ in range(200)] == draws


@pytest.mark.parametrize("flip,rotate", [(True, 5.0), (True, -5.4), (False, 4.0), (True, 0.0)])
def test_image_matrix_maps_raw_pixels_to_where_they_land(flip, rotate):
    """Paint a bright square at a raw pixel, augment, and find it where img_aug_matrix sends that pixel."""
    params = sample_image_aug(np.random.default_rng(4), RAW, FINAL)._replace(flip=flip, rotate_deg=rotate)
    m = image_aug_matrix(params)
    inv = np.linalg.inv(m)
    # Targets near the corners of the output, where a wrong flip, rotation sign or centre shows most.
    for target in [(60.0, 40.0), (650.0, 50.0), (80.0, 220.0), (640.0, 215.0), (352.0, 128.0)]:
        # Pixel coordinates are continuous, pixel (i, j) covering [i, i + 1) x [j, j + 1).
        u, v = (inv @ [target[0], target[1], 0.0, 1.0])[:2]
        assert 5 <= u < RAW[0] - 5 and 5 <= v < RAW[1] - 5  # seed 4 draws resize 0.5+: the crop lies inside
        raw = np.zeros((RAW[1], RAW[0], 3), dtype=np.uint8)
        raw[round(v) - 5 : round(v) + 5, round(u) - 5 : round(u) + 5] = 255  # 10x10, centred on (u, v)
        out, matrix = apply_image_aug(Image.fromarray(raw), params)
        np.testing.assert_array_equal(matrix, m)
        assert out.size == (704, 256)
        lum = np.asarray(out, dtype=np.float64)[..., 0]
        rows, cols = np.nonzero(lum > 128)
        assert len(rows) > 5, f"square for target {target} not in the augmented image"
        w = lum[rows, cols]
        found = np.array([np.average(cols + 0.5, weights=w), np.average(rows + 0.5, weights=w)])
        assert np.abs(found - target).max() < 2.0, (target, found)


def test_flip_and_rotation_change_the_matrix_as_expected():
    base = ImageAugParams(0.5, (40, 194, 744, 450), False, 0.0)
    np.testing.assert_allclose(image_aug_matrix(base), [[0.5, 0, 0, -40], [0, 0.5, 0, -194], [0, 0, 1, 0], [0, 0, 0, 1]])
    flipped = image_aug_matrix(base._replace(flip=True))
    np.testing.assert_allclose(flipped[:2, :2], [[-0.5, 0], [0, 0.5]])
    np.testing.assert_allclose(flipped[:2, 3], [704 + 40, -194])  # u -> 704 - (0.5 u - 40)
    # The crop centre is fixed by the rotation; a point right of it moves up (counter-clockwise on screen).
    rot = image_aug_matrix(base._replace(rotate_deg=90.0))
    centre = np.linalg.inv(image_aug_matrix(base)) @ [352, 128, 0, 1]
    np.testing.assert_allclose((rot @ centre)[:2], [352, 128], atol=1e-9)
    np.testing.assert_allclose((rot @ (centre + [20, 0, 0, 0]))[:2], [352, 128 - 10], atol=1e-9)
    np.testing.assert_array_equal(rot[2:], np.eye(4)[2:])


# --------------------------------------------------------------------------------------------------
# LiDAR
# --------------------------------------------------------------------------------------------------


def box_corners(boxes):
    """float64 [K, 8, 3] corners of (x, y, z_bottom, dx, dy, dz, yaw, ...) boxes: yaw about +z."""
    b = np.asarray(boxes, dtype=np.float64)
    signs = np.array([[sx, sy, sz] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5) for sz in (0.0, 1.0)])
    local = signs[None] * b[:, None, 3:6]  # [K, 8, 3], z from the bottom
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    x = c[:, None] * local[..., 0] - s[:, None] * local[..., 1]
    y = s[:, None] * local[..., 0] + c[:, None] * local[..., 1]
    return np.stack([x, y, local[..., 2]], -1) + b[:, None, :3]


def in_boxes(points, boxes):
    """bool [N, K]: point n strictly inside box k."""
    p = np.asarray(points, dtype=np.float64)[:, None, :3]
    b = np.asarray(boxes, dtype=np.float64)[None]
    d = p - b[..., :3]
    c, s = np.cos(b[..., 6]), np.sin(b[..., 6])
    lx, ly = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
    return (np.abs(lx) < b[..., 3] / 2) & (np.abs(ly) < b[..., 4] / 2) & (d[..., 2] > 0) & (d[..., 2] < b[..., 5])


def transform(matrix, xyz):
    xyz = np.asarray(xyz, dtype=np.float64)
    return xyz @ matrix[:3, :3].T + matrix[:3, 3]


def make_sample(seed=0, k=6):
    rng = np.random.default_rng(seed)
    boxes = np.c_[
        rng.uniform(-40, 40, (k, 2)), rng.uniform(-3, 1, k), rng.uniform(0.5, 6, (k, 3)),
        rng.uniform(-np.pi, np.pi, k), rng.normal(0, 5, (k, 2)),
    ].astype(np.float32)
    # Points well inside each box (|local| < 0.4 of the size), then scattered ones.
    local = rng.uniform(-0.4, 0.4, (k, 20, 3)) * boxes[:, None, 3:6]
    local[..., 2] += boxes[:, None, 5] / 2
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    inside = np.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1], local[..., 2]], -1)
    inside = (inside + boxes[:, None, :3]).reshape(-1, 3)
    xyz = np.r_[inside, rng.uniform([-50, -50, -4], [50, 50, 3], (300, 3))]
    points = np.c_[xyz, rng.uniform(0, 255, len(xyz)), np.arange(len(xyz))].astype(np.float32)  # col 4: row id
    return {
        "points": points,
        "gt_boxes": boxes,
        "gt_labels": rng.integers(0, 10, k),
        "lidar_aug_matrix": np.eye(4),
        "images": np.zeros((6, 3, 4, 4), dtype=np.float32),
        "token": "tok",
    }


def check_consistent(before, after):
    """after's points / boxes are before's moved by after's lidar_aug_matrix (before's is the identity)."""
    m = after["lidar_aug_matrix"]
    assert m.shape == (4, 4) and m.dtype == np.float64
    np.testing.assert_array_equal(m[3], [0, 0, 0, 1])
    order = after["points"][:, 4].astype(int)  # undo any shuffle through the row-id column
    np.testing.assert_array_equal(after["points"][:, 3:], before["points"][order, 3:])
    # inverse(lidar_aug) takes the augmented points back to the original ones.
    np.testing.assert_allclose(transform(np.linalg.inv(m), after["points"][:, :3]), before["points"][order, :3], atol=1e-4)
    # Box corners move with the matrix (as sets: corner order may change under a flip).
    moved, got = transform(m, box_corners(before["gt_boxes"])), box_corners(after["gt_boxes"])
    dist = np.linalg.norm(moved[:, :, None] - got[:, None, :], axis=-1)  # [K, 8, 8]
    assert dist.min(2).max() < 1e-4 and dist.min(1).max() < 1e-4
    # Points inside a box stay inside it, points outside stay outside.
    mask = in_boxes(before["points"][order], before["gt_boxes"])
    k = len(before["gt_boxes"])
    own = in_boxes(before["points"][: 20 * k], before["gt_boxes"])[np.arange(20 * k), np.repeat(np.arange(k), 20)]
    assert own.all() and mask.any(0).all()  # the 20 points made inside each box are inside it
    np.testing.assert_array_equal(in_boxes(after["points"], after["gt_boxes"]), mask)
    # Velocities are vectors: the linear part only.
    vel = np.c_[before["gt_boxes"][:, 7:9], np.zeros(len(before["gt_boxes"]))] @ m[:3, :3].T
    np.testing.assert_allclose(after["gt_boxes"][:, 7:9], vel[:, :2], atol=1e-4)
    np.testing.assert_array_equal(after["gt_labels"], before["gt_labels"])
    assert after["points"].dtype == np.float32 and after["gt_boxes"].dtype == np.float32


def test_rot_scale_trans_order_is_r_then_t_then_s():
    s = {"points": np.array([[1.0, 0.0, 0.0]], dtype=np.float32), "gt_boxes": np.array([[1, 0, 0, 2, 1, 1, 0.1, 1, 0]], np.float32)}
    out = rot_scale_trans(s, math.pi / 2, 2.0, (1.0, 0.0, 0.5))
    # p' = 2 * (R p + t) = 2 * ((0, 1, 0) + (1, 0, 0.5)); R -> S -> T would give (1, 2, 0.5).
    np.testing.assert_allclose(out["points"], [[2.0, 2.0, 1.0]], atol=1e-6)
    np.testing.assert_allclose(out["gt_boxes"], [[2, 2, 1, 4, 2, 2, 0.1 + math.pi / 2, 0, 2]], atol=1e-6)
    np.testing.assert_allclose(out["lidar_aug_matrix"], [[0, -2, 0, 2], [2, 0, 0, 0], [0, 0, 2, 1], [0, 0, 0, 1]], atol=1e-12)


@pytest.mark.parametrize("angle,scale,t", [(0.6, 1.07, (0.3, -0.4, 0.2)), (-0.7, 0.91, (-0.8, 0.5, -0.3))])
def test_rot_scale_trans_matches_the_matrix(angle, scale, t):
    before = make_sample()
    after = rot_scale_trans(before, angle, scale, t)
    check_consistent(before, after)
    np.testing.assert_allclose(after["gt_boxes"][:, 6], before["gt_boxes"][:, 6] + angle, atol=1e-6)
    np.testing.assert_allclose(after["gt_boxes"][:, 3:6], before["gt_boxes"][:, 3:6] * scale, rtol=1e-6)


@pytest.mark.parametrize("horizontal,vertical", [(True, False), (False, True), (True, True), (False, False)])
def test_flips_match_the_matrix(horizontal, vertical):
    before = make_sample(1)
    after = flip_3d(before, horizontal, vertical)
    check_consistent(before, after)
    np.testing.assert_array_equal(after["lidar_aug_matrix"], np.diag([-1.0 if vertical else 1, -1.0 if horizontal else 1, 1, 1]))
    yaw = before["gt_boxes"][:, 6].astype(np.float64)
    yaw = -yaw if horizontal else yaw
    yaw = np.pi - yaw if vertical else yaw
    np.testing.assert_allclose(after["gt_boxes"][:, 6], yaw, atol=1e-6)  # mmdet3d's values, not wrapped


def test_steps_compose_into_lidar_aug_matrix():
    before = make_sample(2)
    out = rot_scale_trans(before, 0.4, 1.05, (0.2, 0.1, -0.1))
    out = flip_3d(out, True, True)
    check_consistent(before, out)
    expected = np.diag([-1.0, -1, 1, 1]) @ rot_scale_trans({}, 0.4, 1.05, (0.2, 0.1, -0.1))["lidar_aug_matrix"]
    np.testing.assert_allclose(out["lidar_aug_matrix"], expected, atol=1e-12)


def test_random_steps_draw_within_their_ranges():
    sample = {"points": np.zeros((1, 3), np.float32)}
    rng = np.random.default_rng(5)
    flips = set()
    for _ in range(100):
        m = global_rot_scale_trans(sample, rng)["lidar_aug_matrix"]
        scale = np.linalg.det(m[:3, :3]) ** (1 / 3)
        assert 0.9 <= scale <= 1.1 and abs(math.atan2(m[1, 0], m[0, 0])) <= math.pi / 4
        np.testing.assert_allclose(m[2, :3], [0, 0, scale], atol=1e-12)  # about z only
        flips.add(tuple(np.diag(random_flip_3d(sample, rng)["lidar_aug_matrix"])[:2]))
    assert flips == {(1, 1), (1, -1), (-1, 1), (-1, -1)}
    np.testing.assert_array_equal(random_flip_3d(sample, rng, 0.0, 0.0)["lidar_aug_matrix"], np.eye(4))
    np.testing.assert_array_equal(random_flip_3d(sample, rng, 1.0, 1.0)["lidar_aug_matrix"], np.diag([-1.0, -1, 1, 1]))


def test_augment_lidar_full_chain():
    before = make_sample(3)
    after = augment_lidar(before, np.random.default_rng(6))
    check_consistent(before, after)
    assert not np.array_equal(after["points"][:, 4], before["points"][:, 4])  # shuffled
    np.testing.assert_array_equal(np.sort(after["points"][:, 4]), before["points"][:, 4])  # a permutation
    assert after["images"] is before["images"] and after["token"] == "tok"  # other keys untouched
    assert not np.allclose(after["lidar_aug_matrix"], np.eye(4))


def test_same_seed_same_result_and_inputs_untouched():
    before = make_sample(4)
    snapshot = copy.deepcopy(before)
    a = augment_lidar(before, np.random.default_rng(7))
    b = augment_lidar(before, np.random.default_rng(7))
    c = augment_lidar(before, np.random.default_rng(8))
    for key in ("points", "gt_boxes", "lidar_aug_matrix"):
        np.testing.assert_array_equal(a[key], b[key])
        assert not np.array_equal(a[key], c[key])
    for key, value in snapshot.items():
        np.testing.assert_array_equal(before[key], value)
    # Outputs own new arrays for what they change.
    for out in (a, flip_3d(before, True, True), rot_scale_trans(before, 0.1, 1.0, (0, 0, 0))):
        for key in ("points", "gt_boxes", "lidar_aug_matrix"):
            assert not np.shares_memory(out[key], before[key]), key
    assert not np.shares_memory(shuffle_points(before, np.random.default_rng(0))["points"], before["points"])
    # A non-identity lidar_aug_matrix on input is composed onto, not replaced or written to.
    start = dict(before, lidar_aug_matrix=np.diag([2.0, 2, 2, 1]))
    out = flip_3d(start, True, False)
    np.testing.assert_array_equal(out["lidar_aug_matrix"], np.diag([2.0, -2, 2, 1]))
    np.testing.assert_array_equal(start["lidar_aug_matrix"], np.diag([2.0, 2, 2, 1]))


def test_empty_and_missing_boxes():
    pts = np.ones((4, 3), np.float32)
    out = augment_lidar({"points": pts, "gt_boxes": np.zeros((0, 9), np.float32)}, np.random.default_rng(0))
    assert out["gt_boxes"].shape == (0, 9) and out["points"].shape == (4, 3)
    out = augment_lidar({"points": pts}, np.random.default_rng(0))
    assert "gt_boxes" not in out
    np.testing.assert_allclose(transform(np.linalg.inv(out["lidar_aug_matrix"]), out["points"]), pts, atol=1e-5)
