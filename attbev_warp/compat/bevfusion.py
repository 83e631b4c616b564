"""Drop-in twins of mmdet3d ``projects/BEVFusion`` ops.

``Voxelization`` is mmcv's (same arguments, outputs and modes) with voxel
coordinates in (x, y, z) order, as the project's own CUDA op writes them and as
``BEVFusionSparseEncoder`` (sparse_shape [1440, 1440, 41]) reads them. Swap it in
with ``model.pts_voxel_layer = Voxelization(**voxelize_cfg)``.

``bev_pool`` is the project's ``ops.bev_pool``. ``depth_lss.py`` imports it by name,
so patch ``projects.BEVFusion.bevfusion.depth_lss.bev_pool``, not the ops module.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from attbev_warp import ops
from attbev_warp.compat import mmcv
from attbev_warp.ops import _checks


def voxelization(
    points: Tensor,
    voxel_size: Sequence[float],
    coors_range: Sequence[float],
    max_points: int = 35,
    max_voxels: int = 20000,
    deterministic: bool = True,
):
    """As :func:`attbev_warp.compat.mmcv.voxelization`, coordinates in (x, y, z) order."""
    return mmcv._voxelization(points, voxel_size, coors_range, max_points, max_voxels, "xyz")


class Voxelization(mmcv.Voxelization):
    """``projects.BEVFusion.bevfusion.ops.Voxelization``: mmcv's, with (x, y, z) coordinates."""

    coord_order = "xyz"


def bev_pool(feats: Tensor, coords: Tensor, B: int, D: int, H: int, W: int) -> Tensor:  # noqa: N803 - mmdet3d's names
    """``projects.BEVFusion.bevfusion.ops.bev_pool``: sum the features of the points of each voxel.

    Args:
        feats: [n, C] float point features (differentiable).
        coords: [n, 4] integer (x, y, z, b) voxel of each point; rows outside
            [0, H) x [0, W) x [0, D) x [0, B) are dropped (mmdet3d's op expects the
            caller to have filtered them).
        B, D, H, W: batch size and the grid's z, x and y sizes (mmdet3d's argument order).

    Returns:
        [B, C, D, H, W]: x indexes H, y indexes W. Computed by the deterministic Warp
        segment sum (``attbev_warp.ops.dynamic_scatter``) rather than mmdet3d's unstable argsort.
    """
    _checks.tensor("feats", feats, ndim=2, dtypes=_checks.FLOAT_DTYPES)
    _checks.tensor("coords", coords, ndim=2, dtypes=_checks.INT_DTYPES, device=feats.device)
    if coords.shape != (feats.shape[0], 4):
        raise ValueError(f"coords must be [n, 4] (x, y, z, b) with n = feats.shape[0] = {feats.shape[0]}, got {tuple(coords.shape)}")
    for name, v in (("B", B), ("D", D), ("H", H), ("W", W)):
        _checks.positive_int(name, v)
    c = coords.long()
    x, y, z, b = c.unbind(1)
    kept = (x >= 0) & (x < H) & (y >= 0) & (y < W) & (z >= 0) & (z < D) & (b >= 0) & (b < B)
    cell = torch.where(kept, ((b * D + z) * H + x) * W + y, -1)
    out = ops.dynamic_scatter(feats, cell, B * D * H * W, "sum")
    return out.view(B, D, H, W, feats.shape[1]).permute(0, 4, 1, 2, 3).contiguous()
