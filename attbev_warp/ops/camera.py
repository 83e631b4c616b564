"""Camera view transform ops (BEVFusion's DepthLSSTransform): frustum geometry, bev_pool, LiDAR depth map.

The lifted frustum (depth x feature, 2M x 80 floats for nuScenes) is never
materialised: :func:`bev_pool` sums ``depth * feats`` per BEV cell straight from the
two inputs, following a :class:`BEVPoolPlan` that depends only on the calibration
and is built once (:func:`bev_pool_plan`). Everything runs on CPU too.

Layouts (BEVFusion's):

* frustum points: ``[B, N, D, fH, fW, 3]`` (x, y, z) in the augmented LiDAR frame.
* depth: ``[B, N, D, fH, fW]``; feats: ``[B, N, C, fH, fW]``.
* BEV: ``[B, Z*C, X, Y]``: rows = x, columns = y, channel = z * C + c.

Cell index along an axis: ``floor((p - lo) / size)``, kept when ``0 <= cell < count``.
BEVFusion computes ``((p - lo) / size).long()``, which truncates toward zero, so a
point up to one cell *below* the lower bound lands in cell 0; pass
``exact_bevfusion=True`` to reproduce that.
"""

from __future__ import annotations

import functools
from typing import List, NamedTuple, Sequence, Tuple

import torch
import warp as wp
from torch import Tensor

from attbev_warp.kernels import frustum as K
from attbev_warp.ops import _checks, _mode, _warp


# --- frustum geometry ---------------------------------------------------------------------


def frustum_values(image_size, feature_size, dbound, device=None) -> tuple[Tensor, Tensor, Tensor]:
    """BEVFusion's frustum axes: u = linspace(0, W-1, fW), v = linspace(0, H-1, fH), d = arange(*dbound), float32."""
    (h, w), (fh, fw) = image_size, feature_size
    return (
        torch.linspace(0, w - 1, fw, dtype=torch.float32, device=device),
        torch.linspace(0, h - 1, fh, dtype=torch.float32, device=device),
        torch.arange(*dbound, dtype=torch.float32, device=device),
    )


def frustum_grid(image_size, feature_size, dbound, device=None) -> Tensor:
    """float32 [D, fH, fW, 3]: BEVFusion's frustum, last dim (u, v, d) (its ``create_frustum``)."""
    us, vs, ds = frustum_values(image_size, feature_size, dbound, device)
    d, h, w = ds.shape[0], vs.shape[0], us.shape[0]
    return torch.stack([us.view(1, 1, w).expand(d, h, w), vs.view(1, h, 1).expand(d, h, w), ds.view(d, 1, 1).expand(d, h, w)], -1)


def frustum_geometry(
    cam2lidar: Tensor,
    camera_intrinsics: Tensor,
    img_aug: Tensor,
    lidar_aug: Tensor,
    image_size: Sequence[int] = (256, 704),
    feature_size: Sequence[int] = (32, 88),
    dbound: Sequence[float] = (1.0, 60.0, 0.5),
) -> Tensor:
    """Every frustum point of every camera in the (augmented) LiDAR frame, as BEVFusion's get_geometry.

    Args:
        cam2lidar: [B, N, 4, 4] rigid camera -> LiDAR transforms.
        camera_intrinsics: [B, N, 4, 4] or [B, N, 3, 3]; K = [..., :3, :3].
        img_aug: [B, N, 4, 4] image augmentation (resize/crop/flip/rotate) applied to the images.
        lidar_aug: [B, 4, 4] LiDAR augmentation applied to the points.
        image_size: (H, W) of the network input; feature_size: (fH, fW) of the camera features.
        dbound: (start, stop, step) of the depth bins (D = len(arange(*dbound))).

    Returns:
        float32 [B, N, D, fH, fW, 3]: (x, y, z) of the pixel (u, v) = (linspace(0, W-1, fW)[j],
        linspace(0, H-1, fH)[i]) at depth d: undo the image augmentation, unproject with K,
        camera -> LiDAR, LiDAR augmentation. Matrices are combined in float32. A camera whose K or
        image-augmentation rotation is singular gets NaN points (bev_pool_plan drops them; BEVFusion's
        torch.inverse would raise, after a host wait on CUDA).
    """
    if _mode.reference():
        return frustum_geometry_reference(cam2lidar, camera_intrinsics, img_aug, lidar_aug, image_size, feature_size, dbound)
    b, n = _check_rig(cam2lidar, camera_intrinsics, img_aug, lidar_aug)
    image_size, feature_size = _checks.sizes("image_size", image_size, 2), _checks.sizes("feature_size", feature_size, 2)
    dbound = _checks.span("dbound", dbound)
    # compiled code makes the axes in its graph (Dynamo would trace through the cache and warn that it does)
    axes = frustum_values if torch.compiler.is_compiling() else _frustum_axes
    us, vs, ds = axes(image_size, feature_size, dbound, cam2lidar.device)
    geometry = _mode.call(_frustum_geometry_op, us, vs, ds, *_rig_matrices(cam2lidar, camera_intrinsics, img_aug, lidar_aug))
    return geometry.view(b, n, ds.shape[0], vs.shape[0], us.shape[0], 3)


def _check_rig(cam2lidar, camera_intrinsics, img_aug, lidar_aug) -> tuple[int, int]:
    _checks.tensor("cam2lidar", cam2lidar, ndim=4, dtypes=_checks.FLOAT_DTYPES)
    b, n = cam2lidar.shape[:2]
    dev = cam2lidar.device
    for name, t, shapes in (
        ("cam2lidar", cam2lidar, [(b, n, 4, 4)]),
        ("camera_intrinsics", camera_intrinsics, [(b, n, 4, 4), (b, n, 3, 3)]),
        ("img_aug", img_aug, [(b, n, 4, 4)]),
        ("lidar_aug", lidar_aug, [(b, 4, 4)]),
    ):
        _checks.tensor(name, t, dtypes=_checks.FLOAT_DTYPES, device=dev)
        if tuple(t.shape) not in shapes:
            raise ValueError(f"{name} must have shape {' or '.join(map(str, shapes))}, got {tuple(t.shape)}")
    return b, n


@functools.lru_cache(maxsize=8)
def _frustum_axes(image_size, feature_size, dbound, device) -> tuple[Tensor, Tensor, Tensor]:
    """frustum_values, made once per configuration and device (three tensor creations a call otherwise)."""
    return frustum_values(image_size, feature_size, dbound, device)


def _rig_matrices(cam2lidar, camera_intrinsics, img_aug, lidar_aug) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The rig as the kernel reads it: float32 (BEVFusion runs the view transform in float32), contiguous,
    cameras flattened: cam2lidar / img_aug [B*N, 4, 4], K [B*N, 3, 3], lidar_aug [B, 4, 4]."""
    b, n = cam2lidar.shape[:2]
    f = lambda t, *shape: t.float().reshape(*shape).contiguous()  # noqa: E731 - no copy where already so
    return (f(cam2lidar, b * n, 4, 4), f(camera_intrinsics[..., :3, :3], b * n, 3, 3), f(img_aug, b * n, 4, 4),
            f(lidar_aug, b, 4, 4))


@_mode.custom_op("attbev::frustum_geometry")
def _frustum_geometry_op(
    us: Tensor, vs: Tensor, ds: Tensor, cam2lidar: Tensor, intrinsics: Tensor, img_aug: Tensor, lidar_aug: Tensor
) -> Tensor:
    """float32 [B*N, D, fH*fW, 3] from the frustum axes and :func:`_rig_matrices`."""
    cams, depth_bins, pixels = cam2lidar.shape[0], ds.shape[0], vs.shape[0] * us.shape[0]
    rot = cam2lidar.new_empty((2, cams, 3, 3))  # per camera: the inverse image-aug rotation, the to-LiDAR rotation
    trans = cam2lidar.new_empty((2, cams, 3))  # the image-aug translation, the to-LiDAR translation
    transforms = [_warp.arg(rot[0], 2), _warp.arg(trans[0], 1), _warp.arg(rot[1], 2), _warp.arg(trans[1], 1)]
    _warp.launch(
        K.rig_transforms, cams,
        [_warp.arg(cam2lidar, 2), _warp.arg(intrinsics, 2), _warp.arg(img_aug, 2), _warp.arg(lidar_aug, 2),
         cams // max(lidar_aug.shape[0], 1)],
        transforms, us,
    )
    geometry = us.new_empty((cams, depth_bins, pixels, 3))
    _warp.launch(K.frustum_points, (cams, depth_bins, pixels), [us, vs, ds, *transforms], [geometry], us)
    return geometry


@_frustum_geometry_op.register_fake
def _(us, vs, ds, cam2lidar, intrinsics, img_aug, lidar_aug):
    return us.new_empty((cam2lidar.shape[0], ds.shape[0], vs.shape[0] * us.shape[0], 3))


def frustum_geometry_reference(
    cam2lidar: Tensor,
    camera_intrinsics: Tensor,
    img_aug: Tensor,
    lidar_aug: Tensor,
    image_size: Sequence[int] = (256, 704),
    feature_size: Sequence[int] = (32, 88),
    dbound: Sequence[float] = (1.0, 60.0, 0.5),
) -> Tensor:
    """BEVFusion's get_geometry step by step, in the inputs' dtype (use float64 for a tight reference)."""
    frustum = frustum_grid(image_size, feature_size, dbound, cam2lidar.device).to(cam2lidar.dtype)
    p = frustum[None, None] - img_aug[:, :, None, None, None, :3, 3]
    p = (torch.inverse(img_aug[:, :, :3, :3])[:, :, None, None, None] @ p[..., None])[..., 0]
    p = torch.cat([p[..., :2] * p[..., 2:3], p[..., 2:3]], -1)
    combine = cam2lidar[..., :3, :3] @ torch.inverse(camera_intrinsics[..., :3, :3].to(cam2lidar.dtype))
    p = (combine[:, :, None, None, None] @ p[..., None])[..., 0] + cam2lidar[:, :, None, None, None, :3, 3]
    p = (lidar_aug[:, None, None, None, None, :3, :3] @ p[..., None])[..., 0] + lidar_aug[:, None, None, None, None, :3, 3]
    return p


# --- bev_pool plan ------------------------------------------------------------------------


class Schedule(NamedTuple):
    """Runs of items (a BEV cell's points, a pixel's points) cut into chunks of at most ``chunk`` items.

    One thread sums one chunk per channel, so no thread walks a long run alone (the cell
    under the ego car holds ~900 frustum points; the median cell 12). A run of one chunk
    writes its result; the chunks of a longer run write slots that a second pass sums in
    chunk order (fixed order: deterministic).

    * chunk_start / chunk_length int32 [J]: the chunk's items ``[start, start + length)``.
    * chunk_dest int32 [J]: the run's destination (>= 0) or ``-1 - slot`` for a chunk of a longer run.
    * run_slot / run_slots / run_dest int32 [R]: per run of several chunks, its first slot,
      its number of slots and its destination.
    * slots: the number of slots (int, known without a sync).
    * complete: every destination has a chunk (empty ones a chunk of length 0, which writes zeros), so the
      output needs no zero fill.
    * chunk: no chunk is longer than this (the ``chunk`` it was cut with).
    """

    chunk_start: Tensor
    chunk_length: Tensor
    chunk_dest: Tensor
    run_slot: Tensor
    run_slots: Tensor
    run_dest: Tensor
    slots: int
    complete: bool
    chunk: int

    def to(self, device) -> "Schedule":
        return Schedule(*(t.to(device) for t in self[:6]), self.slots, self.complete, self.chunk)


def schedule(starts: Tensor, lengths: Tensor, dests: Tensor, chunk: int, destinations: int | None = None,
             order: Tensor | None = None) -> Schedule:
    """The :class:`Schedule` of runs ``[starts, starts + lengths)`` with distinct destinations ``dests`` (int [R]
    each). With ``destinations`` (their range [0, destinations); dests then ascending, as a plan's cells are), each
    destination no run has gets a chunk of length 0 after the others (the schedule is ``complete``: a 41 MB BEV
    needs no zero fill first). With ``order`` (non-negative int [R]), the runs' chunks come in ascending order of it
    (stable) rather than in the runs' order: what the threads of a block sum then shares inputs in the L1 cache (see
    :func:`bev_pool_plan`).

    Two Warp kernels (three with ``destinations``), a Warp scan, a Warp radix sort (with ``order``) and a few torch
    ops on the runs' device; one host sync reads the numbers of chunks and of slots.
    """
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    i32 = dict(dtype=torch.int32, device=starts.device)
    starts, lengths, dests = (t.to(torch.int32).contiguous() for t in (starts, lengths, dests))
    runs = starts.shape[0]
    # a run's chunks stay together and in order: sorting the runs sorts the chunks (stably) by their run's order
    by = torch.empty(runs if order is None else 2 * runs, **i32)  # 2 * runs: the radix sort's scratch half
    torch.arange(runs, out=by[:runs])
    if order is not None:  # a Warp radix sort: a few us on the GPU where torch.sort(stable=True) took ~43
        keys = torch.empty(2 * runs, **i32)
        keys[:runs] = order
        _warp.radix_sort_pairs(keys, by, runs, 31)
        by = by[:runs]
    counts = torch.empty((4, runs), **i32)
    _warp.launch(K.count_chunks, runs, [lengths, by, chunk], [counts], starts)
    ends = torch.empty_like(counts)  # the four rows' inclusive scans as one (see kernels/frustum.py row_scan)
    _warp.scan(counts.view(-1), ends.view(-1), inclusive=True)
    # one host sync: the numbers of chunks, of slots (the chunks of runs of several) and of runs of several
    e0, e1, e2 = ends[:3, -1].tolist() if runs else (0, 0, 0)
    total, slots, several = e0, e1 - e0, e2 - e1
    empties = destinations - runs if destinations is not None else 0
    chunk_start, chunk_length, chunk_dest = (torch.empty(total + empties, **i32) for _ in range(3))
    run_slot, run_slots, run_dest = (torch.empty(several, **i32) for _ in range(3))
    _warp.launch(K.lay_chunks, runs, [starts, lengths, dests, by, counts, ends, chunk],
                 [chunk_start, chunk_length, chunk_dest, run_slot, run_slots, run_dest], starts)
    if destinations is not None:  # the destinations no run has, ascending, as chunks of length 0
        _warp.launch(K.lay_empty_chunks, destinations, [dests, total], [chunk_start, chunk_length, chunk_dest], starts)
    return Schedule(chunk_start, chunk_length, chunk_dest, run_slot, run_slots, run_dest, slots, destinations is not None,
                    chunk)


DEFAULT_CHUNK = 64  # points per thread: the H100 sweep in bench/RESULTS.md (8..1024) found 64 as fast as unchunked


class Segments(NamedTuple):
    """The kept frustum points as segments, what the CUDA forward sums a feature column at a time (kernels/frustum.py
    bev_pool_segments): a segment is a run of consecutive rows of one frustum line (camera, depth bin, column u) whose
    points reach one cell. With one z cell every row of a column at one depth bin lands near one spot, so a line is
    one to a few segments (the real rig: 121,193 segments of 13.2 points on average, for 1,602,672 points).

    * column_ends int32 [B*N*fW]: column ``(b * N + n) * fW + u``'s segments end here (inclusive scan); a column's
      segments come by row span (first + end row: a warp of the forward takes 32 with few rows between them).
    * segments int32 [S, 4]: (depth bin, first row, end row, destination): rows [first, end) of the line; the
      destination is the cell (its only segment) or ``-1 - slot`` (a float32 row that the finish sums).
    * finish_slot / finish_slots / finish_cell int32 [M]: per cell of several segments, its first slot, its number of
      slots (consecutive, in segment order) and the cell.
    * empty_cells int32 [E]: the cells no point reaches, ascending (the forward writes them zeros).
    * slots: the number of slots (int, known without a sync).
    """

    column_ends: Tensor
    segments: Tensor
    finish_slot: Tensor
    finish_slots: Tensor
    finish_cell: Tensor
    empty_cells: Tensor
    slots: int

    def to(self, device) -> "Segments":
        return Segments(*(t.to(device) for t in self[:6]), self.slots)


def column_segments(cell: Tensor, depth_shape: Sequence[int], cells: int, empty_cells: Tensor) -> Segments:
    """The :class:`Segments` of frustum points whose cells (flat, ``-1``: dropped) are ``cell`` (int32, frustum
    order [B, N, D, fH, fW]) of ``cells``; ``empty_cells``: the cells no point reaches, ascending.

    Five Warp kernels, two Warp scans and two Warp radix sorts (a column's segments by row span; then by cell,
    stable: a cell's slots in segment order) on cell's device; two host syncs read the numbers of segments and of
    slots and their cells.
    """
    b, n, d, fh, fw = depth_shape
    i32 = dict(dtype=torch.int32, device=cell.device)
    lines = b * n * fw * d
    counts, line_end = torch.empty(lines, **i32), torch.empty(lines, **i32)
    _warp.launch(K.line_runs, lines, [cell, d, fh, fw], [counts], cell)
    _warp.scan(counts, line_end, inclusive=True)
    total = int(line_end[-1]) if lines else 0  # host sync: the number of segments
    line_segments, segments = torch.empty((total, 4), **i32), torch.empty((total, 4), **i32)
    # the sorts' pairs, 2 * total each: the upper half is the radix sort's scratch
    order_keys, order_ids, cell_keys, cell_ids = (torch.empty(2 * total, **i32) for _ in range(4))
    _warp.launch(K.lay_line_runs, lines, [cell, line_end, d, fh, fw], [_warp.arg(line_segments, 1), order_keys,
                                                                       order_ids], cell)
    _warp.radix_sort_pairs(order_keys, order_ids, total, max((b * n * fw * 2 * fh - 1).bit_length(), 1))
    _warp.launch(K.order_segments, total, [_warp.arg(line_segments, 1), order_ids],
                 [_warp.arg(segments, 1), cell_keys, cell_ids], cell)
    _warp.radix_sort_pairs(cell_keys, cell_ids, total, max((cells - 1).bit_length(), 1))
    flags, ends = torch.empty((2, total), **i32), torch.empty((2, total), **i32)
    _warp.launch(K.cell_segment_flags, total, [cell_keys, total], [flags], cell)
    _warp.scan(flags.view(-1), ends.view(-1), inclusive=True)  # the two rows as one (kernels/frustum.py row_scan)
    slots, several = ends[:, -1].tolist() if total else (0, 0)
    several -= slots
    finish = [torch.empty(several, **i32) for _ in range(3)]
    _warp.launch(K.lay_segment_slots, total, [cell_keys, cell_ids, flags, ends, total],
                 [_warp.arg(segments, 1), *finish], cell)
    column_ends = line_end.view(b * n * fw, d)[:, -1].contiguous() if d else torch.zeros(b * n * fw, **i32)
    return Segments(column_ends, segments, *finish, empty_cells, slots)


class BEVPoolPlan(NamedTuple):
    """Which frustum points reach which BEV cell, for a fixed calibration (tensors only; see :func:`bev_pool_plan`).

    Kept points (K) are sorted by BEV cell (stable, so by frustum index within a cell):

    * ranks_depth int32 [K]: flat index into depth ``[B, N, D, fH, fW]``.
    * ranks_feat int32 [K]: flat pixel index ``(b * N + n) * fH * fW + h * fW + w``.
    * ranks_bev int32 [K]: flat cell ``((b * Z + z) * X + x) * Y + y``.
    * interval_starts / interval_lengths / interval_cells int32 [I]: one run per non-empty cell.
    * pixel_ranks_depth / pixel_ranks_bev int32 [K]: the same points grouped by pixel (in depth
      order within a pixel), what the backward walks; pixel_starts / pixel_lengths int32
      [B*N*fH*fW]: each pixel's run there (length 0: no point of the pixel reaches the grid).
    * pool: :class:`Schedule` of the cell intervals (the forward's threads), in :func:`ray_order`.
    * segments: :class:`Segments` of the kept points (the CUDA forward's, where it applies: see :func:`bev_pool`).
    * depth_shape (B, N, D, fH, fW) and bev_shape (B, Z, X, Y): plain int tuples (known without a sync).
    """

    ranks_depth: Tensor
    ranks_feat: Tensor
    ranks_bev: Tensor
    interval_starts: Tensor
    interval_lengths: Tensor
    interval_cells: Tensor
    pixel_ranks_depth: Tensor
    pixel_ranks_bev: Tensor
    pixel_starts: Tensor
    pixel_lengths: Tensor
    pool: Schedule
    segments: Segments
    depth_shape: tuple[int, int, int, int, int]
    bev_shape: tuple[int, int, int, int]

    def to(self, device) -> "BEVPoolPlan":
        return BEVPoolPlan(*(t.to(device) for t in self[:10]), self.pool.to(device), self.segments.to(device),
                           self.depth_shape, self.bev_shape)

    @property
    def device(self) -> torch.device:
        return self.ranks_depth.device

    def storage_key(self) -> tuple:
        """Address and size of each of the plan's tensors, with the schedule's slot count and completeness: what a
        CUDA graph of bev_pool over this plan depends on (it reads the tensors by address)."""
        tensors = (*self[:10], *self.pool[:6], *self.segments[:6])
        return (*((t.data_ptr(), t.numel()) for t in tensors), self.pool.slots, self.pool.complete, self.pool.chunk,
                self.segments.slots)

    @property
    def pixel_groups(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(pixel_ranks_depth, pixel_ranks_bev, pixel_starts, pixel_lengths): what the backward walks."""
        return self.pixel_ranks_depth, self.pixel_ranks_bev, self.pixel_starts, self.pixel_lengths


def bev_pool_plan(
    geometry: Tensor,
    xbound: Sequence[float] = (-54.0, 54.0, 0.3),
    ybound: Sequence[float] = (-54.0, 54.0, 0.3),
    zbound: Sequence[float] = (-10.0, 10.0, 20.0),
    *,
    exact_bevfusion: bool = False,
    chunk: int = DEFAULT_CHUNK,
) -> BEVPoolPlan:
    """Plan the pooling of frustum points into BEV cells (build once per calibration, reuse per frame).

    Args:
        geometry: [B, N, D, fH, fW, 3] frustum points (:func:`frustum_geometry`). Non-finite
            points are dropped.
        xbound, ybound, zbound: (lo, hi, size) per axis; count = round((hi - lo) / size).
        exact_bevfusion: truncate toward zero like BEVFusion's ``.long()`` (see module doc)
            instead of flooring.
        chunk: at most this many points are summed by one thread (see :class:`Schedule`).

    Returns:
        :class:`BEVPoolPlan` on geometry's device. Built with Warp scans and radix sorts; its
        only host syncs read the sizes of its outputs.
    """
    _checks.tensor("geometry", geometry, ndim=6, dtypes=_checks.FLOAT_DTYPES)
    if geometry.shape[-1] != 3:
        raise ValueError(f"geometry must be [B, N, D, fH, fW, 3], got {tuple(geometry.shape)}")
    lo, size, counts = _bev_grid(xbound, ybound, zbound)
    *tensors, cell = _mode.call(_bev_pool_plan_op, geometry.float().contiguous(), lo, size, counts, exact_bevfusion)
    starts, lengths, cells = tensors[3:6]
    b = geometry.shape[0]
    depth_shape = tuple(geometry.shape[:5])
    grid = b * counts[0] * counts[1] * counts[2]
    pool = schedule(starts, lengths, cells, chunk, grid, ray_order(tensors[0], starts, depth_shape))
    # the schedule's last chunks are the empty cells' (ascending)
    empty_cells = pool.chunk_dest[pool.chunk_dest.shape[0] - (grid - cells.shape[0]):]
    segments = column_segments(cell, depth_shape, grid, empty_cells)
    return BEVPoolPlan(*tensors, pool, segments, depth_shape, (b, counts[2], counts[0], counts[1]))


def ray_order(ranks_depth: Tensor, starts: Tensor, depth_shape: Sequence[int]) -> Tensor:
    """A sort key per run of points ``ranks_depth`` (flat indices into depth [B, N, D, fH, fW]) that starts at
    ``starts`` (int [R]): its first point's (camera, column, depth bin), int32 [R].

    The pools' chunks go in this order of their cell's first point. A cell's points mostly sit on a few pixel
    columns at one depth bin (with one z cell every row of a column lands near the same spot), and the cell one
    bin further along those rays reads the same feature rows: in this order a block's threads share the rows in
    L1. On the real rig, 27% of a 12-chunk block's row reads are distinct rows this way, 88% in cell order.
    """
    _, _, d, fh, fw = depth_shape
    ranks_depth, starts = (t.to(torch.int32).contiguous() for t in (ranks_depth, starts))
    keys = torch.empty_like(starts)
    _warp.launch(K.ray_keys, starts.shape[0], [ranks_depth, starts, d, fh, fw], [keys], starts)
    return keys


def _bev_grid(xbound, ybound, zbound) -> tuple[List[float], List[float], List[int]]:
    lo, size, counts = [], [], []
    for name, bound in (("xbound", xbound), ("ybound", ybound), ("zbound", zbound)):
        vals = _checks.span(name, bound)
        lo.append(vals[0])
        size.append(vals[2])
        counts.append(max(int(round((vals[1] - vals[0]) / vals[2])), 1))
    return lo, size, counts


def _runs(sorted_keys: Tensor, heads: Tensor, count: int, like: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(starts, lengths, keys) of the runs of equal values in sorted_keys[:count], whose first items heads marks."""
    dev = like.device
    run_id = torch.empty(count, dtype=torch.int32, device=dev)
    _warp.scan(heads, run_id, inclusive=True)
    runs = int(run_id[count - 1]) if count else 0
    starts, ends, keys = (torch.empty(runs, dtype=torch.int32, device=dev) for _ in range(3))
    _warp.launch(K.run_bounds, count, [sorted_keys, heads, run_id, count], [starts, ends, keys], like)
    return starts, ends - starts, keys


def pixel_groups(ranks_depth: Tensor, ranks_feat: Tensor, ranks_bev: Tensor, pixels: int) -> tuple[Tensor, ...]:
    """The points of any bev_pool ranks regrouped by pixel (stable), as :attr:`BEVPoolPlan.pixel_groups`."""
    order = torch.sort(ranks_feat, stable=True).indices
    lengths = torch.bincount(ranks_feat.long(), minlength=pixels)[:pixels].to(torch.int32)
    starts = (torch.cumsum(lengths, 0, dtype=torch.int32) - lengths).contiguous()
    return ranks_depth[order].contiguous(), ranks_bev[order].contiguous(), starts, lengths.contiguous()


@_mode.custom_op("attbev::bev_pool_plan")
def _bev_pool_plan_op(
    geometry: Tensor, lo: List[float], size: List[float], counts: List[int], exact_bevfusion: bool
) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The ten tensors of :class:`BEVPoolPlan`, in its order, and each frustum point's cell (int32 [B*N*D*fH*fW],
    -1: dropped; what :func:`column_segments` reads)."""
    b, n, d, fh, fw, _ = geometry.shape
    dev, total, pixels = geometry.device, geometry[..., 0].numel(), fh * fw
    gx, gy, gz = counts
    i32 = dict(dtype=torch.int32, device=dev)
    cell, kept, kept_by_pixel, kept_rank = (torch.empty(total, **i32) for _ in range(4))
    _warp.launch(
        K.frustum_cells,
        total,
        [geometry.view(total, 3), wp.vec3(lo), wp.vec3(size), wp.vec3i(counts), total // max(b, 1), int(exact_bevfusion),
         d, pixels],
        [cell, kept, kept_by_pixel],
        geometry,
    )
    _warp.scan(kept, kept_rank, inclusive=True)
    k = int(kept_rank[total - 1]) if total else 0  # host sync: the number of kept points
    # compacted in frustum order, then sorted in place by cell, stably (2k: the radix sort's scratch half)
    sorted_cells = torch.empty(2 * k, **i32)
    sorted_depth = torch.empty(2 * k, **i32)
    _warp.launch(K.compact_frustum_points, total, [cell, kept, kept_rank], [sorted_cells, sorted_depth], geometry)
    _warp.radix_sort_pairs(sorted_cells, sorted_depth, k, max((b * gz * gx * gy - 1).bit_length(), 1))
    ranks_bev, ranks_depth, ranks_feat, heads = (torch.empty(k, **i32) for _ in range(4))
    _warp.launch(K.sorted_ranks, k, [sorted_cells, sorted_depth, d, pixels], [ranks_bev, ranks_depth, ranks_feat, heads],
                 geometry)
    interval_starts, interval_lengths, interval_cells = _runs(ranks_bev, heads, k, geometry)
    # Group by pixel straight from the frustum order (a pixel's points are its depth bins): kept_rank's storage
    # takes the pixel-order scan (the compaction above was its last reader).
    pixel_starts, pixel_lengths = (torch.empty(b * n * pixels, **i32) for _ in range(2))
    pixel_ranks_depth, pixel_ranks_bev = (torch.empty(k, **i32) for _ in range(2))
    _warp.scan(kept_by_pixel, kept_rank, inclusive=True)
    _warp.launch(K.group_by_pixel, total, [kept_by_pixel, kept_rank, cell, d, pixels],
                 [pixel_ranks_depth, pixel_ranks_bev, pixel_starts, pixel_lengths], geometry)
    return (ranks_depth, ranks_feat, ranks_bev, interval_starts, interval_lengths, interval_cells,
            pixel_ranks_depth, pixel_ranks_bev, pixel_starts, pixel_lengths, cell)


@_bev_pool_plan_op.register_fake
def _(geometry, lo, size, counts, exact_bevfusion):
    ctx = torch.library.get_ctx()
    k, i = ctx.new_dynamic_size(), ctx.new_dynamic_size()
    pixels = geometry.shape[0] * geometry.shape[1] * geometry.shape[3] * geometry.shape[4]
    e = lambda m: geometry.new_empty((m,), dtype=torch.int32)  # noqa: E731
    return e(k), e(k), e(k), e(i), e(i), e(i), e(k), e(k), e(pixels), e(pixels), e(geometry[..., 0].numel())


# --- bev_pool -----------------------------------------------------------------------------


def _channels_last(feats: Tensor) -> Tensor:
    """feats [B, N, C, fH, fW] with channels-last storage ([B, N, fH, fW, C] in memory): read in place if it is; a
    contiguous CUDA tensor by one tiled transpose (:func:`_channels_last_op`), any other by torch's copy."""
    if feats.permute(0, 1, 3, 4, 2).is_contiguous():
        return feats
    if feats.device.type == "cuda" and feats.is_contiguous():
        return _mode.call(_channels_last_op, feats)
    return feats.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)


@_mode.custom_op("attbev::channels_last")
def _channels_last_op(feats: Tensor) -> Tensor:
    """Contiguous CUDA feats [B, N, C, fH, fW], the same values in channels-last storage (kernels/frustum.py
    transpose_planes)."""
    b, n, c, h, w = feats.shape
    rows = feats.new_empty((b, n, h, w, c))
    tiles = b * n * -(-c // 32) * -(-(h * w) // 32)
    _warp.launch(K.TRANSPOSE_PLANES[_warp.wp_dtype(feats.dtype)], tiles * K.TRANSPOSE_BLOCK, [feats.view(-1), c, h * w],
                 [rows.view(-1)], feats, block_dim=K.TRANSPOSE_BLOCK)
    return rows.permute(0, 1, 4, 2, 3)


@_channels_last_op.register_fake
def _(feats):
    b, n, c, h, w = feats.shape
    return feats.new_empty((b, n, h, w, c)).permute(0, 1, 4, 2, 3)


_mode.register_autograd(_channels_last_op, lambda ctx, grad: grad, lambda ctx, inputs, output: None)


def bev_pool(depth: Tensor, feats: Tensor, plan: BEVPoolPlan) -> Tensor:
    """Splat depth x feature of every frustum point into its BEV cell, without the lifted frustum.

    Args:
        depth: [B, N, D, fH, fW] depth distribution per pixel (BEVFusion: softmax over D).
        feats: [B, N, C, fH, fW] context features. On CUDA with one z cell, C % 4 == 0, fH <= 32 and
            fH * C <= 6144 (BEVFusion's 32 x 80) the forward sums the plan's segments and reads feats in
            place in any strides (the backward transposes them channels-last); otherwise the kernels read
            them channels-last: a tensor with that storage is read in place, any other is transposed first
            (one copy).
        plan: :func:`bev_pool_plan` of the rig, on the same device.

    Returns:
        [B, Z*C, X, Y] (channel z * C + c): out[b, z*C + c, x, y] = sum over the frustum points
        in cell (x, y, z) of depth * feats[..., c]. float16/bfloat16 inputs are read as they are
        (half the bytes), summed in float32 and returned in the dtype depth and feats promote to (half
        for two half inputs; the backward runs in float32). With one z cell the tensor is in
        ``torch.channels_last`` memory format (the kernel writes each cell's C channels as one row); use
        ``.contiguous()`` for NCHW storage.
        Differentiable in depth and feats; deterministic (fixed sum order, no float atomics) forward
        and backward.
    """
    _checks.tensor("depth", depth, ndim=5, dtypes=_checks.FLOAT_DTYPES)
    _checks.tensor("feats", feats, ndim=5, dtypes=_checks.FLOAT_DTYPES, device=depth.device)
    if not isinstance(plan, BEVPoolPlan):
        raise TypeError(f"plan must be a BEVPoolPlan (from bev_pool_plan), got {type(plan).__name__}")
    if plan.device != depth.device:
        raise ValueError(f"plan is on {plan.device} but depth is on {depth.device}; move it with plan.to(device)")
    b, n, d, fh, fw = plan.depth_shape
    if tuple(depth.shape) != (b, n, d, fh, fw):
        raise ValueError(f"depth must be [B, N, D, fH, fW] = {[b, n, d, fh, fw]} (the plan's), got {list(depth.shape)}")
    if feats.shape[:2] != depth.shape[:2] or feats.shape[3:] != depth.shape[3:] or feats.shape[2] == 0:
        raise ValueError(f"feats must be [B, N, C, fH, fW] = {[b, n, 'C', fh, fw]} with C >= 1, got {list(feats.shape)}")
    b, gz, gx, gy = plan.bev_shape
    # One z cell (BEVFusion): pool cell-major, the threads of a cell writing one coalesced row, and hand the
    # buffer out as the [B, C, X, Y] tensor it is in channels_last memory format (no transposing copy).
    out = _pool(depth, feats, plan.ranks_depth, plan.ranks_feat, plan.pool, plan.pixel_groups, list(plan.bev_shape),
                gx * gy if gz > 1 else 1, plan.segments)
    return out if gz > 1 else out.view(b, gx, gy, feats.shape[2]).permute(0, 3, 1, 2)


def _pool(depth: Tensor, feats: Tensor, ranks_depth: Tensor, ranks_feat: Tensor, pool: Schedule,
          pixel_groups: Sequence[Tensor], bev_shape: List[int], out_inner: int, segments: Segments | None = None) -> Tensor:
    """The bev_pool op in depth/feats' promoted dtype (half types read as they are, summed in float32): over the
    segments where :func:`_segmented` says so, else over the schedule; checks done by the callers."""
    dtype = torch.promote_types(depth.dtype, feats.dtype)
    # The ops take each tensor as its own argument: lists of tensors cost autograd a pytree walk per call.
    # The kernels index their 1-D arrays as contiguous (kernels/common.py load_item): no-ops for plans' tensors.
    if segments is not None and _segmented(depth, feats, out_inner):
        return _mode.call(
            _bev_pool_segments_op, depth.to(dtype).contiguous(), feats.to(dtype), *(t.contiguous() for t in segments[:6]),
            segments.slots, *(t.contiguous() for t in pixel_groups), bev_shape,
        )
    return _mode.call(
        _bev_pool_op,
        depth.to(dtype).contiguous(), _channels_last(feats.to(dtype)), ranks_depth.contiguous(),
        ranks_feat.contiguous(), *(t.contiguous() for t in pool[:6]), pool.slots, pool.complete,
        *(t.contiguous() for t in pixel_groups), bev_shape, out_inner,
    )


def _bev_out_shape(feats: Tensor, bev_shape: List[int]) -> tuple[int, int, int, int]:
    b, gz, gx, gy = bev_shape
    return b, gz * feats.shape[2], gx, gy


def _segmented(depth: Tensor, feats: Tensor, out_inner: int) -> bool:
    """Whether the forward sums the plan's segments (kernels/frustum.py bev_pool_segments) rather than its schedule's
    chunks: CUDA, depth and feats promoting to a half type or float32 (summed in float32), cell-major rows of whole
    4-vectors (one z cell), at most SEGMENT_ROWS feature rows whose features fit the SEGMENT_TILE floats of shared
    memory."""
    c, fh = feats.shape[2], feats.shape[3]
    dtype = torch.promote_types(depth.dtype, feats.dtype)
    return (depth.device.type == "cuda" and _warp.wp_dtype(dtype) in K.BEV_POOL_SEGMENTS and c % 4 == 0
            and out_inner == 1 and fh <= K.SEGMENT_ROWS and fh * c <= K.SEGMENT_TILE)


@_mode.custom_op("attbev::bev_pool")
def _bev_pool_op(
    depth: Tensor, feats: Tensor, ranks_depth: Tensor, ranks_feat: Tensor, chunk_start: Tensor, chunk_length: Tensor,
    chunk_dest: Tensor, run_slot: Tensor, run_slots: Tensor, run_dest: Tensor, pool_slots: int, pool_complete: bool,
    pixel_ranks_depth: Tensor, pixel_ranks_bev: Tensor, pixel_starts: Tensor, pixel_lengths: Tensor,
    bev_shape: List[int], out_inner: int,
) -> Tensor:
    """feats: channels-last storage; chunk_* / run_* / pool_*: the Schedule's fields. out: [B, Z*C, X, Y] buffer;
    out_inner = X*Y writes that layout, 1 writes cell-major [B, Z, X, Y, C] into it. pixel_*: the plan's pixel
    groups, the backward's (inputs so autograd saves them)."""
    c = feats.shape[2]
    # a complete schedule writes every cell (zeros where no point lands); otherwise those cells keep the fill
    out = (depth.new_empty if pool_complete else depth.new_zeros)(_bev_out_shape(feats, bev_shape))
    partial = depth.new_empty((pool_slots, c), dtype=_checks.accumulator_dtype(depth.dtype))
    rows = _warp.vec4_rows(feats, c)  # held until the launch is queued (a descriptor does not keep its tensor alive)
    wt = _warp.wp_dtype(depth.dtype)
    chunks, c4 = chunk_start.shape[0], -(-c // 4)
    _warp.launch(K.BEV_POOL_FORWARD[wt], (chunks, c4),
                 [_warp.flat(depth), _warp.arg(rows, 1), ranks_depth, ranks_feat, chunk_start, chunk_length, chunk_dest,
                  c, out_inner], [out.view(-1), partial.view(-1)], depth)
    _warp.launch(K.SUM_CHUNK_PARTIALS[wt], (run_slot.shape[0], c),
                 [partial.view(-1), run_slot, run_slots, run_dest, c, out_inner], [out.view(-1)], depth)
    return out


@_bev_pool_op.register_fake
def _(depth, feats, *args):
    *_, bev_shape, _out_inner = args
    return depth.new_empty(_bev_out_shape(feats, bev_shape))


@_mode.custom_op("attbev::bev_pool_segments")
def _bev_pool_segments_op(
    depth: Tensor, feats: Tensor, column_ends: Tensor, segments: Tensor, finish_slot: Tensor, finish_slots: Tensor,
    finish_cell: Tensor, empty_cells: Tensor, slots: int, pixel_ranks_depth: Tensor, pixel_ranks_bev: Tensor,
    pixel_starts: Tensor, pixel_lengths: Tensor, bev_shape: List[int],
) -> Tensor:
    """bev_pool over the plan's segments (see :func:`_segmented`): feats in any strides, read in place; the
    :class:`Segments` fields; out: cell-major [B, 1, X, Y, C] rows in a [B, C, X, Y] buffer. pixel_*: the plan's
    pixel groups, the backward's."""
    b, n, c, fh, fw = feats.shape
    out = depth.new_empty(_bev_out_shape(feats, bev_shape))  # every cell is written: its row, a sum or zeros
    partial = depth.new_empty((slots, c), dtype=torch.float32)
    columns, c4 = b * n * fw, c // 4
    groups = -(-columns // K.SEGMENT_BLOCKS_PER_SM)  # the kernel gives a group's blocks neighbouring columns
    wt = _warp.wp_dtype(depth.dtype)
    cams = feats.flatten(0, 1)  # [B*N, C, fH, fW]: a view unless B and N have strides no one stride can step
    _warp.launch(
        K.BEV_POOL_SEGMENTS[wt], groups * K.SEGMENT_BLOCKS_PER_SM * K.SEGMENT_WARPS * 32,
        [_warp.flat(depth), _warp.span(cams), wp.vec4i(cams.stride()), depth.shape[2], fh, fw, columns, c4,
         column_ends, _warp.arg(segments, 1), empty_cells, empty_cells.shape[0]],
        [_warp.arg(out.view(-1, 4), 1), _warp.arg(partial.view(-1, 4), 1)], depth, block_dim=K.SEGMENT_WARPS * 32,
    )
    _warp.launch(K.SUM_SLOT_ROWS[wt], (finish_slot.shape[0], c4),
                 [_warp.arg(partial.view(-1, 4), 1), finish_slot, finish_slots, finish_cell, c4], [out.view(-1)], depth)
    return out


@_bev_pool_segments_op.register_fake
def _(depth, feats, *args):
    return depth.new_empty(_bev_out_shape(feats, args[-1]))


@_mode.custom_op("attbev::bev_pool_backward")
def _bev_pool_backward_op(
    grad_out: Tensor, depth: Tensor, feats: Tensor, pixel_ranks_depth: Tensor, pixel_ranks_bev: Tensor,
    pixel_starts: Tensor, pixel_lengths: Tensor, out_inner: int,
) -> Tuple[Tensor, Tensor]:
    """(grad_depth like depth, grad_feats with feats' channels-last storage)."""
    c = feats.shape[2]
    if out_inner != 1:  # [B, Z*C, X, Y] -> cell-major [B, Z, X, Y, C]: the kernels' reads coalesce
        b, _, gx, gy = grad_out.shape
        grad_out = grad_out.reshape(b, -1, c, gx, gy).permute(0, 1, 3, 4, 2)
    grad_rows, feat_rows = _warp.vec4_rows(grad_out.contiguous(), c), _warp.vec4_rows(feats, c)  # held until launched
    grad_depth = torch.zeros_like(depth)  # frustum points outside the grid get no gradient
    grad_feats = torch.empty_like(feats)  # same (channels-last) storage as feats; every pixel is written
    pixel_groups = pixel_ranks_depth, pixel_ranks_bev, pixel_starts, pixel_lengths
    wt = _warp.wp_dtype(depth.dtype)
    if depth.device.type == "cuda" and c <= 128:  # a warp per pixel, a lane per 4 channels (warp shuffles)
        _warp.launch(
            K.BEV_POOL_BACKWARD_WARP[wt], (pixel_starts.shape[0], 32),
            [_warp.arg(grad_rows, 1), _warp.arg(feat_rows, 1), _warp.flat(depth), *pixel_groups, c],
            [_warp.flat(grad_depth), _warp.flat(grad_feats)], depth,
        )
        return grad_depth, grad_feats
    width = depth.shape[2]  # D: a pixel has at most one point per depth bin
    _warp.launch(
        K.BEV_POOL_BACKWARD_DEPTH[wt], (pixel_starts.shape[0], width),
        [_warp.arg(grad_rows, 1), _warp.arg(feat_rows, 1), *pixel_groups, c, width, *depth.shape[3:]],
        [_warp.flat(grad_depth)], depth,
    )
    _warp.launch(
        K.BEV_POOL_BACKWARD_FEATS[wt], (pixel_starts.shape[0], -(-c // 4)),
        [_warp.arg(grad_rows, 1), _warp.flat(depth), pixel_ranks_depth, pixel_ranks_bev, pixel_starts, pixel_lengths, c,
         *depth.shape[3:]],
        [_warp.flat(grad_feats)], depth,
    )
    return grad_depth, grad_feats


@_bev_pool_backward_op.register_fake
def _(grad_out, depth, feats, *_):
    return torch.empty_like(depth), torch.empty_like(feats)


def _bev_pool_setup(ctx, inputs, output):
    """The backward takes depth, feats and the pixel groups from _bev_pool_op's inputs (they end: pixel groups,
    bev_shape, out_inner), out_inner (its output's layout) and how many plan inputs get no gradient."""
    ctx.save_for_backward(inputs[0], inputs[1], *inputs[-6:-2])
    ctx.out_inner, ctx.plan_inputs = inputs[-1], len(inputs) - 2


def _bev_pool_segments_setup(ctx, inputs, output):
    """As :func:`_bev_pool_setup` for _bev_pool_segments_op's inputs (they end: pixel groups, bev_shape); its output
    is cell-major."""
    ctx.save_for_backward(inputs[0], inputs[1], *inputs[-5:-1])
    ctx.out_inner, ctx.plan_inputs = 1, len(inputs) - 2


def _bev_pool_backward(ctx, grad_out):
    depth, feats, *pixel_groups = ctx.saved_tensors
    acc = _checks.accumulator_dtype(depth.dtype)  # the backward kernels run in float32 for half types
    # the backward reads feats channels-last (the segment forward read them in whatever strides they came)
    grad_depth, grad_feats = _mode.call(_bev_pool_backward_op, grad_out.to(acc), depth.to(acc),
                                        _channels_last(feats.to(acc)), *pixel_groups, ctx.out_inner)
    return (grad_depth.to(depth.dtype), grad_feats.to(feats.dtype)) + (None,) * ctx.plan_inputs  # none for the plan


_mode.register_autograd(_bev_pool_op, _bev_pool_backward, _bev_pool_setup)
_mode.register_autograd(_bev_pool_segments_op, _bev_pool_backward, _bev_pool_segments_setup)


def bev_pool_reference(
    depth: Tensor,
    feats: Tensor,
    geometry: Tensor,
    xbound: Sequence[float] = (-54.0, 54.0, 0.3),
    ybound: Sequence[float] = (-54.0, 54.0, 0.3),
    zbound: Sequence[float] = (-10.0, 10.0, 20.0),
    *,
    exact_bevfusion: bool = False,
) -> Tensor:
    """The lifted frustum (depth ⊗ feats, materialised) + ``index_add`` into the BEV grid. For tests and benchmarks."""
    lo, size, (gx, gy, gz) = _bev_grid(xbound, ybound, zbound)
    b, n, d, fh, fw = depth.shape
    c = feats.shape[2]
    lifted = (depth[:, :, None] * feats[:, :, :, None]).permute(0, 1, 3, 4, 5, 2).reshape(-1, c)
    f = (geometry.reshape(-1, 3).float() - torch.tensor(lo, device=depth.device)) / torch.tensor(size, device=depth.device)
    idx = (f.trunc() if exact_bevfusion else f.floor())
    kept = ((idx >= 0) & (idx < torch.tensor([gx, gy, gz], device=depth.device))).all(1)
    idx = torch.where(kept[:, None], idx, 0).long()
    batch = torch.arange(b, device=depth.device).repeat_interleave(n * d * fh * fw)
    cell = ((batch * gz + idx[:, 2]) * gx + idx[:, 0]) * gy + idx[:, 1]
    out = lifted.new_zeros((b * gz * gx * gy, c)).index_add(0, cell[kept], lifted[kept])
    return out.view(b, gz, gx, gy, c).permute(0, 1, 4, 2, 3).reshape(b, gz * c, gx, gy)


# --- points_to_depth ----------------------------------------------------------------------


def points_to_depth(
    points: Sequence[Tensor],
    lidar2image: Tensor,
    img_aug: Tensor,
    lidar_aug: Tensor,
    image_size: Sequence[int] = (256, 704),
) -> Tensor:
    """Sparse depth image of the LiDAR points in every camera (BEVFusion's dtransform input).

    Args:
        points: B clouds [N_i, >= 3] (x, y, z first) in the augmented LiDAR frame. Not modified
            (BEVFusion edits them in place).
        lidar2image: [B, N, 4, 4] = cam2img @ lidar2cam; img_aug: [B, N, 4, 4]; lidar_aug: [B, 4, 4].
        image_size: (H, W).

    Returns:
        float32 [B, N, 1, H, W]: per pixel the camera depth (metres) of the *nearest* point
        that lands there, 0 where none does. A point is undone through lidar_aug, projected,
        moved by img_aug, and kept when 0 <= row < H, 0 <= col < W and depth > 0; its pixel is
        (int(row), int(col)). BEVFusion lets the last write win (nondeterministic on CUDA);
        the nearest is what a depth image should hold and is deterministic. A singular lidar_aug
        keeps no point (all zeros).
    """
    if _mode.reference():
        return points_to_depth_reference(points, lidar2image, img_aug, lidar_aug, image_size)
    if isinstance(points, Tensor) or not isinstance(points, Sequence):
        raise TypeError("points must be a sequence of B tensors [N_i, >= 3]")
    _checks.tensor("lidar2image", lidar2image, ndim=4, dtypes=_checks.FLOAT_DTYPES)
    b, n = lidar2image.shape[:2]
    dev = lidar2image.device
    if tuple(lidar2image.shape[2:]) != (4, 4):
        raise ValueError(f"lidar2image must be [B, N, 4, 4], got {tuple(lidar2image.shape)}")
    for name, t, shape in (("img_aug", img_aug, (b, n, 4, 4)), ("lidar_aug", lidar_aug, (b, 4, 4))):
        _checks.tensor(name, t, dtypes=_checks.FLOAT_DTYPES, device=dev)
        if tuple(t.shape) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
    if len(points) != b:
        raise ValueError(f"points must hold B = {b} clouds (lidar2image's batch), got {len(points)}")
    for i, p in enumerate(points):
        _checks.points(f"points[{i}]", p)
        _checks.tensor(f"points[{i}]", p, device=dev)
    h, w = _checks.sizes("image_size", image_size, 2)
    depth = _mode.call(
        _points_to_depth_op,
        [p if p.dtype == torch.float32 else p.float() for p in points], lidar_aug.float().contiguous(),
        lidar2image.float().reshape(b * n, 4, 4).contiguous(), img_aug.float().reshape(b * n, 4, 4).contiguous(), n, h, w,
    )
    return depth.view(b, n, 1, h, w)


@_mode.custom_op("attbev::points_to_depth")
def _points_to_depth_op(
    points: List[Tensor], lidar_aug: Tensor, lidar2image: Tensor, img_aug: Tensor, cameras: int, height: int, width: int,
) -> Tensor:
    """One launch per cloud, reading its x, y, z columns in place (any row stride): no concatenated copy, no
    per-point sample ids, and lidar_aug is inverted in the kernel (no host sync)."""
    depth = torch.full((lidar2image.shape[0], height * width), float("inf"), device=lidar2image.device)
    for i, cloud in enumerate(points):
        _warp.launch(
            K.project_points_nearest,
            (cloud.shape[0], cameras),
            [cloud, i, cameras, _warp.arg(lidar_aug, 2), _warp.arg(lidar2image, 2), _warp.arg(img_aug, 2), height,
             width],
            [depth],
            depth,
        )
    _warp.launch(K.clear_empty_pixels, tuple(depth.shape), [], [depth], depth)
    return depth


@_points_to_depth_op.register_fake
def _(points, lidar_aug, lidar2image, img_aug, cameras, height, width):
    return lidar2image.new_empty((lidar2image.shape[0], height * width))


def points_to_depth_reference(
    points: Sequence[Tensor], lidar2image: Tensor, img_aug: Tensor, lidar_aug: Tensor, image_size=(256, 704)
) -> Tensor:
    """BEVFusion's depth-image loop in torch (on copies), with the nearest point winning. For tests."""
    b, n = lidar2image.shape[:2]
    h, w = image_size
    out = torch.zeros((b, n, h * w), dtype=lidar2image.dtype, device=lidar2image.device)
    for i, p in enumerate(points):
        pts = p[:, :3].to(lidar2image.dtype) - lidar_aug[i, :3, 3]
        pts = pts @ torch.inverse(lidar_aug[i, :3, :3]).T
        for cam in range(n):
            q = pts @ lidar2image[i, cam, :3, :3].T + lidar2image[i, cam, :3, 3]
            dist = q[:, 2].clone()
            z = q[:, 2].clamp(1e-5, 1e5)
            q = torch.stack([q[:, 0] / z, q[:, 1] / z, z], 1)
            q = q @ img_aug[i, cam, :3, :3].T + img_aug[i, cam, :3, 3]
            row, col = q[:, 1], q[:, 0]
            keep = (dist > 0) & (row >= 0) & (row < h) & (col >= 0) & (col < w)
            pix = row[keep].long() * w + col[keep].long()
            img = torch.full((h * w,), float("inf"), dtype=out.dtype, device=out.device)
            img = img.scatter_reduce(0, pix, dist[keep], "amin")
            out[i, cam] = torch.where(torch.isinf(img), 0, img)
    return out.view(b, n, 1, h, w)
