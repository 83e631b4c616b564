"""Sparse 3D convolution index maps on Warp: output sites of a strided convolution and kernel maps.

Sites are int32 (b, x, y, z) rows of a grid of ``spatial_shape`` (X, Y, Z). Offsets are numbered
k = (kx * Ky + ky) * Kz + kz, the order of ``torch.nn.functional.conv3d``'s weight taps, and a
kernel map ``[K, M_out]`` holds, for every output site j and offset k, the input site at
``out_j * stride - padding + offset_k`` (cross-correlation, as conv3d) or -1.
"""

from __future__ import annotations

import math
from typing import List, NamedTuple, Optional, Sequence

import torch
import warp as wp
from torch import Tensor

from attbev_warp.kernels import sparse as K
from attbev_warp.ops import _checks, _mode, _warp
from attbev_warp.ops.voxelize import _next_pow2, unique_keys


def _triple(name: str, v, minimum: int) -> List[int]:
    vals = [int(v)] * 3 if isinstance(v, int) else [int(t) for t in v]
    if len(vals) != 3 or any(t < minimum for t in vals):
        raise ValueError(f"{name} must be an int or 3 ints >= {minimum}, got {v}")
    return vals


def conv_output_shape(spatial_shape, kernel_size, stride, padding) -> List[int]:
    """(n + 2p - k) // s + 1 per axis, as conv3d."""
    k, s, p = _triple("kernel_size", kernel_size, 1), _triple("stride", stride, 1), _triple("padding", padding, 0)
    out = [(n + 2 * pp - kk) // ss + 1 for n, kk, ss, pp in zip(spatial_shape, k, s, p)]
    if any(o < 1 for o in out):
        raise ValueError(f"spatial_shape {list(spatial_shape)} is smaller than kernel_size {k} with padding {p}")
    return out


def _check_coords(coords) -> None:
    _checks.tensor("coords", coords, ndim=2, dtypes=(torch.int32,))
    if coords.shape[1] != 4:
        raise ValueError(f"coords must be int32 [M, 4] (b, x, y, z), got {tuple(coords.shape)}")


def check_sites(name: str, coords: Tensor, spatial_shape: Sequence[int], batch_size: int | None = None,
                distinct: bool = True) -> None:
    """Raise ValueError unless ``coords`` (int32 [M, 4], (b, x, y, z)) has batch ids in [0, batch_size) (>= 0
    when None), x, y, z inside ``spatial_shape`` and, with ``distinct``, no site twice. One host sync (and a sort
    for ``distinct``)."""
    if not coords.shape[0]:
        return
    stats = [coords.amin(0), coords.amax(0)]
    if distinct:
        keys = torch.sort(_site_keys(coords[:, 0].long(), coords[:, 1:].long(), spatial_shape)).values
        stats.append((keys[1:] == keys[:-1]).sum().view(1).to(coords.dtype))
    stats = torch.cat(stats).tolist()
    limits = [batch_size, *spatial_shape]
    for axis, what in enumerate(("batch id", "x", "y", "z")):
        lo, hi = stats[axis], stats[4 + axis]
        if lo < 0 or (limits[axis] is not None and hi >= limits[axis]):
            bound = "" if limits[axis] is None else f", {limits[axis]}"
            raise ValueError(f"{name}: {what} must lie in [0{bound}), got [{lo}, {hi}] "
                             f"(spatial_shape {list(spatial_shape)}, batch_size {batch_size})")
    if distinct and stats[8]:  # keys are only meaningful inside the bounds: counted after them
        raise ValueError(f"{name}: {stats[8]} sites appear more than once (rows must be distinct)")


def output_sites(coords: Tensor, spatial_shape: Sequence[int], kernel_size, stride, padding,
                 batch_size: int | None = None, check: bool = True) -> tuple[Tensor, List[int]]:
    """Output sites of a (non-submanifold) sparse convolution: every in-grid site some active input reaches.

    ``coords``: int32 [M, 4] (b, x, y, z), batch ids in [0, batch_size) (>= 0 without ``batch_size``), x, y, z
    inside ``spatial_shape``; a repeated row counts once. ``check`` validates them (ValueError; one aminmax and a
    host sync more); the sparse layers pass False for the sites of a ``SparseTensor``, checked when it was built
    (unchecked, a site outside the grid writes outside the dense grid's flags). With ``batch_size`` and an
    output grid of at most DENSE_SITES_MAX_CELLS cells over the batch and DENSE_SITES_PER_CANDIDATE per candidate
    (input x offset), the sites are flagged on that dense grid and compacted in order (a scan: no hash, no
    sort); otherwise the candidates are deduplicated by the Warp hash and sorted.

    Returns ``(out_coords int32 [M_out, 4] sorted by (b, x, y, z), out_shape)``.
    """
    if _mode.reference():
        return output_sites_reference(coords, spatial_shape, kernel_size, stride, padding)
    _check_coords(coords)
    out_shape = conv_output_shape(spatial_shape, kernel_size, stride, padding)
    k, s, p = _triple("kernel_size", kernel_size, 1), _triple("stride", stride, 1), _triple("padding", padding, 0)
    cells = (batch_size or 0) * math.prod(out_shape)
    if batch_size is not None and batch_size < 1:
        raise ValueError(f"batch_size must be >= 1 or None, got {batch_size}")
    if check:
        check_sites("coords", coords, spatial_shape, batch_size, distinct=False)
    # the grid's fill, scan and compaction cost ~ its cells; the hash's ~ the candidates (inputs x taps)
    dense = 0 < cells <= min(DENSE_SITES_MAX_CELLS, DENSE_SITES_PER_CANDIDATE * coords.shape[0] * math.prod(k))
    sites = _mode.call(_output_sites_op, coords.contiguous(), out_shape, k, s, p, batch_size if dense else 0)
    return sites, out_shape


# Dense output-site flags up to this many cells (B * X * Y * Z; int32 flags and their scan: 8 bytes a cell, 268 MB
# at most) and this many cells per candidate. BEVFusion's first strided convolution on the 10-sweep cloud: 10.9M
# output cells per sample for 4.0M candidates; on the 2-core CPU 116 ms dense against 237 ms hashed, while a
# 60-voxel cloud pays ~100 ms for the grid.
DENSE_SITES_MAX_CELLS = 1 << 25
DENSE_SITES_PER_CANDIDATE = 16


@_mode.custom_op("attbev::sparse_output_sites")
def _output_sites_op(coords: Tensor, out_shape: List[int], kernel: List[int], stride: List[int], padding: List[int],
                     dense_batches: int) -> Tensor:
    """dense_batches > 0: flag the sites on a dense grid of that many batches; 0: hash the candidates."""
    n, taps = coords.shape[0], kernel[0] * kernel[1] * kernel[2]
    args = [coords, wp.vec3i(out_shape), wp.vec3i(kernel), wp.vec3i(stride), wp.vec3i(padding)]
    if dense_batches:
        cells = dense_batches * math.prod(out_shape)
        flags = torch.zeros(cells, dtype=torch.int32, device=coords.device)
        ranks = torch.empty_like(flags)
        _warp.launch(K.mark_outputs, (n, taps), args, [flags], coords)
        _warp.scan(flags, ranks, inclusive=True)
        out = coords.new_empty((int(ranks[-1]), 4))  # host sync: the number of output sites
        _warp.launch(K.compact_outputs, cells, [flags, ranks, wp.vec3i(out_shape)], [out], coords)
        return out
    keys = torch.empty((n, taps), dtype=torch.int64, device=coords.device)
    _warp.launch(K.candidate_outputs, (n, taps), args, [keys], coords)
    uniq = unique_keys(keys.view(-1)).keys
    x, y, z = out_shape
    return torch.stack([uniq // (x * y * z), uniq // (y * z) % x, uniq // z % y, uniq % z], dim=1).int()


@_output_sites_op.register_fake
def _(coords, out_shape, kernel, stride, padding, dense_batches):
    return coords.new_empty((torch.library.get_ctx().new_dynamic_size(), 4))


def kernel_map(
    in_coords: Tensor, in_shape: Sequence[int], out_coords: Tensor, kernel_size, stride=1, padding=0
) -> Tensor:
    """int32 [K, M_out]: input site of each (offset, output site), -1 where none is active (see module doc).

    ``in_coords``: int32 [M_in, 4] (b, x, y, z), distinct sites with batch ids >= 0 inside ``in_shape``; checked
    on CPU (ValueError), not on CUDA (a host sync per map), where a site outside the grid aliases another and a
    repeated site maps to its first row. ``out_coords``: int32 [M_out, 4], any sites.
    """
    if _mode.reference():
        return kernel_map_reference(in_coords, in_shape, out_coords, kernel_size, stride, padding)
    _check_coords(in_coords)
    _check_coords(out_coords)
    if out_coords.device != in_coords.device:
        raise ValueError(f"out_coords is on {out_coords.device} but in_coords is on {in_coords.device}")
    k, s, p = _triple("kernel_size", kernel_size, 1), _triple("stride", stride, 1), _triple("padding", padding, 0)
    if in_coords.device.type == "cpu":  # distinct: the op counts the hash table's keys (no sort)
        check_sites("in_coords", in_coords, in_shape, distinct=False)
    return _mode.call(_kernel_map_op, in_coords.contiguous(), out_coords.contiguous(), list(in_shape), k, s, p)


@_mode.custom_op("attbev::sparse_kernel_map")
def _kernel_map_op(
    in_coords: Tensor, out_coords: Tensor, in_shape: List[int], kernel: List[int], stride: List[int], padding: List[int]
) -> Tensor:
    n, m, taps = in_coords.shape[0], out_coords.shape[0], kernel[0] * kernel[1] * kernel[2]
    dev = in_coords.device
    table = torch.full((_next_pow2(2 * max(n, 1)),), -1, dtype=torch.int64, device=dev)  # load <= 0.5
    values = torch.full_like(table, torch.iinfo(torch.int32).max, dtype=torch.int32)
    kmap = torch.empty((taps, m), dtype=torch.int32, device=dev)
    shape = wp.vec3i(in_shape)
    _warp.launch(K.insert_sites, n, [in_coords, shape], [table, values], in_coords)
    if dev.type == "cpu" and n and (repeats := n - int((table != -1).sum())):
        raise ValueError(f"in_coords: {repeats} sites appear more than once (rows must be distinct)")
    _warp.launch(
        K.query_kernel_map,
        (taps, m),
        [out_coords, shape, wp.vec3i(kernel), wp.vec3i(stride), wp.vec3i(padding), table, values],
        [kmap],
        in_coords,
    )
    return kmap


@_kernel_map_op.register_fake
def _(in_coords, out_coords, in_shape, kernel, stride, padding):
    return in_coords.new_empty((kernel[0] * kernel[1] * kernel[2], out_coords.shape[0]))


def _offsets(kernel: List[int], device) -> Tensor:
    """[K, 3] kernel offsets in conv3d's tap order (kx slowest, kz fastest)."""
    axes = [torch.arange(k, device=device) for k in kernel]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)


def _site_keys(b: Tensor, xyz: Tensor, shape: Sequence[int]) -> Tensor:
    """int64 (b, x, y, z) keys of sites of a grid of ``shape`` (xyz [..., 3])."""
    x, y, z = shape
    return ((b * x + xyz[..., 0]) * y + xyz[..., 1]) * z + xyz[..., 2]


def output_sites_reference(coords: Tensor, spatial_shape: Sequence[int], kernel_size, stride, padding) -> tuple[Tensor, List[int]]:
    """Pure-torch :func:`output_sites`: o reaches i through offset k when o * s - p + k = i. For tests and benchmarks."""
    out_shape = conv_output_shape(spatial_shape, kernel_size, stride, padding)
    k, s, p = _triple("kernel_size", kernel_size, 1), _triple("stride", stride, 1), _triple("padding", padding, 0)
    c = coords.long()
    s_, p_ = c.new_tensor(s), c.new_tensor(p)
    t = c[:, None, 1:] + p_ - _offsets(k, c.device)  # [M, K, 3] = o * s
    o = torch.div(t, s_, rounding_mode="floor")
    valid = ((t % s_ == 0) & (o >= 0) & (o < c.new_tensor(out_shape))).all(-1)
    keys = torch.unique(_site_keys(c[:, None, 0].expand(-1, t.shape[1]), o, out_shape)[valid])
    x, y, z = out_shape
    out = torch.stack([keys // (x * y * z), keys // (y * z) % x, keys // z % y, keys % z], dim=1)
    return out.int(), out_shape


def kernel_map_reference(in_coords: Tensor, in_shape: Sequence[int], out_coords: Tensor, kernel_size, stride=1,
                         padding=0) -> Tensor:
    """Pure-torch :func:`kernel_map` (sorted keys + ``searchsorted`` instead of a hash). For tests and benchmarks."""
    k, s, p = _triple("kernel_size", kernel_size, 1), _triple("stride", stride, 1), _triple("padding", padding, 0)
    ci, co = in_coords.long(), out_coords.long()
    keys, order = _site_keys(ci[:, 0], ci[:, 1:], in_shape).sort()
    q = co[:, None, 1:] * co.new_tensor(s) - co.new_tensor(p) + _offsets(k, co.device)  # [M_out, K, 3]
    inside = ((q >= 0) & (q < co.new_tensor(list(in_shape)))).all(-1)
    qk = _site_keys(co[:, None, 0].expand(-1, q.shape[1]), q, in_shape)
    if keys.numel() == 0:
        return torch.full((q.shape[1], co.shape[0]), -1, dtype=torch.int32, device=co.device)
    pos = torch.searchsorted(keys, qk).clamp(max=keys.numel() - 1)
    found = inside & (keys[pos] == qk)
    return torch.where(found, order[pos], -1).T.contiguous().int()


class KernelPairs(NamedTuple):
    """The active (output, input) pairs of a kernel map, for ``sparse_conv(algorithm="pairs")``:

    * ``outputs``, ``inputs``: int64 [P], grouped by offset (k ascending, then output ascending);
      ``counts[k]``: the number of pairs of offset k (a list: the GEMM sizes);
    * ``by_output``: int32 [P], the pair ids sorted by output (offsets ascending within one output)
      and ``output_starts``: int32 [M_out + 1], where each output's run begins (CSR);
    * ``by_input``, ``input_starts``: the same by input ([M_in + 1]) for the feature gradient, or
      None (built by the backward when it runs). See :func:`kernel_pairs`.
    """

    outputs: Tensor
    inputs: Tensor
    counts: List[int]
    by_output: Tensor
    output_starts: Tensor
    by_input: Tensor | None
    input_starts: Tensor | None


def _runs(keys: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """(ids of keys sorted stably, int32 [P]; int32 [n + 1] start of each key's run): keys in [0, n)."""
    order = torch.sort(keys, stable=True).indices.int()
    starts = torch.zeros(n + 1, dtype=torch.int32, device=keys.device)
    starts[1:] = torch.bincount(keys, minlength=n).cumsum(0)
    return order, starts


def kernel_pairs(kmap: Tensor, num_inputs: int | None = None) -> KernelPairs:
    """The pairs of ``kmap`` (int32 [K, M_out]); with ``num_inputs`` (M_in) also their order by input,
    which the backward needs. One host sync (the pair counts): build them once per kernel map (the
    sparse layers do, per ``indice_key``) and pass them to every convolution on it."""
    _checks.tensor("kmap", kmap, ndim=2, dtypes=(torch.int32,))
    active = kmap >= 0
    counts = active.sum(1).tolist()
    k, j = torch.nonzero_static(active, size=sum(counts)).unbind(1)  # row-major: grouped by k, outputs ascending
    inputs = kmap[k, j].long()
    by_input = _runs(inputs, num_inputs) if num_inputs is not None else (None, None)
    return KernelPairs(j, inputs, counts, *_runs(j, kmap.shape[1]), *by_input)


ALGORITHMS = ("auto", "fused", "pairs", "gather_gemm")
FUSED_MAX_MACS = 16 * 16  # "auto" on CUDA: the fused kernel up to this Cin * Cout, gather_gemm above (sweep: RESULTS.md)


def resolve_algorithm(algorithm: str, device_type: str, in_channels: int, out_channels: int) -> str:
    """The algorithm ``sparse_conv`` runs for ``algorithm`` (see there) on this device and channel counts."""
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {ALGORITHMS}, got {algorithm!r}")
    if _mode.reference():  # gather + GEMM is plain torch on the kernel map: the reference of the others
        return "gather_gemm"
    if algorithm != "auto":
        return algorithm
    if device_type == "cuda":
        return "fused" if in_channels * out_channels <= FUSED_MAX_MACS else "gather_gemm"
    return "pairs"


def weight_dtype(algorithm: str, dtype: torch.dtype) -> torch.dtype:
    """The dtype sparse_conv takes weight and bias in for features of ``dtype`` and a resolved ``algorithm``: the
    fused kernel multiplies in the accumulator dtype (float32 for half types), the GEMMs in the features' dtype.
    Callers that cache their weights in it (the layers do) spare a cast per call."""
    return _checks.accumulator_dtype(dtype) if algorithm == "fused" else dtype


def sparse_conv(features: Tensor, weight: Tensor, kmap: Tensor, algorithm: str = "auto",
                pairs: KernelPairs | None = None, bias: Tensor | None = None) -> Tensor:
    """Convolve active sites through a kernel map: ``out[j] = bias + sum_k features[kmap[k, j]] @ weight[:, k].T``.

    Args:
        features: [M_in, Cin] float; weight: [Cout, K, Cin]; kmap: int32 [K, M_out] (-1: no input), its
            entries in [-1, M_in) (as :func:`kernel_map` makes them). Checked on CPU (ValueError); not on CUDA,
            where the check would cost a host sync per layer and an entry past M_in reads outside features.
        bias: optional [Cout] float, added by the GEMM (or the fused kernel) rather than by another pass.
        algorithm: how it is computed; every one sums in a fixed order with no racing additions, so
            outputs and gradients are bit-identical run to run:

            * ``"fused"``: the Warp kernel ``gather_conv``, one thread per (output site, 4 output
              channels) summing its K inputs straight from ``features`` (nothing materialised);
            * ``"pairs"``: the active (input, output) pairs only: one gather of every pair's input
              row, one torch GEMM per offset k with weight[:, k] (tensor cores) and one ordered sum
              per output (a Warp kernel over the pairs sorted by output on CUDA, ``index_add_`` in
              pair order on CPU), offsets added in order (half inputs: each product row is rounded
              to their dtype, then accumulated in float32). Memory: P * (Cin + Cout) values for P
              pairs. The backward runs the same pairs the other way (no transposed map);
            * ``"gather_gemm"``: the K inputs of each output row gathered side by side into
              [rows, K * Cin] blocks (at most BLOCK_BYTES each, zeros for inactive taps; on CUDA the
              Warp kernel ``gather_columns``), one torch GEMM per block with the [K * Cin, Cout]
              weight. No pair list (so no host sync for its size) and no per-offset launches:
              K * M_out rows gathered, inactive taps included;
            * ``"auto"`` (default): on CUDA ``fused`` while Cin * Cout <= FUSED_MAX_MACS, else
              ``gather_gemm``; on CPU ``pairs`` (Warp runs CPU kernels on one thread; torch's GEMM
              uses every core, and the pairs skip the inactive taps).
        pairs: :func:`kernel_pairs` of ``kmap``, for ``pairs`` (built here when None).

    Returns:
        [M_out, Cout] in features' dtype (the autocast dtype under autocast; float32 accumulation for
        half types). Differentiable in features, weight and bias. A weight that is a permuted view of a
        contiguous [K, Cin, Cout] tensor of the compute dtype (the accumulator dtype for ``fused``: float32
        for half features) is read in place (the layers cache theirs so).
    """
    _checks.tensor("features", features, ndim=2, dtypes=_checks.FLOAT_DTYPES)
    _checks.tensor("weight", weight, ndim=3, dtypes=_checks.FLOAT_DTYPES, device=features.device)
    _checks.tensor("kmap", kmap, ndim=2, dtypes=(torch.int32,), device=features.device)
    if weight.shape[2] != features.shape[1] or weight.shape[1] != kmap.shape[0]:
        raise ValueError(
            f"weight must be [Cout, K, Cin] with K = kmap.shape[0] = {kmap.shape[0]} and Cin = features.shape[1] = "
            f"{features.shape[1]}, got {list(weight.shape)}"
        )
    if bias is not None:
        _checks.tensor("bias", bias, ndim=1, dtypes=_checks.FLOAT_DTYPES, device=features.device)
        if bias.shape[0] != weight.shape[0]:
            raise ValueError(f"bias must be [Cout] = [{weight.shape[0]}], got {list(bias.shape)}")
    device = features.device.type
    if device == "cpu" and kmap.numel():  # one reduction pass: every layer of the CPU encoder comes through here
        lo, hi = (int(v) for v in torch.aminmax(kmap))
        if lo < -1 or hi >= features.shape[0]:
            raise ValueError(f"kmap entries must lie in [-1, M_in = {features.shape[0]}), got [{lo}, {hi}]")
    algorithm = resolve_algorithm(algorithm, device, weight.shape[2], weight.shape[0])
    if torch.is_autocast_enabled(device):  # a custom op is not cast by autocast: take its dtype here
        features = features.to(torch.get_autocast_dtype(device))
    param_dtype = weight_dtype(algorithm, features.dtype)
    features, weight = features.contiguous(), weight.to(param_dtype)
    bias = None if bias is None else bias.to(param_dtype)
    if algorithm == "pairs":
        pairs = kernel_pairs(kmap, features.shape[0]) if pairs is None else pairs
        if len(pairs.counts) != kmap.shape[0] or pairs.outputs.shape != pairs.inputs.shape \
                or pairs.outputs.shape[0] != sum(pairs.counts) or pairs.output_starts.shape[0] != kmap.shape[1] + 1:
            raise ValueError(f"pairs must be kernel_pairs(kmap) ({kmap.shape[0]} offsets, {kmap.shape[1]} outputs), got "
                             f"{len(pairs.counts)} offsets, {pairs.output_starts.shape[0] - 1} outputs and "
                             f"{pairs.outputs.shape[0]} pairs for {sum(pairs.counts)} counted")
        if pairs.input_starts is not None and pairs.input_starts.shape[0] != features.shape[0] + 1:
            raise ValueError(f"pairs were ordered for {pairs.input_starts.shape[0] - 1} inputs, features has "
                             f"{features.shape[0]} rows")
        out = _mode.call(_sparse_conv_pairs_op, features, weight, *pairs)
        return out if bias is None else out + bias
    return _mode.call(_sparse_conv_op, features, weight, kmap.contiguous(), algorithm, bias)


# Gathered input columns per GEMM block: the memory bound of one convolution. One block covers each encoder layer
# of the 10-sweep cloud (the largest, 719 MB in float32); the encoder took 22.1 / 20.7 / 18.9 ms fp32 with 64 MB /
# 256 MB / 1 GB blocks (H200, bench/RESULTS.md).
BLOCK_BYTES = 1 << 30


def _units(x: Tensor) -> int:
    """The number of 16-byte units in a row of contiguous x [M, C] when the Warp row kernels can move its rows
    (whole 16-byte units, 16-byte aligned), else 0."""
    units, rest = divmod(x.shape[1] * x.element_size(), 16)
    return units if rest == 0 and x.shape[0] > 0 and _warp.aligned(x, 16) else 0


def _unit_rows(t: Tensor, units: int):
    """Kernel argument of contiguous t [..., C] as int32 4-vectors [..., units] (the bits of any dtype)."""
    return _warp.arg(t.view(torch.int32).view(*t.shape[:-1], units, 4), 1)


def _column_blocks(x: Tensor, index: Tensor):
    """Yield ``(start, stop, columns)`` for blocks of index's output rows whose gathered columns fit BLOCK_BYTES:
    columns [rows, K * C] with row j = (x[index[0, j]], ..., x[index[K-1, j]]) and zeros where index is -1.

    CUDA (rows of whole 16-byte units): the Warp kernel ``gather_columns``, one pass. Otherwise (and under
    ``reference_ops``) ``index_select`` of a zero-padded copy of x (x[-1] of the copy for -1)."""
    k, rows = index.shape
    index = index.contiguous()  # the kernel reads it as contiguous rows
    step = max(1, BLOCK_BYTES // max(k * x.shape[1] * x.element_size(), 1))
    # CPU: torch's gather runs on every core, Warp's on one; reference ops: plain torch
    units = _units(x) if x.is_cuda and not _mode.reference() else 0
    padded = None if units else torch.cat([x, x.new_zeros((1, x.shape[1]))])
    for start in range(0, rows, step):
        stop = min(start + step, rows)
        if units:
            columns = x.new_empty((stop - start, k * x.shape[1]))
            _warp.launch(K.gather_columns, (stop - start, k, units), [_unit_rows(x, units), index, start],
                         [_unit_rows(columns, k * units)], x)
        else:
            taps = index[:, start:stop].T.reshape(-1).long()
            columns = padded.index_select(0, torch.where(taps < 0, x.shape[0], taps))
        yield start, stop, columns.view(stop - start, -1)


def _conv_through(x: Tensor, weight: Tensor, index: Tensor, bias: Tensor | None = None) -> Tensor:
    """out[j] = bias + [x[index[0, j]], ..., x[index[K-1, j]]] @ weight: one gather and one GEMM per block of
    output rows (weight [K * C, Cout]); -1 reads zeros. Fixed block and GEMM shapes: deterministic."""
    out = x.new_empty((index.shape[1], weight.shape[1]))
    for start, stop, columns in _column_blocks(x, index):
        if bias is None:
            torch.mm(columns, weight, out=out[start:stop])
        else:
            torch.addmm(bias, columns, weight, out=out[start:stop])
    return out


def _gather_conv(x: Tensor, weight: Tensor, index: Tensor, bias: Tensor | None = None) -> Tensor:
    """out[j] = bias + sum_k x[index[k, j]] @ weight[k] (weight [K, C, Cout]; -1 reads nothing): the Warp kernel."""
    k, c, cout = weight.shape
    acc = _checks.accumulator_dtype(x.dtype)
    pad = -cout % 4  # 4 output channels per thread (no copy when Cout is a multiple of 4 already)
    padded = lambda t: (torch.nn.functional.pad(t, (0, pad)) if pad else t).contiguous()  # noqa: E731
    w = padded(weight.to(acc))
    b = x.new_zeros(cout + pad, dtype=acc) if bias is None else padded(bias.to(acc))
    out = x.new_empty((index.shape[1], w.shape[2]))
    c4 = w.shape[2] // 4
    # weight rows [K * C, Cout / 4], bias [Cout / 4] and output rows [M_out, Cout / 4] as 4-vectors
    _warp.launch(K.GATHER_CONV[_warp.wp_dtype(x.dtype)], (index.shape[1], c4),
                 [x.contiguous(), _warp.arg(w.view(k * c, c4, 4), 1), _warp.arg(b.view(c4, 4), 1), index.contiguous()],
                 [_warp.arg(out.view(out.shape[0], c4, 4), 1)], x)
    return out[:, :cout].contiguous() if pad else out


def _convolve(x: Tensor, weight: Tensor, index: Tensor, algorithm: str, bias: Tensor | None = None) -> Tensor:
    """out[j] = bias + sum_k x[index[k, j]] @ weight[k] for weight [K, C, Cout], by ``algorithm`` (see sparse_conv)."""
    if algorithm == "fused":
        return _gather_conv(x, weight, index, bias)
    return _conv_through(x, weight.reshape(-1, weight.shape[2]), index, bias)


@_mode.custom_op("attbev::sparse_conv")
def _sparse_conv_op(features: Tensor, weight: Tensor, kmap: Tensor, algorithm: str, bias: Optional[Tensor]) -> Tensor:
    return _convolve(features, weight.permute(1, 2, 0), kmap, algorithm, bias)


@_sparse_conv_op.register_fake
def _(features, weight, kmap, algorithm, bias):
    return features.new_empty((kmap.shape[1], weight.shape[0]))


def transpose_kernel_map(kmap: Tensor, num_inputs: int) -> Tensor:
    """int32 [K, M_in]: the output j that input i reaches through offset k, or -1. For one offset each input
    reaches at most one output, so this scatter has no collisions (deterministic)."""
    tmap = torch.full((kmap.shape[0], num_inputs), -1, dtype=torch.int32, device=kmap.device)
    k, j = (kmap >= 0).nonzero(as_tuple=True)
    tmap[k, kmap[k, j].long()] = j.int()
    return tmap


def _sparse_conv_setup(ctx, inputs, output):
    features, weight, kmap, ctx.algorithm, bias = inputs
    ctx.bias_dtype = None if bias is None else bias.dtype
    ctx.save_for_backward(features, weight, kmap)


def _sparse_conv_backward(ctx, grad_out):
    features, weight, kmap = ctx.saved_tensors
    grad_out = grad_out.to(features.dtype).contiguous()
    # d features: the transposed map gathers output gradients per input (no scatter-add).
    tmap = transpose_kernel_map(kmap, features.shape[0])
    grad_features = _mode.call(_sparse_conv_op, grad_out, weight.permute(2, 1, 0), tmap, ctx.algorithm, None)
    grad_weight = _mode.call(_weight_grad_op, features, grad_out, kmap)
    grad_bias = None if ctx.bias_dtype is None else grad_out.sum(0, dtype=torch.float32).to(ctx.bias_dtype)
    return grad_features, grad_weight.to(weight.dtype), None, None, grad_bias


@_mode.custom_op("attbev::sparse_conv_weight_grad")
def _weight_grad_op(features: Tensor, grad_out: Tensor, kmap: Tensor) -> Tensor:
    """d weight [Cout, K, Cin] of sparse_conv = grad_out^T @ columns, summed over the row blocks in order."""
    k, cin, cout = kmap.shape[0], features.shape[1], grad_out.shape[1]
    grad_weight = features.new_zeros((cout, k * cin))
    for start, stop, columns in _column_blocks(features, kmap):
        grad_weight = grad_weight + grad_out[start:stop].T @ columns
    return grad_weight.view(cout, k, cin)


@_weight_grad_op.register_fake
def _(features, grad_out, kmap):
    return features.new_empty((grad_out.shape[1], kmap.shape[0], features.shape[1]))


_mode.register_autograd(_sparse_conv_op, _sparse_conv_backward, _sparse_conv_setup)


def _groups(counts: List[int]):
    """(k, start, stop) of each offset's slice of the pairs."""
    start = 0
    for k, n in enumerate(counts):
        yield k, start, start + n
        start += n


def _sum_pair_rows(products: Tensor, order: Tensor, starts: Tensor) -> Tensor:
    """[M, C] accumulator-dtype sums of each CSR run of products (the Warp kernel ``sum_pair_rows``)."""
    out = products.new_empty((starts.shape[0] - 1, products.shape[1]), dtype=_checks.accumulator_dtype(products.dtype))
    _warp.launch(K.SUM_PAIR_ROWS[_warp.wp_dtype(products.dtype)], out.shape, [products, order, starts], [out], products)
    return out


def _gather_rows(x: Tensor, index: Tensor) -> Tensor:
    """x[index] for x [M, C] and int64 index [P]: the Warp kernel ``gather_rows`` (16 bytes per thread, any dtype)
    when a row is a whole number of 16-byte units, else ``index_select`` (torch's, at ~1/5 of the H200's bandwidth
    for these rows)."""
    units = _units(x)
    if not units:
        return x.index_select(0, index)
    out = x.new_empty((index.shape[0], x.shape[1]))
    _warp.launch(K.gather_rows, (index.shape[0], units), [_unit_rows(x, units), index.contiguous()],
                 [_unit_rows(out, units)], x)
    return out


def _pairs_conv(x: Tensor, weight: Tensor, targets: Tensor, sources: Tensor, counts: List[int], order: Tensor,
                starts: Tensor) -> Tensor:
    """[M, Cout] = sum over the pairs p of each offset k, k ascending, of x[sources[p]] @ weight[k] into row
    targets[p] (weight [K, Cin, Cout]; order, starts: the pairs' CSR by target), summed in the accumulator
    dtype (half types: each product row is rounded to their dtype first).

    CUDA: one gather of every pair's row, one GEMM per offset into its slice of the products, one ordered
    sum per target (Warp). CPU: per offset a gather, a GEMM and an ``index_add_`` (serial, in pair order:
    the same order), cache-sized and on torch's threads (Warp runs CPU kernels on one thread)."""
    m, acc = starts.shape[0] - 1, _checks.accumulator_dtype(x.dtype)
    if x.device.type == "cpu":
        out = x.new_zeros((m, weight.shape[2]), dtype=acc)
        for k, i, j in _groups(counts):
            if j > i:
                out.index_add_(0, targets[i:j], (x[sources[i:j]] @ weight[k]).to(acc))
        return out.to(x.dtype)
    rows = _gather_rows(x, sources)
    products = rows.new_empty((rows.shape[0], weight.shape[2]))
    for k, i, j in _groups(counts):
        if j > i:
            torch.mm(rows[i:j], weight[k], out=products[i:j])
    del rows
    return _sum_pair_rows(products, order, starts).to(x.dtype)


@_mode.custom_op("attbev::sparse_conv_pairs")
def _sparse_conv_pairs_op(features: Tensor, weight: Tensor, outputs: Tensor, inputs: Tensor, counts: List[int],
                          by_output: Tensor, output_starts: Tensor, by_input: Optional[Tensor],
                          input_starts: Optional[Tensor]) -> Tensor:
    """out[o] = sum over the pairs (o, i) of offset k, k ascending, of features[i] @ weight[:, k].T."""
    with torch.autocast(features.device.type, enabled=False):  # dtypes are settled by sparse_conv; mm(out=) as is
        return _pairs_conv(features, weight.permute(1, 2, 0), outputs, inputs, counts, by_output, output_starts)


@_sparse_conv_pairs_op.register_fake
def _(features, weight, outputs, inputs, counts, by_output, output_starts, by_input, input_starts):
    return features.new_empty((output_starts.shape[0] - 1, weight.shape[0]))


def _pairs_setup(ctx, inputs, output):
    features, weight, outputs, pair_inputs, ctx.counts, _, _, by_input, input_starts = inputs
    if by_input is None:
        by_input, input_starts = _runs(pair_inputs, features.shape[0])
    ctx.save_for_backward(features, weight, outputs, pair_inputs, by_input, input_starts)


def _pairs_backward(ctx, grad_out):
    features, weight, outputs, inputs, by_input, input_starts = ctx.saved_tensors
    grad_out = grad_out.to(features.dtype).contiguous()
    # The same pairs the other way (through the op, so traced graphs stay opaque to the Warp launches):
    # d features[i] = sum over the pairs (o, i) of offset k of grad_out[o] @ weight[:, k], in offset order.
    grad_features = _mode.call(_sparse_conv_pairs_op, grad_out, weight.transpose(0, 2), inputs, outputs, ctx.counts,
                               by_input, input_starts, None, None)
    grad_weight = torch.stack([grad_out[outputs[i:j]].T @ features[inputs[i:j]] for _, i, j in _groups(ctx.counts)], 1)
    return grad_features, grad_weight.to(weight.dtype), None, None, None, None, None, None, None


_mode.register_autograd(_sparse_conv_pairs_op, _pairs_backward, _pairs_setup)
