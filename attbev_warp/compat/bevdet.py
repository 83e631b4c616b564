"""Drop-in twin of BEVDet's ``mmdet3d.ops.bev_pool_v2.bev_pool_v2``, on the Warp bev_pool kernels."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from attbev_warp.ops import _checks, camera  # noqa: F401 - camera registers torch.ops.attbev.bev_pool


def bev_pool_v2(
    depth: Tensor,
    feat: Tensor,
    ranks_depth: Tensor,
    ranks_feat: Tensor,
    ranks_bev: Tensor,
    bev_feat_shape: Sequence[int],
    interval_starts: Tensor,
    interval_lengths: Tensor,
) -> Tensor:
    """BEVDet's ``bev_pool_v2`` with its arguments and output.

    Args:
        depth: [B, N, D, fH, fW]; feat: [B, N, fH, fW, C] (channels last, as BEVDet keeps it).
        ranks_depth / ranks_feat / ranks_bev: int [K] flat indices of each kept frustum point
            into depth, into feat's pixels (B*N*fH*fW) and into the (B, Z, Y, X) grid, sorted by
            ranks_bev (BEVDet's ``voxel_pooling_prepare_v2``). Each depth entry appears at most once.
        bev_feat_shape: (B, Z, Y, X, C).
        interval_starts / interval_lengths: int [I], the runs of equal ranks_bev.

    Returns:
        [B, C, Z, Y, X]. Differentiable in depth and feat, deterministically (the feature
        gradient is summed in a fixed order; BEVDet's uses the same grouping by ranks_feat).
    """
    _checks.tensor("depth", depth, ndim=5, dtypes=_checks.FLOAT_DTYPES)
    _checks.tensor("feat", feat, ndim=5, dtypes=_checks.FLOAT_DTYPES, device=depth.device)
    b, z, y, x, c = (int(v) for v in bev_feat_shape)
    if feat.shape[-1] != c or feat.shape[:4] != (depth.shape[:2] + depth.shape[3:]):
        raise ValueError(f"feat must be [B, N, fH, fW, C] matching depth {list(depth.shape)} and C = {c}, got {list(feat.shape)}")
    for name, t in (("ranks_depth", ranks_depth), ("ranks_feat", ranks_feat), ("ranks_bev", ranks_bev),
                    ("interval_starts", interval_starts), ("interval_lengths", interval_lengths)):
        _checks.tensor(name, t, ndim=1, dtypes=_checks.INT_DTYPES, device=depth.device)
    i32 = lambda t: t.to(torch.int32).contiguous()  # noqa: E731
    ranks_depth, ranks_feat, ranks_bev = i32(ranks_depth), i32(ranks_feat), i32(ranks_bev)
    interval_starts, interval_lengths = i32(interval_starts), i32(interval_lengths)
    first = interval_starts.long()
    pool = camera.schedule(interval_starts, interval_lengths, ranks_bev[first], camera.DEFAULT_CHUNK,
                           order=camera.ray_order(ranks_depth[first], depth.shape))
    pixels = depth.shape[0] * depth.shape[1] * depth.shape[3] * depth.shape[4]
    groups = camera.pixel_groups(ranks_depth, ranks_feat, ranks_bev, pixels)
    out = camera._pool(depth, feat.permute(0, 1, 4, 2, 3), ranks_depth, ranks_feat, pool, groups, [b, z, y, x], 1)
    return out.view(b, z, y, x, c).permute(0, 4, 1, 2, 3).contiguous().to(depth.dtype)
