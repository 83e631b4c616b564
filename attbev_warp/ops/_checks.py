"""Input validation at the op boundary: clear ``TypeError``/``ValueError`` naming the argument."""

from __future__ import annotations

import functools
import math
from typing import NamedTuple, Sequence

import numpy as np
import torch

FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
INT_DTYPES = (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)

# Packed voxel keys are int64 and must stay clear of the sign bit (negative = dropped).
MAX_PACKED_KEYS = 1 << 62


def accumulator_dtype(dtype: torch.dtype) -> torch.dtype:
    """What sums of ``dtype`` values are kept in: float32 for the half types (and float32), float64 for float64."""
    return torch.float64 if dtype == torch.float64 else torch.float32


def tensor(name: str, t, ndim: int | None = None, dtypes=None, device: torch.device | None = None) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if ndim is not None and t.dim() != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {tuple(t.shape)}")
    if dtypes is not None and t.dtype not in dtypes:
        names = ", ".join(str(d).replace("torch.", "") for d in dtypes)
        raise TypeError(f"{name} must have dtype in ({names}), got {str(t.dtype).replace('torch.', '')}")
    if device is not None and t.device != device:
        raise ValueError(f"{name} is on {t.device} but must be on {device} (the device of the other inputs)")


def points(name: str, t) -> None:
    """[N, C >= 3] floating point cloud."""
    tensor(name, t, ndim=2, dtypes=FLOAT_DTYPES)
    if t.shape[1] < 3:
        raise ValueError(f"{name} must be [N, C] with C >= 3 (x, y, z first), got shape {tuple(t.shape)}")


class Grid(NamedTuple):
    """Voxel grid of a point-cloud range: origin, voxel size and cell counts, all in (x, y, z)."""

    lo: tuple[float, float, float]
    size: tuple[float, float, float]
    shape: tuple[int, int, int]

    @property
    def num_cells(self) -> int:
        return self.shape[0] * self.shape[1] * self.shape[2]


def grid(voxel_size: Sequence[float], point_cloud_range: Sequence[float]) -> Grid:
    """Validate the geometry; grid = round((max - min) / size) computed in float32, as mmcv does."""
    return _grid(floats("voxel_size", voxel_size, 3), floats("point_cloud_range", point_cloud_range, 6))


@functools.lru_cache(maxsize=64)  # a detector asks for the same few geometries on every call
def _grid(vs: tuple[float, ...], pcr: tuple[float, ...]) -> Grid:
    if any(not (v > 0.0) for v in vs):  # finite: floats() checked that
        raise ValueError(f"voxel_size must be 3 positive numbers (x, y, z), got {list(vs)}")
    lo, hi = np.float32(pcr[:3]), np.float32(pcr[3:])
    if np.any(lo >= hi):
        raise ValueError(
            f"point_cloud_range must be [x_min, y_min, z_min, x_max, y_max, z_max] with min < max, got {list(pcr)}"
        )
    shape = np.round((hi - lo) / np.float32(vs)).astype(np.int64)
    if np.any(shape < 1):
        raise ValueError(f"voxel_size {list(vs)} is larger than the point_cloud_range extent {list(hi - lo)}")
    if np.any(shape >= 2**31):
        raise ValueError(f"grid {shape.tolist()} has more than 2**31 - 1 cells along an axis")
    return Grid(tuple(float(v) for v in lo), tuple(float(v) for v in np.float32(vs)), tuple(int(s) for s in shape))


def packable(g: Grid, batch_size: int) -> None:
    if batch_size * g.num_cells >= MAX_PACKED_KEYS:
        raise ValueError(
            f"cannot pack voxel keys: batch_size {batch_size} x grid {list(g.shape)} = "
            f"{batch_size * g.num_cells} cells exceeds 2**62; use a coarser voxel_size or a smaller range"
        )


def floats(name: str, seq, n: int) -> tuple[float, ...]:
    if isinstance(seq, torch.Tensor):
        seq = seq.tolist()
    try:
        vals = tuple(float(v) for v in seq)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a sequence of {n} numbers, got {seq!r}") from None
    if len(vals) != n:
        raise ValueError(f"{name} must have {n} numbers, got {len(vals)}")
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"{name} must be finite, got {list(vals)}")
    return vals


def span(name: str, seq) -> tuple[float, ...]:
    """(start, stop, step) of a range of bins (a BEV axis bound, the depth bins): stop > start, step > 0."""
    vals = floats(name, seq, 3)
    if not (vals[2] > 0 and vals[1] > vals[0]):
        raise ValueError(f"{name} must be (start, stop, step) with stop > start and step > 0, got {list(vals)}")
    return vals


def sizes(name: str, seq, n: int) -> tuple[int, ...]:
    """n positive ints (an image or feature size)."""
    if isinstance(seq, (str, bytes)) or not hasattr(seq, "__len__") or len(seq) != n:
        raise ValueError(f"{name} must be {n} positive ints, got {seq!r}")
    return tuple(positive_int(f"{name}[{i}]", v) for i, v in enumerate(seq))


def positive_int(name: str, v, allow_zero: bool = False) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise TypeError(f"{name} must be an int, got {type(v).__name__}")
    if v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f"{name} must be {'>= 0' if allow_zero else '> 0'}, got {v}")
    return int(v)
