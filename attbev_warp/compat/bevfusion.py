"""Drop-in twins of mmdet3d ``projects/BEVFusion`` ops.

``Voxelization`` is mmcv's (same arguments, outputs and modes) with voxel
coordinates in (x, y, z) order, as the project's own CUDA op writes them and as
``BEVFusionSparseEncoder`` (sparse_shape [1440, 1440, 41]) reads them. Swap it in
with ``model.pts_voxel_layer = Voxelization(**voxelize_cfg)``.
"""

from __future__ import annotations

from typing import Sequence

from torch import Tensor

from attbev_warp.compat import mmcv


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
