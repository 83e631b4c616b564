"""A synthetic nuScenes-format dataset that ``nuscenes-devkit`` loads and evaluates, with no download.

``build_synthetic_nuscenes(root)`` writes ``v1.0-mini`` (all 13 tables) with two scenes named
``scene-0103`` and ``scene-0916`` (they form the devkit's ``mini_val`` split), six key frames each,
0.5 s apart. Each scene has one track per detection class, moving or parked as its attribute says
(so GT velocities exist), plus filter probes the devkit drops: a car with no LiDAR points and a
car beyond the class range. The ego is parked at a non-trivial global pose and the LiDAR has a
non-trivial mounting, and each camera fires a few ms after the LiDAR with the ego a few cm further on (its own
ego pose, as in nuScenes), so frame conversions are exercised. LiDAR files (``.pcd.bin``: ground points
and points inside every box), six 1600 x 900 camera images per sample (grey, each box drawn as
its projected 2-D hull) and a tiny map PNG are written too.
"""

from __future__ import annotations

import hashlib
import json
import struct
import zlib
from pathlib import Path

import numpy as np

SCENES = ("scene-0103", "scene-0916")
SAMPLES_PER_SCENE = 6
SAMPLE_INTERVAL_US = 500_000
# (detection class, nuScenes category, attribute or None, speed m/s along the track, size w, l, h)
TRACKS = (
    ("car", "vehicle.car", "vehicle.moving", 2.0, (1.9, 4.5, 1.6)),
    ("truck", "vehicle.truck", "vehicle.parked", 0.0, (2.5, 7.0, 3.0)),
    ("construction_vehicle", "vehicle.construction", "vehicle.parked", 0.0, (2.8, 6.0, 3.2)),
    ("bus", "vehicle.bus.rigid", "vehicle.moving", 3.0, (2.9, 11.0, 3.5)),
    ("trailer", "vehicle.trailer", "vehicle.parked", 0.0, (2.3, 9.0, 3.8)),
    ("barrier", "movable_object.barrier", None, 0.0, (2.0, 0.5, 1.0)),
    ("motorcycle", "vehicle.motorcycle", "cycle.with_rider", 1.5, (0.8, 2.1, 1.5)),
    ("bicycle", "vehicle.bicycle", "cycle.with_rider", 1.0, (0.6, 1.7, 1.3)),
    ("pedestrian", "human.pedestrian.adult", "pedestrian.moving", 1.2, (0.7, 0.7, 1.8)),
    ("traffic_cone", "movable_object.trafficcone", None, 0.0, (0.4, 0.4, 0.8)),
)
ATTRIBUTES = ("vehicle.moving", "vehicle.parked", "vehicle.stopped", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down")
EGO_TRANSLATION = (600.0, 1600.0, 0.0)
EGO_YAW = 0.6
LIDAR_TRANSLATION = (0.94, 0.0, 1.84)
LIDAR_YAW = np.pi / 2  # nuScenes' LIDAR_TOP is mounted about 90 degrees from the ego x axis
# Six cameras as nuScenes mounts them (heading in degrees from the ego x axis), 1600 x 900 pinhole.
CAMERA_HEADINGS = {"CAM_FRONT": 0, "CAM_FRONT_RIGHT": -55, "CAM_FRONT_LEFT": 55, "CAM_BACK": 180,
                   "CAM_BACK_LEFT": 110, "CAM_BACK_RIGHT": -110}
CAMERA_TRANSLATION = (1.0, 0.0, 1.5)
# Where the ego is, in its LiDAR-time frame, when each camera fires (nuScenes' cameras fire up to ~40 ms apart on a
# moving car, each sample_data with its own ego pose): LiDAR -> camera must go through the camera's own pose.
CAMERA_DELAY_US = 8_000
CAMERA_EGO_SHIFT = 0.05  # metres along ego x per camera in firing order (CAMERA_HEADINGS' order)
IMAGE_SIZE = (1600, 900)
INTRINSIC = ((1266.0, 0.0, 800.0), (0.0, 1266.0, 450.0), (0.0, 0.0, 1.0))
# Camera axes (x right, y down, z forward) in the ego frame of a camera looking along ego x.
CAM_TO_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _token(*parts) -> str:
    """A stable 32-hex token (Python's hash() of strings changes per process)."""
    return hashlib.md5(repr(parts).encode()).hexdigest()


def _quat_z(yaw: float) -> list[float]:
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _png(path: Path, size: int = 8) -> None:
    """A tiny valid greyscale PNG written with zlib alone (the devkit only checks that the map exists)."""
    raw = b"".join(b"\x00" + b"\xff" * size for _ in range(size))
    chunk = lambda tag, data: struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))  # noqa: E731
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", size, size, 8, 0, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def _box_points(centre, yaw, wlh, rng, n=40) -> np.ndarray:
    w, length, h = wlh
    local = (rng.random((n, 3)) - 0.5) * np.array([length, w, h])
    return local @ _rot_z(yaw).T + centre


def camera_to_ego(channel: str) -> np.ndarray:
    """Rotation cam -> ego of a synthetic camera."""
    return _rot_z(np.deg2rad(CAMERA_HEADINGS[channel])) @ CAM_TO_FORWARD


def _render(path: Path, boxes_ego: list, channel: str) -> None:
    """A grey image with each box drawn as the filled 2-D hull of its projected corners (far boxes first)."""
    from PIL import Image, ImageDraw

    img = Image.new("RGB", IMAGE_SIZE, (110, 110, 110))
    draw = ImageDraw.Draw(img)
    rot, k = camera_to_ego(channel), np.array(INTRINSIC)
    for centre, yaw, wlh, colour in sorted(boxes_ego, key=lambda b: -np.linalg.norm(b[0])):
        w, length, h = wlh
        corners = np.array([[sx * length / 2, sy * w / 2, sz * h / 2] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        cam = (corners @ _rot_z(yaw).T + centre - np.array(CAMERA_TRANSLATION)) @ rot  # ego -> camera
        if (cam[:, 2] < 0.5).any():
            continue
        uv = cam[:, :2] / cam[:, 2:3] * np.diag(k)[:2] + k[:2, 2]
        draw.rectangle([*uv.min(0).tolist(), *uv.max(0).tolist()], fill=colour)
    img.save(path, quality=90)


def build_synthetic_nuscenes(root: str | Path, seed: int = 0) -> Path:
    """Write the dataset under ``root`` (see module doc) and return ``root``; version ``v1.0-mini``."""
    root = Path(root)
    meta = root / "v1.0-mini"
    for d in (meta, root / "maps", root / "samples" / "LIDAR_TOP", *(root / "samples" / c for c in CAMERA_HEADINGS)):
        d.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    tables = {name: [] for name in ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
                                    "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")}
    categories = {cat: _token("category", cat) for _, cat, *_ in TRACKS}
    for cat, tok in categories.items():
        tables["category"].append({"token": tok, "name": cat, "description": ""})
    attributes = {a: _token("attribute", a) for a in ATTRIBUTES}
    tables["attribute"] = [{"token": t, "name": a, "description": ""} for a, t in attributes.items()]
    tables["visibility"] = [{"token": "4", "level": "v80-100", "description": ""}]
    lidar = _token("sensor", "LIDAR_TOP")
    tables["sensor"] = [{"token": lidar, "channel": "LIDAR_TOP", "modality": "lidar"}]
    calib = _token("calibrated_sensor", "LIDAR_TOP")
    tables["calibrated_sensor"] = [{"token": calib, "sensor_token": lidar, "translation": list(LIDAR_TRANSLATION),
                                    "rotation": _quat_z(LIDAR_YAW), "camera_intrinsic": []}]
    from pyquaternion import Quaternion

    for channel in CAMERA_HEADINGS:
        sensor = _token("sensor", channel)
        tables["sensor"].append({"token": sensor, "channel": channel, "modality": "camera"})
        tables["calibrated_sensor"].append({
            "token": _token("calibrated_sensor", channel), "sensor_token": sensor,
            "translation": list(CAMERA_TRANSLATION), "rotation": [float(v) for v in Quaternion(matrix=camera_to_ego(channel)).elements],
            "camera_intrinsic": [list(r) for r in INTRINSIC],
        })
    ego_rot, ego_t = _rot_z(EGO_YAW), np.array(EGO_TRANSLATION)
    lidar_rot, lidar_t = _rot_z(LIDAR_YAW), np.array(LIDAR_TRANSLATION)
    logs = []
    for s, scene in enumerate(SCENES):
        log = _token("log", scene)
        logs.append(log)
        tables["log"].append({"token": log, "logfile": scene, "vehicle": "synthetic", "date_captured": "2026-12-12",
                              "location": "singapore-onenorth"})
        sample_tokens = [_token("sample", scene, i) for i in range(SAMPLES_PER_SCENE)]
        tables["scene"].append({"token": _token("scene", scene), "name": scene, "log_token": log, "description": "",
                                "nbr_samples": SAMPLES_PER_SCENE, "first_sample_token": sample_tokens[0],
                                "last_sample_token": sample_tokens[-1]})
        tracks = [(*t, 8.0 + 1.5 * k, 2.0 * np.pi * k / len(TRACKS) + 0.3 * s) for k, t in enumerate(TRACKS)]
        probes = [("car", "vehicle.car", "vehicle.parked", 0.0, (1.9, 4.5, 1.6), 12.0, 2.9, 0),  # no LiDAR points
                  ("car", "vehicle.car", "vehicle.parked", 0.0, (1.9, 4.5, 1.6), 70.0, 1.0, None)]  # beyond 50 m
        instances = []
        for k, (_, cat, attr, speed, wlh, radius, bearing, *pts) in enumerate(tracks + probes):
            inst = _token("instance", scene, k)
            ann = [_token("ann", scene, k, i) for i in range(SAMPLES_PER_SCENE)]
            tables["instance"].append({"token": inst, "category_token": categories[cat], "nbr_annotations": len(ann),
                                       "first_annotation_token": ann[0], "last_annotation_token": ann[-1]})
            instances.append((inst, ann, attr, speed, wlh, radius, bearing, pts[0] if pts else None))
        for i, sample in enumerate(sample_tokens):
            t_us = 1_600_000_000_000_000 + s * 100_000_000 + i * SAMPLE_INTERVAL_US
            pose = _token("ego_pose", scene, i)
            tables["ego_pose"].append({"token": pose, "translation": list(EGO_TRANSLATION), "rotation": _quat_z(EGO_YAW),
                                       "timestamp": t_us})
            tables["sample"].append({"token": sample, "timestamp": t_us, "scene_token": _token("scene", scene),
                                     "prev": sample_tokens[i - 1] if i else "",
                                     "next": sample_tokens[i + 1] if i + 1 < SAMPLES_PER_SCENE else ""})
            cloud = [np.c_[rng.uniform(-40, 40, (2000, 2)), np.full(2000, -LIDAR_TRANSLATION[2])]]  # ground, LiDAR frame
            drawn = []
            for inst, ann, attr, speed, wlh, radius, bearing, pts in instances:
                heading = bearing + np.pi / 2  # tracks move tangentially around the ego
                centre_ego = np.array([radius * np.cos(bearing), radius * np.sin(bearing), wlh[2] / 2])
                centre_ego[:2] += speed * i * SAMPLE_INTERVAL_US / 1e6 * np.array([np.cos(heading), np.sin(heading)])
                centre = ego_rot @ centre_ego + ego_t
                yaw_global = heading + EGO_YAW
                drawn.append((centre_ego, heading, wlh, tuple(int(c) for c in rng.integers(0, 255, 3))))
                n_pts = 40 if pts is None else pts
                if n_pts:
                    box_lidar = lidar_rot.T @ (centre_ego - lidar_t)
                    cloud.append(_box_points(box_lidar, heading - LIDAR_YAW, wlh, rng, n_pts))
                tables["sample_annotation"].append({
                    "token": ann[i], "sample_token": sample, "instance_token": inst, "visibility_token": "4",
                    "attribute_tokens": [attributes[attr]] if attr else [],
                    "translation": [float(v) for v in centre], "size": list(wlh), "rotation": _quat_z(yaw_global),
                    "prev": ann[i - 1] if i else "", "next": ann[i + 1] if i + 1 < SAMPLES_PER_SCENE else "",
                    "num_lidar_pts": n_pts, "num_radar_pts": 0,
                })
            points = np.concatenate(cloud)
            filename = f"samples/LIDAR_TOP/{scene}__LIDAR_TOP__{t_us}.pcd.bin"
            intensity_ring = np.c_[rng.uniform(0, 255, len(points)), np.zeros(len(points))]
            np.c_[points, intensity_ring].astype(np.float32).tofile(root / filename)
            tables["sample_data"].append({
                "token": _token("sample_data", scene, i), "sample_token": sample, "ego_pose_token": pose,
                "calibrated_sensor_token": calib, "is_key_frame": True, "filename": filename, "fileformat": "pcd",
                "width": 0, "height": 0, "timestamp": t_us,
                "prev": _token("sample_data", scene, i - 1) if i else "",
                "next": _token("sample_data", scene, i + 1) if i + 1 < SAMPLES_PER_SCENE else "",
            })
            for c, channel in enumerate(CAMERA_HEADINGS):
                t_cam, shift = t_us + (c + 1) * CAMERA_DELAY_US, np.array([(c + 1) * CAMERA_EGO_SHIFT, 0.0, 0.0])
                cam_pose = _token("ego_pose", scene, channel, i)
                tables["ego_pose"].append({"token": cam_pose, "translation": [float(v) for v in ego_rot @ shift + ego_t],
                                           "rotation": _quat_z(EGO_YAW), "timestamp": t_cam})
                image = f"samples/{channel}/{scene}__{channel}__{t_cam}.jpg"
                _render(root / image, [(centre - shift, *rest) for centre, *rest in drawn], channel)
                tables["sample_data"].append({
                    "token": _token("sample_data", scene, channel, i), "sample_token": sample, "ego_pose_token": cam_pose,
                    "calibrated_sensor_token": _token("calibrated_sensor", channel), "is_key_frame": True,
                    "filename": image, "fileformat": "jpg", "width": IMAGE_SIZE[0], "height": IMAGE_SIZE[1],
                    "timestamp": t_cam, "prev": _token("sample_data", scene, channel, i - 1) if i else "",
                    "next": _token("sample_data", scene, channel, i + 1) if i + 1 < SAMPLES_PER_SCENE else "",
                })
    _png(root / "maps" / "synthetic.png")
    tables["map"] = [{"token": _token("map"), "log_tokens": logs, "category": "semantic_prior", "filename": "maps/synthetic.png"}]
    for name, rows in tables.items():
        (meta / f"{name}.json").write_text(json.dumps(rows))
    return root


def lidar_poses() -> tuple[np.ndarray, np.ndarray]:
    """(lidar2ego, ego2global at the LiDAR time) 4x4 of every synthetic sample (one rig, the ego parked there)."""
    l2e, e2g = np.eye(4), np.eye(4)
    l2e[:3, :3], l2e[:3, 3] = _rot_z(LIDAR_YAW), LIDAR_TRANSLATION
    e2g[:3, :3], e2g[:3, 3] = _rot_z(EGO_YAW), EGO_TRANSLATION
    return l2e, e2g
