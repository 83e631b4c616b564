"""Points -> voxels: hash voxelization, key deduplication and mmcv-exact hard voxelization.

Each public function validates its inputs and calls a ``torch.library`` custom op
(namespace ``attbev``) backed by the Warp kernels of ``attbev_warp.kernels.voxel``.
Beside each op is a pure-torch ``*_reference``: the semantics the tests and
benchmarks hold the op to.

Conventions shared by every function here:

* Cells are ``floor((p - min) / size)`` computed in float32 on the point's x, y, z
  (the first three columns); a point is kept when ``0 <= cell < grid`` on every
  axis, with ``grid = round((max - min) / size)``. NaN/inf coordinates are dropped.
* Coordinates are int32 in (x, y, z) order (batch first where there is one);
  the mmcv (z, y, x) order lives in ``attbev_warp.compat.mmcv``.
* -1 marks a dropped point in every per-point index.
"""

from __future__ import annotations

from typing import List, NamedTuple, Optional, Sequence, Tuple

import torch
import warp as wp
from torch import Tensor

from attbev_warp.kernels import voxel as K
from attbev_warp.ops import _checks, _mode, _warp


class Voxels(NamedTuple):
    """Result of :func:`voxelize`.

    coords: int32 [M, 4], (b, x, y, z) of each voxel.
    point2voxel: int64 [N], voxel of each point, -1 for a dropped point.
    num_points: int32 [M], points in each voxel (all of them: no cap).
    """

    coords: Tensor
    point2voxel: Tensor
    num_points: Tensor


class UniqueKeys(NamedTuple):
    """Result of :func:`unique_keys`: keys int64 [M], inverse int64 [N] (-1 for a negative key), counts int32 [M]."""

    keys: Tensor
    inverse: Tensor
    counts: Tensor


class HardVoxels(NamedTuple):
    """Result of :func:`hard_voxelize`.

    voxels: [M, max_points, C] point features (points' dtype), zero-padded past num_points.
    coords: int32 [M, 3], (x, y, z) of each voxel.
    num_points: int32 [M], kept points per voxel (1..max_points).
    """

    voxels: Tensor
    coords: Tensor
    num_points: Tensor


def _next_pow2(n: int) -> int:
    return 1 << max(n - 1, 1).bit_length()


def _xyz_float32(points: Tensor) -> Tensor:
    """The x, y, z columns as float32, without a copy when they already are."""
    xyz = points[:, :3]
    return xyz if xyz.dtype == torch.float32 else xyz.float()


class _Hash(NamedTuple):
    """Open-addressing table of int64 keys (-1 = free; load <= 0.5, so a free slot always
    exists), the first item of each slot, and each item's slot (-1 = dropped)."""

    table: Tensor
    slot_first: Tensor
    item_slot: Tensor


def _hash_buffers(n: int, device: torch.device) -> _Hash:
    capacity = _next_pow2(2 * n)
    return _Hash(
        table=torch.full((capacity,), -1, dtype=torch.int64, device=device),
        slot_first=torch.full((capacity,), n, dtype=torch.int32, device=device),  # n: past every item index
        item_slot=torch.empty(n, dtype=torch.int32, device=device),
    )


def _distinct_keys(h: _Hash, key_bound: int | None, like: Tensor) -> tuple[Tensor, Tensor, int, int]:
    """Number the hashed keys by first appearance.

    Returns (keys [2M], slots [2M] int32, M, end_bit): the first M entries are the
    distinct keys and their slots (the upper half is radix-sort scratch). Keys are
    int32 when they fit below 2**31, else int64. ``key_bound`` is an exclusive upper
    bound of the keys; None reads the largest key in the same host sync as M.
    """
    n, dev = h.item_slot.shape[0], like.device
    first_flag = torch.empty(n, dtype=torch.int32, device=dev)
    first_rank = torch.empty(n, dtype=torch.int32, device=dev)
    _warp.launch(K.mark_first_items, n, [h.item_slot, h.slot_first], [first_flag], like)
    _warp.scan(first_flag, first_rank, inclusive=True)
    if key_bound is None:
        m, max_key = torch.stack([first_rank[n - 1].long(), h.table.max()]).tolist()
        key_bound = max_key + 1
    else:
        m = int(first_rank[n - 1])  # the op's one host sync: M sizes the outputs
    key_dtype = torch.int32 if key_bound <= 2**31 else torch.int64
    keys = torch.empty(2 * m, dtype=key_dtype, device=dev)
    slots = torch.empty(2 * m, dtype=torch.int32, device=dev)
    _warp.launch(
        K.COMPACT_FIRST_ITEMS[_warp.wp_dtype(key_dtype)],
        n,
        [h.item_slot, first_flag, first_rank, h.table],
        [keys, slots],
        like,
    )
    return keys, slots, m, max(key_bound - 1, 1).bit_length()


def _rank_items(h: _Hash, slot_rank: Tensor, m: int, like: Tensor) -> tuple[Tensor, Tensor]:
    """Per-item rank of its key (-1 if dropped) and the item count of each rank."""
    n = h.item_slot.shape[0]
    rank = torch.empty(n, dtype=torch.int64, device=like.device)
    counts = torch.zeros(m, dtype=torch.int32, device=like.device)
    _warp.launch(K.gather_ranks, n, [h.item_slot, slot_rank], [rank, counts], like)
    return rank, counts


# --- voxelize ------------------------------------------------------------------------------


def voxelize(
    points: Tensor,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    batch_index: Optional[Tensor] = None,
    *,
    ordered: bool = True,
) -> Voxels:
    """Dynamic voxelization: every in-range point is assigned to its voxel, with no caps.

    Args:
        points: [N, C >= 3] float16/bfloat16/float32/float64, x, y, z in the first
            three columns (other columns are ignored here). Not modified.
        voxel_size: (vx, vy, vz) > 0.
        point_cloud_range: (x_min, y_min, z_min, x_max, y_max, z_max), min < max.
        batch_index: optional [N] integer tensor, sample of each point (>= 0);
            None puts every point in sample 0.
        ordered: True (default) sorts the voxels by (b, x, y, z). False skips that
            sort and numbers the voxels in order of their first point in the input.
            Both are deterministic on every device.

    Returns:
        :class:`Voxels` ``(coords int32 [M, 4] as (b, x, y, z), point2voxel int64 [N]
        with -1 for dropped points, num_points int32 [M])``.

    Raises:
        TypeError/ValueError on a bad shape, dtype, device or geometry, a negative
        batch index, or a grid x batch too large to pack into int64 keys.
    """
    if _mode.reference():  # sorted by (b, x, y, z) whatever `ordered` says
        return voxelize_reference(points, voxel_size, point_cloud_range, batch_index)
    _checks.points("points", points)  # the geometry is checked by the op itself (it needs the grid)
    if batch_index is not None:
        _checks.tensor("batch_index", batch_index, ndim=1, dtypes=_checks.INT_DTYPES, device=points.device)
        if batch_index.shape[0] != points.shape[0]:
            raise ValueError(
                f"batch_index must be [N] with N = points.shape[0] = {points.shape[0]}, got {tuple(batch_index.shape)}"
            )
    return Voxels(*_mode.call(_voxelize_op, points, batch_index, list(voxel_size), list(point_cloud_range), ordered))


@_mode.custom_op("attbev::voxelize")
def _voxelize_op(
    points: Tensor,
    batch_index: Optional[Tensor],
    voxel_size: List[float],
    point_cloud_range: List[float],
    ordered: bool,
) -> Tuple[Tensor, Tensor, Tensor]:
    g = _checks.grid(voxel_size, point_cloud_range)
    n, dev = points.shape[0], points.device
    batch_size = 1
    batch = torch.empty(0, dtype=torch.int32, device=dev)
    if batch_index is not None and n > 0:
        lo_b, hi_b = (int(v) for v in torch.aminmax(batch_index))
        if lo_b < 0:
            raise ValueError(f"batch_index must be >= 0, got a minimum of {lo_b}")
        if hi_b >= 2**31 - 1:  # coords are int32
            raise ValueError(f"batch_index must be < 2**31 - 1 (coords are int32), got a maximum of {hi_b}")
        batch_size = hi_b + 1
        batch = batch_index.to(torch.int32)
    _checks.packable(g, batch_size)
    if n == 0:
        return (
            torch.empty((0, 4), dtype=torch.int32, device=dev),
            torch.empty(0, dtype=torch.int64, device=dev),
            torch.empty(0, dtype=torch.int32, device=dev),
        )
    h = _hash_buffers(n, dev)
    _warp.launch(
        K.hash_points,
        n,
        [_xyz_float32(points), batch, wp.vec3(g.lo), wp.vec3(g.size), wp.vec3i(g.shape), g.num_cells],
        list(h),
        points,
    )
    keys, slots, m, end_bit = _distinct_keys(h, batch_size * g.num_cells, points)
    if ordered:
        _warp.radix_sort_pairs(keys, slots, m, end_bit)
    slot_rank = torch.empty_like(h.slot_first)
    coords = torch.empty((m, 4), dtype=torch.int32, device=dev)
    _warp.launch(
        K.NUMBER_VOXELS[_warp.wp_dtype(keys.dtype)],
        m,
        [keys, slots, wp.vec3i(g.shape), g.num_cells],
        [slot_rank, coords],
        points,
    )
    point2voxel, num_points = _rank_items(h, slot_rank, m, points)
    return coords, point2voxel, num_points


@_voxelize_op.register_fake
def _(points, batch_index, voxel_size, point_cloud_range, ordered):
    m = torch.library.get_ctx().new_dynamic_size()
    return (
        points.new_empty((m, 4), dtype=torch.int32),
        points.new_empty((points.shape[0],), dtype=torch.int64),
        points.new_empty((m,), dtype=torch.int32),
    )


def _cells_reference(points: Tensor, g: _checks.Grid) -> tuple[Tensor, Tensor]:
    """(cells int64 [N, 3] (x, y, z), kept bool [N]); cells of dropped points are 0."""
    lo = torch.tensor(g.lo, dtype=torch.float32, device=points.device)
    size = torch.tensor(g.size, dtype=torch.float32, device=points.device)
    shape = torch.tensor(g.shape, dtype=torch.float32, device=points.device)
    f = torch.floor((points[:, :3].float() - lo) / size)
    kept = ((f >= 0) & (f < shape)).all(dim=1)  # NaN compares false, so NaN/inf are dropped
    return torch.where(kept[:, None], f, 0).long(), kept


def voxelize_reference(
    points: Tensor,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    batch_index: Optional[Tensor] = None,
) -> Voxels:
    """Pure-torch :func:`voxelize` (ordered): ``torch.unique`` of packed keys. For tests and benchmarks."""
    g = _checks.grid(voxel_size, point_cloud_range)
    cells, kept = _cells_reference(points, g)
    gx, gy, gz = g.shape
    b = torch.zeros_like(cells[:, 0]) if batch_index is None else batch_index.long()
    key = ((b * gx + cells[:, 0]) * gy + cells[:, 1]) * gz + cells[:, 2]
    keys, inverse, counts = torch.unique(key[kept], return_inverse=True, return_counts=True)
    point2voxel = torch.full_like(key, -1)
    point2voxel[kept] = inverse
    coords = torch.stack([keys // (gx * gy * gz), keys // (gy * gz) % gx, keys // gz % gy, keys % gz], dim=1)
    return Voxels(coords.int(), point2voxel, counts.int())


# --- unique_keys ---------------------------------------------------------------------------


def unique_keys(keys: Tensor, *, ordered: bool = True) -> UniqueKeys:
    """Distinct non-negative int64 keys through the Warp hash (a ``torch.unique`` for packed coordinates).

    Args:
        keys: int64 [N]; a negative key marks an item to drop.
        ordered: True sorts the distinct keys ascending; False numbers them in
            order of first appearance. Both are deterministic on every device.

    Returns:
        :class:`UniqueKeys` ``(keys int64 [M], inverse int64 [N] with -1 for dropped
        items, counts int32 [M])``.
    """
    _checks.tensor("keys", keys, ndim=1, dtypes=(torch.int64,))
    return UniqueKeys(*_mode.call(_unique_keys_op, keys, ordered))


@_mode.custom_op("attbev::unique_keys")
def _unique_keys_op(keys: Tensor, ordered: bool) -> Tuple[Tensor, Tensor, Tensor]:
    n, dev = keys.shape[0], keys.device
    if n == 0:
        return keys.new_empty(0), keys.new_empty(0), keys.new_empty(0, dtype=torch.int32)
    h = _hash_buffers(n, dev)
    _warp.launch(K.hash_keys, n, [keys], list(h), keys)
    uniq, slots, m, end_bit = _distinct_keys(h, None, keys)
    if ordered:
        _warp.radix_sort_pairs(uniq, slots, m, end_bit)
    slot_rank = torch.empty_like(h.slot_first)
    _warp.launch(K.number_slots, m, [slots], [slot_rank], keys)
    inverse, counts = _rank_items(h, slot_rank, m, keys)
    return uniq[:m].to(torch.int64, copy=True), inverse, counts


@_unique_keys_op.register_fake
def _(keys, ordered):
    m = torch.library.get_ctx().new_dynamic_size()
    return keys.new_empty((m,)), keys.new_empty((keys.shape[0],)), keys.new_empty((m,), dtype=torch.int32)


def unique_keys_reference(keys: Tensor) -> UniqueKeys:
    """Pure-torch :func:`unique_keys` (ordered). For tests and benchmarks."""
    kept = keys >= 0
    uniq, inverse, counts = torch.unique(keys[kept], return_inverse=True, return_counts=True)
    full = torch.full_like(keys, -1)
    full[kept] = inverse
    return UniqueKeys(uniq, full, counts.int())


# --- hard_voxelize -------------------------------------------------------------------------


def hard_voxelize(
    points: Tensor,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    max_points: int,
    max_voxels: int,
) -> HardVoxels:
    """Hard voxelization with mmcv's deterministic semantics, computed in parallel.

    Voxel ids follow the order of each voxel's first point in the input; a voxel
    keeps its first ``max_points`` points in input order; once ``max_voxels``
    voxels exist, points of later voxels are dropped. (mmcv's CUDA op finds this
    with a single-threaded pass; here it is a stable radix sort by cell, a rank
    within each cell and a scan over first points.)

    Args:
        points: [N, C >= 3] float16/bfloat16/float32/float64 (single sample). Not modified.
        voxel_size, point_cloud_range: as in :func:`voxelize`.
        max_points: points kept per voxel (> 0).
        max_voxels: voxels kept (> 0).

    Returns:
        :class:`HardVoxels` ``(voxels [M, max_points, C] zero-padded, coords int32
        [M, 3] as (x, y, z), num_points int32 [M])``, M <= max_voxels.
    """
    if _mode.reference():
        return hard_voxelize_reference(points, voxel_size, point_cloud_range, max_points, max_voxels)
    _checks.points("points", points)  # the geometry is checked by the op itself (it needs the grid)
    _checks.positive_int("max_points", max_points)
    _checks.positive_int("max_voxels", max_voxels)
    return HardVoxels(
        *_mode.call(_hard_voxelize_op, points, list(voxel_size), list(point_cloud_range), max_points, max_voxels)
    )


@_mode.custom_op("attbev::hard_voxelize")
def _hard_voxelize_op(
    points: Tensor, voxel_size: List[float], point_cloud_range: List[float], max_points: int, max_voxels: int
) -> Tuple[Tensor, Tensor, Tensor]:
    g = _checks.grid(voxel_size, point_cloud_range)
    _checks.packable(g, 1)  # a cell key (and one past the last) must fit the radix sort's 62 bits
    n, c, dev = points.shape[0], points.shape[1], points.device
    if n == 0:
        return (
            points.new_zeros((0, max_points, c)),
            torch.empty((0, 3), dtype=torch.int32, device=dev),
            torch.empty(0, dtype=torch.int32, device=dev),
        )
    feats = points if points.dtype in (torch.float32, torch.float64) else points.float()
    dropped_key = g.num_cells  # one past every cell key: dropped points sort last
    keys = torch.empty(2 * n, dtype=torch.int64, device=dev)
    order = torch.empty(2 * n, dtype=torch.int32, device=dev)
    heads = torch.empty(n, dtype=torch.int32, device=dev)
    segment_id = torch.empty(n, dtype=torch.int32, device=dev)
    segment_start = torch.empty(n, dtype=torch.int32, device=dev)
    first_flag = torch.zeros(n, dtype=torch.int32, device=dev)
    voxel_of_first = torch.empty(n, dtype=torch.int32, device=dev)
    _warp.launch(K.hard_point_keys, n, [_xyz_float32(points), wp.vec3(g.lo), wp.vec3(g.size), wp.vec3i(g.shape), dropped_key], [keys, order], points)
    _warp.radix_sort_pairs(keys, order, n, dropped_key.bit_length())
    _warp.launch(K.mark_voxel_heads, n, [keys, dropped_key], [heads], points)
    _warp.scan(heads, segment_id, inclusive=True)
    _warp.launch(K.mark_first_points, n, [order, heads, segment_id], [segment_start, first_flag], points)
    _warp.scan(first_flag, voxel_of_first, inclusive=False)
    m = min(int(segment_id[n - 1]), max_voxels)  # the op's one host sync: M sizes the outputs
    voxels = torch.zeros((m, max_points, c), dtype=feats.dtype, device=dev)
    coords = torch.empty((m, 3), dtype=torch.int32, device=dev)
    num_points = torch.empty(m, dtype=torch.int32, device=dev)
    _warp.launch(
        K.FILL_HARD_VOXELS[_warp.wp_dtype(feats.dtype)],
        n,
        [feats, keys, order, segment_id, segment_start, voxel_of_first, dropped_key, wp.vec3i(g.shape), n, max_points, max_voxels],
        [voxels, coords, num_points],
        points,
    )
    return voxels.to(points.dtype), coords, num_points


@_hard_voxelize_op.register_fake
def _(points, voxel_size, point_cloud_range, max_points, max_voxels):
    m = torch.library.get_ctx().new_dynamic_size(max=max_voxels)
    return (
        points.new_empty((m, max_points, points.shape[1])),
        points.new_empty((m, 3), dtype=torch.int32),
        points.new_empty((m,), dtype=torch.int32),
    )


def hard_voxelize_reference(
    points: Tensor,
    voxel_size: Sequence[float],
    point_cloud_range: Sequence[float],
    max_points: int,
    max_voxels: int,
) -> HardVoxels:
    """Pure-torch :func:`hard_voxelize` (stable sort + first occurrence). For tests and benchmarks."""
    g = _checks.grid(voxel_size, point_cloud_range)
    cells, kept = _cells_reference(points, g)
    gx, gy, gz = g.shape
    idx = kept.nonzero().squeeze(1)
    key = ((cells[idx, 0] * gy + cells[idx, 1]) * gz + cells[idx, 2])
    sorted_key, perm = torch.sort(key, stable=True)
    _, inverse, counts = torch.unique_consecutive(sorted_key, return_inverse=True, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(len(sorted_key), device=points.device) - starts[inverse]
    first_point = idx[perm][starts]  # stable sort: the earliest point of each voxel heads its run
    voxel_id = torch.empty_like(starts)
    voxel_id[torch.argsort(first_point)] = torch.arange(len(starts), device=points.device)
    vid = voxel_id[inverse]
    keep = (slot < max_points) & (vid < max_voxels)
    m = min(len(starts), max_voxels)
    voxels = points.new_zeros((m, max_points, points.shape[1]))
    voxels[vid[keep], slot[keep]] = points[idx[perm][keep]]
    coords = torch.empty((m, 3), dtype=torch.int32, device=points.device)
    heads = keep & (slot == 0)
    coords[vid[heads]] = cells[idx[perm][heads]].int()
    num_points = torch.zeros(m, dtype=torch.int32, device=points.device)
    in_range = voxel_id < max_voxels
    num_points[voxel_id[in_range]] = counts[in_range].clamp(max=max_points).int()
    return HardVoxels(voxels, coords, num_points)
