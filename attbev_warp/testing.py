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


# BEVFusion's test-time image augmentation: resize 1600x900 by 0.48, crop to 704x256.
BEVFUSION_IMG_AUG = ((0.48, 0.0, 0.0, -32.0), (0.0, 0.48, 0.0, -176.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0))


def real_rig(device: str | torch.device = "cpu", batch: int = 1) -> dict[str, torch.Tensor]:
    """The bundled frame's 6-camera calibration as BEVFusion's inputs (float32, [B, 6, 4, 4] / [B, 4, 4]).

    Keys: cam2lidar, camera_intrinsics, lidar2image, img_aug (BEVFusion's test aug), lidar_aug (identity).
    """
    from attbev_warp.data import infos

    info = infos.load_info_pkl(sample.INFO_FILE)["data_list"][0]
    rig = infos.camera_rig(info, sample.CAMERAS)
    rep = lambda a: torch.as_tensor(a, dtype=torch.float32, device=device).expand(batch, *a.shape).contiguous()  # noqa: E731
    img_aug = torch.tensor(BEVFUSION_IMG_AUG).expand(len(sample.CAMERAS), 4, 4)
    return {
        "cam2lidar": rep(rig["cam2lidar"]),
        "camera_intrinsics": rep(rig["cam2img"]),
        "lidar2image": rep(rig["lidar2image"]),
        "img_aug": rep(img_aug.numpy()),
        "lidar_aug": torch.eye(4, device=device).expand(batch, 4, 4).contiguous(),
    }
