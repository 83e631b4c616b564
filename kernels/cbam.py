# SPDX-License-Identifier: Apache-2.0
###########################################################################
# BEV attention pools (CBAM)
#
# Warp kernels of the CBAM ops (torch ops in attbev_warp.ops.cbam) over a
# [B, C, H*W] map x of dtype T (float16, bfloat16, float32, float64), with
# accumulators and scales of dtype A (float32 for the half types, else T):
#   * channel pool: sum, max and arg-max over H*W per row (b, c): lanes of a
#     row (enough threads to stream x), then the lanes combined: by a warp a
#     row on CUDA (each lane in order, then register shuffles), by one thread
#     a row on the CPU (whose kernels run serially anyway),
#   * spatial pool: sum, max and arg-max over C of x * channel_scale per
#     (b, pixel): channel groups, then the groups combined,
#   * cbam_apply: x * channel_scale * spatial_scale,
#   * spatial attention: sigmoid(conv_k(pooled) + bias) of the [B, 2, H, W]
#     spatial pool (its backward is torch's convolution gradients),
# and their backward kernels (a max's gradient goes to the saved arg-max).
# Every reduction has a fixed order and no atomics: bit-identical results.
#
# The hot loops load UNROLL elements before using any: a GPU thread stalls at
# the first use of a load, so one load per iteration leaves the memory system
# idle (measured on the H100: 0.5 us per iteration, latency-bound).
###########################################################################

from typing import Any

import warp as wp

from .common import (DATA_ACCUMULATOR_TYPES, VEC4_TYPES, half_warp_sum, load_item, load_vector, store_vector,
                     takes_max, warp_best_lane, warp_read, warp_sum)

# Backward kernels are written out; Warp's adjoint would misplace a max's gradient.
wp.set_module_options({"enable_backward": False})

UNROLL = wp.constant(4)


@wp.func
def pool_step(v: Any, i: int, acc: Any, best: Any, arg: int):
    """Element v at index i into a running (sum, max, arg-max); a tie keeps the earlier index."""
    if arg < 0 or takes_max(v, best):
        return acc + v, v, i
    return acc + v, best, arg


@wp.func
def merge_max(v: Any, a: int, best: Any, best_arg: int):
    """Two partial maxima (arg < 0: empty); a tie goes to the lower index, whatever the merge order."""
    if a >= 0 and (best_arg < 0 or takes_max(v, best) or (v == best and a < best_arg)):
        return v, a
    return best, best_arg


@wp.func
def combine_lanes(part_sum: wp.array2d[Any], part_max: wp.array2d[Any], part_arg: wp.array2d[wp.int32], r: int, lane: int, step: int):
    """Sum, max and arg-max of the partials part_*[r, lane], [r, lane + step], ... in lane order."""
    n = part_sum.shape[1]
    acc = part_sum.dtype(0.0)
    best = part_max.dtype(-wp.inf)
    best_arg = int(-1)
    i = lane
    while i + 3 * step < n:
        s0, s1, s2, s3 = part_sum[r, i], part_sum[r, i + step], part_sum[r, i + 2 * step], part_sum[r, i + 3 * step]
        m0, m1, m2, m3 = part_max[r, i], part_max[r, i + step], part_max[r, i + 2 * step], part_max[r, i + 3 * step]
        a0, a1, a2, a3 = part_arg[r, i], part_arg[r, i + step], part_arg[r, i + 2 * step], part_arg[r, i + 3 * step]
        acc = acc + s0 + s1 + s2 + s3
        best, best_arg = merge_max(m0, a0, best, best_arg)
        best, best_arg = merge_max(m1, a1, best, best_arg)
        best, best_arg = merge_max(m2, a2, best, best_arg)
        best, best_arg = merge_max(m3, a3, best, best_arg)
        i += UNROLL * step
    while i < n:
        acc += part_sum[r, i]
        best, best_arg = merge_max(part_max[r, i], part_arg[r, i], best, best_arg)
        i += step
    return acc, best, best_arg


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
    i = lane
    while i + 3 * lanes < n:
        v0 = part_sum.dtype(x[r, i])
        v1 = part_sum.dtype(x[r, i + lanes])
        v2 = part_sum.dtype(x[r, i + 2 * lanes])
        v3 = part_sum.dtype(x[r, i + 3 * lanes])
        acc, best, arg = pool_step(v0, i, acc, best, arg)
        acc, best, arg = pool_step(v1, i + lanes, acc, best, arg)
        acc, best, arg = pool_step(v2, i + 2 * lanes, acc, best, arg)
        acc, best, arg = pool_step(v3, i + 3 * lanes, acc, best, arg)
        i += UNROLL * lanes
    while i < n:
        acc, best, arg = pool_step(part_sum.dtype(x[r, i]), i, acc, best, arg)
        i += lanes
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
    """A thread a row combines all its lane partials in order (the CPU's finish: its kernels run serially)."""
    r = wp.tid()
    acc, best, best_arg = combine_lanes(part_sum, part_max, part_arg, r, 0, 1)
    avg[r] = avg.dtype(acc / part_sum.dtype(count))
    mx[r] = mx.dtype(best)
    arg[r] = best_arg


@wp.kernel
def channel_pool_finish_warp(
    part_sum: wp.array2d[Any],
    part_max: wp.array2d[Any],
    part_arg: wp.array2d[wp.int32],
    count: int,
    # outputs
    avg: wp.array[Any],
    mx: wp.array[Any],
    arg: wp.array[wp.int32],
):
    """A CUDA warp a row (launch (rows, 32)): lane l combines partials l, l + 32, ... in order (coalesced across the
    warp), then the 32 lane results meet by shuffles. On the H100 the thread-a-row finish and the pass before it that
    cut 1,024 lanes to 32 took 14.9 + 9.7 us for 256 rows (bench/RESULTS.md, 2026-12-13)."""
    r, lane = wp.tid()
    acc, best, best_arg = combine_lanes(part_sum, part_max, part_arg, r, lane, 32)
    total = warp_sum(acc)
    winner = warp_best_lane(best, best_arg)
    best, best_arg = warp_read(best, winner), warp_read(best_arg, winner)
    if lane == 0:
        avg[r] = avg.dtype(total / part_sum.dtype(count))
        mx[r] = mx.dtype(best)
        arg[r] = best_arg


@wp.kernel
def channel_pool_backward(
    grad_avg: wp.array[Any],
    grad_max: wp.array[Any],
    arg: wp.array[wp.int32],
    count: int,
    quads: int,
    # outputs
    grad_x: wp.array[Any],
):
    """grad_x [rows * quads] 4-vectors of T (a row's count pixels, padded to quads * 4), 4 pixels a thread:
    grad_avg / count everywhere, plus grad_max at the row's arg-max (grads in A). A thread a pixel (a division each)
    took 46.1 us for [1, 256, 180, 180] on the H100 (RESULTS.md, 2026-12-21)."""
    r, q = wp.tid()
    v = grad_avg[r] / grad_avg.dtype(count)
    g = wp.vector(v, v, v, v)
    k = arg[r] - 4 * q
    if k >= 0 and k < 4:
        g[k] = g[k] + grad_max[r]
    store_vector(grad_x, r * quads + q, grad_x.dtype(g))


@wp.kernel
def spatial_pool_partials(
    x: wp.array3d[Any],
    scale: wp.array2d[Any],
    group_size: int,
    # outputs
    part_sum: wp.array3d[Any],
    part_max: wp.array3d[Any],
    part_arg: wp.array3d[wp.int32],
):
    """Channel group g of pixel p: sum, max and arg-max over channels [g * size, (g + 1) * size) of x * scale.

    scale with no rows means 1. Neighbouring threads read neighbouring pixels.
    """
    b, g, p = wp.tid()
    c = g * group_size
    end = wp.min(c + group_size, x.shape[1])
    has_scale = scale.shape[0] > 0
    acc = part_sum.dtype(0.0)
    best = part_max.dtype(-wp.inf)
    arg = int(-1)
    while c + 3 < end:
        v0 = part_sum.dtype(x[b, c, p])
        v1 = part_sum.dtype(x[b, c + 1, p])
        v2 = part_sum.dtype(x[b, c + 2, p])
        v3 = part_sum.dtype(x[b, c + 3, p])
        if has_scale:
            v0, v1, v2, v3 = v0 * scale[b, c], v1 * scale[b, c + 1], v2 * scale[b, c + 2], v3 * scale[b, c + 3]
        acc, best, arg = pool_step(v0, c, acc, best, arg)
        acc, best, arg = pool_step(v1, c + 1, acc, best, arg)
        acc, best, arg = pool_step(v2, c + 2, acc, best, arg)
        acc, best, arg = pool_step(v3, c + 3, acc, best, arg)
        c += UNROLL
    while c < end:
        v = part_sum.dtype(x[b, c, p])
        if has_scale:
            v = v * scale[b, c]
        acc, best, arg = pool_step(v, c, acc, best, arg)
        c += 1
    part_sum[b, g, p] = acc
    part_max[b, g, p] = best
    part_arg[b, g, p] = arg


@wp.kernel
def spatial_pool_finish(
    part_sum: wp.array3d[Any],
    part_max: wp.array3d[Any],
    part_arg: wp.array3d[wp.int32],
    channels: int,
    # outputs
    out: wp.array3d[Any],
    arg: wp.array2d[wp.int32],
):
    """out[b, 0, p] = mean, out[b, 1, p] = max over the channel groups in order; arg = channel of the max."""
    b, p = wp.tid()
    acc = part_sum.dtype(0.0)
    best = part_max.dtype(-wp.inf)
    best_arg = int(-1)
    for g in range(part_sum.shape[1]):
        acc += part_sum[b, g, p]
        best, best_arg = merge_max(part_max[b, g, p], part_arg[b, g, p], best, best_arg)
    out[b, 0, p] = out.dtype(acc / part_sum.dtype(channels))
    out[b, 1, p] = out.dtype(best)
    arg[b, p] = best_arg


@wp.func
def pool_weight(
    grad_out: wp.array[Any], arg: wp.array[wp.int32], b: int, c: int, p: int, channels: int, pixels: int, like: Any
):
    """d(spatial pool output)/d(x * scale)[b, c, p] contracted with grad_out (flat [B, 2, HW]), in like's dtype."""
    g = like.dtype(grad_out[(2 * b) * pixels + p]) / like.dtype(channels)
    if arg[b * pixels + p] == c:
        g += like.dtype(grad_out[(2 * b + 1) * pixels + p])
    return g


@wp.kernel
def spatial_pool_backward_x(
    grad_out: wp.array[Any],
    scale: wp.array[Any],
    arg: wp.array[Any],
    channels: int,
    quads: int,
    # outputs
    grad_x: wp.array[Any],
):
    """d out / d x = (grad_mean / C + grad_max at the arg-max channel) * scale[b, c], 4 pixels a thread: grad_out
    [B * 2 * quads] and grad_x [B * C * quads] 4-vectors of T, arg [B * quads] 4-vectors of int32 (rows of H*W
    pixels padded to quads * 4), scale flat [B * C] of A, or no items (1). A thread a pixel (two divisions each) took
    61.5 us for [1, 256, 180, 180] on the H100 (RESULTS.md, 2026-12-21)."""
    row, q = wp.tid()
    b = row / channels
    c = row - b * channels
    g = wp.vector(load_vector(grad_out, 2 * b * quads + q), dtype=scale.dtype) / scale.dtype(channels)
    top = wp.vector(load_vector(grad_out, (2 * b + 1) * quads + q), dtype=scale.dtype)
    hit = load_vector(arg, b * quads + q)
    for k in range(4):
        if hit[k] == c:
            g[k] = g[k] + top[k]
    if scale.shape[0] > 0:
        g = g * scale[row]
    store_vector(grad_x, row * quads + q, grad_x.dtype(g))


@wp.kernel
def spatial_scale_grad_partials(
    x: wp.array[Any],
    grad_out: wp.array[Any],
    arg: wp.array[wp.int32],
    channels: int,
    pixels: int,
    lanes: int,
    # outputs
    part: wp.array2d[Any],
):
    """Lane sums over pixels of x * d(pool)/d(x * scale), per row (b, c): the channel-scale gradient."""
    row, lane = wp.tid()
    b = row / channels
    c = row - b * channels
    base = row * pixels
    acc = part.dtype(0.0)
    p = lane
    while p + 3 * lanes < pixels:
        x0, x1, x2, x3 = x[base + p], x[base + p + lanes], x[base + p + 2 * lanes], x[base + p + 3 * lanes]
        w0 = pool_weight(grad_out, arg, b, c, p, channels, pixels, part)
        w1 = pool_weight(grad_out, arg, b, c, p + lanes, channels, pixels, part)
        w2 = pool_weight(grad_out, arg, b, c, p + 2 * lanes, channels, pixels, part)
        w3 = pool_weight(grad_out, arg, b, c, p + 3 * lanes, channels, pixels, part)
        acc += part.dtype(x0) * w0
        acc += part.dtype(x1) * w1
        acc += part.dtype(x2) * w2
        acc += part.dtype(x3) * w3
        p += UNROLL * lanes
    while p < pixels:
        acc += part.dtype(x[base + p]) * pool_weight(grad_out, arg, b, c, p, channels, pixels, part)
        p += lanes
    part[row, lane] = acc


@wp.kernel
def apply_channel_grad_partials(
    grad_y: wp.array2d[Any],
    x: wp.array2d[Any],
    spatial_scale: wp.array2d[Any],
    channels: int,
    lanes: int,
    # outputs
    part: wp.array2d[Any],
):
    """Lane sums over pixels of grad_y * x * spatial_scale per row (b, c): the channel-scale gradient of cbam_apply."""
    row, lane = wp.tid()
    b = row / channels
    n = x.shape[1]
    acc = part.dtype(0.0)
    p = lane
    while p + 3 * lanes < n:
        g0, g1, g2, g3 = grad_y[row, p], grad_y[row, p + lanes], grad_y[row, p + 2 * lanes], grad_y[row, p + 3 * lanes]
        x0, x1, x2, x3 = x[row, p], x[row, p + lanes], x[row, p + 2 * lanes], x[row, p + 3 * lanes]
        s0, s1 = spatial_scale[b, p], spatial_scale[b, p + lanes]
        s2, s3 = spatial_scale[b, p + 2 * lanes], spatial_scale[b, p + 3 * lanes]
        acc += part.dtype(g0) * part.dtype(x0) * s0
        acc += part.dtype(g1) * part.dtype(x1) * s1
        acc += part.dtype(g2) * part.dtype(x2) * s2
        acc += part.dtype(g3) * part.dtype(x3) * s3
        p += UNROLL * lanes
    while p < n:
        acc += part.dtype(grad_y[row, p]) * part.dtype(x[row, p]) * spatial_scale[b, p]
        p += lanes
    part[row, lane] = acc


@wp.func
def lane_sum(part: wp.array2d[Any], r: int, lane: int, step: int):
    """Sum of the partials part[r, lane], [r, lane + step], ... in lane order."""
    n = part.shape[1]
    acc = part.dtype(0.0)
    i = lane
    while i + 3 * step < n:
        acc = acc + part[r, i] + part[r, i + step] + part[r, i + 2 * step] + part[r, i + 3 * step]
        i += UNROLL * step
    while i < n:
        acc += part[r, i]
        i += step
    return acc


@wp.kernel
def sum_lanes(
    part: wp.array2d[Any],
    # outputs
    out: wp.array[Any],
):
    """out[r] = the sum of row r's lane partials in lane order (one thread a row: the CPU's finish)."""
    r = wp.tid()
    out[r] = lane_sum(part, r, 0, 1)


@wp.kernel
def sum_lanes_warp(
    part: wp.array2d[Any],
    # outputs
    out: wp.array[Any],
):
    """out[r] = the sum of row r's lane partials by a CUDA warp a row (launch (rows, 32)): lane l adds partials l,
    l + 32, ... in order, then the lanes meet by shuffles (a fixed order)."""
    r, lane = wp.tid()
    total = warp_sum(lane_sum(part, r, lane, 32))
    if lane == 0:
        out[r] = total


@wp.kernel
def cbam_apply_forward(
    x: wp.array[Any],
    channel_scale: wp.array[Any],
    spatial_scale: wp.array[Any],
    channels: int,
    quads: int,
    # outputs
    out: wp.array[Any],
):
    """out = x * channel_scale[b, c] * spatial_scale[b, p] (also the x-gradient, x = grad_y), 4 pixels a thread:
    x and out are [B * C * quads] 4-vectors of T (each row's H*W pixels, zero-padded to quads * 4), spatial_scale
    [B * quads] 4-vectors of A, channel_scale [B * C] of A. One 8- or 16-byte access a vector and no division a
    pixel: a thread a pixel moved the 66 MB of [1, 256, 180, 180] at 1.3 TB/s on the H100 (RESULTS.md, 2026-12-13)."""
    row, q = wp.tid()
    i = row * quads + q
    scale = channel_scale[row]
    v = wp.cw_mul(wp.vector(load_vector(x, i), dtype=channel_scale.dtype) * scale,
                  load_vector(spatial_scale, (row / channels) * quads + q))
    store_vector(out, i, out.dtype(v))


@wp.kernel
def apply_spatial_grad_partials(
    grad_y: wp.array3d[Any],
    x: wp.array3d[Any],
    channel_scale: wp.array2d[Any],
    group_size: int,
    # outputs
    part: wp.array3d[Any],
):
    """Channel group g of pixel p: sum over its channels of grad_y * x * channel_scale (d spatial_scale, partial)."""
    b, g, p = wp.tid()
    c = g * group_size
    end = wp.min(c + group_size, x.shape[1])
    acc = part.dtype(0.0)
    while c + 3 < end:
        g0, g1, g2, g3 = grad_y[b, c, p], grad_y[b, c + 1, p], grad_y[b, c + 2, p], grad_y[b, c + 3, p]
        x0, x1, x2, x3 = x[b, c, p], x[b, c + 1, p], x[b, c + 2, p], x[b, c + 3, p]
        acc += part.dtype(g0) * part.dtype(x0) * channel_scale[b, c]
        acc += part.dtype(g1) * part.dtype(x1) * channel_scale[b, c + 1]
        acc += part.dtype(g2) * part.dtype(x2) * channel_scale[b, c + 2]
        acc += part.dtype(g3) * part.dtype(x3) * channel_scale[b, c + 3]
        c += UNROLL
    while c < end:
        acc += part.dtype(grad_y[b, c, p]) * part.dtype(x[b, c, p]) * channel_scale[b, c]
        c += 1
    part[b, g, p] = acc


@wp.kernel
def sum_groups(
    part: wp.array3d[Any],
    # outputs
    out: wp.array2d[Any],
):
    """out[b, p] = sum over the groups g of part[b, g, p], in group order."""
    b, p = wp.tid()
    acc = out.dtype(0.0)
    for g in range(part.shape[1]):
        acc += part[b, g, p]
    out[b, p] = acc


@wp.kernel
def spatial_attention_forward(
    pooled: wp.array[Any],
    weight: wp.array[Any],
    bias: wp.array[Any],
    height: int,
    width: int,
    k: int,
    # outputs
    out: wp.array[Any],
):
    """out[b, y, x] = sigmoid(bias + sum over (c, dy, dx) of weight[c, dy, dx] * pooled[b, c, y + dy - k // 2,
    x + dx - k // 2]), zero padding: the 2 -> 1 channel k x k convolution of CBAM's spatial attention. pooled flat
    [B, 2, H, W] of T, weight flat [2, k, k] (k odd) of A, bias 1 item or none, out flat [B, H, W] of T.

    CUDA only: 16 lanes a pixel (launch (B, H, W, 16)), lane (c, j) summing the kernel rows j, j + 8, ... of channel
    c in A, then the lanes meet by half-warp shuffles (a fixed order). On the H100 cuDNN took 17.1 us for this
    convolution of [1, 2, 180, 180] and its BatchNorm 13.6 more; a thread a pixel (1,012 warps) took 14.5 us with
    both folded in (RESULTS.md, 2026-12-21)."""
    b, y, x, lane = wp.tid()
    c = lane / 8
    r = k / 2
    acc = weight.dtype(0.0)
    dy = lane - c * 8
    while dy < k:
        yy = y + dy - r
        if yy >= 0 and yy < height:
            row = ((b * 2 + c) * height + yy) * width
            taps = (c * k + dy) * k
            for dx in range(k):
                xx = x + dx - r
                if xx >= 0 and xx < width:
                    acc += load_item(weight, taps + dx) * weight.dtype(load_item(pooled, row + xx))
        dy += 8
    total = half_warp_sum(acc)
    if lane == 0:
        if bias.shape[0] > 0:
            total += bias[0]
        out[(b * height + y) * width + x] = out.dtype(weight.dtype(1.0) / (weight.dtype(1.0) + wp.exp(-total)))


# Typed instances, created before any launch (one module build): data dtype T, accumulator dtype A.
A1, A2, A3 = (lambda t: wp.array[t]), (lambda t: wp.array2d[t]), (lambda t: wp.array3d[t])
V4 = lambda t: wp.array[VEC4_TYPES[t]]  # noqa: E731  (4-vectors of t)


def _typed(kernel, data=(), acc=()):
    """{T: overload} with the named (argument, array kind) pairs of dtype T (data) or A (accumulators)."""
    return {
        t: wp.overload(kernel, {**{n: kind(t) for n, kind in data}, **{n: kind(a) for n, kind in acc}})
        for t, a in DATA_ACCUMULATOR_TYPES
    }


CHANNEL_POOL_PARTIALS = _typed(channel_pool_partials, [("x", A2)], [("part_sum", A2), ("part_max", A2)])
CHANNEL_POOL_FINISH = _typed(channel_pool_finish, [("avg", A1), ("mx", A1)], [("part_sum", A2), ("part_max", A2)])
CHANNEL_POOL_FINISH_WARP = _typed(
    channel_pool_finish_warp, [("avg", A1), ("mx", A1)], [("part_sum", A2), ("part_max", A2)]
)
CHANNEL_POOL_BACKWARD = _typed(channel_pool_backward, [("grad_x", V4)], [("grad_avg", A1), ("grad_max", A1)])
SPATIAL_POOL_PARTIALS = _typed(spatial_pool_partials, [("x", A3)], [("scale", A2), ("part_sum", A3), ("part_max", A3)])
SPATIAL_POOL_FINISH = _typed(spatial_pool_finish, [("out", A3)], [("part_sum", A3), ("part_max", A3)])
SPATIAL_POOL_BACKWARD_X = {
    t: wp.overload(spatial_pool_backward_x, {"grad_out": V4(t), "scale": A1(a), "arg": V4(wp.int32), "grad_x": V4(t)})
    for t, a in DATA_ACCUMULATOR_TYPES
}
SPATIAL_SCALE_GRAD_PARTIALS = _typed(spatial_scale_grad_partials, [("x", A1), ("grad_out", A1)], [("part", A2)])
APPLY_CHANNEL_GRAD_PARTIALS = _typed(
    apply_channel_grad_partials, [("grad_y", A2), ("x", A2)], [("spatial_scale", A2), ("part", A2)]
)
SUM_LANES = _typed(sum_lanes, (), [("part", A2), ("out", A1)])
SUM_LANES_WARP = _typed(sum_lanes_warp, (), [("part", A2), ("out", A1)])
CBAM_APPLY_FORWARD = _typed(
    cbam_apply_forward, [("x", V4), ("out", V4)], [("channel_scale", A1), ("spatial_scale", V4)]
)
APPLY_SPATIAL_GRAD_PARTIALS = _typed(
    apply_spatial_grad_partials, [("grad_y", A3), ("x", A3)], [("channel_scale", A2), ("part", A3)]
)
SUM_GROUPS = _typed(sum_groups, (), [("part", A3), ("out", A2)])
SPATIAL_ATTENTION_FORWARD = _typed(
    spatial_attention_forward, [("pooled", A1), ("out", A1)], [("weight", A1), ("bias", A1)]
)
