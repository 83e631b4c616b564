"""CBAM attention pools as fused Warp ops: channel_pool, spatial_pool, cbam_apply (differentiable).

Every op reads ``x [B, C, H, W]`` (any float dtype; float16/bfloat16 are computed in
float32 and returned in their dtype; a non-contiguous or channels-last ``x`` is
copied to contiguous first). Reductions use a fixed order and no float atomics, so
outputs and gradients are bit-identical run to run. A max's gradient goes to one
arg-max element: the lowest index among ties. NaN in ``x`` propagates (a NaN is the
max, as in ``torch.amax``).
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Tuple

import torch
from torch import Tensor

from attbev_warp.kernels import cbam as K
from attbev_warp.ops import _checks, _warp

MAX_LANES = 256  # partial sums per (b, c) row in the first pass of an H*W reduction


class ChannelPool(NamedTuple):
    """Result of :func:`channel_pool`: avg [B, C] and max [B, C] over H*W."""

    avg: Tensor
    max: Tensor


def _compute_dtype(x: Tensor) -> torch.dtype:
    return x.dtype if x.dtype in (torch.float32, torch.float64) else torch.float32


def _compute(x: Tensor) -> Tensor:
    return x.to(_compute_dtype(x)).contiguous()


def _check_map(x) -> None:
    _checks.tensor("x", x, ndim=4, dtypes=_checks.FLOAT_DTYPES)


def _check_scale(name: str, t, shape: tuple[int, ...], x: Tensor) -> None:
    _checks.tensor(name, t, dtypes=_checks.FLOAT_DTYPES, device=x.device)
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} must have shape {list(shape)} for x of shape {list(x.shape)}, got {list(t.shape)}")


def _lanes(hw: int) -> int:
    return max(1, min(MAX_LANES, hw))


# --- channel_pool -------------------------------------------------------------------------


def channel_pool(x: Tensor) -> ChannelPool:
    """Mean and max of x over H*W per (b, c), in one pass over x. Returns :class:`ChannelPool` in x's dtype."""
    _check_map(x)
    avg, mx, _ = torch.ops.attbev.channel_pool(_compute(x))
    return ChannelPool(avg.to(x.dtype), mx.to(x.dtype))


@torch.library.custom_op("attbev::channel_pool", mutates_args=())
def _channel_pool_op(x: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """(avg [B, C], max [B, C], arg int32 [B, C] = flat pixel index of the max)."""
    b, c, h, w = x.shape
    rows, hw, lanes = b * c, h * w, _lanes(h * w)
    avg, mx = x.new_empty((b, c)), x.new_empty((b, c))
    arg = torch.empty((b, c), dtype=torch.int32, device=x.device)
    if rows == 0:
        return avg, mx, arg
    part_sum, part_max = x.new_empty((rows, lanes)), x.new_empty((rows, lanes))
    part_arg = torch.empty((rows, lanes), dtype=torch.int32, device=x.device)
    wt = _warp.wp_dtype(x.dtype)
    with _warp.stream_scope(x):
        _warp.launch(K.CHANNEL_POOL_PARTIALS[wt], (rows, lanes), [x.view(rows, hw), lanes], [part_sum, part_max, part_arg], x)
        _warp.launch(K.CHANNEL_POOL_FINISH[wt], rows, [part_sum, part_max, part_arg, hw], [avg.view(-1), mx.view(-1), arg.view(-1)], x)
    return avg, mx, arg


@_channel_pool_op.register_fake
def _(x):
    b, c = x.shape[:2]
    return x.new_empty((b, c)), x.new_empty((b, c)), x.new_empty((b, c), dtype=torch.int32)


@torch.library.custom_op("attbev::channel_pool_backward", mutates_args=())
def _channel_pool_backward_op(grad_avg: Tensor, grad_max: Tensor, arg: Tensor, hw: int) -> Tensor:
    b, c = arg.shape
    grad_x = grad_avg.new_empty((b * c, hw))
    with _warp.stream_scope(grad_avg):
        _warp.launch(
            K.CHANNEL_POOL_BACKWARD[_warp.wp_dtype(grad_avg.dtype)],
            (b * c, hw),
            [grad_avg.contiguous().view(-1), grad_max.contiguous().view(-1), arg.view(-1)],
            [grad_x],
            grad_avg,
        )
    return grad_x.view(b, c, hw)


@_channel_pool_backward_op.register_fake
def _(grad_avg, grad_max, arg, hw):
    return grad_avg.new_empty((arg.shape[0], arg.shape[1], hw))


def _channel_pool_setup(ctx, inputs, output):
    ctx.save_for_backward(output[2])
    ctx.shape = inputs[0].shape


def _channel_pool_backward(ctx, grad_avg, grad_max, _grad_arg):
    (arg,) = ctx.saved_tensors
    b, c, h, w = ctx.shape
    return torch.ops.attbev.channel_pool_backward(grad_avg, grad_max, arg, h * w).view(b, c, h, w)


_channel_pool_op.register_autograd(_channel_pool_backward, setup_context=_channel_pool_setup)


def channel_pool_reference(x: Tensor) -> ChannelPool:
    """``x.mean((2, 3))`` and ``x.amax((2, 3))``. For tests and benchmarks."""
    return ChannelPool(x.mean(dim=(2, 3)), x.amax(dim=(2, 3)))


# --- spatial_pool -------------------------------------------------------------------------


def spatial_pool(x: Tensor, channel_scale: Optional[Tensor] = None) -> Tensor:
    """[B, 2, H, W]: mean (channel 0) and max (channel 1) over C of x * channel_scale, never materialising the product.

    channel_scale: [B, C] or None (1). Differentiable in x and channel_scale.
    """
    _check_map(x)
    if channel_scale is not None:
        _check_scale("channel_scale", channel_scale, tuple(x.shape[:2]), x)
        channel_scale = channel_scale.to(_compute_dtype(x)).contiguous()
    out, _ = torch.ops.attbev.spatial_pool(_compute(x), channel_scale)
    return out.to(x.dtype)


def _no_scale(x: Tensor) -> Tensor:
    return x.new_empty((0, x.shape[1]))


@torch.library.custom_op("attbev::spatial_pool", mutates_args=())
def _spatial_pool_op(x: Tensor, channel_scale: Optional[Tensor]) -> Tuple[Tensor, Tensor]:
    """(out [B, 2, H, W], arg int32 [B, H, W] = channel of the max)."""
    b, c, h, w = x.shape
    out = x.new_empty((b, 2, h, w))
    arg = torch.empty((b, h, w), dtype=torch.int32, device=x.device)
    scale = _no_scale(x) if channel_scale is None else channel_scale
    with _warp.stream_scope(x):
        _warp.launch(
            K.SPATIAL_POOL_FORWARD[_warp.wp_dtype(x.dtype)],
            (b, h * w),
            [x.view(b, c, h * w), scale],
            [out.view(b, 2, h * w), arg.view(b, h * w)],
            x,
        )
    return out, arg


@_spatial_pool_op.register_fake
def _(x, channel_scale):
    b, _, h, w = x.shape
    return x.new_empty((b, 2, h, w)), x.new_empty((b, h, w), dtype=torch.int32)


@torch.library.custom_op("attbev::spatial_pool_backward", mutates_args=())
def _spatial_pool_backward_op(
    grad_out: Tensor, x: Tensor, channel_scale: Optional[Tensor], arg: Tensor
) -> Tuple[Tensor, Tensor]:
    """(grad_x [B, C, H, W], grad_scale [B, C], or [0, C] when there is no scale)."""
    b, c, h, w = x.shape
    hw, lanes = h * w, _lanes(h * w)
    g = grad_out.contiguous().view(b, 2, hw)
    scale = _no_scale(x) if channel_scale is None else channel_scale
    grad_x = torch.empty_like(x)
    grad_scale = x.new_empty((0 if channel_scale is None else b, c))
    wt = _warp.wp_dtype(x.dtype)
    with _warp.stream_scope(x):
        _warp.launch(K.SPATIAL_POOL_BACKWARD_X[wt], (b, c, hw), [g, scale, arg.view(b, hw)], [grad_x.view(b, c, hw)], x)
        if channel_scale is not None:
            part = x.new_empty((b, c, lanes))
            _warp.launch(
                K.SPATIAL_SCALE_GRAD_PARTIALS[wt], (b, c, lanes), [x.view(b, c, hw), g, arg.view(b, hw), lanes], [part], x
            )
            _warp.launch(K.SUM_LANES[wt], (b, c), [part], [grad_scale], x)
    return grad_x, grad_scale


@_spatial_pool_backward_op.register_fake
def _(grad_out, x, channel_scale, arg):
    return torch.empty_like(x), x.new_empty((0 if channel_scale is None else x.shape[0], x.shape[1]))


def _spatial_pool_setup(ctx, inputs, output):
    x, channel_scale = inputs
    ctx.has_scale = channel_scale is not None
    ctx.save_for_backward(x, channel_scale if ctx.has_scale else None, output[1])


def _spatial_pool_backward(ctx, grad_out, _grad_arg):
    x, channel_scale, arg = ctx.saved_tensors
    grad_x, grad_scale = torch.ops.attbev.spatial_pool_backward(grad_out, x, channel_scale, arg)
    return grad_x, grad_scale if ctx.has_scale else None


_spatial_pool_op.register_autograd(_spatial_pool_backward, setup_context=_spatial_pool_setup)


def spatial_pool_reference(x: Tensor, channel_scale: Optional[Tensor] = None) -> Tensor:
    """``cat([mean_c(x * s), max_c(x * s)])`` with the product materialised. For tests and benchmarks."""
    y = x if channel_scale is None else x * channel_scale[:, :, None, None]
    return torch.cat([y.mean(dim=1, keepdim=True), y.amax(dim=1, keepdim=True)], dim=1)


# --- cbam_apply ---------------------------------------------------------------------------


def cbam_apply(x: Tensor, channel_scale: Tensor, spatial_scale: Tensor) -> Tensor:
    """x * channel_scale[:, :, None, None] * spatial_scale in one pass over x (x's dtype, contiguous).

    channel_scale: [B, C]; spatial_scale: [B, 1, H, W]. Differentiable in all three.
    """
    _check_map(x)
    b, c, h, w = x.shape
    _check_scale("channel_scale", channel_scale, (b, c), x)
    _check_scale("spatial_scale", spatial_scale, (b, 1, h, w), x)
    dt = _compute_dtype(x)
    cs, ss = channel_scale.to(dt).contiguous(), spatial_scale.to(dt).contiguous()
    return torch.ops.attbev.cbam_apply(_compute(x), cs, ss).to(x.dtype)


@torch.library.custom_op("attbev::cbam_apply", mutates_args=())
def _cbam_apply_op(x: Tensor, channel_scale: Tensor, spatial_scale: Tensor) -> Tensor:
    b, c, h, w = x.shape
    out = torch.empty_like(x)
    with _warp.stream_scope(x):
        _warp.launch(
            K.CBAM_APPLY_FORWARD[_warp.wp_dtype(x.dtype)],
            (b, c, h * w),
            [x.view(b, c, h * w), channel_scale, spatial_scale.view(b, h * w)],
            [out.view(b, c, h * w)],
            x,
        )
    return out


@_cbam_apply_op.register_fake
def _(x, channel_scale, spatial_scale):
    return torch.empty_like(x)


@torch.library.custom_op("attbev::cbam_apply_backward", mutates_args=())
def _cbam_apply_backward_op(
    grad_y: Tensor, x: Tensor, channel_scale: Tensor, spatial_scale: Tensor
) -> Tuple[Tensor, Tensor, Tensor]:
    b, c, h, w = x.shape
    hw, lanes = h * w, _lanes(h * w)
    g = grad_y.contiguous().view(b, c, hw)
    xv, ss = x.view(b, c, hw), spatial_scale.view(b, hw)
    grad_x = torch.empty_like(x)
    grad_cs = x.new_empty((b, c))
    grad_ss = x.new_empty((b, 1, h, w))
    part = x.new_empty((b, c, lanes))
    wt = _warp.wp_dtype(x.dtype)
    with _warp.stream_scope(x):
        _warp.launch(K.CBAM_APPLY_FORWARD[wt], (b, c, hw), [g, channel_scale, ss], [grad_x.view(b, c, hw)], x)
        _warp.launch(K.APPLY_CHANNEL_GRAD_PARTIALS[wt], (b, c, lanes), [g, xv, ss, lanes], [part], x)
        _warp.launch(K.SUM_LANES[wt], (b, c), [part], [grad_cs], x)
        _warp.launch(K.APPLY_SPATIAL_GRAD[wt], (b, hw), [g, xv, channel_scale], [grad_ss.view(b, hw)], x)
    return grad_x, grad_cs, grad_ss


@_cbam_apply_backward_op.register_fake
def _(grad_y, x, channel_scale, spatial_scale):
    return torch.empty_like(x), torch.empty_like(channel_scale), torch.empty_like(spatial_scale)


def _cbam_apply_setup(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _cbam_apply_backward(ctx, grad_y):
    return torch.ops.attbev.cbam_apply_backward(grad_y, *ctx.saved_tensors)


_cbam_apply_op.register_autograd(_cbam_apply_backward, setup_context=_cbam_apply_setup)


def cbam_apply_reference(x: Tensor, channel_scale: Tensor, spatial_scale: Tensor) -> Tensor:
    """``x * channel_scale[:, :, None, None] * spatial_scale``. For tests and benchmarks."""
    return x * channel_scale[:, :, None, None] * spatial_scale
