"""mmdet3d info files (.pkl, v1.1) read safely, and the camera rig they describe.

Info files are pickles, and unpickling runs whatever the file names. They are read
with a restricted unpickler that admits only plain builtins and the numpy pieces
that pickled scalars and arrays need; anything else is refused by name.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path

import numpy as np

from attbev_warp.data import augment

_ALLOWED = {
    ("builtins", name) for name in ("dict", "list", "tuple", "set", "frozenset", "int", "float", "str", "bytes", "bool")
} | {
    ("_codecs", "encode"),  # how numpy scalars pickle their raw bytes
    ("numpy", "dtype"),
    ("numpy", "ndarray"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy._core.multiarray", "_reconstruct"),
}


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) not in _ALLOWED:
            raise pickle.UnpicklingError(f"refusing to load {module}.{name} from an info file (only builtins and numpy arrays)")
        if module.startswith("numpy") and module != "numpy":
            module = "numpy._core.multiarray" if int(np.__version__.split(".")[0]) >= 2 else "numpy.core.multiarray"
        return super().find_class(module, name)


def load_info_pkl(path: str | Path) -> dict:
    """Load an mmdet3d info .pkl without executing code from it (see module doc)."""
    return _RestrictedUnpickler(io.BytesIO(Path(path).read_bytes())).load()


def camera_rig(sample: dict, cameras) -> dict[str, np.ndarray]:
    """float64 [N, 4, 4] matrices of a v1.1 info sample: cam2img (K padded), lidar2cam, cam2lidar, lidar2image."""
    cam2img, lidar2cam = [], []
    for cam in cameras:
        info = sample["images"][cam]
        k = np.eye(4)
        k[:3, :3] = np.asarray(info["cam2img"], dtype=np.float64)[:3, :3]
        cam2img.append(k)
        lidar2cam.append(np.asarray(info["lidar2cam"], dtype=np.float64))
    cam2img, lidar2cam = np.stack(cam2img), np.stack(lidar2cam)
    return {
        "cam2img": cam2img,
        "lidar2cam": lidar2cam,
        "cam2lidar": np.linalg.inv(lidar2cam),
        "lidar2image": cam2img @ lidar2cam,
    }


# BEVFusion's image normalisation (RGB, ImageNet statistics in 0..255).
IMAGE_MEAN = (123.675, 116.28, 103.53)
IMAGE_STD = (58.395, 57.12, 57.375)
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")


def test_time_image_aug(width: int, height: int, image_size) -> tuple[float, int, int]:
    """BEVFusion's test aug for an image of (width, height): (scale, x0, y0) of resize by 0.48 * W / 704 then a
    bottom crop centred horizontally (at 704 x 256: 0.48 and the (32, 176, 736, 432) crop)."""
    h, w = image_size
    scale = 0.48 * w / 704
    rw, rh = round(width * scale), round(height * scale)
    return scale, (rw - w) // 2, rh - h


def load_camera_image(path: str | Path, image_size) -> tuple[np.ndarray, list[list[float]]]:
    """One camera image through BEVFusion's test pipeline: (float32 [3, H, W] normalised RGB, img_aug 4x4)."""
    from PIL import Image

    h, w = image_size
    img = Image.open(path).convert("RGB")
    scale, x0, y0 = test_time_image_aug(img.width, img.height, image_size)
    img = img.resize((round(img.width * scale), round(img.height * scale)), Image.BICUBIC).crop((x0, y0, x0 + w, y0 + h))
    return normalise(img), [[scale, 0, 0, -x0], [0, scale, 0, -y0], [0, 0, 1, 0], [0, 0, 0, 1]]


def normalise(img) -> np.ndarray:
    """An RGB PIL image as BEVFusion's network input: float32 [3, H, W], (pixel - IMAGE_MEAN) / IMAGE_STD."""
    return ((np.asarray(img, dtype=np.float32) - IMAGE_MEAN) / IMAGE_STD).astype(np.float32).transpose(2, 0, 1)


POINT_CLOUD_RANGE = (-54.0, -54.0, -5.0, 54.0, 54.0, 3.0)  # BEVFusion's: the training range filters


def load_image(path: str | Path, image_size, rng=None) -> tuple[np.ndarray, object]:
    """The test pipeline (:func:`load_camera_image`) or, with an rng, BEVFusion's training ImageAug3D."""
    if rng is None:
        return load_camera_image(path, image_size)
    return augment.load_augmented_camera_image(path, rng, image_size, **augment.TRAIN_IMAGE_AUG)


class InfoPklDataset:
    """Samples of an mmdet3d v1.1 info file (test mode: no augmentation, key frame only).

    Each item is a dict: ``points`` float32 [N, 5] (x, y, z, intensity, time lag 0), ``images``
    float32 [6, 3, H, W] normalised RGB, ``lidar2image``, ``camera_intrinsics``, ``camera2lidar``,
    ``img_aug_matrix`` [6, 4, 4], ``lidar_aug_matrix`` [4, 4], ``gt_boxes`` [K, 9] (x, y, z_bottom,
    dx, dy, dz, yaw, vx, vy) in the LiDAR frame, ``gt_labels`` [K] in BEVFusion's class order (boxes
    with no LiDAR or radar point and classes outside the 10 are dropped), ``token``, ``lidar2ego``,
    ``ego2global``. Files are read with a restricted unpickler (:func:`load_info_pkl`).
    """

    def __init__(self, info_pkl: str | Path, data_root: str | Path, image_size=(256, 704),
                 point_cloud_range=POINT_CLOUD_RANGE):
        from attbev_warp.nn.head import CLASSES

        info = load_info_pkl(info_pkl)
        self.samples = info["data_list"]
        self.data_root, self.image_size = Path(data_root), tuple(image_size)
        self.point_cloud_range = tuple(point_cloud_range)
        names = {v: k for k, v in info["metainfo"]["categories"].items()}
        self.label_map = {i: CLASSES.index(n) for i, n in names.items() if n in CLASSES}

    def __len__(self) -> int:
        return len(self.samples)

    def _file(self, name: str) -> Path:
        path = self.data_root / Path(name).name
        if not path.exists():
            raise FileNotFoundError(f"{path} (named in the info file) does not exist under data_root {self.data_root}")
        return path

    def __getitem__(self, index: int) -> dict:
        return self.get(index)

    def get(self, index: int, rng=None) -> dict:
        """Sample ``index``; with a ``numpy.random.Generator``, through BEVFusion's training augmentations
        (:mod:`attbev_warp.data.augment`: images while loading, then the LiDAR side and range filters)."""
        s = self.samples[index]
        points = np.fromfile(self._file(s["lidar_points"]["lidar_path"]), dtype=np.float32).reshape(-1, s["lidar_points"]["num_pts_feats"])
        points = np.c_[points[:, :4], np.zeros(len(points), dtype=np.float32)]  # key frame: time lag 0
        images, augs = zip(*(load_image(self._file(s["images"][cam]["img_path"]), self.image_size, rng) for cam in CAMERAS))
        rig = camera_rig(s, CAMERAS)
        boxes, labels = [], []
        for inst in s["instances"]:
            if inst["bbox_label_3d"] not in self.label_map or inst["num_lidar_pts"] + inst["num_radar_pts"] == 0:
                continue
            x, y, z, dx, dy, dz, yaw = inst["bbox_3d"]  # gravity centre in the info file
            boxes.append([x, y, z - dz / 2, dx, dy, dz, yaw, *np.nan_to_num(inst["velocity"])])
            labels.append(self.label_map[inst["bbox_label_3d"]])
        item = {
            "points": points,
            "images": np.stack(images),
            "lidar2image": rig["lidar2image"],
            "camera_intrinsics": rig["cam2img"],
            "camera2lidar": rig["cam2lidar"],
            "img_aug_matrix": np.asarray(augs, dtype=np.float64),
            "lidar_aug_matrix": np.eye(4),
            "gt_boxes": np.asarray(boxes, dtype=np.float32).reshape(-1, 9),
            "gt_labels": np.asarray(labels, dtype=np.int64),
            "token": s["token"],
            "lidar2ego": np.asarray(s["lidar_points"]["lidar2ego"]),
            "ego2global": np.asarray(s["ego2global"]),
        }
        return item if rng is None else augment.augment_train(item, rng, self.point_cloud_range)


def collate(items: list[dict], device="cpu") -> dict:
    """Stack items into a detector batch: per-sample lists for points and GT, float32 tensors for the rest."""
    import torch

    f32 = lambda key: torch.as_tensor(np.stack([it[key] for it in items]), dtype=torch.float32, device=device)  # noqa: E731
    batch = {k: f32(k) for k in ("images", "lidar2image", "camera_intrinsics", "camera2lidar", "img_aug_matrix", "lidar_aug_matrix")}
    batch["points"] = [torch.as_tensor(it["points"], device=device) for it in items]
    batch["gt_boxes"] = [torch.as_tensor(it["gt_boxes"], device=device) for it in items]
    batch["gt_labels"] = [torch.as_tensor(it["gt_labels"], device=device) for it in items]
    batch["samples"] = [{k: it[k] for k in ("token", "lidar2ego", "ego2global")} for it in items]
    batch["token"] = items[0]["token"] if len(items) == 1 else [it["token"] for it in items]
    return batch
