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
