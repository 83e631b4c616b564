# SPDX-License-Identifier: Apache-2.0
###########################################################################
# Points -> voxels
#
# Warp kernels for the LiDAR voxel ops (no torch here; the torch ops live in
# attbev_warp.ops.voxelize and attbev_warp.ops.scatter):
#   * an open-addressing hash of packed int64 voxel keys (atomic CAS, linear
#     probing) that numbers the distinct keys in order of first appearance,
#   * numbering/decoding of the distinct voxels and the point -> voxel map,
#   * segment reductions (sum / mean / max) over points sorted by voxel,
#     with explicit backward kernels,
#   * the pieces of a parallel, mmcv-exact hard voxelization.
###########################################################################

from typing import Any

import warp as wp

from .common import takes_max

# Every kernel here has an explicit backward kernel (or none is needed), so
# Warp's adjoints are never generated: it would get the max reduction wrong.
wp.set_module_options({"enable_backward": False})

EMPTY = wp.constant(wp.int64(-1))  # free hash slot, and the key of a dropped point
SPLITMIX_C1 = wp.constant(wp.uint64(0xBF58476D1CE4E5B9))
SPLITMIX_C2 = wp.constant(wp.uint64(0x94D049BB133111EB))

REDUCE_SUM = wp.constant(0)
REDUCE_MEAN = wp.constant(1)
REDUCE_MAX = wp.constant(2)


@wp.func
def splitmix64(key: wp.int64) -> wp.uint64:
    # Packed keys of neighbouring voxels differ in their low bits only; the
    # finaliser spreads them over the table so linear probing stays short.
    z = wp.uint64(key)
    z = (z ^ (z >> wp.uint64(30))) * SPLITMIX_C1
    z = (z ^ (z >> wp.uint64(27))) * SPLITMIX_C2
    return z ^ (z >> wp.uint64(31))


@wp.func
def voxel_cell_key(p: wp.vec3, lo: wp.vec3, size: wp.vec3, grid: wp.vec3i) -> wp.int64:
    """(x * gy + y) * gz + z of the cell floor((p - lo) / size), or EMPTY outside the grid.

    The comparisons are made on the float cell before any integer cast, so
    NaN (every comparison false) and +-inf fall out without overflow.
    """
    fx = wp.floor((p[0] - lo[0]) / size[0])
    fy = wp.floor((p[1] - lo[1]) / size[1])
    fz = wp.floor((p[2] - lo[2]) / size[2])
    inside = fx >= 0.0 and fx < float(grid[0])
    inside = inside and fy >= 0.0 and fy < float(grid[1])
    inside = inside and fz >= 0.0 and fz < float(grid[2])
    if inside:
        return (wp.int64(int(fx)) * wp.int64(grid[1]) + wp.int64(int(fy))) * wp.int64(grid[2]) + wp.int64(int(fz))
    return EMPTY


@wp.func
def cell_of_key(cell_key: wp.int64, grid: wp.vec3i) -> wp.vec3i:
    z = cell_key % wp.int64(grid[2])
    xy = cell_key / wp.int64(grid[2])
    y = xy % wp.int64(grid[1])
    x = xy / wp.int64(grid[1])
    return wp.vec3i(int(x), int(y), int(z))


@wp.func
def hash_insert(key: wp.int64, table: wp.array[wp.int64]) -> int:
    """Insert key (>= 0) with linear probing; return its slot.

    The table is a power of two at least twice the number of keys, so a free
    slot always exists and probing terminates.
    """
    mask = table.shape[0] - 1
    slot = int(splitmix64(key) & wp.uint64(mask))
    found = int(-1)
    while found < 0:
        # Use CAS's return value, never a re-read: there is no volatile on GPU.
        old = wp.atomic_cas(table, slot, EMPTY, key)
        if old == EMPTY or old == key:
            found = slot
        else:
            slot = (slot + 1) & mask
    return found


@wp.func
def claim_slot(item: int, key: wp.int64, table: wp.array[wp.int64], slot_first: wp.array[wp.int32]) -> int:
    """Insert key and record the lowest item index that holds it (the key's first appearance).

    The distinct keys are numbered later from these first items by a scan, not by
    a global atomic counter: one counter hit by every new key serialises on a
    single address (it cost 150 us for 150k voxels on an H100), while these
    atomic_min calls spread over the table.
    """
    slot = hash_insert(key, table)
    wp.atomic_min(slot_first, slot, wp.int32(item))
    return slot


@wp.kernel
def hash_points(
    points: wp.array2d[float],
    batch: wp.array[wp.int32],
    lo: wp.vec3,
    size: wp.vec3,
    grid: wp.vec3i,
    cells_per_batch: wp.int64,
    # outputs
    table: wp.array[wp.int64],
    slot_first: wp.array[wp.int32],
    point_slot: wp.array[wp.int32],
):
    """Hash each point's packed key b * cells_per_batch + cell; slot -1 marks a dropped point.

    batch has one entry per point, or none (every point in batch 0).
    """
    tid = wp.tid()
    key = voxel_cell_key(wp.vec3(points[tid, 0], points[tid, 1], points[tid, 2]), lo, size, grid)
    if key == EMPTY:
        point_slot[tid] = -1
        return
    if batch.shape[0] > 0:
        key = key + wp.int64(batch[tid]) * cells_per_batch
    point_slot[tid] = wp.int32(claim_slot(tid, key, table, slot_first))


@wp.kernel
def hash_keys(
    keys: wp.array[wp.int64],
    # outputs
    table: wp.array[wp.int64],
    slot_first: wp.array[wp.int32],
    item_slot: wp.array[wp.int32],
):
    """Hash caller-given keys; a negative key is dropped (slot -1)."""
    tid = wp.tid()
    key = keys[tid]
    if key < wp.int64(0):
        item_slot[tid] = -1
        return
    item_slot[tid] = wp.int32(claim_slot(tid, key, table, slot_first))


@wp.kernel
def mark_first_items(
    item_slot: wp.array[wp.int32],
    slot_first: wp.array[wp.int32],
    # outputs
    first_flag: wp.array[wp.int32],
):
    tid = wp.tid()
    slot = item_slot[tid]
    flag = 0
    if slot >= 0:
        if slot_first[slot] == tid:
            flag = 1
    first_flag[tid] = flag


@wp.kernel
def compact_first_items(
    item_slot: wp.array[wp.int32],
    first_flag: wp.array[wp.int32],
    first_rank: wp.array[wp.int32],
    table: wp.array[wp.int64],
    # outputs
    unique_keys: wp.array[Any],
    unique_slots: wp.array[wp.int32],
):
    """Key number r (inclusive scan of first_flag, minus one) = r-th key by first appearance."""
    tid = wp.tid()
    if first_flag[tid] == 1:
        rank = first_rank[tid] - 1
        slot = item_slot[tid]
        unique_keys[rank] = unique_keys.dtype(table[slot])
        unique_slots[rank] = slot


@wp.kernel
def number_slots(
    unique_slots: wp.array[wp.int32],
    # outputs
    slot_rank: wp.array[wp.int32],
):
    tid = wp.tid()
    slot_rank[unique_slots[tid]] = tid


@wp.kernel
def number_voxels(
    unique_keys: wp.array[Any],
    unique_slots: wp.array[wp.int32],
    grid: wp.vec3i,
    cells_per_batch: wp.int64,
    # outputs
    slot_rank: wp.array[wp.int32],
    coords: wp.array2d[wp.int32],
):
    """Voxel tid gets its hash slot's rank and its (b, x, y, z) coordinates."""
    tid = wp.tid()
    slot_rank[unique_slots[tid]] = tid
    key = wp.int64(unique_keys[tid])
    b = key / cells_per_batch
    cell = cell_of_key(key - b * cells_per_batch, grid)
    coords[tid, 0] = int(b)
    coords[tid, 1] = cell[0]
    coords[tid, 2] = cell[1]
    coords[tid, 3] = cell[2]


@wp.kernel
def gather_ranks(
    point_slot: wp.array[wp.int32],
    slot_rank: wp.array[wp.int32],
    # outputs
    point_rank: wp.array[wp.int64],
    rank_count: wp.array[wp.int32],
):
    """point_rank[i] = rank of point i's key (-1 if dropped); rank_count counts points per rank."""
    tid = wp.tid()
    slot = point_slot[tid]
    if slot < 0:
        point_rank[tid] = wp.int64(-1)
        return
    rank = slot_rank[slot]
    point_rank[tid] = wp.int64(rank)
    wp.atomic_add(rank_count, rank, 1)  # integer atomics: the counts are exact in any order


# --- segment reductions (dynamic scatter) -------------------------------------------------


@wp.kernel
def segment_sort_keys(
    point2voxel: wp.array[wp.int64],
    num_voxels: int,
    # outputs
    keys: wp.array[wp.int32],
    order: wp.array[wp.int32],
):
    """Sort key = voxel id, with every id outside [0, num_voxels) sent to num_voxels (past the end)."""
    tid = wp.tid()
    v = point2voxel[tid]
    key = num_voxels
    if v >= wp.int64(0) and v < wp.int64(num_voxels):
        key = int(v)
    keys[tid] = key
    order[tid] = tid


@wp.kernel
def segment_bounds(
    sorted_keys: wp.array[wp.int32],
    count: int,
    num_voxels: int,
    # outputs
    bounds: wp.array2d[wp.int32],
):
    """bounds[0, v], bounds[1, v] = first and one-past-last sorted position of voxel v (zeros if empty)."""
    tid = wp.tid()
    v = sorted_keys[tid]
    if v >= num_voxels:
        return
    if tid == 0 or sorted_keys[tid - 1] != v:
        bounds[0, v] = tid
    if tid == count - 1 or sorted_keys[tid + 1] != v:
        bounds[1, v] = tid + 1


@wp.func
def keep_max(x: Any, i: int, best: Any, best_i: int):
    """x (point i) replaces the running max when larger, or when it is the first NaN (NaN propagates)."""
    if takes_max(x, best):
        return x, i
    return best, best_i


# The segment loops load four points before using any: one voxel can hold ~1,000 points
# (the ego car's roof), and one load per step leaves that thread latency-bound (H100 profile).
# They are functions of their own: Warp 1.19 mis-generates while loops in the branches of a
# kernel-level if (both branches' results reached the output).


@wp.func
def segment_max(features: wp.array2d[Any], order: wp.array[wp.int32], start: int, end: int, c: int):
    """(max, point) of features[order[start:end], c]; the first among equal maxima, the first NaN."""
    best_i = order[start]
    best = features[best_i, c]
    k = start + 1
    while k + 3 < end:
        i0, i1, i2, i3 = order[k], order[k + 1], order[k + 2], order[k + 3]
        x0, x1, x2, x3 = features[i0, c], features[i1, c], features[i2, c], features[i3, c]
        best, best_i = keep_max(x0, i0, best, best_i)
        best, best_i = keep_max(x1, i1, best, best_i)
        best, best_i = keep_max(x2, i2, best, best_i)
        best, best_i = keep_max(x3, i3, best, best_i)
        k += 4
    while k < end:
        i = order[k]
        best, best_i = keep_max(features[i, c], i, best, best_i)
        k += 1
    return best, best_i


@wp.func
def segment_sum(features: wp.array2d[Any], order: wp.array[wp.int32], start: int, end: int, c: int):
    """Sum of features[order[start:end], c] in order."""
    acc = features.dtype(0.0)
    k = start
    while k + 3 < end:
        i0, i1, i2, i3 = order[k], order[k + 1], order[k + 2], order[k + 3]
        acc = acc + features[i0, c] + features[i1, c] + features[i2, c] + features[i3, c]
        k += 4
    while k < end:
        acc += features[order[k], c]
        k += 1
    return acc


@wp.kernel
def segment_reduce(
    features: wp.array2d[Any],
    order: wp.array[wp.int32],
    bounds: wp.array2d[wp.int32],
    reduce: int,
    # outputs
    out: wp.array2d[Any],
    argmax: wp.array2d[wp.int32],
):
    """One thread per (voxel, channel), walking the voxel's points in input order.

    No float atomics: the summation order is fixed, so results are bit-identical
    run to run. Max keeps the first (lowest-index) point among equal maxima and
    propagates NaN (the first NaN wins). Empty voxels keep out = 0, argmax = -1.
    """
    v, c = wp.tid()
    start = bounds[0, v]
    end = bounds[1, v]
    if reduce == REDUCE_MAX:
        if end > start:
            best, best_i = segment_max(features, order, start, end, c)
            out[v, c] = best
            argmax[v, c] = best_i
    else:
        acc = segment_sum(features, order, start, end, c)
        if reduce == REDUCE_MEAN and end > start:
            acc = acc / out.dtype(end - start)
        out[v, c] = acc


@wp.kernel
def segment_reduce_backward(
    grad_out: wp.array2d[Any],
    point2voxel: wp.array[wp.int64],
    bounds: wp.array2d[wp.int32],
    argmax: wp.array2d[wp.int32],
    reduce: int,
    # outputs
    grad_features: wp.array2d[Any],
):
    """d features[i, c]: the voxel's gradient (sum), divided by its count (mean), or
    only for the arg-max point (max). Every point writes its own entry: no atomics."""
    i, c = wp.tid()
    v64 = point2voxel[i]
    if v64 < wp.int64(0) or v64 >= wp.int64(grad_out.shape[0]):
        return
    v = int(v64)
    if reduce == REDUCE_MAX:
        if argmax[v, c] == i:
            grad_features[i, c] = grad_out[v, c]
    elif reduce == REDUCE_MEAN:
        grad_features[i, c] = grad_out[v, c] / grad_out.dtype(bounds[1, v] - bounds[0, v])
    else:
        grad_features[i, c] = grad_out[v, c]


# --- hard voxelization (mmcv deterministic semantics, in parallel) -------------------------


@wp.kernel
def hard_point_keys(
    points: wp.array2d[float],
    lo: wp.vec3,
    size: wp.vec3,
    grid: wp.vec3i,
    dropped_key: wp.int64,
    # outputs
    keys: wp.array[wp.int64],
    order: wp.array[wp.int32],
):
    """Cell key per point; dropped points get dropped_key (= number of cells) so they sort last."""
    tid = wp.tid()
    key = voxel_cell_key(wp.vec3(points[tid, 0], points[tid, 1], points[tid, 2]), lo, size, grid)
    if key == EMPTY:
        key = dropped_key
    keys[tid] = key
    order[tid] = tid


@wp.kernel
def mark_voxel_heads(
    sorted_keys: wp.array[wp.int64],
    dropped_key: wp.int64,
    # outputs
    heads: wp.array[wp.int32],
):
    tid = wp.tid()
    key = sorted_keys[tid]
    head = 0
    if key != dropped_key and (tid == 0 or sorted_keys[tid - 1] != key):
        head = 1
    heads[tid] = head


@wp.kernel
def mark_first_points(
    order: wp.array[wp.int32],
    heads: wp.array[wp.int32],
    segment_id: wp.array[wp.int32],
    # outputs
    segment_start: wp.array[wp.int32],
    first_flag: wp.array[wp.int32],
):
    """The stable sort puts each voxel's first point (in input order) at its segment head."""
    tid = wp.tid()
    if heads[tid] == 1:
        segment_start[segment_id[tid] - 1] = tid
        first_flag[order[tid]] = 1


@wp.kernel
def fill_hard_voxels(
    points: wp.array2d[Any],
    sorted_keys: wp.array[wp.int64],
    order: wp.array[wp.int32],
    segment_id: wp.array[wp.int32],
    segment_start: wp.array[wp.int32],
    voxel_of_first: wp.array[wp.int32],
    dropped_key: wp.int64,
    grid: wp.vec3i,
    count: int,
    max_points: int,
    max_voxels: int,
    # outputs
    voxels: wp.array3d[Any],
    coords: wp.array2d[wp.int32],
    num_points: wp.array[wp.int32],
):
    """Sorted point tid has rank (tid - segment start) in its voxel, whose id is the
    number of voxels whose first point comes earlier in the input (voxel_of_first)."""
    tid = wp.tid()
    key = sorted_keys[tid]
    if key == dropped_key:
        return
    start = segment_start[segment_id[tid] - 1]
    vid = voxel_of_first[order[start]]
    if vid >= max_voxels:
        return
    slot = tid - start
    if slot < max_points:
        src = order[tid]
        for c in range(points.shape[1]):
            voxels[vid, slot, c] = points[src, c]
    if slot == 0:
        cell = cell_of_key(key, grid)
        coords[vid, 0] = cell[0]
        coords[vid, 1] = cell[1]
        coords[vid, 2] = cell[2]
    if tid == count - 1 or sorted_keys[tid + 1] != key:
        num_points[vid] = wp.min(slot + 1, max_points)


# Typed instances of the generic kernels, created before any launch (one module build).
# Distinct keys are sorted as int32 when they fit (half the radix-sort traffic), else int64.
KEY_TYPES = (wp.int32, wp.int64)
COMPACT_FIRST_ITEMS = {t: wp.overload(compact_first_items, {"unique_keys": wp.array[t]}) for t in KEY_TYPES}
NUMBER_VOXELS = {t: wp.overload(number_voxels, {"unique_keys": wp.array[t]}) for t in KEY_TYPES}
FLOAT_TYPES = (wp.float32, wp.float64)
SEGMENT_REDUCE = {
    t: wp.overload(segment_reduce, {"features": wp.array2d[t], "out": wp.array2d[t]}) for t in FLOAT_TYPES
}
SEGMENT_REDUCE_BACKWARD = {
    t: wp.overload(segment_reduce_backward, {"grad_out": wp.array2d[t], "grad_features": wp.array2d[t]})
    for t in FLOAT_TYPES
}
FILL_HARD_VOXELS = {t: wp.overload(fill_hard_voxels, {"points": wp.array2d[t], "voxels": wp.array3d[t]}) for t in FLOAT_TYPES}
