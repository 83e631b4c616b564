# SPDX-License-Identifier: Apache-2.0
###########################################################################
# Sparse-conv kernel maps
#
# Warp kernels that build the index maps of sparse 3D convolutions (torch
# ops in attbev_warp.ops.sparse): a hash of the active sites' packed
# (b, x, y, z) keys (the voxel module's table), the input site of every
# (kernel offset, output site), and the candidate output sites of a
# strided convolution; and the convolution itself through a kernel map
# (gather_conv: each thread sums its output site's K inputs for 4 output
# channels in a fixed order, so no columns are materialised and no atomics
# are used: bit-identical results), the ordered sum of the per-pair GEMM
# rows of the pairs algorithm (sum_pair_rows) and its row gather, and the
# column gather of the gather-GEMM algorithm (gather_columns).
###########################################################################

from typing import Any

import warp as wp

from .common import DATA_ACCUMULATOR_TYPES, VEC4_TYPES, load_item, load_vector, store_vector
from .voxel import EMPTY, hash_insert, splitmix64

wp.set_module_options({"enable_backward": False})


@wp.func
def site_key(b: int, x: int, y: int, z: int, shape: wp.vec3i) -> wp.int64:
    return ((wp.int64(b) * wp.int64(shape[0]) + wp.int64(x)) * wp.int64(shape[1]) + wp.int64(y)) * wp.int64(shape[2]) + wp.int64(z)


@wp.kernel
def insert_sites(
    coords: wp.array2d[wp.int32],
    shape: wp.vec3i,
    # outputs
    table: wp.array[wp.int64],
    values: wp.array[wp.int32],
):
    """table[slot] = key of site tid, values[slot] = tid (values filled with INT32_MAX first). A site given twice
    keeps its lowest row (an atomic min), so even that input maps the same way every run."""
    tid = wp.tid()
    key = site_key(coords[tid, 0], coords[tid, 1], coords[tid, 2], coords[tid, 3], shape)
    wp.atomic_min(values, hash_insert(key, table), tid)


@wp.func
def kernel_offset(k: int, kernel: wp.vec3i) -> wp.vec3i:
    """(kx, ky, kz) of flat offset k, kz fastest: conv3d's weight-tap order."""
    return wp.vec3i(k / (kernel[2] * kernel[1]), (k / kernel[2]) % kernel[1], k % kernel[2])


@wp.func
def find_site(key: wp.int64, table: wp.array[wp.int64], values: wp.array[wp.int32]) -> int:
    mask = table.shape[0] - 1
    slot = int(splitmix64(key) & wp.uint64(mask))
    found = int(-2)
    while found == -2:
        k = table[slot]
        if k == key:
            found = values[slot]
        elif k == EMPTY:
            found = -1
        else:
            slot = (slot + 1) & mask
    return found


@wp.kernel
def query_kernel_map(
    out_coords: wp.array2d[wp.int32],
    in_shape: wp.vec3i,
    kernel: wp.vec3i,
    stride: wp.vec3i,
    padding: wp.vec3i,
    table: wp.array[wp.int64],
    values: wp.array[wp.int32],
    # outputs
    kernel_map: wp.array2d[wp.int32],
):
    """kernel_map[k, j] = input site at out * stride - padding + offset_k of output j, or -1."""
    k, j = wp.tid()
    off = kernel_offset(k, kernel)
    x = out_coords[j, 1] * stride[0] - padding[0] + off[0]
    y = out_coords[j, 2] * stride[1] - padding[1] + off[1]
    z = out_coords[j, 3] * stride[2] - padding[2] + off[2]
    site = int(-1)
    if x >= 0 and x < in_shape[0] and y >= 0 and y < in_shape[1] and z >= 0 and z < in_shape[2]:
        site = find_site(site_key(out_coords[j, 0], x, y, z, in_shape), table, values)
    kernel_map[k, j] = site


@wp.func
def reached_output(
    in_coords: wp.array2d[wp.int32], i: int, k: int, out_shape: wp.vec3i, kernel: wp.vec3i, stride: wp.vec3i,
    padding: wp.vec3i,
) -> wp.int64:
    """Packed output site that input i reaches through offset k, or EMPTY (-1): out = (in + padding - offset) /
    stride when that divides exactly and lands inside out_shape."""
    off = kernel_offset(k, kernel)
    px = in_coords[i, 1] + padding[0] - off[0]
    py = in_coords[i, 2] + padding[1] - off[1]
    pz = in_coords[i, 3] + padding[2] - off[2]
    key = EMPTY
    if px >= 0 and py >= 0 and pz >= 0 and px % stride[0] == 0 and py % stride[1] == 0 and pz % stride[2] == 0:
        x = px / stride[0]
        y = py / stride[1]
        z = pz / stride[2]
        if x < out_shape[0] and y < out_shape[1] and z < out_shape[2]:
            key = site_key(in_coords[i, 0], x, y, z, out_shape)
    return key


@wp.kernel
def candidate_outputs(
    in_coords: wp.array2d[wp.int32],
    out_shape: wp.vec3i,
    kernel: wp.vec3i,
    stride: wp.vec3i,
    padding: wp.vec3i,
    # outputs
    keys: wp.array2d[wp.int64],
):
    """keys[i, k] = packed output site that input i reaches through offset k, or -1 (for a hash dedup)."""
    i, k = wp.tid()
    keys[i, k] = reached_output(in_coords, i, k, out_shape, kernel, stride, padding)


@wp.kernel
def mark_outputs(
    in_coords: wp.array2d[wp.int32],
    out_shape: wp.vec3i,
    kernel: wp.vec3i,
    stride: wp.vec3i,
    padding: wp.vec3i,
    # outputs
    flags: wp.array[wp.int32],
):
    """flags[site] = 1 for every output site some (input i, offset k) reaches, on a dense grid of the output sites
    of flags.shape[0] / (X * Y * Z) batches (zeroed first; sites of later batches are not marked). Threads reaching
    one site all store the same 1: no atomics, deterministic."""
    i, k = wp.tid()
    key = reached_output(in_coords, i, k, out_shape, kernel, stride, padding)
    if key >= wp.int64(0) and key < wp.int64(flags.shape[0]):  # EMPTY, or a negative batch id: no site
        flags[int(key)] = 1


@wp.kernel
def compact_outputs(
    flags: wp.array[wp.int32],
    ranks: wp.array[wp.int32],
    out_shape: wp.vec3i,
    # outputs
    out_coords: wp.array2d[wp.int32],
):
    """The flagged sites as (b, x, y, z) rows, in site order (ranks: inclusive scan of flags): sorted outputs."""
    site = wp.tid()
    if flags[site] == 1:
        r = ranks[site] - 1
        yz = out_shape[1] * out_shape[2]
        cells = out_shape[0] * yz
        out_coords[r, 0] = site / cells
        out_coords[r, 1] = (site % cells) / yz
        out_coords[r, 2] = (site % yz) / out_shape[2]
        out_coords[r, 3] = site % out_shape[2]


@wp.kernel
def gather_conv(
    x: wp.array2d[Any],
    weight: wp.array2d[Any],
    bias: wp.array[Any],
    kernel_map: wp.array2d[wp.int32],
    # outputs
    out: wp.array2d[Any],
):
    """out[j, g] = bias[g] + sum over k, ci of x[kernel_map[k, j], ci] * weight[k * Cin + ci, g]: 4 output channels
    per thread.

    x [M_in, Cin] of dtype T; weight [K * Cin, Cout / 4] and bias [Cout / 4] 4-vectors of the accumulator dtype A,
    out [M_out, Cout / 4] 4-vectors of T (Cout padded to a multiple of 4), each moved with one vector access.
    Threads of one site are neighbours: they read the same x row (one broadcast load) and adjacent weights.
    """
    j, g = wp.tid()
    cin = x.shape[1]
    acc = load_vector(bias, g)
    for k in range(kernel_map.shape[0]):
        i = load_item(kernel_map, k, j)
        if i >= 0:
            for ci in range(cin):
                acc += load_vector(weight, k * cin + ci, g) * acc.dtype(load_item(x, i, ci))
    store_vector(out, j, g, out.dtype(acc))


@wp.kernel
def sum_pair_rows(
    products: wp.array2d[Any],
    order: wp.array[wp.int32],
    starts: wp.array[wp.int32],
    # outputs
    out: wp.array2d[Any],
):
    """out[r, c] = sum of products[order[t], c] for t in [starts[r], starts[r + 1]), t ascending.

    The pairs of row r listed in a fixed order (CSR by output, offsets ascending), so the sum has no
    racing additions: bit-identical run to run. products [P, C] of dtype T, out of the accumulator
    dtype A; threads of one row read one coalesced product row.
    """
    r, c = wp.tid()
    acc = out.dtype(0.0)
    for t in range(starts[r], starts[r + 1]):
        acc += out.dtype(products[order[t], c])
    out[r, c] = acc


@wp.kernel
def gather_rows(
    x: wp.array2d[wp.vec4i],
    index: wp.array[wp.int64],
    # outputs
    out: wp.array2d[wp.vec4i],
):
    """out[p] = x[index[p]] for rows of 16-byte units (the bits of any dtype): the threads of one row copy
    it with coalesced 16-byte loads and stores."""
    p, u = wp.tid()
    store_vector(out, p, u, load_vector(x, int(load_item(index, p)), u))


@wp.kernel
def gather_columns(
    x: wp.array2d[wp.vec4i],
    kernel_map: wp.array2d[wp.int32],
    start: int,
    # outputs
    columns: wp.array2d[wp.vec4i],
):
    """columns[j, k * U + u] = x[kernel_map[k, start + j], u], zeros where the map holds -1: the K inputs of
    output rows start, start + 1, ... side by side, the left operand [rows, K * C] of one GEMM with the
    [K * C, Cout] weight. Rows of U 16-byte units (the bits of any dtype), written contiguously."""
    j, k, u = wp.tid()
    i = load_item(kernel_map, k, start + j)
    v = wp.vec4i()
    if i >= 0:
        v = load_vector(x, i, u)
    store_vector(columns, j, k * x.shape[1] + u, v)


# Typed instances, created before any launch (one module build): data dtype T, accumulator dtype A.
GATHER_CONV = {
    t: wp.overload(gather_conv, {"x": wp.array2d[t], "weight": wp.array2d[VEC4_TYPES[a]], "bias": wp.array[VEC4_TYPES[a]],
                                 "out": wp.array2d[VEC4_TYPES[t]]})
    for t, a in DATA_ACCUMULATOR_TYPES
}
SUM_PAIR_ROWS = {
    t: wp.overload(sum_pair_rows, {"products": wp.array2d[t], "out": wp.array2d[a]}) for t, a in DATA_ACCUMULATOR_TYPES
}
