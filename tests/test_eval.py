import numpy as np
import pytest

nuscenes = pytest.importorskip("nuscenes")  # the test extra installs nuscenes-devkit (and pyquaternion)

from pyquaternion import Quaternion  # noqa: E402

from attbev_warp.data.synthetic import build_synthetic_nuscenes, lidar_poses  # noqa: E402
from attbev_warp.eval import evaluate, to_nuscenes_results  # noqa: E402
from attbev_warp.eval.nuscenes import CLASSES  # noqa: E402
NAMES = {"vehicle.car": "car", "vehicle.truck": "truck", "vehicle.construction": "construction_vehicle",
         "vehicle.bus.rigid": "bus", "vehicle.trailer": "trailer", "movable_object.barrier": "barrier",
         "vehicle.motorcycle": "motorcycle", "vehicle.bicycle": "bicycle", "human.pedestrian.adult": "pedestrian",
         "movable_object.trafficcone": "traffic_cone"}


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from nuscenes import NuScenes

    root = build_synthetic_nuscenes(tmp_path_factory.mktemp("nusc"))
    return root, NuScenes("v1.0-mini", str(root), verbose=False)


def gt_detections(nusc):
    """GT of every sample in the model's LiDAR-frame convention, through the devkit's own Box transforms."""
    detections, samples = [], []
    l2e, e2g = lidar_poses()
    for sample in nusc.sample:
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pose, cs = nusc.get("ego_pose", sd["ego_pose_token"]), nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        to_lidar = (Quaternion(cs["rotation"]).inverse * Quaternion(pose["rotation"]).inverse).rotation_matrix
        boxes, labels = [], []
        for ann_token in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            if ann["num_lidar_pts"] + ann["num_radar_pts"] == 0:
                continue  # the devkit drops such GT; a copy would be a false positive
            box = nusc.get_box(ann_token)
            box.translate(-np.array(pose["translation"]))
            box.rotate(Quaternion(pose["rotation"]).inverse)
            box.translate(-np.array(cs["translation"]))
            box.rotate(Quaternion(cs["rotation"]).inverse)
            w, length, h = box.wlh
            vel = to_lidar @ np.nan_to_num(nusc.box_velocity(ann_token))
            boxes.append([*box.center[:2], box.center[2] - h / 2, length, w, h, box.orientation.yaw_pitch_roll[0], *vel[:2]])
            labels.append(CLASSES.index(NAMES[nusc.get("category", nusc.get("instance", ann["instance_token"])["category_token"])["name"]]))
        detections.append({"boxes": np.array(boxes).reshape(-1, 9), "scores": np.ones(len(boxes)), "labels": np.array(labels)})
        samples.append({"token": sample["token"], "lidar2ego": l2e, "ego2global": e2g})
    return detections, samples


def test_round_trip_is_perfect(synthetic, tmp_path):
    root, nusc = synthetic
    detections, samples = gt_detections(nusc)
    results = to_nuscenes_results(detections, samples)
    assert set(results["results"]) == {s["token"] for s in nusc.sample} and "meta" in results
    report = evaluate(results, root, "v1.0-mini", "mini_val", tmp_path)
    assert report["mAP"] == pytest.approx(1.0) and report["NDS"] == pytest.approx(1.0)
    assert all(aps["2.0"] == pytest.approx(1.0) for aps in report["per_class_ap"].values())
    assert (tmp_path / "report.md").exists() and (tmp_path / "metrics_summary.json").exists()


def test_known_converter_bugs_cost_what_they_should(synthetic, tmp_path):
    root, nusc = synthetic
    detections, samples = gt_detections(nusc)
    results = to_nuscenes_results(detections, samples)
    for entries in results["results"].values():
        for e in entries:
            w, x, y, z = e["rotation"]
            e["rotation"] = [x, y, z, w]  # xyzw instead of wxyz
    wrong_quat = evaluate(results, root, "v1.0-mini", "mini_val", tmp_path / "quat")
    assert wrong_quat["mAP"] == pytest.approx(1.0) and wrong_quat["mAOE"] > 0.5 and wrong_quat["NDS"] < 0.96
    swapped = [dict(d, boxes=d["boxes"][:, [0, 1, 2, 4, 3, 5, 6, 7, 8]]) for d in detections]  # lwh mix-up
    wrong_size = evaluate(to_nuscenes_results(swapped, samples), root, "v1.0-mini", "mini_val", tmp_path / "size")
    assert wrong_size["mASE"] > 0.1 and wrong_size["NDS"] < 0.99


def test_empty_samples_and_class_range():
    l2e, e2g = lidar_poses()
    far = {"boxes": np.array([[80.0, 0, 0, 4, 2, 1.5, 0, 0, 0]]), "scores": np.array([0.9]), "labels": np.array([0])}
    none = {"boxes": np.zeros((0, 9)), "scores": np.zeros(0), "labels": np.zeros(0)}
    res = to_nuscenes_results([far, none], [{"token": "a", "lidar2ego": l2e, "ego2global": e2g},
                                            {"token": "b", "lidar2ego": l2e, "ego2global": e2g}])
    assert res["results"] == {"a": [], "b": []}
    with pytest.raises(ValueError, match="detections has 1 entries"):
        to_nuscenes_results([far], [])
