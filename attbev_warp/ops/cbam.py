"""CBAM attention pools as fused Warp ops: channel_pool, spatial_pool, spatial_attention, cbam_apply (differentiable).

Every op reads ``x [B, C, H, W]`` in its own dtype (float16/bfloat16 are read as they
are and accumulated in float32; results come back in x's dtype; a non-contiguous or
channels-last ``x`` is copied to contiguous first). Reductions use a fixed order and no float atomics, so
outputs and gradients are bit-identical run to run. A max's gradient goes to one
arg-max element: the lowest index among ties. NaN in ``x`` propagates (a NaN is the
max, as in ``torch.amax``).
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Sequence, Tuple

import torch
from torch import Tensor

from attbev_warp.kernels import cbam as K
from attbev_warp.ops import _checks, _mode, _warp

THREADS = 1 << 18  # threads a first reduction pass aims for (an H100 keeps 270k resident)
MAX_LANES = 1024  # partials per row in the first pass of an H*W reduction
MAX_GROUPS = 32  # channel groups per pixel in the first pass of a reduction over C


class ChannelPool(NamedTuple):
    """Result of :func:`channel_pool`: avg [B, C] and max [B, C] over H*W."""

    avg: Tensor
    max: Tensor


def _check_map(x) -> None:
    _checks.tensor("x", x, ndim=4, dtypes=_checks.FLOAT_DTYPES)
    if 0 in x.shape[1:]:  # a mean or max over nothing (B = 0 is fine: an empty batch)
        raise ValueError(f"x must be [B, C, H, W] with C, H, W >= 1, got shape {list(x.shape)}")


def _check_scale(name: str, t, shape: tuple[int, ...], x: Tensor) -> None:
    _checks.tensor(name, t, dtypes=_checks.FLOAT_DTYPES, device=x.device)
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} must have shape {list(shape)} for x of shape {list(x.shape)}, got {list(t.shape)}")


def _lanes(rows: int, n: int) -> int:
    """Partials per row for a reduction of rows x n: enough threads in total, at most n per row."""
    return max(1, min(n, MAX_LANES, max(32, THREADS // max(rows, 1))))


def _groups(batch: int, channels: int, pixels: int) -> tuple[int, int]:
    """(groups, channels per group) for a reduction over C at each of batch x pixels."""
    size = -(-channels // max(1, min(channels, MAX_GROUPS, THREADS // max(batch * pixels, 1))))
    return -(-channels // size), size


def _sum_rows(part: Tensor, like: Tensor) -> Tensor:
    """[R, L] lane partials -> [R], in lane order: by a warp a row on CUDA, a thread a row on the CPU."""
    wt = _warp.wp_dtype(like.dtype)
    out = part.new_empty(part.shape[0])
    if like.is_cuda:
        _warp.launch(K.SUM_LANES_WARP[wt], (part.shape[0], 32), [part], [out], like)
    else:
        _warp.launch(K.SUM_LANES[wt], part.shape[0], [part], [out], like)
    return out


def _quads(hw: int) -> int:
    """4-pixel vectors a row of hw pixels takes (the kernels that move 4 pixels a thread)."""
    return -(-hw // 4)


def _from_rows(rows: Tensor, shape: Sequence[int]) -> Tensor:
    """[B * C * quads, 4] rows of 4-pixel vectors -> [B, C, H, W]: a view when H*W % 4 == 0, else a copy out of
    the padding."""
    b, c, h, w = shape
    return rows.view(b, c, h, w) if h * w % 4 == 0 else rows.view(b, c, -1)[..., :h * w].contiguous().view(b, c, h, w)


# --- channel_pool -------------------------------------------------------------------------


def channel_pool(x: Tensor) -> ChannelPool:
    """Mean and max of x over H*W per (b, c), in one pass over x. Returns :class:`ChannelPool` in x's dtype."""
    if _mode.reference():
        return channel_pool_reference(x)
    _check_map(x)
    avg, mx, _ = _mode.call(_channel_pool_op, x.contiguous())
    return ChannelPool(avg, mx)


@_mode.custom_op("attbev::channel_pool")
def _channel_pool_op(x: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """(avg [B, C], max [B, C], arg int32 [B, C] = flat pixel index of the max)."""
    b, c, h, w = x.shape
    rows, hw = b * c, h * w
    lanes = _lanes(rows, hw)
    avg, mx = x.new_empty((b, c)), x.new_empty((b, c))
    arg = torch.empty((b, c), dtype=torch.int32, device=x.device)
    if rows == 0:
        return avg, mx, arg

    def partials(n):  # (sum, max, arg-max) per (row, lane)
        acc = dict(dtype=_checks.accumulator_dtype(x.dtype), device=x.device)
        return torch.empty((rows, n), **acc), torch.empty((rows, n), **acc), torch.empty((rows, n), dtype=torch.int32, device=x.device)

    wt = _warp.wp_dtype(x.dtype)
    part = partials(lanes)
    _warp.launch(K.CHANNEL_POOL_PARTIALS[wt], (rows, lanes), [x.view(rows, hw), lanes], list(part), x)
    results = [avg.view(-1), mx.view(-1), arg.view(-1)]
    if x.is_cuda:  # a warp a row
        _warp.launch(K.CHANNEL_POOL_FINISH_WARP[wt], (rows, 32), [*part, hw], results, x)
    else:
        _warp.launch(K.CHANNEL_POOL_FINISH[wt], rows, [*part, hw], results, x)
    return avg, mx, arg


@_channel_pool_op.register_fake
def _(x):
    b, c = x.shape[:2]
    return x.new_empty((b, c)), x.new_empty((b, c)), x.new_empty((b, c), dtype=torch.int32)


@_mode.custom_op("attbev::channel_pool_backward")
def _channel_pool_backward_op(grad_avg: Tensor, grad_max: Tensor, arg: Tensor, hw: int) -> Tensor:
    b, c = arg.shape
    quads = _quads(hw)
    rows = grad_avg.new_empty((b * c * quads, 4))
    acc = _checks.accumulator_dtype(grad_avg.dtype)
    _warp.launch(
        K.CHANNEL_POOL_BACKWARD[_warp.wp_dtype(grad_avg.dtype)],
        (b * c, quads),
        [grad_avg.to(acc).contiguous().view(-1), grad_max.to(acc).contiguous().view(-1), arg.view(-1), hw, quads],
        [_warp.arg(rows, 1)],
        grad_avg,
    )
    return _from_rows(rows, (b, c, 1, hw)).view(b, c, hw)


@_channel_pool_backward_op.register_fake
def _(grad_avg, grad_max, arg, hw):
    return grad_avg.new_empty((arg.shape[0], arg.shape[1], hw))


def _channel_pool_setup(ctx, inputs, output):
    ctx.save_for_backward(output[2])
    ctx.shape = inputs[0].shape


def _channel_pool_backward(ctx, grad_avg, grad_max, _grad_arg):
    (arg,) = ctx.saved_tensors
    b, c, h, w = ctx.shape
    return _mode.call(_channel_pool_backward_op, grad_avg, grad_max, arg, h * w).view(b, c, h, w)


_mode.register_autograd(_channel_pool_op, _channel_pool_backward, _channel_pool_setup)


def channel_pool_reference(x: Tensor) -> ChannelPool:
    """``x.mean((2, 3))`` and ``x.amax((2, 3))``. For tests and benchmarks."""
    return ChannelPool(x.mean(dim=(2, 3)), x.amax(dim=(2, 3)))


# --- spatial_pool -------------------------------------------------------------------------


def spatial_pool(x: Tensor, channel_scale: Optional[Tensor] = None) -> Tensor:
    """[B, 2, H, W]: mean (channel 0) and max (channel 1) over C of x * channel_scale, never materialising the product.

    channel_scale: [B, C] or None (1); the product is taken in float32 for half x. Differentiable
    in x and channel_scale. Returns x's dtype.
    """
    if _mode.reference():
        return spatial_pool_reference(x, channel_scale)
    _check_map(x)
    if channel_scale is not None:
        _check_scale("channel_scale", channel_scale, tuple(x.shape[:2]), x)
        channel_scale = channel_scale.to(_checks.accumulator_dtype(x.dtype)).contiguous()
    out, _ = _mode.call(_spatial_pool_op, x.contiguous(), channel_scale)
    return out


def _no_scale(x: Tensor) -> Tensor:
    return torch.empty((0, x.shape[1]), dtype=_checks.accumulator_dtype(x.dtype), device=x.device)


@_mode.custom_op("attbev::spatial_pool")
def _spatial_pool_op(x: Tensor, channel_scale: Optional[Tensor]) -> Tuple[Tensor, Tensor]:
    """(out [B, 2, H, W], arg int32 [B, H, W] = channel of the max)."""
    b, c, h, w = x.shape
    hw = h * w
    out = x.new_empty((b, 2, h, w))
    arg = torch.empty((b, h, w), dtype=torch.int32, device=x.device)
    if c == 0:
        return out, arg
    scale = _no_scale(x) if channel_scale is None else channel_scale
    groups, size = _groups(b, c, hw)
    acc = dict(dtype=_checks.accumulator_dtype(x.dtype), device=x.device)
    part = (torch.empty((b, groups, hw), **acc), torch.empty((b, groups, hw), **acc),
            torch.empty((b, groups, hw), dtype=torch.int32, device=x.device))
    wt = _warp.wp_dtype(x.dtype)
    _warp.launch(K.SPATIAL_POOL_PARTIALS[wt], (b, groups, hw), [x.view(b, c, hw), scale, size], list(part), x)
    _warp.launch(K.SPATIAL_POOL_FINISH[wt], (b, hw), [*part, c], [out.view(b, 2, hw), arg.view(b, hw)], x)
    return out, arg


@_spatial_pool_op.register_fake
def _(x, channel_scale):
    b, _, h, w = x.shape
    return x.new_empty((b, 2, h, w)), x.new_empty((b, h, w), dtype=torch.int32)


@_mode.custom_op("attbev::spatial_pool_backward")
def _spatial_pool_backward_op(
    grad_out: Tensor, x: Tensor, channel_scale: Optional[Tensor], arg: Tensor
) -> Tuple[Tensor, Tensor]:
    """(grad_x [B, C, H, W], grad_scale [B, C], or [0, C] when there is no scale)."""
    b, c, h, w = x.shape
    hw = h * w
    g = grad_out.to(x.dtype).contiguous().view(-1)
    scale = _no_scale(x) if channel_scale is None else channel_scale
    grad_scale = torch.empty((0 if channel_scale is None else b, c), dtype=_checks.accumulator_dtype(x.dtype), device=x.device)
    wt = _warp.wp_dtype(x.dtype)
    quads = _quads(hw)
    g_rows, arg_rows = _warp.vec4_rows(g, hw), _warp.vec4_rows(arg, hw)  # held until launched
    rows = x.new_empty((b * c * quads, 4))
    _warp.launch(K.SPATIAL_POOL_BACKWARD_X[wt], (b * c, quads),
                 [_warp.arg(g_rows, 1), scale.view(-1), _warp.arg(arg_rows, 1), c, quads], [_warp.arg(rows, 1)], x)
    grad_x = _from_rows(rows, x.shape)
    if channel_scale is not None and x.numel():
        lanes = _lanes(b * c, hw)
        part = torch.empty((b * c, lanes), dtype=_checks.accumulator_dtype(x.dtype), device=x.device)
        _warp.launch(
            K.SPATIAL_SCALE_GRAD_PARTIALS[wt], (b * c, lanes), [x.view(-1), g, arg.view(-1), c, hw, lanes], [part], x
        )
        grad_scale = _sum_rows(part, x).view(b, c)
    return grad_x, grad_scale


@_spatial_pool_backward_op.register_fake
def _(grad_out, x, channel_scale, arg):
    shape = (0 if channel_scale is None else x.shape[0], x.shape[1])
    return torch.empty_like(x), x.new_empty(shape, dtype=_checks.accumulator_dtype(x.dtype))


def _spatial_pool_setup(ctx, inputs, output):
    x, channel_scale = inputs
    ctx.has_scale = channel_scale is not None
    ctx.save_for_backward(x, channel_scale if ctx.has_scale else None, output[1])


def _spatial_pool_backward(ctx, grad_out, _grad_arg):
    x, channel_scale, arg = ctx.saved_tensors
    grad_x, grad_scale = _mode.call(_spatial_pool_backward_op, grad_out, x, channel_scale, arg)
    return grad_x, grad_scale if ctx.has_scale else None


_mode.register_autograd(_spatial_pool_op, _spatial_pool_backward, _spatial_pool_setup)


def spatial_pool_reference(x: Tensor, channel_scale: Optional[Tensor] = None) -> Tensor:
    """``cat([mean_c(x * s), max_c(x * s)])`` with the product materialised. For tests and benchmarks."""
    y = x if channel_scale is None else x * channel_scale[:, :, None, None]
    return torch.cat([y.mean(dim=1, keepdim=True), y.amax(dim=1, keepdim=True)], dim=1)


# --- spatial_attention --------------------------------------------------------------------


def spatial_attention(pooled: Tensor, weight: Tensor, bias: Optional[Tensor] = None) -> Tensor:
    """``sigmoid(conv2d(pooled, weight, bias, padding=k // 2))``: CBAM's spatial attention map in one pass.

    pooled: [B, 2, H, W] (:func:`spatial_pool`'s mean and max); weight: [1, 2, k, k] with k odd; bias: [1] or
    None. Returns [B, 1, H, W] in pooled's dtype; summed in float32 for half pooled (float64 for float64), in a
    fixed order (a Warp kernel on CUDA, torch's convolution on the CPU). Fold an eval-mode BatchNorm that follows
    the convolution into weight and bias first (:class:`attbev_warp.nn.CBAM` does). Differentiable in all three
    (the backward is torch's convolution gradients)."""
    if _mode.reference():
        return spatial_attention_reference(pooled, weight, bias)
    _checks.tensor("pooled", pooled, ndim=4, dtypes=_checks.FLOAT_DTYPES)
    if pooled.shape[1] != 2 or 0 in pooled.shape[2:]:
        raise ValueError(f"pooled must be [B, 2, H, W] with H, W >= 1, got shape {list(pooled.shape)}")
    _checks.tensor("weight", weight, ndim=4, dtypes=_checks.FLOAT_DTYPES, device=pooled.device)
    k = weight.shape[-1]
    if tuple(weight.shape[:3]) != (1, 2, k) or k % 2 == 0:
        raise ValueError(f"weight must be [1, 2, k, k] with k odd, got shape {list(weight.shape)}")
    if bias is not None:
        _checks.tensor("bias", bias, dtypes=_checks.FLOAT_DTYPES, device=pooled.device)
        if tuple(bias.shape) != (1,):
            raise ValueError(f"bias must have shape [1], got {list(bias.shape)}")
    acc = _checks.accumulator_dtype(pooled.dtype)
    return _mode.call(_spatial_attention_op, pooled.contiguous(), weight.to(acc).contiguous(),
                      None if bias is None else bias.to(acc).contiguous())


@_mode.custom_op("attbev::spatial_attention")
def _spatial_attention_op(pooled: Tensor, weight: Tensor, bias: Optional[Tensor]) -> Tensor:
    # The kernel is CUDA's (half-warp shuffles). On the CPU torch's convolution, multithreaded, ran 11x faster than a
    # Warp thread a pixel on the 2-core CI machine.
    if not pooled.is_cuda:
        return spatial_attention_reference(pooled.to(weight.dtype), weight, bias).to(pooled.dtype)
    b, _, h, w = pooled.shape
    out = pooled.new_empty((b, 1, h, w))
    biases = weight.new_empty(0) if bias is None else bias
    _warp.launch(K.SPATIAL_ATTENTION_FORWARD[_warp.wp_dtype(pooled.dtype)], (b, h, w, 16),
                 [pooled.view(-1), weight.view(-1), biases, h, w, weight.shape[-1]], [out.view(-1)], pooled)
    return out


@_spatial_attention_op.register_fake
def _(pooled, weight, bias):
    b, _, h, w = pooled.shape
    return pooled.new_empty((b, 1, h, w))


def _spatial_attention_setup(ctx, inputs, output):
    ctx.has_bias = inputs[2] is not None
    ctx.save_for_backward(inputs[0], inputs[1], output)


def _spatial_attention_backward(ctx, grad_out):
    pooled, weight, out = ctx.saved_tensors
    s = out.to(weight.dtype)
    grad = grad_out.to(weight.dtype) * s * (1 - s)  # through the sigmoid, in the accumulator dtype
    pad = weight.shape[-1] // 2
    grad_pooled = torch.nn.grad.conv2d_input(pooled.shape, weight, grad, padding=pad).to(pooled.dtype)
    grad_weight = torch.nn.grad.conv2d_weight(pooled.to(weight.dtype), weight.shape, grad, padding=pad)
    return grad_pooled, grad_weight, grad.sum().view(1) if ctx.has_bias else None


_mode.register_autograd(_spatial_attention_op, _spatial_attention_backward, _spatial_attention_setup)


def spatial_attention_reference(pooled: Tensor, weight: Tensor, bias: Optional[Tensor] = None) -> Tensor:
    """``torch.sigmoid(F.conv2d(pooled, weight, bias, padding=k // 2))``. For tests and benchmarks."""
    return torch.sigmoid(torch.nn.functional.conv2d(pooled, weight.to(pooled.dtype),
                                                    None if bias is None else bias.to(pooled.dtype),
                                                    padding=weight.shape[-1] // 2))


# --- cbam_apply ---------------------------------------------------------------------------


def cbam_apply(x: Tensor, channel_scale: Tensor, spatial_scale: Tensor) -> Tensor:
    """x * channel_scale[:, :, None, None] * spatial_scale in one pass over x (x's dtype, contiguous).

    channel_scale: [B, C]; spatial_scale: [B, 1, H, W] (multiplied in float32 for half x).
    Differentiable in all three.
    """
    if _mode.reference():
        return cbam_apply_reference(x, channel_scale, spatial_scale)
    _check_map(x)
    b, c, h, w = x.shape
    _check_scale("channel_scale", channel_scale, (b, c), x)
    _check_scale("spatial_scale", spatial_scale, (b, 1, h, w), x)
    acc = _checks.accumulator_dtype(x.dtype)
    cs, ss = channel_scale.to(acc).contiguous(), spatial_scale.to(acc).contiguous()
    return _mode.call(_cbam_apply_op, x.contiguous(), cs, ss)


def _apply(source: Tensor, channel_scale: Tensor, spatial_scale: Tensor) -> Tensor:
    """source * channel_scale * spatial_scale, 4 pixels a thread (the forward, and the x-gradient): rows of H*W
    pixels padded to a multiple of 4 by a copy when they are not one (then the result is copied out of the padding)."""
    b, c, h, w = source.shape
    hw = h * w
    rows, scales = _warp.vec4_rows(source, hw), _warp.vec4_rows(spatial_scale, hw)  # held until launched
    quads = _quads(hw)
    out = torch.empty_like(rows)
    _warp.launch(K.CBAM_APPLY_FORWARD[_warp.wp_dtype(source.dtype)], (b * c, quads),
                 [_warp.arg(rows, 1), channel_scale.view(-1), _warp.arg(scales, 1), c, quads], [_warp.arg(out, 1)],
                 source)
    return _from_rows(out, source.shape)


@_mode.custom_op("attbev::cbam_apply")
def _cbam_apply_op(x: Tensor, channel_scale: Tensor, spatial_scale: Tensor) -> Tensor:
    return _apply(x, channel_scale, spatial_scale)


@_cbam_apply_op.register_fake
def _(x, channel_scale, spatial_scale):
    return torch.empty_like(x)


@_mode.custom_op("attbev::cbam_apply_backward")
def _cbam_apply_backward_op(
    grad_y: Tensor, x: Tensor, channel_scale: Tensor, spatial_scale: Tensor
) -> Tuple[Tensor, Tensor, Tensor]:
    b, c, h, w = x.shape
    hw = h * w
    g = grad_y.to(x.dtype).contiguous()
    grad_cs = torch.zeros_like(channel_scale)
    grad_ss = torch.zeros_like(spatial_scale)
    if x.numel() == 0:
        return torch.empty_like(x), grad_cs, grad_ss
    wt = _warp.wp_dtype(x.dtype)
    lanes = _lanes(b * c, hw)
    groups, size = _groups(b, c, hw)
    part = channel_scale.new_empty((b * c, lanes))
    spatial_part = channel_scale.new_empty((b, groups, hw))
    grad_x = _apply(g, channel_scale, spatial_scale)
    _warp.launch(K.APPLY_CHANNEL_GRAD_PARTIALS[wt], (b * c, lanes), [g.view(b * c, hw), x.view(b * c, hw),
                 spatial_scale.view(b, hw), c, lanes], [part], x)
    grad_cs = _sum_rows(part, x).view(b, c)
    _warp.launch(K.APPLY_SPATIAL_GRAD_PARTIALS[wt], (b, groups, hw), [g.view(b, c, hw), x.view(b, c, hw),
                 channel_scale, size], [spatial_part], x)
    _warp.launch(K.SUM_GROUPS[wt], (b, hw), [spatial_part], [grad_ss.view(b, hw)], x)
    return grad_x, grad_cs, grad_ss


@_cbam_apply_backward_op.register_fake
def _(grad_y, x, channel_scale, spatial_scale):
    return torch.empty_like(x), torch.empty_like(channel_scale), torch.empty_like(spatial_scale)


def _cbam_apply_setup(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _cbam_apply_backward(ctx, grad_y):
    return _mode.call(_cbam_apply_backward_op, grad_y, *ctx.saved_tensors)


_mode.register_autograd(_cbam_apply_op, _cbam_apply_backward, _cbam_apply_setup)


def cbam_apply_reference(x: Tensor, channel_scale: Tensor, spatial_scale: Tensor) -> Tensor:
    """``x * channel_scale[:, :, None, None] * spatial_scale``. For tests and benchmarks."""
    return x * channel_scale[:, :, None, None] * spatial_scale
