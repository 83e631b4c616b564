"""Per-voxel reduction of point features (mmcv's ``dynamic_scatter`` core), differentiable.

The forward sorts the points by voxel (stable radix sort) and reduces each
(voxel, channel) in one thread, in input order: no float atomics, so outputs and
gradients are bit-identical run to run on every device. The backward kernels are
written out (Warp's auto-adjoint puts a max's gradient on the wrong element).
"""

from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

from attbev_warp.kernels import voxel as K
from attbev_warp.ops import _checks, _mode, _warp

REDUCE_MODES = {"sum": K.REDUCE_SUM, "mean": K.REDUCE_MEAN, "max": K.REDUCE_MAX}
_NATIVE = (torch.float32, torch.float64)


def dynamic_scatter(features: Tensor, point2voxel: Tensor, num_voxels: int, reduce: str = "mean") -> Tensor:
    """Reduce point features into their voxels.

    Args:
        features: [N, C] float16/bfloat16/float32/float64 (any strides). Half
            types are reduced in float32 and returned in their own dtype. Not modified.
        point2voxel: [N] int32/int64 voxel id of each point (e.g.
            :func:`attbev_warp.ops.voxelize`'s); points with an id outside
            ``[0, num_voxels)`` (-1: dropped) take no part.
        num_voxels: M, the number of output rows.
        reduce: "mean" (default), "sum" or "max".

    Returns:
        [M, C] in features' dtype. A voxel with no points is 0 for every reduction.

    Gradient: to ``features`` only. mean: the voxel's gradient / its point count;
    sum: the voxel's gradient; max: all of it to the arg-max point, which on ties
    is the lowest point index (NaN propagates: the first NaN is the max).
    """
    if _mode.reference():
        return dynamic_scatter_reference(features, point2voxel, num_voxels, reduce)
    _checks.tensor("features", features, ndim=2, dtypes=_checks.FLOAT_DTYPES)
    _checks.tensor("point2voxel", point2voxel, ndim=1, dtypes=(torch.int32, torch.int64), device=features.device)
    if point2voxel.shape[0] != features.shape[0]:
        raise ValueError(
            f"point2voxel must be [N] with N = features.shape[0] = {features.shape[0]}, got {tuple(point2voxel.shape)}"
        )
    if not torch.compiler.is_compiling():  # traced, num_voxels is a symbolic size (e.g. of voxelize's M)
        _checks.positive_int("num_voxels", num_voxels, allow_zero=True)
    if reduce not in REDUCE_MODES:
        raise ValueError(f"reduce must be one of {sorted(REDUCE_MODES)}, got {reduce!r}")
    x = features if features.dtype in _NATIVE else features.float()
    out = _mode.call(_dynamic_scatter_op, x, point2voxel.long(), num_voxels, reduce)[0]
    return out.to(features.dtype)


@_mode.custom_op("attbev::dynamic_scatter")
def _dynamic_scatter_op(
    features: Tensor, point2voxel: Tensor, num_voxels: int, reduce: str
) -> Tuple[Tensor, Tensor, Tensor]:
    """Returns (out [M, C], bounds int32 [2, M] = each voxel's [start, end) in sorted
    order, argmax int32 [M, C] for "max" or [0, C] otherwise); the last two feed the backward."""
    n, c, dev = features.shape[0], features.shape[1], features.device
    out = features.new_zeros((num_voxels, c))
    bounds = torch.zeros((2, num_voxels), dtype=torch.int32, device=dev)
    argmax = torch.full((num_voxels if reduce == "max" else 0, c), -1, dtype=torch.int32, device=dev)
    if n == 0 or num_voxels == 0:
        return out, bounds, argmax
    keys = torch.empty(2 * n, dtype=torch.int32, device=dev)  # 2n: the sort's scratch half
    order = torch.empty(2 * n, dtype=torch.int32, device=dev)
    _warp.launch(K.segment_sort_keys, n, [point2voxel, num_voxels], [keys, order], features)
    _warp.radix_sort_pairs(keys, order, n, num_voxels.bit_length())
    _warp.launch(K.segment_bounds, n, [keys, n, num_voxels], [bounds], features)
    _warp.launch(
        K.SEGMENT_REDUCE[_warp.wp_dtype(features.dtype)],
        (num_voxels, c),
        [features, order, bounds, REDUCE_MODES[reduce]],
        [out, argmax],
        features,
    )
    return out, bounds, argmax


@_dynamic_scatter_op.register_fake
def _(features, point2voxel, num_voxels, reduce):
    c = features.shape[1]
    return (
        features.new_empty((num_voxels, c)),
        features.new_empty((2, num_voxels), dtype=torch.int32),
        features.new_empty((num_voxels if reduce == "max" else 0, c), dtype=torch.int32),
    )


@_mode.custom_op("attbev::dynamic_scatter_backward")
def _dynamic_scatter_backward_op(
    grad_out: Tensor, point2voxel: Tensor, bounds: Tensor, argmax: Tensor, reduce: str
) -> Tensor:
    n, c = point2voxel.shape[0], grad_out.shape[1]
    grad_features = grad_out.new_zeros((n, c))
    if n == 0 or grad_out.shape[0] == 0:
        return grad_features
    _warp.launch(
        K.SEGMENT_REDUCE_BACKWARD[_warp.wp_dtype(grad_out.dtype)],
        (n, c),
        [grad_out, point2voxel, bounds, argmax, REDUCE_MODES[reduce]],
        [grad_features],
        grad_out,
    )
    return grad_features


@_dynamic_scatter_backward_op.register_fake
def _(grad_out, point2voxel, bounds, argmax, reduce):
    return grad_out.new_empty((point2voxel.shape[0], grad_out.shape[1]))


def _setup_context(ctx, inputs, output):
    _, point2voxel, _, reduce = inputs
    _, bounds, argmax = output
    ctx.save_for_backward(point2voxel, bounds, argmax)
    ctx.reduce = reduce


def _backward(ctx, grad_out, _grad_bounds, _grad_argmax):
    point2voxel, bounds, argmax = ctx.saved_tensors
    grad = _mode.call(_dynamic_scatter_backward_op, grad_out, point2voxel, bounds, argmax, ctx.reduce)
    return grad, None, None, None


_mode.register_autograd(_dynamic_scatter_op, _backward, _setup_context)


def dynamic_scatter_reference(features: Tensor, point2voxel: Tensor, num_voxels: int, reduce: str = "mean") -> Tensor:
    """Pure-torch :func:`dynamic_scatter` (``index_add`` / ``scatter_reduce``). For tests and benchmarks.

    Its max gradient is torch's: shared evenly among tied maxima (ours goes to the lowest index).
    """
    kept = (point2voxel >= 0) & (point2voxel < num_voxels)
    idx, x = point2voxel[kept].long(), features[kept]
    out = features.new_zeros((num_voxels, features.shape[1]))
    if reduce == "max":
        return out.scatter_reduce(0, idx[:, None].expand_as(x), x, "amax", include_self=False)
    out = out.index_add(0, idx, x)
    if reduce == "mean":
        count = torch.zeros(num_voxels, dtype=features.dtype, device=features.device).index_add(
            0, idx, torch.ones_like(idx, dtype=features.dtype)
        )
        out = out / count.clamp(min=1)[:, None]
    return out
