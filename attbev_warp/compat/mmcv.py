"""Drop-in twins of ``mmcv.ops`` voxel ops (mmcv 2.x signatures and outputs), on Warp kernels.

``mmcv.ops.Voxelization`` / ``voxelization`` write voxel coordinates in (z, y, x)
order; ``attbev_warp.compat.bevfusion.Voxelization`` is the same op in the (x, y, z)
order of mmdet3d's ``projects/BEVFusion``. Swap one in by assignment, e.g.
``model.pts_voxel_layer = Voxelization(**cfg)``.

Differences from mmcv, all on the safe side:

* ``deterministic=False`` is accepted and gives the deterministic result (mmcv
  then returns an arbitrary voxel order, of which this is one).
* Dynamic mode marks an out-of-range point with a whole row of -1; mmcv only
  guarantees ``coors[:, 0] == -1``.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from attbev_warp import ops
from attbev_warp.ops import _checks


def _voxelization(points, voxel_size, coors_range, max_points, max_voxels, coord_order: str):
    """Shared body of the mmcv and BEVFusion twins; ``coord_order`` is "zyx" or "xyz"."""
    if max_points == -1 or max_voxels == -1:
        v = ops.voxelize(points, voxel_size, coors_range, ordered=False)  # per-point cells: order is irrelevant
        kept = v.point2voxel >= 0
        coors = torch.full((points.shape[0], 3), -1, dtype=torch.int32, device=points.device)
        coors[kept] = v.coords[v.point2voxel[kept], 1:]
    else:
        voxels, coors, num_points = ops.hard_voxelize(points, voxel_size, coors_range, max_points, max_voxels)
    if coord_order == "zyx":
        coors = coors.flip(1)
    if max_points == -1 or max_voxels == -1:
        return coors
    return voxels, coors, num_points


def voxelization(
    points: Tensor,
    voxel_size: Sequence[float],
    coors_range: Sequence[float],
    max_points: int = 35,
    max_voxels: int = 20000,
    deterministic: bool = True,
):
    """``mmcv.ops.voxelization``: hard mode ``(voxels [M, max_points, C], coors int32 [M, 3] (z, y, x),
    num_points int32 [M])``; dynamic mode (``max_points`` or ``max_voxels`` == -1) ``coors int32 [N, 3]``
    (z, y, x) per point, -1 rows for out-of-range points."""
    return _voxelization(points, voxel_size, coors_range, max_points, max_voxels, "zyx")


class Voxelization(nn.Module):
    """``mmcv.ops.Voxelization(voxel_size, point_cloud_range, max_num_points, max_voxels=20000, deterministic=True)``.

    ``max_voxels`` is an int or a (train, test) pair, picked by ``self.training``.
    ``forward(points [N, C >= 3])`` returns what :func:`voxelization` returns.
    """

    coord_order = "zyx"

    def __init__(
        self,
        voxel_size: Sequence[float],
        point_cloud_range: Sequence[float],
        max_num_points: int,
        max_voxels: int | Sequence[int] = 20000,
        deterministic: bool = True,
    ):
        super().__init__()
        g = _checks.grid(voxel_size, point_cloud_range)
        self.voxel_size = list(voxel_size)
        self.point_cloud_range = list(point_cloud_range)
        self.max_num_points = max_num_points
        self.max_voxels = tuple(max_voxels) if isinstance(max_voxels, (tuple, list)) else (max_voxels, max_voxels)
        if len(self.max_voxels) != 2:
            raise ValueError(f"max_voxels must be an int or a (train, test) pair, got {max_voxels!r}")
        self.deterministic = deterministic
        # (x, y, z) cell counts, as mmcv exposes them (BEVFusion reads grid_size to size its sparse tensor).
        self.grid_size = torch.tensor(g.shape)
        self.pcd_shape = [*g.shape[:2], 1][::-1]

    def forward(self, input: Tensor):
        max_voxels = self.max_voxels[0] if self.training else self.max_voxels[1]
        return _voxelization(
            input, self.voxel_size, self.point_cloud_range, self.max_num_points, max_voxels, self.coord_order
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(voxel_size={self.voxel_size}, point_cloud_range={self.point_cloud_range}, "
            f"max_num_points={self.max_num_points}, max_voxels={self.max_voxels}, "
            f"deterministic={self.deterministic}, coord_order={self.coord_order!r})"
        )


def dynamic_scatter(feats: Tensor, coors: Tensor, reduce_type: str = "max") -> tuple[Tensor, Tensor]:
    """``mmcv.ops.dynamic_scatter``: reduce the points of each distinct coordinate row.

    Args:
        feats: [N, C] float point features (differentiable).
        coors: [N, D] integer voxel coordinates of each point (any order of columns,
            e.g. (z, y, x) or (b, z, y, x)); a row with any negative entry is dropped.
        reduce_type: "max" (default, as mmcv), "sum" or "mean".

    Returns:
        ``(voxel_feats [M, C], voxel_coors int32 [M, D])`` with the rows sorted
        lexicographically, as mmcv's ``unique(dim=0)`` sorts them.
    """
    _checks.tensor("feats", feats, ndim=2, dtypes=_checks.FLOAT_DTYPES)
    _checks.tensor("coors", coors, ndim=2, dtypes=_checks.INT_DTYPES, device=feats.device)
    if coors.shape[0] != feats.shape[0]:
        raise ValueError(f"coors must be [N, D] with N = feats.shape[0] = {feats.shape[0]}, got {tuple(coors.shape)}")
    c = coors.long()
    kept = (c >= 0).all(dim=1)
    extent = (c.amax(dim=0) + 1).clamp(min=1).tolist() if c.shape[0] else [1] * c.shape[1]
    total = 1
    for e in extent:
        total *= e
    if total >= _checks.MAX_PACKED_KEYS:
        raise ValueError(f"coors extents {extent} are too large to pack into int64 keys")
    key = torch.zeros_like(c[:, 0])
    for j, e in enumerate(extent):  # mixed radix, first column most significant: sorted keys = sorted rows
        key = key * e + c[:, j]
    uniq = ops.unique_keys(torch.where(kept, key, -1))
    voxel_coors = torch.empty((uniq.keys.shape[0], c.shape[1]), dtype=torch.int32, device=c.device)
    rest = uniq.keys
    for j in range(c.shape[1] - 1, -1, -1):
        voxel_coors[:, j] = rest % extent[j]
        rest = rest // extent[j]
    return ops.dynamic_scatter(feats, uniq.inverse, uniq.keys.shape[0], reduce_type), voxel_coors


class DynamicScatter(nn.Module):
    """``mmcv.ops.DynamicScatter(voxel_size, point_cloud_range, average_points)``.

    ``forward(points [N, C], coors [N, 3] or [N, 4] with the batch first)`` returns
    ``(voxel_feats [M, C], voxel_coors int32 [M, 3 or 4])``: the mean (``average_points``)
    or the max of each voxel's points, voxels sorted by their coordinate rows.
    The batched form is one call here (mmcv loops over samples); the result is the same.
    """

    def __init__(self, voxel_size: Sequence[float], point_cloud_range: Sequence[float], average_points: bool):
        super().__init__()
        self.voxel_size = list(voxel_size)
        self.point_cloud_range = list(point_cloud_range)
        self.average_points = average_points

    def forward_single(self, points: Tensor, coors: Tensor) -> tuple[Tensor, Tensor]:
        return dynamic_scatter(points, coors, "mean" if self.average_points else "max")

    def forward(self, points: Tensor, coors: Tensor) -> tuple[Tensor, Tensor]:
        return self.forward_single(points, coors)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(voxel_size={self.voxel_size}, point_cloud_range={self.point_cloud_range}, "
            f"average_points={self.average_points})"
        )
