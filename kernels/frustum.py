# SPDX-License-Identifier: Apache-2.0
###########################################################################
# Frustum -> BEV
#
# Warp kernels of the camera view transform (torch ops in
# attbev_warp.ops.camera):
#   * frustum geometry: every (depth bin, feature pixel) of every camera in
#     the augmented LiDAR frame, without Python loops over cameras,
#   * the bev_pool plan: BEV cell of each frustum point, compaction of the
#     kept points and their interval structure (built once per calibration),
#   * bev_pool forward and backward over the plan, summing depth x feature
#     products without materialising the lifted frustum and without atomics,
#   * the sparse LiDAR depth image (nearest point wins).
###########################################################################

from typing import Any

import warp as wp

from .common import (DATA_ACCUMULATOR_TYPES, VEC4_TYPES, VECTOR_ACCESS, load_item, load_vector, store_four,
                     warp_sum)

# Backward kernels are written out; Warp's adjoints are never generated.
wp.set_module_options({"enable_backward": False})

DROPPED = wp.constant(-1)


@wp.func
def rotation(m: wp.mat44) -> wp.mat33:
    return wp.mat33(m[0, 0], m[0, 1], m[0, 2], m[1, 0], m[1, 1], m[1, 2], m[2, 0], m[2, 1], m[2, 2])


@wp.func
def translation(m: wp.mat44) -> wp.vec3:
    return wp.vec3(m[0, 3], m[1, 3], m[2, 3])


@wp.func
def inverse_or_nan(m: wp.mat33) -> wp.mat33:
    """m^-1, or all NaN for a singular m (wp.inverse would return zeros: finite points, all at the camera): the
    camera's frustum points then come out non-finite, and the plan drops them."""
    det = wp.determinant(m)
    if det == 0.0 or not wp.isfinite(det):
        return wp.mat33(wp.nan, wp.nan, wp.nan, wp.nan, wp.nan, wp.nan, wp.nan, wp.nan, wp.nan)
    return wp.inverse(m)


@wp.kernel
def rig_transforms(
    cam2lidar: wp.array[wp.mat44],
    intrinsics: wp.array[wp.mat33],
    img_aug: wp.array[wp.mat44],
    lidar_aug: wp.array[wp.mat44],
    cams_per_sample: int,
    # outputs
    undo_img_rot: wp.array[wp.mat33],
    img_trans: wp.array[wp.vec3],
    to_lidar_rot: wp.array[wp.mat33],
    to_lidar_trans: wp.array[wp.vec3],
):
    """Per camera, what frustum_points applies: the inverse image-augmentation rotation and its translation, and
    to_lidar = lidar_aug * cam2lidar * K^-1 (BEVFusion's get_geometry chain, combined). A kernel rather than torch
    matrix ops: one launch, and no wait for the device (torch.inverse on CUDA checks for singular input on the host).
    """
    cam = wp.tid()
    img = img_aug[cam]
    c2l = cam2lidar[cam]
    aug = lidar_aug[cam / cams_per_sample]
    undo_img_rot[cam] = inverse_or_nan(rotation(img))
    img_trans[cam] = translation(img)
    to_lidar_rot[cam] = rotation(aug) @ (rotation(c2l) @ inverse_or_nan(intrinsics[cam]))
    to_lidar_trans[cam] = rotation(aug) @ translation(c2l) + translation(aug)


@wp.kernel
def frustum_points(
    us: wp.array[float],
    vs: wp.array[float],
    ds: wp.array[float],
    undo_img_rot: wp.array[wp.mat33],
    img_trans: wp.array[wp.vec3],
    to_lidar_rot: wp.array[wp.mat33],
    to_lidar_trans: wp.array[wp.vec3],
    # outputs
    geometry: wp.array4d[float],
):
    """geometry[cam, d, v * fW + u] = the frustum point (u, v, d) of camera cam in the LiDAR frame.

    Per camera (rig_transforms): undo the image augmentation (translation, then the inverse of its
    rotation), scale (u, v) by depth, then apply to_lidar = lidar_aug * cam2lidar * K^-1.
    """
    cam, d, hw = wp.tid()
    fw = us.shape[0]
    p = wp.vec3(us[hw % fw], vs[hw / fw], ds[d]) - img_trans[cam]
    p = undo_img_rot[cam] @ p
    p = wp.vec3(p[0] * p[2], p[1] * p[2], p[2])
    q = to_lidar_rot[cam] @ p + to_lidar_trans[cam]
    geometry[cam, d, hw, 0] = q[0]
    geometry[cam, d, hw, 1] = q[1]
    geometry[cam, d, hw, 2] = q[2]


@wp.func
def cell_index(value: float, lo: float, size: float, count: int, truncate: int) -> int:
    """Cell of value along one axis, or DROPPED; truncate=1 reproduces BEVFusion's .long()."""
    f = (value - lo) / size
    if truncate == 1:
        f = wp.trunc(f)
    else:
        f = wp.floor(f)
    if f >= 0.0 and f < float(count):
        return int(f)
    return DROPPED


@wp.kernel
def frustum_cells(
    geometry: wp.array2d[float],
    lo: wp.vec3,
    size: wp.vec3,
    grid: wp.vec3i,
    points_per_sample: int,
    truncate: int,
    depth_bins: int,
    pixels: int,
    # outputs
    cell: wp.array[wp.int32],
    kept: wp.array[wp.int32],
    kept_by_pixel: wp.array[wp.int32],
):
    """BEV cell b * (Z * X * Y) + (z * X + x) * Y + y of each frustum point (rows = x, columns = y), or -1, and
    whether it is kept, in frustum order [cams, D, pixels] (kept) and in pixel order [cams, pixels, D]
    (kept_by_pixel, what group_by_pixel scans)."""
    tid = wp.tid()
    x = cell_index(geometry[tid, 0], lo[0], size[0], grid[0], truncate)
    y = cell_index(geometry[tid, 1], lo[1], size[1], grid[1], truncate)
    z = cell_index(geometry[tid, 2], lo[2], size[2], grid[2], truncate)
    c = int(DROPPED)
    k = 0
    if x != DROPPED and y != DROPPED and z != DROPPED:
        b = tid / points_per_sample
        c = ((b * grid[2] + z) * grid[0] + x) * grid[1] + y
        k = 1
    cell[tid] = c
    kept[tid] = k
    q = tid % pixels
    camera_bin = tid / pixels
    kept_by_pixel[((camera_bin / depth_bins) * pixels + q) * depth_bins + camera_bin % depth_bins] = k


@wp.kernel
def compact_frustum_points(
    cell: wp.array[wp.int32],
    kept: wp.array[wp.int32],
    kept_rank: wp.array[wp.int32],
    # outputs
    sort_keys: wp.array[wp.int32],
    ranks_depth: wp.array[wp.int32],
):
    """Kept frustum point r (inclusive scan of kept, minus one) in input order: its cell and its flat index."""
    tid = wp.tid()
    if kept[tid] == 1:
        r = kept_rank[tid] - 1
        sort_keys[r] = cell[tid]
        ranks_depth[r] = tid


@wp.kernel
def sorted_ranks(
    sorted_cells: wp.array[wp.int32],
    sorted_depth: wp.array[wp.int32],
    depth_bins: int,
    pixels: int,
    # outputs
    ranks_bev: wp.array[wp.int32],
    ranks_depth: wp.array[wp.int32],
    ranks_feat: wp.array[wp.int32],
    heads: wp.array[wp.int32],
):
    """The plan's ranks from the sorted (cell, flat index) pairs (the radix sort's buffers, twice as long):
    ranks_feat = the (b, n, h, w) pixel of the flat index (b, n, d, h, w); heads = 1 where a cell's run starts."""
    tid = wp.tid()
    q = sorted_depth[tid]
    c = sorted_cells[tid]
    ranks_bev[tid] = c
    ranks_depth[tid] = q
    ranks_feat[tid] = q / (depth_bins * pixels) * pixels + q % pixels
    h = 0
    if tid == 0 or sorted_cells[tid - 1] != c:
        h = 1
    heads[tid] = h


@wp.kernel
def run_bounds(
    sorted_keys: wp.array[wp.int32],
    heads: wp.array[wp.int32],
    run_id: wp.array[wp.int32],
    count: int,
    # outputs
    run_start: wp.array[wp.int32],
    run_end: wp.array[wp.int32],
    run_key: wp.array[wp.int32],
):
    """[start, end) and key of each run of equal sorted keys (run_id = inclusive scan of heads).

    Each bound is written by its own thread (the run's first / last element): no
    thread reads what another writes in this launch.
    """
    tid = wp.tid()
    r = run_id[tid] - 1
    if heads[tid] == 1:
        run_start[r] = tid
        run_key[r] = sorted_keys[tid]
    if tid == count - 1 or heads[tid + 1] == 1:
        run_end[r] = tid + 1


@wp.kernel
def ray_keys(
    ranks_depth: wp.array[wp.int32],
    starts: wp.array[wp.int32],
    depth_bins: int,
    rows: int,
    columns: int,
    # outputs
    keys: wp.array[wp.int32],
):
    """(camera, column, depth bin) of the flat depth index [B*N, D, fH, fW] of each run's first point, as one
    sortable key."""
    tid = wp.tid()
    q = ranks_depth[starts[tid]]
    camera_bin = q / (rows * columns)
    column = (q % (rows * columns)) % columns
    keys[tid] = ((camera_bin / depth_bins) * columns + column) * depth_bins + camera_bin % depth_bins


@wp.func
def chunks_of(length: int, chunk: int) -> int:
    return (length + chunk - 1) / chunk


@wp.kernel
def count_chunks(
    lengths: wp.array[wp.int32],
    by: wp.array[wp.int32],
    chunk: int,
    # outputs
    counts: wp.array2d[wp.int32],
):
    """Per run r: counts[0, r] its chunks, counts[1, r] its slots (its chunks if it has several, else 0),
    counts[2, r] whether it has several; counts[3, r] the chunks of run by[r] (the r-th in chunk order)."""
    r = wp.tid()
    n = chunks_of(lengths[r], chunk)
    several = 0
    if n > 1:
        several = 1
    counts[0, r] = n
    counts[1, r] = n * several
    counts[2, r] = several
    counts[3, r] = chunks_of(lengths[by[r]], chunk)


@wp.func
def row_scan(ends: wp.array2d[wp.int32], row: int, i: int) -> int:
    """Entry i of row ``row``'s inclusive scan, from ``ends``: the inclusive scan of all rows as one (row after row;
    one flat scan is a few us on the GPU where torch's scan along the rows of a [4, runs] tensor took ~115)."""
    e = ends[row, i]
    if row > 0:
        e -= ends[row - 1, ends.shape[1] - 1]
    return e


@wp.kernel
def lay_chunks(
    starts: wp.array[wp.int32],
    lengths: wp.array[wp.int32],
    dests: wp.array[wp.int32],
    by: wp.array[wp.int32],
    counts: wp.array2d[wp.int32],
    ends: wp.array2d[wp.int32],
    chunk: int,
    # outputs
    chunk_start: wp.array[wp.int32],
    chunk_length: wp.array[wp.int32],
    chunk_dest: wp.array[wp.int32],
    run_slot: wp.array[wp.int32],
    run_slots: wp.array[wp.int32],
    run_dest: wp.array[wp.int32],
):
    """The chunks of the s-th run in chunk order (run r = by[s]), from count_chunks' counts and their inclusive
    scan (ends, see row_scan): placed after the chunks of the runs before it in that order; its slots (a run of
    several chunks) numbered after those of the runs before it in run order, as is its entry in run_slot/slots/dest."""
    s = wp.tid()
    r = by[s]
    n = counts[0, r]
    first = row_scan(ends, 3, s) - n
    slot = row_scan(ends, 1, r) - counts[1, r]
    for i in range(n):
        offset = i * chunk
        chunk_start[first + i] = starts[r] + offset
        chunk_length[first + i] = wp.min(lengths[r] - offset, chunk)
        if n > 1:
            chunk_dest[first + i] = -1 - (slot + i)
        else:
            chunk_dest[first + i] = dests[r]
    if n > 1:
        m = row_scan(ends, 2, r) - 1
        run_slot[m] = slot
        run_slots[m] = n
        run_dest[m] = dests[r]


@wp.kernel
def lay_empty_chunks(
    dests: wp.array[wp.int32],
    first: int,
    # outputs
    chunk_start: wp.array[wp.int32],
    chunk_length: wp.array[wp.int32],
    chunk_dest: wp.array[wp.int32],
):
    """Destination t, if no run has it (dests: the runs' destinations, ascending), as a chunk of length 0 at
    first + t - (the runs with a destination below t, found by bisection): the destinations no run has, ascending."""
    t = wp.tid()
    lo = int(0)
    hi = dests.shape[0]
    while lo < hi:
        mid = (lo + hi) / 2
        if dests[mid] < t:
            lo = mid + 1
        else:
            hi = mid
    if lo == dests.shape[0] or dests[lo] != t:
        j = first + t - lo
        chunk_start[j] = 0
        chunk_length[j] = 0
        chunk_dest[j] = t


# --- segments: the kept points of one frustum line (the rows of one camera, depth bin and feature column) that
# reach one cell, a run of consecutive rows. The CUDA forward sums them a column at a time (bev_pool_segments).


@wp.func
def line_of(t: int, depth_bins: int, columns: int) -> int:
    """The line (cam * columns + u) * depth_bins + d (lines in column order: a column's lines are consecutive, by
    depth bin) of thread t = (cam * depth_bins + d) * columns + u (frustum order: neighbouring threads read
    neighbouring columns)."""
    u = t % columns
    cam_bin = t / columns
    return ((cam_bin / depth_bins) * columns + u) * depth_bins + cam_bin % depth_bins


@wp.func
def line_base(t: int, rows: int, columns: int) -> int:
    """Frustum index of row 0 of thread t's line (see line_of) in a [cams, D, rows, columns] frustum."""
    return (t / columns) * rows * columns + t % columns


@wp.kernel
def line_runs(
    cell: wp.array[wp.int32],
    depth_bins: int,
    rows: int,
    columns: int,
    # outputs
    counts: wp.array[wp.int32],
):
    """Each line's segments: its runs of consecutive rows in one cell (cell: each frustum point's, or DROPPED; a
    dropped row ends a run). A thread per line, in frustum order (see line_of)."""
    t = wp.tid()
    base = line_base(t, rows, columns)
    n = int(0)
    prev = int(DROPPED)
    for v in range(rows):
        c = cell[base + v * columns]
        if c != DROPPED and c != prev:
            n += 1
        prev = c
    counts[line_of(t, depth_bins, columns)] = n


@wp.kernel
def lay_line_runs(
    cell: wp.array[wp.int32],
    line_end: wp.array[wp.int32],
    depth_bins: int,
    rows: int,
    columns: int,
    # outputs
    segments: wp.array[wp.vec4i],
    order_keys: wp.array[wp.int32],
    order_ids: wp.array[wp.int32],
):
    """Each line's segments after those of the lines before it (line_end: the inclusive scan of line_runs' counts)
    as (depth bin, first row, end row, cell), with the sort pairs that order a column's segments by row span:
    (column * 2 * rows + first + end, own index)."""
    t = wp.tid()
    base = line_base(t, rows, columns)
    line = line_of(t, depth_bins, columns)
    d = line % depth_bins
    s = int(0)
    if line > 0:
        s = line_end[line - 1]
    first = int(0)
    for v in range(rows):
        c = cell[base + v * columns]
        if v == rows - 1 or cell[base + (v + 1) * columns] != c:  # the run of row v ends here
            if c != DROPPED:
                segments[s] = wp.vec4i(d, first, v + 1, c)
                order_keys[s] = (line / depth_bins) * 2 * rows + first + v + 1
                order_ids[s] = s
                s += 1
            first = v + 1


@wp.kernel
def order_segments(
    line_segments: wp.array[wp.vec4i],
    order_ids: wp.array[wp.int32],
    # outputs
    segments: wp.array[wp.vec4i],
    cell_keys: wp.array[wp.int32],
    cell_ids: wp.array[wp.int32],
):
    """Segment t of the final order is line segment order_ids[t] (each column's by row span, so a warp's 32 segments
    span few rows: 60% of the rows it walks are its segments' on the real rig, 45% in line order), its cell out as
    the cell sort's pair (cell, t)."""
    t = wp.tid()
    v = line_segments[order_ids[t]]
    segments[t] = wp.vec4i(v[0], v[1], v[2], 0)
    cell_keys[t] = v[3]
    cell_ids[t] = t


@wp.kernel
def cell_segment_flags(
    sorted_cells: wp.array[wp.int32],
    count: int,
    # outputs
    flags: wp.array2d[wp.int32],
):
    """In the segments sorted by cell: whether a segment's cell has others (row 0; it then sums into a slot), and
    whether it is the first of such a cell (row 1)."""
    r = wp.tid()
    c = sorted_cells[r]
    first = r == 0 or sorted_cells[r - 1] != c
    last = r == count - 1 or sorted_cells[r + 1] != c
    s = 1
    if first and last:
        s = 0
    f = 0
    if first and s == 1:
        f = 1
    flags[0, r] = s
    flags[1, r] = f


@wp.kernel
def lay_segment_slots(
    sorted_cells: wp.array[wp.int32],
    sorted_ids: wp.array[wp.int32],
    flags: wp.array2d[wp.int32],
    ends: wp.array2d[wp.int32],
    count: int,
    # outputs
    segments: wp.array[wp.vec4i],
    finish_slot: wp.array[wp.int32],
    finish_slots: wp.array[wp.int32],
    finish_cell: wp.array[wp.int32],
):
    """Each segment's destination: its cell, or -1 - slot where its cell has several (slots numbered in cell order,
    a cell's in segment order; ends: the inclusive scan of cell_segment_flags' two rows as one, see row_scan); the
    first of such a cell writes the cell's (first slot, slots, cell)."""
    r = wp.tid()
    c = sorted_cells[r]
    dest = c
    if flags[0, r] == 1:
        slot = row_scan(ends, 0, r) - 1
        dest = -1 - slot
        if flags[1, r] == 1:
            n = int(1)
            while r + n < count and sorted_cells[r + n] == c:
                n += 1
            e = row_scan(ends, 1, r) - 1
            finish_slot[e] = slot
            finish_slots[e] = n
            finish_cell[e] = c
    s = sorted_ids[r]
    v = segments[s]
    segments[s] = wp.vec4i(v[0], v[1], v[2], dest)


@wp.func
def split_offset(index: int, inner: int, channels: int) -> int:
    """Flat offset of channel 0 of item index in a [outer, channels, inner] layout."""
    return (index / inner) * channels * inner + index % inner


@wp.func
def store_row_part(v: Any, row: int, c: int, channels: int, a: wp.array[Any]):
    """Channels c..c+3 (those < channels) of row ``row`` of a [rows, channels] array: one 8- / 16-byte store
    where the rows are whole 4-vectors (then aligned), else item by item."""
    if channels % 4 == 0:
        store_four(a, row * channels + c, v)
    else:
        for i in range(wp.min(channels - c, 4)):
            a[row * channels + c + i] = v[i]


@wp.func
def store_chunk(acc: Any, dest: int, c: int, channels: int, inner: int, out: wp.array[Any], partial: wp.array[Any]):
    """Channels c..c+3 (those < channels) of a chunk's sum go to its run's item (dest >= 0, in out's dtype) or,
    for a run of several chunks, to row -1 - dest of the partial sums ([slots, channels], the accumulator dtype)."""
    if dest >= 0 and inner == 1:  # cell-major: the item's channels are one row (no layout division)
        store_row_part(wp.vector(acc, dtype=out.dtype), dest, c, channels, out)
    elif dest >= 0:
        o = split_offset(dest, inner, channels) + c * inner
        for i in range(wp.min(channels - c, 4)):
            out[o + i * inner] = out.dtype(acc[i])
    else:
        store_row_part(acc, -1 - dest, c, channels, partial)


@wp.func
def depth_feat(d: Any, f: Any, like: Any) -> Any:
    """d * f (a scalar times a 4-vector) in the dtype of the accumulator ``like``."""
    return wp.vector(f, dtype=like.dtype) * like.dtype(d)


@wp.kernel
def bev_pool_forward(
    depth: wp.array[Any],
    feats: wp.array[Any],
    ranks_depth: wp.array[wp.int32],
    ranks_feat: wp.array[wp.int32],
    chunk_start: wp.array[wp.int32],
    chunk_length: wp.array[wp.int32],
    chunk_dest: wp.array[wp.int32],
    channels: int,
    out_inner: int,
    # outputs
    out: wp.array[Any],
    partial: wp.array[Any],
):
    """Sum of depth * feats[pixel, c..c+3] over one chunk of a cell's points, one thread per (chunk, 4 channels).

    depth, feats and out of dtype T, summed in partial's dtype A (float32 for half types: they are read
    as they are, half the bytes of float32). feats is channels-last, as 4-vectors [pixels * C4]
    (channels padded to C4 * 4), so a thread loads its 4 channels at once and the threads of a chunk
    read one coalesced row; the ranks and depth of a point are loaded once per 4 channels. Four points
    are loaded before any is used (a thread stalls at a load's first use). out is a flat
    [outer, C, out_inner] buffer: out_inner = X * Y for the (B, Z*C, X, Y) BEV, 1 for cell-major.
    """
    j, g = wp.tid()
    c4 = (channels + 3) / 4
    k = chunk_start[j]
    end = k + chunk_length[j]
    acc = wp.vector(length=4, dtype=partial.dtype)
    while k + 3 < end:
        d0, d1 = load_item(ranks_depth, k), load_item(ranks_depth, k + 1)
        d2, d3 = load_item(ranks_depth, k + 2), load_item(ranks_depth, k + 3)
        f0, f1 = load_item(ranks_feat, k), load_item(ranks_feat, k + 1)
        f2, f3 = load_item(ranks_feat, k + 2), load_item(ranks_feat, k + 3)
        v0 = depth_feat(load_item(depth, d0), load_vector(feats, f0 * c4 + g), acc)
        v1 = depth_feat(load_item(depth, d1), load_vector(feats, f1 * c4 + g), acc)
        v2 = depth_feat(load_item(depth, d2), load_vector(feats, f2 * c4 + g), acc)
        v3 = depth_feat(load_item(depth, d3), load_vector(feats, f3 * c4 + g), acc)
        acc = acc + v0 + v1 + v2 + v3
        k += 4
    while k < end:
        d, f = load_item(ranks_depth, k), load_item(ranks_feat, k)
        acc += depth_feat(load_item(depth, d), load_vector(feats, f * c4 + g), acc)
        k += 1
    store_chunk(acc, chunk_dest[j], g * 4, channels, out_inner, out, partial)


# bev_pool's CUDA forward for half types and float32 with cell-major rows of whole 4-vectors (BEVFusion's case), over
# the plan's segments (see line_runs): a block per feature column (camera, u) stages the column's [fH, C] features in
# shared memory, read once, in whatever strides feats has (so channels-first feats need no transpose). A warp takes
# 32 of the column's segments at a time and stages their depth values by row, [fH][32], 0 off each segment's rows.
# Each lane then sums 4 segments x 20 channels (80 accumulators) over the warp's rows: per row one 4-segment load and
# 5 4-channel loads from shared memory feed 80 FMAs (the loop kernels spend a global load of 4 channels on 4). The
# FMAs of a segment's own rows only: a non-finite feature reaches only the cells of its pixel. A segment of a cell
# no other segment reaches is its cell's row, else a float32 slot that sum_slot_rows adds up in segment order
# (deterministic); each block also zero-fills a share of the empty cells. C > 80 sums in passes of 80 channels.
# The blocks take the columns in an order that gives the 4 blocks an SM holds neighbouring columns (see the
# snippet): on the H100 the kernel's L1 hit rate was 24 % with it (ncu; 12.5-16.8 % in builds without it) and the
# forward 2.8 us shorter.
# On the real rig (121,193 segments of 1,602,672 points) on the H100 this kernel takes 50.3 us and the slots' sum
# 9.2, the op's forward 59.5 us with channels-first feats (bench/RESULTS.md, 2026-12-24, fortieth session); on an
# H200 the staged chunk loop it replaced took 77.4 where the first segment forward took 58.8 (2026-12-21). CUDA only
# (shared memory, barriers, shuffles): a block of SEGMENT_WARPS warps per column, the launch a whole number of groups
# of SEGMENT_BLOCKS_PER_SM blocks (see the snippet).
SEGMENT_WARPS = 4
SEGMENT_BLOCKS_PER_SM = 4  # the registers a thread may take: 65,536 / (4 * 128) = 128 (139 uncapped, NVRTC sm_90)
SEGMENT_ROWS = 32  # feature rows (fH) at most
SEGMENT_TILE = 6144  # floats of a column's features (fH * C) at most: 24 KB of shared memory, 16 KB more for depth

# the data types summed in float32 (the snippet's accumulators and slots)
SEGMENT_TYPES = tuple(t for t, a in DATA_ACCUMULATOR_TYPES if a is wp.float32)

_SEGMENT_FORWARD = """
#if defined(__CUDA_ARCH__)
    using T = decltype(wp::add(*depth.data, *depth.data));
    using V = decltype(wp::add(*out.data, *out.data));  // 4 channels of T
    constexpr int WARPS = @WARPS@, ROWS = @ROWS@, TILE = @TILE@, PASS = 5;  // a lane's 4-vectors a pass
    __shared__ __align__(16) float tile[TILE];            // the column's features [rows, C]
    __shared__ __align__(16) float weights[WARPS][ROWS][32];  // a warp's 32 segments' depth values by row
@VECTOR_ACCESS@
    struct Whole { static constexpr bool guarded() { return false; } };  // a pass of whole 4 * PASS 4-vectors
    struct Partial { static constexpr bool guarded() { return true; } };
    auto fma4 = [](float4& acc, float a, const float4& f) {
        acc.x = fmaf(a, f.x, acc.x); acc.y = fmaf(a, f.y, acc.y); acc.z = fmaf(a, f.z, acc.z); acc.w = fmaf(a, f.w, acc.w);
    };
    // Block b sums column (b % groups) * PER_SM + b / groups. The block scheduler spreads a launch's first blocks over
    // the SMs before it doubles up, so with groups = the SM count (the real rig: 528 columns, 132 SMs) blocks b and
    // b + groups mostly share an SM (64 % of the 528 on an H100, 4 an SM, by %smid) and an SM's blocks mostly take
    // neighbouring columns, whose feature and depth values share 32-byte sectors: one block's loads are the others'
    // L1 hits. Where the blocks land elsewhere the sums are the same, only fewer sectors are shared.
    constexpr int PER_SM = @PER_SM@;
    const int groups = (columns_total + PER_SM - 1) / PER_SM, b = tid / (WARPS * 32);
    const int col = (b % groups) * PER_SM + b / groups;
    if (col >= columns_total) return;  // the launch's PER_SM * groups blocks pass the columns by up to PER_SM - 1
    const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
    const int cam = col / columns, u = col - cam * columns, c = c4 * 4;
    const long long fbase = static_cast<long long>(cam) * feat_strides.c[0] + static_cast<long long>(u) * feat_strides.c[3];
#pragma unroll 4
    for (int i = threadIdx.x; i < rows * c; i += WARPS * 32) {  // unrolled: 4 loads in flight, not 1
        const int v = i / c, ch = i - v * c;
        tile[i] = static_cast<float>(feats.data[fbase + static_cast<long long>(ch) * feat_strides.c[1] +
                                                static_cast<long long>(v) * feat_strides.c[2]]);
    }
    {  // this block's share of the empty cells: zeros
        const int blocks = columns_total, e0 = static_cast<long long>(empties) * col / blocks,
                  e1 = static_cast<long long>(empties) * (col + 1) / blocks;
        V zero;
        for (int k = 0; k < 4; ++k) zero.c[k] = T(0.f);
        for (int i = e0 * c4 + threadIdx.x; i < e1 * c4; i += WARPS * 32) {
            const int e = i / c4;
            vector_store(out.data + static_cast<long long>(empty_cells.data[e]) * c4 + (i - e * c4), zero, true);
        }
    }
    __syncthreads();  // the block's only barrier
    const int first = col ? column_ends.data[col - 1] : 0, last = column_ends.data[col];
    const int t = lane >> 2, g = lane & 3;
    const T* depth_column = depth.data + static_cast<long long>(cam) * depth_bins * rows * columns + u;
    for (int k0 = first + warp * 32; k0 < last; k0 += WARPS * 32) {
        wp::vec_t<4, int> s(0, rows, 0, 0);  // (depth bin, first row, end row, destination); none past the end
        if (k0 + lane < last) s = segments.data[k0 + lane];
        const T* rowp = depth_column + static_cast<long long>(s.c[0]) * rows * columns;
#pragma unroll 8
        for (int v = 0; v < rows; ++v) {  // unrolled: 8 depth loads in flight
            weights[warp][v][lane] = (v >= s.c[1] && v < s.c[2]) ? static_cast<float>(rowp[v * columns]) : 0.f;
        }
        const int lo = __reduce_min_sync(~0u, s.c[1]), hi = __reduce_max_sync(~0u, s.c[2]);
        int l[4], h[4], dest[4];
#pragma unroll
        for (int i = 0; i < 4; ++i) {
            l[i] = __shfl_sync(~0u, s.c[1], t * 4 + i);
            h[i] = __shfl_sync(~0u, s.c[2], t * 4 + i);
            dest[i] = __shfl_sync(~0u, s.c[3], t * 4 + i);
        }
        __syncwarp();
        // one pass of 4 * PASS 4-vectors of channels from q0; the guarded pass takes the last, partial one
        auto sum_pass = [&](const int q0, auto pass) {
            constexpr bool GUARD = decltype(pass)::guarded();
            float4 acc[4][PASS];
#pragma unroll
            for (int i = 0; i < 4; ++i)
#pragma unroll
                for (int j = 0; j < PASS; ++j) acc[i][j] = make_float4(0.f, 0.f, 0.f, 0.f);
            for (int v = lo; v < hi; ++v) {
                const float4 a = *reinterpret_cast<const float4*>(&weights[warp][v][t * 4]);
                const bool p0 = v >= l[0] && v < h[0], p1 = v >= l[1] && v < h[1], p2 = v >= l[2] && v < h[2],
                           p3 = v >= l[3] && v < h[3];
                const float4* f_row = reinterpret_cast<const float4*>(tile + v * c);
#pragma unroll
                for (int j = 0; j < PASS; ++j) {
                    const int q = q0 + g + 4 * j;
                    if (!GUARD || q < c4) {
                        const float4 f = f_row[q];
                        if (p0) fma4(acc[0][j], a.x, f);
                        if (p1) fma4(acc[1][j], a.y, f);
                        if (p2) fma4(acc[2][j], a.z, f);
                        if (p3) fma4(acc[3][j], a.w, f);
                    }
                }
            }
#pragma unroll
            for (int i = 0; i < 4; ++i) {
                if (k0 + t * 4 + i >= last) continue;
#pragma unroll
                for (int j = 0; j < PASS; ++j) {
                    const int q = q0 + g + 4 * j;
                    if (GUARD && q >= c4) continue;
                    const float4 r = acc[i][j];
                    if (dest[i] >= 0) {  // the cell's row, streamed (written once, not read here)
                        V o;
                        o.c[0] = T(r.x); o.c[1] = T(r.y); o.c[2] = T(r.z); o.c[3] = T(r.w);
                        vector_store(out.data + static_cast<long long>(dest[i]) * c4 + q, o, true);
                    } else {
                        vector_store(partial.data + static_cast<long long>(-1 - dest[i]) * c4 + q,
                                     wp::vec4(r.x, r.y, r.z, r.w));
                    }
                }
            }
        };
        int q0 = 0;
        for (; q0 + 4 * PASS <= c4; q0 += 4 * PASS) sum_pass(q0, Whole{});
        if (q0 < c4) sum_pass(q0, Partial{});
        __syncwarp();  // the next segments' depth values overwrite these
    }
#endif
""".replace("@WARPS@", str(SEGMENT_WARPS)).replace("@PER_SM@", str(SEGMENT_BLOCKS_PER_SM)).replace(
    "@ROWS@", str(SEGMENT_ROWS)).replace(
    "@TILE@", str(SEGMENT_TILE)).replace("@VECTOR_ACCESS@", VECTOR_ACCESS)

for _t in SEGMENT_TYPES:

    @wp.func_native(_SEGMENT_FORWARD)
    def segment_sums(
        tid: int,
        depth: wp.array[_t],
        feats: wp.array[_t],
        feat_strides: wp.vec4i,
        depth_bins: int,
        rows: int,
        columns: int,
        columns_total: int,
        c4: int,
        column_ends: wp.array[wp.int32],
        segments: wp.array[wp.vec4i],
        empty_cells: wp.array[wp.int32],
        empties: int,
        out: wp.array[VEC4_TYPES[_t]],
        partial: wp.array[wp.vec4f],
    ): ...


@wp.kernel(launch_bounds=(SEGMENT_WARPS * 32, SEGMENT_BLOCKS_PER_SM))
def bev_pool_segments(
    depth: wp.array[Any],
    feats: wp.array[Any],
    feat_strides: wp.vec4i,
    depth_bins: int,
    rows: int,
    columns: int,
    columns_total: int,
    c4: int,
    column_ends: wp.array[wp.int32],
    segments: wp.array[wp.vec4i],
    empty_cells: wp.array[wp.int32],
    empties: int,
    # outputs
    out: wp.array[Any],
    partial: wp.array[wp.vec4f],
):
    """The segment sums (see above) of depth [cams, D, rows, columns] and feats (element (cam, c, v, u) at
    cam * feat_strides[0] + c * feat_strides[1] + v * feat_strides[2] + u * feat_strides[3]) of dtype T, into out
    (cell-major rows of c4 4-vectors of T) and partial (slot rows of c4 float32 4-vectors): a block of
    SEGMENT_WARPS * 32 threads per column of columns_total (column ends: the inclusive ends of each column's
    segments), which also zero-fills its share of the empties empty_cells. Launched as SEGMENT_BLOCKS_PER_SM * q
    blocks, q = ceil(columns_total / SEGMENT_BLOCKS_PER_SM): block b takes column (b % q) * SEGMENT_BLOCKS_PER_SM +
    b // q (none where that passes the last)."""
    segment_sums(wp.tid(), depth, feats, feat_strides, depth_bins, rows, columns, columns_total, c4, column_ends,
                 segments, empty_cells, empties, out, partial)


# feats [planes, C, P] (channels-first) copied to [planes, P, C] (channels-last, what the pools read): a block of
# 32 x 8 threads moves one 32 x 32 tile of a plane through shared memory, so that both the reads (along P) and the
# writes (along C) coalesce: 8.6 us on the real rig's feats on the H100, ~1 us less than torch's permuted copy
# (bench/RESULTS.md, 2026-12-21). CUDA only (a barrier): the op copies with torch elsewhere.
_TRANSPOSE_PLANES = """
#if defined(__CUDA_ARCH__)
    using T = decltype(wp::add(*src.data, *src.data));
    __shared__ T tile[32][33];  // one column of padding: the transposed reads hit 32 banks
    const int tx = threadIdx.x & 31, ty = threadIdx.x >> 5;
    const int ptiles = (pixels + 31) / 32, ctiles = (channels + 31) / 32;
    const int pt = blockIdx.x % ptiles, ct = (blockIdx.x / ptiles) % ctiles, plane = blockIdx.x / ptiles / ctiles;
    const long long base = static_cast<long long>(plane) * channels * pixels;
    for (int r = ty; r < 32; r += 8) {
        const int c = ct * 32 + r, p = pt * 32 + tx;
        if (c < channels && p < pixels) tile[r][tx] = src.data[base + static_cast<long long>(c) * pixels + p];
    }
    __syncthreads();
    for (int r = ty; r < 32; r += 8) {
        const int p = pt * 32 + r, c = ct * 32 + tx;
        if (c < channels && p < pixels) dst.data[base + static_cast<long long>(p) * channels + c] = tile[tx][r];
    }
#endif
"""
TRANSPOSE_BLOCK = 256

for _t, _ in DATA_ACCUMULATOR_TYPES:

    @wp.func_native(_TRANSPOSE_PLANES)
    def transpose_tile(src: wp.array[_t], channels: int, pixels: int, dst: wp.array[_t]): ...


@wp.kernel
def transpose_planes(
    src: wp.array[Any],
    channels: int,
    pixels: int,
    # outputs
    dst: wp.array[Any],
):
    """dst[plane, p, c] = src[plane, c, p] (flat, contiguous): a block of TRANSPOSE_BLOCK threads per 32 x 32 tile,
    tiles numbered (plane, channel tile, pixel tile) with the pixel tile fastest."""
    transpose_tile(src, channels, pixels, dst)


@wp.kernel
def sum_chunk_partials(
    partial: wp.array[Any],
    run_slot: wp.array[wp.int32],
    run_slots: wp.array[wp.int32],
    run_dest: wp.array[wp.int32],
    channels: int,
    inner: int,
    # outputs
    out: wp.array[Any],
):
    """A run of several chunks: its slots summed in chunk order (a fixed order, so bit-identical results)."""
    r, c = wp.tid()
    first = run_slot[r]
    acc = partial.dtype(0.0)
    for s in range(first, first + run_slots[r]):
        acc += load_item(partial, s * channels + c)
    out[split_offset(run_dest[r], inner, channels) + c * inner] = out.dtype(acc)


@wp.kernel
def sum_slot_rows(
    partial: wp.array[wp.vec4f],
    finish_slot: wp.array[wp.int32],
    finish_slots: wp.array[wp.int32],
    finish_cell: wp.array[wp.int32],
    c4: int,
    # outputs
    out: wp.array[Any],
):
    """The segment forward's cells of several segments: 4 channels of a cell's slots (rows of c4 float32 4-vectors)
    summed in slot order into its cell-major row of out (c4 * 4 channels of T a row)."""
    e, g = wp.tid()
    first = finish_slot[e]
    # a cell here has two slots at least: both are loaded before either is added (one memory latency, not two:
    # 1.4 us of the H100's 10.5), and the sum starts from 0 as the loop's does (bit for bit the same)
    a, b = load_vector(partial, first * c4 + g), load_vector(partial, (first + 1) * c4 + g)
    acc = wp.vec4f() + a + b
    for k in range(first + 2, first + finish_slots[e]):
        acc += load_vector(partial, k * c4 + g)
    store_four(out, (finish_cell[e] * c4 + g) * 4, wp.vector(acc, dtype=out.dtype))


@wp.func
def column_major_pixel(w: int, rows: int, columns: int) -> int:
    """The w-th pixel of [cameras, rows, columns] pixels taken column by column: (camera, column, row) order.

    The two-kernel backward (CPU, and CUDA above 128 channels) walks pixels this way: the rows of a column reach
    mostly the same cells (one z cell), so consecutive pixels share grad_out rows in cache. On the real rig a block
    of 8 / 32 pixels reads 17% / 7% distinct rows this way, 83% / 81% row by row (bench/RESULTS.md); the CPU
    backward runs 1.2x faster. The warp backward on CUDA (bev_pool_backward_warp) measured faster in memory order.
    """
    per_camera = rows * columns
    camera = w / per_camera
    r = w - camera * per_camera
    column = r / rows
    return camera * per_camera + (r - column * rows) * columns + column


@wp.func
def row_dot(a: wp.array[Any], ao: int, b: wp.array[Any], bo: int, c4: int) -> Any:
    """sum of a[ao : ao + c4] * b[bo : bo + c4] (4-vector rows), four vectors of each row in flight per step."""
    acc = a.dtype(0.0)
    c = int(0)
    while c + 3 < c4:
        a0, a1 = load_vector(a, ao + c), load_vector(a, ao + c + 1)
        a2, a3 = load_vector(a, ao + c + 2), load_vector(a, ao + c + 3)
        b0, b1 = load_vector(b, bo + c), load_vector(b, bo + c + 1)
        b2, b3 = load_vector(b, bo + c + 2), load_vector(b, bo + c + 3)
        acc = acc + wp.cw_mul(a0, b0) + wp.cw_mul(a1, b1) + wp.cw_mul(a2, b2) + wp.cw_mul(a3, b3)
        c += 4
    while c < c4:
        acc += wp.cw_mul(load_vector(a, ao + c), load_vector(b, bo + c))
        c += 1
    return acc[0] + acc[1] + acc[2] + acc[3]


@wp.kernel
def bev_pool_backward_depth(
    grad_out: wp.array[Any],
    feats: wp.array[Any],
    pixel_ranks_depth: wp.array[wp.int32],
    pixel_ranks_bev: wp.array[wp.int32],
    pixel_starts: wp.array[wp.int32],
    pixel_lengths: wp.array[wp.int32],
    channels: int,
    width: int,
    rows: int,
    columns: int,
    # outputs
    grad_depth: wp.array[Any],
):
    """d depth of each kept point = sum_c grad_out[cell, c] * feats[pixel, c] (each depth entry has one point).

    One thread per (pixel q, s < width), pixels in column_major_pixel order: q's points s, s + width,
    ... (width = the depth bins: one each). The threads of a warp are one pixel's depth bins, so they
    share one feats row (a broadcast) and read their cells' grad_out rows. grad_out (cell-major) and
    feats (channels-last) are 4-vector rows [*, C4] with zero padding.
    """
    w, s = wp.tid()
    q = column_major_pixel(w, rows, columns)
    c4 = (channels + 3) / 4
    end = pixel_starts[q] + pixel_lengths[q]
    for t in range(pixel_starts[q] + s, end, width):
        cell = load_item(pixel_ranks_bev, t)
        grad_depth[load_item(pixel_ranks_depth, t)] = row_dot(grad_out, cell * c4, feats, q * c4, c4)


@wp.kernel
def bev_pool_backward_feats(
    grad_out: wp.array[Any],
    depth: wp.array[Any],
    pixel_ranks_depth: wp.array[wp.int32],
    pixel_ranks_bev: wp.array[wp.int32],
    pixel_starts: wp.array[wp.int32],
    pixel_lengths: wp.array[wp.int32],
    channels: int,
    rows: int,
    columns: int,
    # outputs
    grad_feats: wp.array[Any],
):
    """d feats[q, c..c+3] = sum over pixel q's kept points of grad_out[cell, c..c+3] * depth, one thread per
    (pixel, 4 channels), pixels in column_major_pixel order.

    The pixel_* arrays list the kept points grouped by pixel (at most D per pixel), so the
    sum order is fixed: no atomics, bit-identical gradients run to run. grad_out is
    cell-major 4-vector rows [cells, C4] (zero-padded) and grad_feats channels-last [pixels, C]:
    coalesced.
    """
    w, g = wp.tid()
    q = column_major_pixel(w, rows, columns)
    c4 = (channels + 3) / 4
    t = pixel_starts[q]
    end = t + pixel_lengths[q]
    acc = grad_out.dtype(0.0)
    while t + 3 < end:
        b0, b1 = load_item(pixel_ranks_bev, t), load_item(pixel_ranks_bev, t + 1)
        b2, b3 = load_item(pixel_ranks_bev, t + 2), load_item(pixel_ranks_bev, t + 3)
        d0, d1 = load_item(pixel_ranks_depth, t), load_item(pixel_ranks_depth, t + 1)
        d2, d3 = load_item(pixel_ranks_depth, t + 2), load_item(pixel_ranks_depth, t + 3)
        v0 = load_vector(grad_out, b0 * c4 + g) * load_item(depth, d0)
        v1 = load_vector(grad_out, b1 * c4 + g) * load_item(depth, d1)
        v2 = load_vector(grad_out, b2 * c4 + g) * load_item(depth, d2)
        v3 = load_vector(grad_out, b3 * c4 + g) * load_item(depth, d3)
        acc = acc + v0 + v1 + v2 + v3
        t += 4
    while t < end:
        b, d = load_item(pixel_ranks_bev, t), load_item(pixel_ranks_depth, t)
        acc += load_vector(grad_out, b * c4 + g) * load_item(depth, d)
        t += 1
    store_row_part(acc, q, g * 4, channels, grad_feats)


@wp.func
def point_grads(grad_out: wp.array[Any], cell: int, c4: int, g: int, f: Any, d: Any) -> Any:
    """(lane g's part of d depth = grad_out[cell] . feats, its 4 channels of grad_out[cell] * depth)."""
    v = load_vector(grad_out, cell * c4 + g)
    return wp.dot(v, f), v * d


@wp.kernel
def bev_pool_backward_warp(
    grad_out: wp.array[Any],
    feats: wp.array[Any],
    depth: wp.array[Any],
    pixel_ranks_depth: wp.array[wp.int32],
    pixel_ranks_bev: wp.array[wp.int32],
    pixel_starts: wp.array[wp.int32],
    pixel_lengths: wp.array[wp.int32],
    channels: int,
    # outputs
    grad_depth: wp.array[Any],
    grad_feats: wp.array[Any],
):
    """Both gradients in one pass, one CUDA warp per pixel: launch (pixels, 32) on CUDA only, C <= 128.

    Lane g < C4 holds feats[q, 4g..4g+3]. For each of q's points (4 at a time) the lanes read its cell's
    grad_out row once, coalesced (the two-kernel backward reads it twice, the depth kernel one row per
    thread): the warp sum of the row's dot with feats[q] is the point's d depth, and row * depth adds up
    d feats[q] in registers. Fixed order, no atomics. Lanes past the row read its last vector (in bounds)
    against zero feats and store nothing. Pixels in memory order, 8 warps per block: on the H200 (real rig,
    C = 80) 188 us against 202-260 us taking them column by column (column_major_pixel) or 32 warps per block.
    """
    q, lane = wp.tid()
    c4 = (channels + 3) / 4
    g = wp.min(lane, c4 - 1)
    acc = wp.vector(length=4, dtype=depth.dtype)
    f = wp.vector(length=4, dtype=depth.dtype)
    if lane < c4:
        f = load_vector(feats, q * c4 + g)
    t = load_item(pixel_starts, q)
    end = t + load_item(pixel_lengths, q)
    while t + 3 < end:
        d0, d1 = load_item(pixel_ranks_depth, t), load_item(pixel_ranks_depth, t + 1)
        d2, d3 = load_item(pixel_ranks_depth, t + 2), load_item(pixel_ranks_depth, t + 3)
        s0, v0 = point_grads(grad_out, load_item(pixel_ranks_bev, t), c4, g, f, load_item(depth, d0))
        s1, v1 = point_grads(grad_out, load_item(pixel_ranks_bev, t + 1), c4, g, f, load_item(depth, d1))
        s2, v2 = point_grads(grad_out, load_item(pixel_ranks_bev, t + 2), c4, g, f, load_item(depth, d2))
        s3, v3 = point_grads(grad_out, load_item(pixel_ranks_bev, t + 3), c4, g, f, load_item(depth, d3))
        acc = acc + v0 + v1 + v2 + v3
        s0, s1, s2, s3 = warp_sum(s0), warp_sum(s1), warp_sum(s2), warp_sum(s3)
        if lane < 4:  # every lane has the four sums: lanes 0..3 store one each
            grad_depth[wp.where(lane < 2, wp.where(lane == 0, d0, d1), wp.where(lane == 2, d2, d3))] = wp.where(
                lane < 2, wp.where(lane == 0, s0, s1), wp.where(lane == 2, s2, s3))
        t += 4
    while t < end:
        d = load_item(pixel_ranks_depth, t)
        s, v = point_grads(grad_out, load_item(pixel_ranks_bev, t), c4, g, f, load_item(depth, d))
        acc += v
        s = warp_sum(s)
        if lane == 0:
            grad_depth[d] = s
        t += 1
    if lane < c4:
        store_row_part(acc, q, g * 4, channels, grad_feats)


@wp.func
def pixel_base(q: int, depth_bins: int, pixels: int) -> int:
    """Frustum index of depth bin 0 of (camera, pixel) q in a [cams, D, pixels] frustum; bin d is + d * pixels."""
    return (q / pixels) * depth_bins * pixels + q % pixels


@wp.kernel
def group_by_pixel(
    kept_by_pixel: wp.array[wp.int32],
    pixel_rank: wp.array[wp.int32],
    cell: wp.array[wp.int32],
    depth_bins: int,
    pixels: int,
    # outputs
    pixel_ranks_depth: wp.array[wp.int32],
    pixel_ranks_bev: wp.array[wp.int32],
    starts: wp.array[wp.int32],
    lengths: wp.array[wp.int32],
):
    """The kept points grouped by (camera, pixel) q, in depth order within a pixel, with no sort: a thread per
    (q, depth bin) in pixel order, where pixel_rank is the inclusive scan of kept_by_pixel (frustum_cells), so the
    t-th point in that order goes to pixel_rank[t] - 1; the pixel's depth bin 0 writes its run [starts, + lengths).
    A thread per point rather than per pixel: 16,896 pixels (the real rig) are too few threads to walk 118 bins
    each (on the H100 that walk took 92 us and a count before it 13; this kernel takes 21, the pixel-order flags
    20 more in frustum_cells, their scan ~7: bench/RESULTS.md 2026-12-21)."""
    t = wp.tid()
    q = t / depth_bins
    d = t % depth_bins
    i = pixel_base(q, depth_bins, pixels) + d * pixels
    if kept_by_pixel[t] == 1:
        r = pixel_rank[t] - 1
        pixel_ranks_depth[r] = i
        pixel_ranks_bev[r] = cell[i]
    if d == 0:
        first = pixel_rank[t] - kept_by_pixel[t]
        starts[q] = first
        lengths[q] = pixel_rank[t + depth_bins - 1] - first


@wp.kernel
def project_points_nearest(
    points: wp.array2d[float],
    b: int,
    cameras: int,
    lidar_aug: wp.array[wp.mat44],
    lidar2image: wp.array[wp.mat44],
    img_aug: wp.array[wp.mat44],
    height: int,
    width: int,
    # outputs
    depth: wp.array2d[float],
):
    """Point i of sample b's cloud (x, y, z in its first columns) into camera n: undo the LiDAR augmentation,
    project, apply the image augmentation; the nearest point per pixel is kept (depth starts at +inf and takes
    an atomic min: order-independent). A singular LiDAR augmentation makes every point NaN: none is kept."""
    i, n = wp.tid()
    aug = lidar_aug[b]
    p = inverse_or_nan(rotation(aug)) @ (wp.vec3(points[i, 0], points[i, 1], points[i, 2]) - translation(aug))
    m = lidar2image[b * cameras + n]
    q = rotation(m) @ p + translation(m)
    dist = q[2]
    z = wp.clamp(q[2], 1e-5, 1e5)
    q = wp.vec3(q[0] / z, q[1] / z, z)
    a = img_aug[b * cameras + n]
    col = a[0, 0] * q[0] + a[0, 1] * q[1] + a[0, 2] * q[2] + a[0, 3]
    row = a[1, 0] * q[0] + a[1, 1] * q[1] + a[1, 2] * q[2] + a[1, 3]
    if dist > 0.0 and row >= 0.0 and row < float(height) and col >= 0.0 and col < float(width):
        wp.atomic_min(depth, b * cameras + n, int(row) * width + int(col), dist)


@wp.kernel
def clear_empty_pixels(
    # outputs
    depth: wp.array2d[float],
):
    cam, px = wp.tid()
    if depth[cam, px] == wp.inf:
        depth[cam, px] = 0.0


# Typed instances of the generic kernels, created before any launch (one module build). The forward reads
# half types as they are (data dtype T, float32 accumulator A); the backward runs in float32 or float64.
FLOAT_TYPES = (wp.float32, wp.float64)
BEV_POOL_FORWARD = {
    t: wp.overload(bev_pool_forward, {"depth": wp.array[t], "feats": wp.array[VEC4_TYPES[t]], "out": wp.array[t],
                                      "partial": wp.array[a]})
    for t, a in DATA_ACCUMULATOR_TYPES
}
SUM_SLOT_ROWS = {t: wp.overload(sum_slot_rows, {"out": wp.array[t]}) for t in SEGMENT_TYPES}
BEV_POOL_SEGMENTS = {
    t: wp.overload(bev_pool_segments, {"depth": wp.array[t], "feats": wp.array[t], "out": wp.array[VEC4_TYPES[t]]})
    for t in SEGMENT_TYPES
}
TRANSPOSE_PLANES = {
    t: wp.overload(transpose_planes, {"src": wp.array[t], "dst": wp.array[t]})
    for t, _ in DATA_ACCUMULATOR_TYPES
}
SUM_CHUNK_PARTIALS = {
    t: wp.overload(sum_chunk_partials, {"partial": wp.array[a], "out": wp.array[t]})
    for t, a in DATA_ACCUMULATOR_TYPES
}
BEV_POOL_BACKWARD_DEPTH = {
    t: wp.overload(bev_pool_backward_depth, {"grad_out": wp.array[VEC4_TYPES[t]], "feats": wp.array[VEC4_TYPES[t]],
                                             "grad_depth": wp.array[t]})
    for t in FLOAT_TYPES
}
BEV_POOL_BACKWARD_FEATS = {
    t: wp.overload(
        bev_pool_backward_feats, {"grad_out": wp.array[VEC4_TYPES[t]], "depth": wp.array[t], "grad_feats": wp.array[t]}
    )
    for t in FLOAT_TYPES
}
BEV_POOL_BACKWARD_WARP = {
    t: wp.overload(bev_pool_backward_warp, {"grad_out": wp.array[VEC4_TYPES[t]], "feats": wp.array[VEC4_TYPES[t]],
                                            "depth": wp.array[t], "grad_depth": wp.array[t], "grad_feats": wp.array[t]})
    for t in FLOAT_TYPES
}
