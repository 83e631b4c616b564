"""Case builders shared by the tests and the benchmarks (``attbev bench ops``).

Everything here is deterministic given its seed, so a failing test case can be
rebuilt exactly in a benchmark or a notebook.
"""

from __future__ import annotations

import torch

from attbev_warp.data import sample

# mmdet3d BEVFusion (voxel0075) geometry: grid 1440 x 1440 x 40.
BEVFUSION_VOXEL_SIZE = (0.075, 0.075, 0.2)
BEVFUSION_RANGE = (-54.0, -54.0, -5.0, 54.0, 54.0, 3.0)


def random_cloud(
    n: int,
    channels: int = 5,
    *,
    extent: float = 60.0,
    seed: int = 0,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """[n, channels] points, x/y uniform in (-extent, extent), z in (-6, 4): some fall outside BEVFusion's range."""
    gen = torch.Generator().manual_seed(seed)
    pts = torch.rand((n, channels), generator=gen, dtype=torch.float64)
    pts[:, :2] = (pts[:, :2] * 2 - 1) * extent
    pts[:, 2] = pts[:, 2] * 10 - 6
    return pts.to(device=device, dtype=dtype)


def real_frame_points(device: str | torch.device = "cpu") -> torch.Tensor:
    """The bundled nuScenes LIDAR_TOP sweep, float32 [34688, 5] (x, y, z, intensity, ring)."""
    return torch.from_numpy(sample.load_points()).to(device)


def sweeps_cloud(num_sweeps: int = 10, device: str | torch.device = "cpu") -> torch.Tensor:
    """A nuScenes-size multi-sweep cloud: the real frame replicated ``num_sweeps`` times.

    Sweep k (k = 0 is the key frame) is shifted by a small ego motion, 0.5 m per
    sweep along x plus a 0.1 m lateral wobble (a car at 10 m/s, sweeps 50 ms apart),
    and its 5th column is the time lag 0.05 k s, as mmdet3d's
    LoadPointsFromMultiSweeps writes it. 10 sweeps = 346,880 points.
    """
    frame = real_frame_points("cpu")
    sweeps = []
    for k in range(num_sweeps):
        s = frame.clone()
        s[:, 0] += 0.5 * k
        s[:, 1] += 0.1 * ((k % 3) - 1)
        s[:, 4] = 0.05 * k
        sweeps.append(s)
    return torch.cat(sweeps).to(device)
