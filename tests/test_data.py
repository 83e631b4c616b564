import numpy as np
import pytest

from attbev_warp.data import infos, sample
from attbev_warp.data.infos import CAMERAS, InfoPklDataset


def test_info_pkl_dataset_on_the_bundled_frame():
    ds = InfoPklDataset(sample.INFO_FILE, sample.SAMPLE_DIR)
    item = ds[0]
    raw = infos.load_info_pkl(sample.INFO_FILE)["data_list"][0]
    assert len(ds) == 1 and len(raw["instances"]) == 69
    # 69 GT boxes: one of a class outside the 10 and three with no LiDAR/radar point are dropped.
    assert item["gt_boxes"].shape == (65, 9) and item["gt_labels"].shape == (65,)
    assert item["points"].shape == (34688, 5) and not item["points"][:, 4].any()
    assert item["images"].shape == (6, 3, 256, 704) and item["images"].dtype == np.float32
    np.testing.assert_allclose(item["img_aug_matrix"][0], [[0.48, 0, 0, -32], [0, 0.48, 0, -176], [0, 0, 1, 0], [0, 0, 0, 1]])
    # BEVFusion's order: pedestrian is label 8 (7 in the info file); 27 of the frame's 30 have points.
    assert int((item["gt_labels"] == 8).sum()) == 27


def test_gt_centres_project_onto_center_2d():
    """The LiDAR-frame GT (from 'instances') and our lidar2image hit the camera annotations' center_2d."""
    item = InfoPklDataset(sample.INFO_FILE, sample.SAMPLE_DIR)[0]
    raw = infos.load_info_pkl(sample.INFO_FILE)["data_list"][0]
    centres = item["gt_boxes"][:, :3].astype(np.float64)
    centres[:, 2] += item["gt_boxes"][:, 5] / 2  # gravity centre
    nearest = []
    for n, cam in enumerate(CAMERAS):
        q = (item["lidar2image"][n] @ np.c_[centres, np.ones(len(centres))].T).T
        uv = q[q[:, 2] > 0, :2] / q[q[:, 2] > 0, 2:3]
        nearest += [np.linalg.norm(uv - np.asarray(ci["center_2d"]), axis=1).min() for ci in raw["cam_instances"][cam]]
    nearest = np.asarray(nearest)
    assert len(nearest) == 84 and (nearest < 0.01).sum() >= 81  # the rest belong to the dropped boxes


def test_viz_projection_lands_gt_centres_on_center_2d():
    """viz.project (what the camera mosaic draws with) puts the GT centres on the annotations' center_2d,
    moved by the network input's img_aug."""
    from attbev_warp import viz

    item = InfoPklDataset(sample.INFO_FILE, sample.SAMPLE_DIR)[0]
    raw = infos.load_info_pkl(sample.INFO_FILE)["data_list"][0]
    centres = item["gt_boxes"][:, :3].astype(np.float64)
    centres[:, 2] += item["gt_boxes"][:, 5] / 2
    hits = 0
    for n, cam in enumerate(CAMERAS):
        pix, front = viz.project(centres[:, None], item["lidar2image"][n], item["img_aug_matrix"][n])
        aug = item["img_aug_matrix"][n]
        for ci in raw["cam_instances"][cam]:
            want = aug[:2, :2] @ np.asarray(ci["center_2d"]) + aug[:2, 3]
            hits += np.linalg.norm(pix[front[:, 0], 0] - want, axis=1).min() < 0.01
    assert hits >= 81
    corners = viz.box_corners(np.array([[0, 0, 0, 4, 2, 1, np.pi / 2, 0, 0]]))[0]
    np.testing.assert_allclose(corners[:4, :2], [[-1, 2], [-1, -2], [1, -2], [1, 2]], atol=1e-12)
    assert (corners[:4, 2] == 0).all() and (corners[4:, 2] == 1).all()


def test_training_sample_of_the_bundled_frame():
    ds = InfoPklDataset(sample.INFO_FILE, sample.SAMPLE_DIR)
    test_mode = ds[0]
    a, b, c = (ds.get(0, np.random.default_rng(seed)) for seed in (1, 1, 2))
    for key in ("points", "images", "img_aug_matrix", "lidar_aug_matrix", "gt_boxes"):
        assert np.array_equal(a[key], b[key]), key  # the rng alone decides the sample
    assert not np.array_equal(a["lidar_aug_matrix"], c["lidar_aug_matrix"])
    assert all(np.array_equal(v, ds[0][k]) for k, v in test_mode.items() if isinstance(v, np.ndarray))
    assert a["images"].shape == test_mode["images"].shape and a["images"].dtype == np.float32
    assert not np.allclose(a["img_aug_matrix"], test_mode["img_aug_matrix"])
    # The augmented points are the original points moved by lidar_aug (range-filtered, shuffled).
    from scipy.spatial import cKDTree

    undone = (np.c_[a["points"][:, :3], np.ones(len(a["points"]))] @ np.linalg.inv(a["lidar_aug_matrix"]).T)[:, :3]
    assert len(a["points"]) > 0.8 * len(test_mode["points"])
    assert cKDTree(test_mode["points"][:, :3]).query(undone)[0].max() < 1e-4
    lo, hi = np.asarray(ds.point_cloud_range[:3]), np.asarray(ds.point_cloud_range[3:])
    assert ((a["points"][:, :3] >= lo) & (a["points"][:, :3] < hi)).all()
    assert (np.abs(a["gt_boxes"][:, :2]) < 54).all() and (np.abs(a["gt_boxes"][:, 6]) <= np.pi).all()
    assert len(a["gt_boxes"]) == len(a["gt_labels"]) > 0


def test_missing_files_are_named(tmp_path):
    ds = InfoPklDataset(sample.INFO_FILE, tmp_path)
    with pytest.raises(FileNotFoundError, match="LIDAR_TOP.*does not exist under data_root"):
        ds[0]


def test_nuscenes_dataset_on_synthetic(tmp_path):
    pytest.importorskip("nuscenes")
    from attbev_warp.data.nuscenes import NuScenesDataset
    from attbev_warp.data.synthetic import build_synthetic_nuscenes

    root = build_synthetic_nuscenes(tmp_path)
    ds = NuScenesDataset(root, "v1.0-mini", "mini_val", image_size=(64, 176))
    assert len(ds) == 12
    item = ds[3]
    assert item["images"].shape == (6, 3, 64, 176) and item["points"].shape[1] == 5
    # 10 tracks + the far car; the car with no points is dropped.
    assert item["gt_boxes"].shape == (11, 9) and sorted(set(item["gt_labels"].tolist())) == list(range(10))
    # Every camera's matrices against the devkit's own boxes in that camera's frame: each GT box (gravity centre,
    # heading) mapped LiDAR -> camera by the item equals one devkit box, and lidar2image = intrinsics @ lidar2cam.
    from nuscenes.utils.geometry_utils import BoxVisibility
    from attbev_warp.data.nuscenes import CAMERAS

    sample = ds.samples[3]
    centres = np.c_[item["gt_boxes"][:, :2], item["gt_boxes"][:, 2] + item["gt_boxes"][:, 5] / 2, np.ones(11)]
    heading = np.c_[np.cos(item["gt_boxes"][:, 6]), np.sin(item["gt_boxes"][:, 6]), np.zeros(11)]
    seen = 0
    for c, cam in enumerate(CAMERAS):
        lidar2cam = np.linalg.inv(item["camera2lidar"][c])
        np.testing.assert_allclose(item["lidar2image"][c], item["camera_intrinsics"][c] @ lidar2cam, atol=1e-9)
        _, boxes, intrinsic = ds.nusc.get_sample_data(sample["data"][cam], box_vis_level=BoxVisibility.NONE)
        np.testing.assert_allclose(item["camera_intrinsics"][c][:3, :3], intrinsic)
        ref_centres = np.stack([b.center for b in boxes])
        ref_heading = np.stack([b.orientation.rotation_matrix[:, 0] for b in boxes])
        got = (lidar2cam @ centres.T).T[:, :3]
        match = np.linalg.norm(got[:, None] - ref_centres[None], axis=-1).argmin(1)
        np.testing.assert_allclose(got, ref_centres[match], atol=1e-4)
        np.testing.assert_allclose(heading @ lidar2cam[:3, :3].T, ref_heading[match], atol=1e-5)
        q = (item["lidar2image"][c] @ centres.T).T
        uv = q[:, :2] / q[:, 2:3]
        seen += ((q[:, 2] > 1) & (uv >= 0).all(1) & (uv < [1600, 900]).all(1)).sum()
    assert seen >= 11  # every box is in front of some camera, inside its image
    with pytest.raises(ValueError, match="unknown split"):
        NuScenesDataset(root, "v1.0-mini", "nope")


def test_cli_eval_on_synthetic(tmp_path, capsys):
    pytest.importorskip("nuscenes")
    from attbev_warp import cli
    from attbev_warp.data.synthetic import build_synthetic_nuscenes

    root = build_synthetic_nuscenes(tmp_path / "nusc")
    out = tmp_path / "out"
    assert cli.main(["eval", "--dataroot", str(root), "--preset", "attbev-tiny", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "samples/s" in text and "| NDS |" in text and "weights are random" in text
    assert (out / "results_nusc.json").exists() and (out / "report.json").exists()
