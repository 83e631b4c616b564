"""Detections -> nuScenes results JSON, and nuscenes-devkit's DetectionEval with a report.

Conventions (mmdet3d's, which the devkit's metrics expect):

* Model boxes are LiDAR-frame ``(x, y, z_bottom, dx, dy, dz, yaw, vx, vy)``; nuScenes boxes are
  global-frame gravity centres with size ``[w, l, h] = [dy, dx, dz]``, rotation as a
  ``[w, x, y, z]`` quaternion of yaw about z, and 2-D velocity.
* LiDAR -> ego -> global through each sample's ``lidar2ego`` and ``ego2global`` (4x4).
* Boxes beyond the class range (xy distance from the ego) are dropped, attributes follow
  mmdet3d's default rules, and every sample gets an entry (possibly empty).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

CLASSES = ("car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle", "bicycle",
           "pedestrian", "traffic_cone")
CLASS_RANGE = {"car": 50, "truck": 50, "bus": 50, "trailer": 50, "construction_vehicle": 50, "pedestrian": 40,
               "motorcycle": 40, "bicycle": 40, "traffic_cone": 30, "barrier": 30}  # detection_cvpr_2019
DEFAULT_ATTRIBUTE = {"car": "vehicle.parked", "pedestrian": "pedestrian.moving", "trailer": "vehicle.parked",
                     "truck": "vehicle.parked", "bus": "vehicle.moving", "motorcycle": "cycle.without_rider",
                     "construction_vehicle": "vehicle.parked", "bicycle": "cycle.without_rider", "barrier": "",
                     "traffic_cone": ""}
TP_ERRORS = {"mATE": "trans_err", "mASE": "scale_err", "mAOE": "orient_err", "mAVE": "vel_err", "mAAE": "attr_err"}
META = {"use_camera": True, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}


def attribute(name: str, velocity_xy: Sequence[float]) -> str:
    """mmdet3d's attribute rule from the class and the predicted speed."""
    if float(np.hypot(*velocity_xy)) > 0.2:
        if name in ("car", "construction_vehicle", "bus", "truck", "trailer"):
            return "vehicle.moving"
        if name in ("bicycle", "motorcycle"):
            return "cycle.with_rider"
        return DEFAULT_ATTRIBUTE[name]
    if name == "pedestrian":
        return "pedestrian.standing"
    if name == "bus":
        return "vehicle.stopped"
    return DEFAULT_ATTRIBUTE[name]


def _quaternion_wxyz(rot: np.ndarray) -> list[float]:
    """[w, x, y, z] of a rotation matrix (re-orthonormalised: stored poses are float32)."""
    from pyquaternion import Quaternion

    u, _, vt = np.linalg.svd(rot)
    q = Quaternion(matrix=u @ vt)
    return [float(v) for v in q.elements]


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def to_nuscenes_results(detections: Sequence[Mapping], samples: Sequence[Mapping], meta: Mapping | None = None) -> dict:
    """The results JSON dict for ``DetectionEval`` (see module doc).

    Args:
        detections: per sample ``{"boxes": [K, 9], "scores": [K], "labels": [K]}`` (tensors or arrays).
        samples: per sample ``{"token", "lidar2ego" 4x4, "ego2global" 4x4}``, in the same order.
        meta: the ``meta`` block (default: camera + LiDAR, no radar/map/external).
    """
    if len(detections) != len(samples):
        raise ValueError(f"detections has {len(detections)} entries but samples has {len(samples)}")
    results = {}
    for det, smp in zip(detections, samples):
        boxes, scores, labels = (np.asarray(_numpy(det[k]), dtype=np.float64) for k in ("boxes", "scores", "labels"))
        l2e, e2g = np.asarray(smp["lidar2ego"], dtype=np.float64), np.asarray(smp["ego2global"], dtype=np.float64)
        entries = []
        for box, score, label in zip(boxes.reshape(-1, 9), scores.reshape(-1), labels.reshape(-1)):
            name = CLASSES[int(label)]
            x, y, zb, dx, dy, dz, yaw, vx, vy = box
            centre_ego = l2e[:3, :3] @ np.array([x, y, zb + dz / 2]) + l2e[:3, 3]
            if np.hypot(*centre_ego[:2]) > CLASS_RANGE[name]:
                continue
            centre = e2g[:3, :3] @ centre_ego + e2g[:3, 3]
            rot = e2g[:3, :3] @ l2e[:3, :3] @ _yaw_matrix(yaw)
            vel = (e2g[:3, :3] @ l2e[:3, :3] @ np.array([vx, vy, 0.0]))[:2]
            entries.append({
                "sample_token": smp["token"],
                "translation": [float(v) for v in centre],
                "size": [float(dy), float(dx), float(dz)],
                "rotation": _quaternion_wxyz(rot),
                "velocity": [float(v) for v in vel],
                "detection_name": name,
                "detection_score": float(score),
                "attribute_name": attribute(name, vel),
            })
        results[smp["token"]] = entries
    return {"meta": dict(META if meta is None else meta), "results": results}


def _numpy(v):
    return v.detach().cpu().numpy() if hasattr(v, "detach") else v


def evaluate(results: Mapping | str | Path, dataroot: str | Path, version: str, split: str, output_dir: str | Path) -> dict:
    """Run nuscenes-devkit's DetectionEval (detection_cvpr_2019) and write a report.

    Writes ``results_nusc.json`` (if given a dict), the devkit's ``metrics_summary.json`` /
    ``metrics_details.json``, and ``report.md`` / ``report.json`` with NDS, mAP, mATE..mAAE and
    per-class AP at 0.5 / 1 / 2 / 4 m. Returns the report dict.
    """
    from nuscenes import NuScenes
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    if isinstance(results, Mapping):
        path = out / "results_nusc.json"
        path.write_text(json.dumps(results))
    else:
        path = Path(results)
    nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    evaluator = DetectionEval(nusc, config_factory("detection_cvpr_2019"), str(path), split, str(out), verbose=False)
    summary = evaluator.main(plot_examples=0, render_curves=False)
    report = {
        "NDS": float(summary["nd_score"]),
        "mAP": float(summary["mean_ap"]),
        **{metric: float(summary["tp_errors"][err]) for metric, err in TP_ERRORS.items()},
        "per_class_ap": {
            name: {str(th): float(summary["label_aps"][name][th]) for th in (0.5, 1.0, 2.0, 4.0)} for name in CLASSES
        },
    }
    (out / "report.json").write_text(json.dumps(report, indent=1))
    (out / "report.md").write_text(format_report(report))
    return report


def format_report(report: Mapping) -> str:
    """Markdown tables: the paper's Table I (NDS, mAP, mATE..mAAE) and Table II (per-class AP by threshold)."""
    head = ["NDS", "mAP", "mATE", "mASE", "mAOE", "mAVE", "mAAE"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head),
             "| " + " | ".join(f"{report[k]:.4f}" for k in head) + " |", "",
             "| class | AP@0.5 | AP@1 | AP@2 | AP@4 |", "|---|---|---|---|---|"]
    for name, aps in report["per_class_ap"].items():
        lines.append(f"| {name} | " + " | ".join(f"{aps[t]:.4f}" for t in ("0.5", "1.0", "2.0", "4.0")) + " |")
    return "\n".join(lines) + "\n"
