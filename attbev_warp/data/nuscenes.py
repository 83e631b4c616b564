"""nuScenes samples through nuscenes-devkit, in the detector's batch format.

``NuScenesDataset(dataroot, version, split, sweeps=9)`` yields per sample what
:class:`~attbev_warp.data.infos.InfoPklDataset` yields: the LiDAR key frame plus the nearest
``sweeps`` earlier sweeps moved into the key frame (5th column = time lag in s; sweep points within
1 m of the sensor in x and y removed, as mmdet3d does), the six cameras through BEVFusion's test
pipeline with their calibration, and the GT in the LiDAR frame (x, y, z_bottom, dx, dy, dz, yaw,
vx, vy) in BEVFusion's class order, boxes with no LiDAR or radar point dropped. ``dataset[i]`` is
the test pipeline (deterministic, nearest sweeps); ``dataset.get(i, rng)`` adds BEVFusion's training
augmentations (:mod:`attbev_warp.data.augment`), drawn from ``rng`` alone.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from attbev_warp.data import augment
from attbev_warp.data.infos import CAMERAS, POINT_CLOUD_RANGE, load_image


def _pose(record: dict) -> np.ndarray:
    from pyquaternion import Quaternion

    m = np.eye(4)
    m[:3, :3] = Quaternion(record["rotation"]).rotation_matrix
    m[:3, 3] = record["translation"]
    return m


def split_scenes(nusc, split: str) -> set[str]:
    """Scene names of a devkit split (``mini_val``, ``val``, ...) or of ``<version>/splits.json``."""
    from nuscenes.utils.splits import create_splits_scenes

    splits = create_splits_scenes()
    if split in splits:
        return set(splits[split])
    custom = Path(nusc.dataroot) / nusc.version / "splits.json"
    if custom.exists():
        import json

        table = json.loads(custom.read_text())
        if split in table:
            return set(table[split])
    raise ValueError(f"unknown split {split!r}: not a devkit split and not in {custom}")


class NuScenesDataset:
    """See the module doc. ``image_size`` is the network input (H, W)."""

    def __init__(self, dataroot: str | Path, version: str, split: str, sweeps: int = 9, image_size=(256, 704),
                 point_cloud_range=POINT_CLOUD_RANGE):
        from nuscenes import NuScenes

        from attbev_warp.nn.head import CLASSES

        self.nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
        scenes = split_scenes(self.nusc, split)
        names = {s["token"] for s in self.nusc.scene if s["name"] in scenes}
        self.samples = sorted((s for s in self.nusc.sample if s["scene_token"] in names), key=lambda s: s["timestamp"])
        if not self.samples:
            raise ValueError(f"split {split!r} has no samples in {dataroot} ({version})")
        self.sweeps, self.image_size, self.classes = sweeps, tuple(image_size), CLASSES
        self.point_cloud_range = tuple(point_cloud_range)  # the training range filters (get with an rng)

    def __len__(self) -> int:
        return len(self.samples)

    def _sensor_to_global(self, sd: dict) -> np.ndarray:
        return _pose(self.nusc.get("ego_pose", sd["ego_pose_token"])) @ _pose(self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]))

    def _points(self, lidar_sd: dict, lidar_to_global: np.ndarray) -> np.ndarray:
        path = Path(self.nusc.dataroot) / lidar_sd["filename"]
        key = np.fromfile(path, dtype=np.float32).reshape(-1, 5)
        clouds = [np.c_[key[:, :4], np.zeros(len(key), dtype=np.float32)]]
        sd, global_to_lidar = lidar_sd, np.linalg.inv(lidar_to_global)
        while len(clouds) <= self.sweeps and sd["prev"]:
            sd = self.nusc.get("sample_data", sd["prev"])
            pts = np.fromfile(Path(self.nusc.dataroot) / sd["filename"], dtype=np.float32).reshape(-1, 5)
            pts = pts[~((np.abs(pts[:, 0]) < 1.0) & (np.abs(pts[:, 1]) < 1.0))]  # mmdet3d's remove_close
            to_key = global_to_lidar @ self._sensor_to_global(sd)
            xyz = pts[:, :3] @ to_key[:3, :3].T + to_key[:3, 3]
            lag = (lidar_sd["timestamp"] - sd["timestamp"]) / 1e6
            clouds.append(np.c_[xyz, pts[:, 3], np.full(len(pts), lag)].astype(np.float32))
        return np.concatenate(clouds)

    def gt(self, sample: dict, lidar_to_global: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """GT boxes [K, 9] in the LiDAR frame and labels [K] in BEVFusion's order."""
        from nuscenes.eval.detection.utils import category_to_detection_name

        global_to_lidar = np.linalg.inv(lidar_to_global)
        boxes, labels = [], []
        for token in sample["anns"]:
            ann = self.nusc.get("sample_annotation", token)
            name = category_to_detection_name(ann["category_name"])
            if name is None or ann["num_lidar_pts"] + ann["num_radar_pts"] == 0:
                continue
            box = self.nusc.get_box(token)
            centre = global_to_lidar[:3, :3] @ box.center + global_to_lidar[:3, 3]
            heading = global_to_lidar[:3, :3] @ box.orientation.rotation_matrix[:, 0]
            vel = global_to_lidar[:3, :3] @ np.nan_to_num(self.nusc.box_velocity(token))
            w, length, h = box.wlh
            boxes.append([centre[0], centre[1], centre[2] - h / 2, length, w, h, np.arctan2(heading[1], heading[0]), vel[0], vel[1]])
            labels.append(self.classes.index(name))
        return np.asarray(boxes, dtype=np.float32).reshape(-1, 9), np.asarray(labels, dtype=np.int64)

    def __getitem__(self, index: int) -> dict:
        return self.get(index)

    def get(self, index: int, rng=None) -> dict:
        """Sample ``index``; with a ``numpy.random.Generator``, through BEVFusion's training augmentations
        (:mod:`attbev_warp.data.augment`: images while loading, then the LiDAR side and range filters)."""
        sample = self.samples[index]
        lidar_sd = self.nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        lidar_cs = self.nusc.get("calibrated_sensor", lidar_sd["calibrated_sensor_token"])
        lidar_to_global = self._sensor_to_global(lidar_sd)
        images, augs, lidar2cam, cam2img = [], [], [], []
        for cam in CAMERAS:
            sd = self.nusc.get("sample_data", sample["data"][cam])
            pixels, aug = load_image(Path(self.nusc.dataroot) / sd["filename"], self.image_size, rng)
            images.append(pixels)
            augs.append(aug)
            # LiDAR -> global (at the LiDAR time) -> camera (at the camera time): includes ego motion.
            lidar2cam.append(np.linalg.inv(self._sensor_to_global(sd)) @ lidar_to_global)
            k = np.eye(4)
            k[:3, :3] = self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])["camera_intrinsic"]
            cam2img.append(k)
        lidar2cam, cam2img = np.stack(lidar2cam), np.stack(cam2img)
        gt_boxes, gt_labels = self.gt(sample, lidar_to_global)
        item = {
            "points": self._points(lidar_sd, lidar_to_global),
            "images": np.stack(images),
            "lidar2image": cam2img @ lidar2cam,
            "camera_intrinsics": cam2img,
            "camera2lidar": np.linalg.inv(lidar2cam),
            "img_aug_matrix": np.asarray(augs, dtype=np.float64),
            "lidar_aug_matrix": np.eye(4),
            "gt_boxes": gt_boxes,
            "gt_labels": gt_labels,
            "token": sample["token"],
            "lidar2ego": _pose(lidar_cs),
            "ego2global": _pose(self.nusc.get("ego_pose", lidar_sd["ego_pose_token"])),
        }
        return item if rng is None else augment.augment_train(item, rng, self.point_cloud_range)
