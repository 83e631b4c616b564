# SPDX-License-Identifier: Apache-2.0
###########################################################################
# BEV attention pools (CBAM)
#
# Warp kernels of the CBAM ops (torch ops in attbev_warp.ops.cbam) over a
# [B, C, H*W] map:
#   * channel pool: mean and max over H*W per (b, c), in two passes over
#     fixed lanes (no atomics, fixed order: deterministic),
#   * spatial pool: mean and max over C of x * channel_scale per (b, pixel),
#   * cbam_apply: x * channel_scale * spatial_scale,
# and their backward kernels (max gradients go to the saved arg-max).
###########################################################################

from typing import Any

import warp as wp

# Backward kernels are written out; Warp's adjoint would misplace a max's gradient.
wp.set_module_options({"enable_backward": False})


@wp.func
def takes_max(x: Any, best: Any) -> bool:
    """x replaces the running max: larger, or the first NaN (NaN propagates, as torch.amax)."""
    return x > best or (x != x and best == best)


@wp.kernel
def channel_pool_partials(
    x: wp.array2d[Any],
    lanes: int,
    # outputs
    part_sum: wp.array2d[Any],
    part_max: wp.array2d[Any],
    part_arg: wp.array2d[wp.int32],
):
    """Lane l of row r reduces x[r, l], x[r, l + lanes], ...: neighbouring lanes read neighbouring pixels."""
    r, lane = wp.tid()
    n = x.shape[1]
    acc = part_sum.dtype(0.0)
    best = part_max.dtype(-wp.inf)
    arg = int(-1)
    for i in range(lane, n, lanes):
        v = x[r, i]
        acc += v
        if arg < 0 or takes_max(v, best):
            best = v
            arg = i
    part_sum[r, lane] = acc
    part_max[r, lane] = best
    part_arg[r, lane] = arg


@wp.kernel
def channel_pool_finish(
    part_sum: wp.array2d[Any],
    part_max: wp.array2d[Any],
    part_arg: wp.array2d[wp.int32],
    count: int,
    # outputs
    avg: wp.array[Any],
    mx: wp.array[Any],
    arg: wp.array[wp.int32],
):
    """Combine the lanes in lane order; a tie goes to the lowest pixel index."""
    r = wp.tid()
    acc = avg.dtype(0.0)
    best = mx.dtype(-wp.inf)
    best_arg = int(-1)
    for lane in range(part_sum.shape[1]):
        acc += part_sum[r, lane]
        a = part_arg[r, lane]
        if a >= 0:
            v = part_max[r, lane]
            if best_arg < 0 or takes_max(v, best) or (v == best and a < best_arg):
                best = v
                best_arg = a
    avg[r] = acc / avg.dtype(count)
    mx[r] = best
    arg[r] = best_arg


@wp.kernel
def channel_pool_backward(
    grad_avg: wp.array[Any],
    grad_max: wp.array[Any],
    arg: wp.array[wp.int32],
    # outputs
    grad_x: wp.array2d[Any],
):
    r, i = wp.tid()
    g = grad_avg[r] / grad_x.dtype(grad_x.shape[1])
    if i == arg[r]:
        g += grad_max[r]
    grad_x[r, i] = g


@wp.kernel
def spatial_pool_forward(
    x: wp.array3d[Any],
    scale: wp.array2d[Any],
    # outputs
    out: wp.array3d[Any],
    arg: wp.array2d[wp.int32],
):
    """out[b, 0, p] = mean_c, out[b, 1, p] = max_c of x * scale (scale with no rows: 1); arg = channel of the max."""
    b, p = wp.tid()
    channels = x.shape[1]
    acc = out.dtype(0.0)
    best = out.dtype(-wp.inf)
    best_c = int(0)
    for c in range(channels):
        v = x[b, c, p]
        if scale.shape[0] > 0:
            v = v * scale[b, c]
        acc += v
        if c == 0 or takes_max(v, best):
            best = v
            best_c = c
    out[b, 0, p] = acc / out.dtype(channels)
    out[b, 1, p] = best
    arg[b, p] = best_c


@wp.func
def spatial_pool_weight(grad_out: wp.array3d[Any], arg: wp.array2d[wp.int32], b: int, c: int, p: int, channels: int):
    """d(pool output)/d(x * scale)[b, c, p] contracted with grad_out."""
    g = grad_out[b, 0, p] / grad_out.dtype(channels)
    if arg[b, p] == c:
        g += grad_out[b, 1, p]
    return g


@wp.kernel
def spatial_pool_backward_x(
    grad_out: wp.array3d[Any],
    scale: wp.array2d[Any],
    arg: wp.array2d[wp.int32],
    # outputs
    grad_x: wp.array3d[Any],
):
    b, c, p = wp.tid()
    g = spatial_pool_weight(grad_out, arg, b, c, p, grad_x.shape[1])
    if scale.shape[0] > 0:
        g = g * scale[b, c]
    grad_x[b, c, p] = g


@wp.kernel
def spatial_scale_grad_partials(
    x: wp.array3d[Any],
    grad_out: wp.array3d[Any],
    arg: wp.array2d[wp.int32],
    lanes: int,
    # outputs
    part: wp.array3d[Any],
):
    """Lane sums over pixels of x * d(pool)/d(x * scale): the channel-scale gradient, per lane."""
    b, c, lane = wp.tid()
    acc = part.dtype(0.0)
    for p in range(lane, x.shape[2], lanes):
        acc += x[b, c, p] * spatial_pool_weight(grad_out, arg, b, c, p, x.shape[1])
    part[b, c, lane] = acc


@wp.kernel
def apply_channel_grad_partials(
    grad_y: wp.array3d[Any],
    x: wp.array3d[Any],
    spatial_scale: wp.array2d[Any],
    lanes: int,
    # outputs
    part: wp.array3d[Any],
):
    """Lane sums over pixels of grad_y * x * spatial_scale: the channel-scale gradient of cbam_apply."""
    b, c, lane = wp.tid()
    acc = part.dtype(0.0)
    for p in range(lane, x.shape[2], lanes):
        acc += grad_y[b, c, p] * x[b, c, p] * spatial_scale[b, p]
    part[b, c, lane] = acc


@wp.kernel
def sum_lanes(
    part: wp.array3d[Any],
    # outputs
    out: wp.array2d[Any],
):
    b, c = wp.tid()
    acc = out.dtype(0.0)
    for lane in range(part.shape[2]):
        acc += part[b, c, lane]
    out[b, c] = acc


@wp.kernel
def cbam_apply_forward(
    x: wp.array3d[Any],
    channel_scale: wp.array2d[Any],
    spatial_scale: wp.array2d[Any],
    # outputs
    out: wp.array3d[Any],
):
    """out = x * channel_scale[b, c] * spatial_scale[b, p] (also the x-gradient, with x = grad_out)."""
    b, c, p = wp.tid()
    out[b, c, p] = x[b, c, p] * channel_scale[b, c] * spatial_scale[b, p]


@wp.kernel
def apply_spatial_grad(
    grad_y: wp.array3d[Any],
    x: wp.array3d[Any],
    channel_scale: wp.array2d[Any],
    # outputs
    grad_spatial: wp.array2d[Any],
):
    """d spatial_scale[b, p] = sum over channels of grad_y * x * channel_scale, in channel order."""
    b, p = wp.tid()
    acc = grad_spatial.dtype(0.0)
    for c in range(x.shape[1]):
        acc += grad_y[b, c, p] * x[b, c, p] * channel_scale[b, c]
    grad_spatial[b, p] = acc


# Typed instances of the generic kernels, created before any launch (one module build).
FLOAT_TYPES = (wp.float32, wp.float64)


def _typed(kernel, *names):
    return {t: wp.overload(kernel, {n: (ann(t)) for n, ann in names}) for t in FLOAT_TYPES}


A1, A2, A3 = (lambda t: wp.array[t]), (lambda t: wp.array2d[t]), (lambda t: wp.array3d[t])
CHANNEL_POOL_PARTIALS = _typed(channel_pool_partials, ("x", A2), ("part_sum", A2), ("part_max", A2))
CHANNEL_POOL_FINISH = _typed(channel_pool_finish, ("part_sum", A2), ("part_max", A2), ("avg", A1), ("mx", A1))
CHANNEL_POOL_BACKWARD = _typed(channel_pool_backward, ("grad_avg", A1), ("grad_max", A1), ("grad_x", A2))
SPATIAL_POOL_FORWARD = _typed(spatial_pool_forward, ("x", A3), ("scale", A2), ("out", A3))
SPATIAL_POOL_BACKWARD_X = _typed(spatial_pool_backward_x, ("grad_out", A3), ("scale", A2), ("grad_x", A3))
SPATIAL_SCALE_GRAD_PARTIALS = _typed(spatial_scale_grad_partials, ("x", A3), ("grad_out", A3), ("part", A3))
APPLY_CHANNEL_GRAD_PARTIALS = _typed(
    apply_channel_grad_partials, ("grad_y", A3), ("x", A3), ("spatial_scale", A2), ("part", A3)
)
SUM_LANES = _typed(sum_lanes, ("part", A3), ("out", A2))
CBAM_APPLY_FORWARD = _typed(cbam_apply_forward, ("x", A3), ("channel_scale", A2), ("spatial_scale", A2), ("out", A3))
APPLY_SPATIAL_GRAD = _typed(apply_spatial_grad, ("grad_y", A3), ("x", A3), ("channel_scale", A2), ("grad_spatial", A2))
