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
        interval_starts / interval_lengths: int [I], the runs of equal ranks_bev, one per cell (as in
            BEVDet, two intervals of one cell leave that cell the sum of one of them).

    Raises ValueError (one host sync) when an index lies outside depth, feat's pixels or the grid, or an
    interval outside the K points: BEVDet's kernel reads and writes past its buffers there.

    Returns:
        [B, C, Z, Y, X]. Differentiable in depth and feat, deterministically (the feature
        gradient is summed in a fixed order; BEVDet's uses the same grouping by ranks_feat).
    """
    _checks.tensor("depth", depth, ndim=5, dtypes=_checks.FLOAT_DTYPES)
    _checks.tensor("feat", feat, ndim=5, dtypes=_checks.FLOAT_DTYPES, device=depth.device)
    b, z, y, x, c = _checks.sizes("bev_feat_shape", bev_feat_shape, 5)
    if feat.shape[-1] != c or feat.shape[:4] != (depth.shape[:2] + depth.shape[3:]):
        raise ValueError(f"feat must be [B, N, fH, fW, C] matching depth {list(depth.shape)} and C = {c}, got {list(feat.shape)}")
    if depth.shape[0] != b:
        raise ValueError(f"bev_feat_shape's B = {b} must be depth's batch size {depth.shape[0]}")
    for name, t in (("ranks_depth", ranks_depth), ("ranks_feat", ranks_feat), ("ranks_bev", ranks_bev),
                    ("interval_starts", interval_starts), ("interval_lengths", interval_lengths)):
        _checks.tensor(name, t, ndim=1, dtypes=_checks.INT_DTYPES, device=depth.device)
    pixels = depth.shape[0] * depth.shape[1] * depth.shape[3] * depth.shape[4]
    _check_ranks(depth, ranks_depth, ranks_feat, ranks_bev, pixels, b * z * y * x, interval_starts, interval_lengths)
    i32 = lambda t: t.to(torch.int32).contiguous()  # noqa: E731
    ranks_depth, ranks_feat, ranks_bev = i32(ranks_depth), i32(ranks_feat), i32(ranks_bev)
    interval_starts, interval_lengths = i32(interval_starts), i32(interval_lengths)
    first = interval_starts.long()
    pool = camera.schedule(interval_starts, interval_lengths, ranks_bev[first], camera.DEFAULT_CHUNK,
                           order=camera.ray_order(ranks_depth, interval_starts, depth.shape))
    groups = camera.pixel_groups(ranks_depth, ranks_feat, ranks_bev, pixels)
    out = camera._pool(depth, feat.permute(0, 1, 4, 2, 3), ranks_depth, ranks_feat, pool, groups, [b, z, y, x], 1)
    return out.view(b, z, y, x, c).permute(0, 4, 1, 2, 3).contiguous().to(depth.dtype)


def _check_ranks(depth, ranks_depth, ranks_feat, ranks_bev, pixels, cells, interval_starts, interval_lengths) -> None:
    """Equal lengths, every index inside its tensor and every interval inside the points: what the kernels read
    unchecked (an index past the end reads or writes outside the buffers). One host sync."""
    k = ranks_depth.shape[0]
    for name, t in (("ranks_feat", ranks_feat), ("ranks_bev", ranks_bev)):
        if t.shape[0] != k:
            raise ValueError(f"{name} must have the K = {k} entries of ranks_depth, got {t.shape[0]}")
    if interval_lengths.shape != interval_starts.shape:
        raise ValueError(f"interval_lengths must match interval_starts' shape {list(interval_starts.shape)}, "
                         f"got {list(interval_lengths.shape)}")
    bounds = (("ranks_depth", ranks_depth, depth.numel()), ("ranks_feat", ranks_feat, pixels), ("ranks_bev", ranks_bev, cells))
    checks, names = [], []
    if k:
        for name, t, hi in bounds:
            checks.append(((t < 0) | (t >= hi)).any())
            names.append(f"{name} must lie in [0, {hi})")
    if interval_starts.shape[0]:
        starts, lengths = interval_starts.long(), interval_lengths.long()
        checks.append(((starts < 0) | (lengths < 1) | (starts + lengths > k)).any())
        names.append(f"the intervals [start, start + length) must be non-empty and lie in [0, K = {k})")
    if checks:
        bad = [name for name, b in zip(names, torch.stack(checks).tolist()) if b]
        if bad:
            raise ValueError("; ".join(bad))
