"""Voxel feature encoders without parameters: AttBEV's dynamic mean and BEVFusion's hard mean."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from attbev_warp import ops
from attbev_warp.ops import _checks


def _as_batch(points: Tensor | Sequence[Tensor]) -> list[Tensor]:
    """A single [N, C] cloud is a batch of one; a sequence is one cloud per sample."""
    clouds = [points] if isinstance(points, Tensor) else list(points)
    if not clouds:
        raise ValueError("points must be a [N, C] tensor or a non-empty sequence of them")
    for i, p in enumerate(clouds):
        _checks.points(f"points[{i}]", p)
        if p.shape[1] != clouds[0].shape[1] or p.device != clouds[0].device:
            raise ValueError(
                f"points[{i}] is [{p.shape[1]} columns] on {p.device}; every cloud must match points[0] "
                f"([{clouds[0].shape[1]} columns] on {clouds[0].device})"
            )
    return clouds


class DynamicSimpleVFE(nn.Module):
    """Mean of *all* points of each voxel, with no per-voxel or voxel-count cap (AttBEV).

    ``forward(points)``: ``points`` is one [N, C] cloud or a sequence of per-sample
    clouds. Returns ``(voxel_features [M, C] in points' dtype, coords int32 [M, 4]
    as (b, x, y, z))``, voxels sorted by (b, x, y, z). Equivalent to mmdet3d's
    ``DynamicSimpleVFE`` fed by dynamic voxelization, with BEVFusion's (x, y, z) order.
    """

    def __init__(self, voxel_size: Sequence[float], point_cloud_range: Sequence[float]):
        super().__init__()
        _checks.grid(voxel_size, point_cloud_range)
        self.voxel_size = list(voxel_size)
        self.point_cloud_range = list(point_cloud_range)

    @torch.no_grad()
    def forward(self, points: Tensor | Sequence[Tensor]) -> tuple[Tensor, Tensor]:
        clouds = _as_batch(points)
        flat = torch.cat(clouds)
        batch_index = None
        if len(clouds) > 1:
            sizes = torch.tensor([len(p) for p in clouds], device=flat.device)
            batch_index = torch.repeat_interleave(torch.arange(len(clouds), device=flat.device), sizes)
        v = ops.voxelize(flat, self.voxel_size, self.point_cloud_range, batch_index)
        feats = ops.dynamic_scatter(flat, v.point2voxel, v.coords.shape[0], "mean")
        return feats, v.coords

    def extra_repr(self) -> str:
        return f"voxel_size={self.voxel_size}, point_cloud_range={self.point_cloud_range}"


class HardSimpleVFE(nn.Module):
    """Mean of the first <= ``max_points`` points of each voxel, first ``max_voxels`` voxels (BEVFusion).

    ``max_voxels`` is an int or a (train, test) pair picked by ``self.training``
    (BEVFusion: 10 points, (120000, 160000) voxels). ``num_features`` keeps only the
    first columns (None: all). ``forward(points)`` as :class:`DynamicSimpleVFE`;
    voxels are in order of first appearance within each sample, samples in order.
    """

    def __init__(
        self,
        voxel_size: Sequence[float],
        point_cloud_range: Sequence[float],
        max_points: int = 10,
        max_voxels: int | Sequence[int] = (120000, 160000),
        num_features: int | None = None,
    ):
        super().__init__()
        _checks.grid(voxel_size, point_cloud_range)
        self.voxel_size = list(voxel_size)
        self.point_cloud_range = list(point_cloud_range)
        self.max_points = _checks.positive_int("max_points", max_points)
        self.max_voxels = tuple(max_voxels) if isinstance(max_voxels, (tuple, list)) else (max_voxels, max_voxels)
        self.num_features = num_features

    @torch.no_grad()
    def forward(self, points: Tensor | Sequence[Tensor]) -> tuple[Tensor, Tensor]:
        max_voxels = self.max_voxels[0] if self.training else self.max_voxels[1]
        feats, coords = [], []
        for b, cloud in enumerate(_as_batch(points)):
            hv = ops.hard_voxelize(cloud, self.voxel_size, self.point_cloud_range, self.max_points, max_voxels)
            x = hv.voxels[:, :, : self.num_features]  # padded slots are zero, so the sum is over kept points
            feats.append(x.sum(dim=1) / hv.num_points.to(x.dtype)[:, None])
            coords.append(nn.functional.pad(hv.coords, (1, 0), value=b))
        return torch.cat(feats), torch.cat(coords)

    def extra_repr(self) -> str:
        return (
            f"voxel_size={self.voxel_size}, point_cloud_range={self.point_cloud_range}, "
            f"max_points={self.max_points}, max_voxels={self.max_voxels}, num_features={self.num_features}"
        )
