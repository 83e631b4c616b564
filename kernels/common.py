# SPDX-License-Identifier: Apache-2.0
###########################################################################
# Small Warp functions shared by the kernel families
###########################################################################

from typing import Any

import warp as wp

# The dtypes the kernels read and write (T) and what they sum in (A): half types are summed in float32.
DATA_ACCUMULATOR_TYPES = (
    (wp.float16, wp.float32), (wp.bfloat16, wp.float32), (wp.float32, wp.float32), (wp.float64, wp.float64)
)


@wp.func
def takes_max(x: Any, best: Any) -> bool:
    """x replaces the running max: larger, or the first NaN (NaN propagates, as torch.amax)."""
    return x > best or (x != x and best == best)


# Contiguous-array access for the hot gather loops. Warp's indexing costs several instructions per access (the
# wrap of negative indices, a 64-bit multiply by the runtime stride), and its vectors have the alignment of their
# scalar, so the CUDA compiler splits every vector access: a wp.vec4f is read with four 4-byte loads (PTX
# ld.global.f32), a 4-vector of float16 with four 2-byte ones. ncu on the H100: bev_pool_forward issued an
# instruction on 75% of scheduler cycles, ~60 per point and 4 channels. These take a non-negative index into a
# CONTIGUOUS array (the element's address is data + i, or data + i * shape[1] + j for 2-D):
#   * load_vector / store_vector: an 8- or 16-byte vector with one instruction (ld.global.nc.v2 / v4,
#     st.global.v2 / v4) on CUDA; other sizes element-wise. The element must be aligned to its size (the ops'
#     _warp.arg checks vector arguments: contiguous, base pointer aligned);
#   * load_item: one element of a contiguous 1-D or 2-D array.
# load_vector reads through the read-only cache: only for arrays that no thread of the launch writes.
_OFFSET = {"i": "i", "i, j": "static_cast<long long>(i) * a.shape[1] + j"}


# CUDA C++ lambdas the snippets share: vector_load(p) reads the value at p, vector_store(p, v) writes v's bytes there;
# an 8- or 16-byte value with one instruction (ld.global.nc.v2 / v4 through the read-only cache, st.global.v2 / v4),
# other sizes as they are. vector_store(p, v, true) makes that one store streaming (st.global.cs, evict-first), for
# data written once and not read again soon. Bits go through int2 / int4 (memcpy), since a wp vector has only its
# scalar's alignment.
VECTOR_ACCESS = """
    auto vector_load = [](const auto* p) {
        using V = decltype(wp::add(*p, *p));
        V v;
        if constexpr (sizeof(V) == 16) {
            const int4 bits = __ldg(reinterpret_cast<const int4*>(p));
            memcpy(&v, &bits, 16);
        } else if constexpr (sizeof(V) == 8) {
            const int2 bits = __ldg(reinterpret_cast<const int2*>(p));
            memcpy(&v, &bits, 8);
        } else {
            v = *p;
        }
        return v;
    };
    auto vector_store = [](auto* p, auto v, bool streaming = false) {
        if constexpr (sizeof(v) == 16) {
            int4 bits;
            memcpy(&bits, &v, 16);
            if (streaming) {
                __stcs(reinterpret_cast<int4*>(p), bits);
            } else {
                *reinterpret_cast<int4*>(p) = bits;
            }
        } else if constexpr (sizeof(v) == 8) {
            int2 bits;
            memcpy(&bits, &v, 8);
            if (streaming) {
                __stcs(reinterpret_cast<int2*>(p), bits);
            } else {
                *reinterpret_cast<int2*>(p) = bits;
            }
        } else {
            memcpy(p, &v, sizeof(v));  // compiled for every caller's types (no template to discard it); not taken
        }
    };
"""


def _load_snippet(index: str) -> str:
    return f"""
    auto p = a.data + {_OFFSET[index]};
#if defined(__CUDA_ARCH__)
{VECTOR_ACCESS}
    return vector_load(p);
#else
    return *p;
#endif
"""


def _store_snippet(index: str, element_wise: str = "*p = v;") -> str:
    """v stored at a's element (i) or (i, j); ``element_wise``: the C++ that stores it without a vector store."""
    return f"""
    auto p = a.data + {_OFFSET[index]};
#if defined(__CUDA_ARCH__)
{VECTOR_ACCESS}
    if constexpr (sizeof(v) == 16 || sizeof(v) == 8) {{
        vector_store(p, v);
    }} else {{
        {element_wise}
    }}
#else
    {element_wise}
#endif
"""


# 4-vectors of every data and accumulator dtype, and of int32 (16-byte units of raw bits).
VEC4_TYPES = {t: wp.types.vector(4, t) for t in (wp.float16, wp.bfloat16, wp.float32, wp.float64, wp.int32)}

for _v in VEC4_TYPES.values():  # one overload per vector type and array rank

    @wp.func_native(_load_snippet("i"))
    def load_vector(a: wp.array[_v], i: int) -> _v: ...

    @wp.func_native(_load_snippet("i, j"))
    def load_vector(a: wp.array2d[_v], i: int, j: int) -> _v: ...  # noqa: F811 (Warp overloads by signature)

    @wp.func_native(_store_snippet("i"))
    def store_vector(a: wp.array[_v], i: int, v: _v): ...

    @wp.func_native(_store_snippet("i, j"))
    def store_vector(a: wp.array2d[_v], i: int, j: int, v: _v): ...  # noqa: F811


_FOUR_ITEMS = "for (int k = 0; k < 4; ++k) p[k] = v[k];"  # a 4-vector into 4 scalar items

for _t, _v in ((t, VEC4_TYPES[t]) for t in (wp.float16, wp.bfloat16, wp.float32, wp.float64)):
    # store_four: the 4 consecutive items from a[i] on, from a 4-vector, with one 8- or 16-byte store on CUDA; a[i]
    # must be aligned to the vector's size. (bev_pool_forward's store path with four 4-byte stores took 23 us more
    # than with one 16-byte store on the H100: RESULTS.md, 2026-12-14.)

    @wp.func_native(_store_snippet("i", _FOUR_ITEMS))
    def store_four(a: wp.array[_t], i: int, v: _v): ...


for _t in (wp.int32, wp.int64, wp.float16, wp.bfloat16, wp.float32, wp.float64):

    @wp.func_native(f"return a.data[{_OFFSET['i']}];")
    def load_item(a: wp.array[_t], i: int) -> _t: ...

    @wp.func_native(f"return a.data[{_OFFSET['i, j']}];")
    def load_item(a: wp.array2d[_t], i: int, j: int) -> _t: ...  # noqa: F811


def _lane_sum(lanes: int, mask: str) -> str:
    """The sum over ``lanes`` neighbouring lanes of a CUDA warp (the shuffle ``mask`` names them), in each of them:
    register shuffles, no shared memory. CUDA only: a CPU launch runs its threads one after another, there is no
    warp to sum over (v comes back as it is); the kernels that call it are launched on CUDA devices only, with the
    lanes as the launch's inner dimension."""
    return f"""
#if defined(__CUDA_ARCH__)
    for (int o = {lanes // 2}; o > 0; o >>= 1) v += __shfl_xor_sync({mask}, v, o);
#endif
    return v;
"""


_WARP_SUM = _lane_sum(32, "0xffffffff")  # a whole warp: the launch needs whole warps
# a half warp (lanes 0-15 or 16-31, the inner launch dimension 16): only its 16 lanes take part, so the launch needs
# whole halves, not whole warps
_HALF_WARP_SUM = _lane_sum(16, "0xffffu << (threadIdx.x & 16)")

# The lane (0-31) of a CUDA warp whose (v, arg) wins a max with arg-max over the warp, in every lane: the largest v,
# a NaN over any number (NaN propagates, as torch.amax), the lower arg among equal values or NaNs; arg < 0 marks an
# empty lane, which never wins. Args are distinct, so that is a total order and the butterfly agrees in every lane.
# CUDA only, as warp_sum (the CPU gets lane 0).
_WARP_BEST_LANE = """
#if defined(__CUDA_ARCH__)
    int lane = threadIdx.x & 31;
    for (int o = 16; o > 0; o >>= 1) {
        auto w = __shfl_xor_sync(0xffffffff, v, o);
        int wa = __shfl_xor_sync(0xffffffff, arg, o);
        int wl = __shfl_xor_sync(0xffffffff, lane, o);
        bool same = w == v || (w != w && v != v);
        if (wa >= 0 && (arg < 0 || w > v || (w != w && v == v) || (same && wa < arg))) {
            v = w;
            arg = wa;
            lane = wl;
        }
    }
    return lane;
#else
    return 0;
#endif
"""

# v of warp lane ``lane``, in every lane (CUDA only: the CPU gets its own v).
_WARP_READ = """
#if defined(__CUDA_ARCH__)
    return __shfl_sync(0xffffffff, v, lane);
#else
    return v;
#endif
"""

for _t in (wp.float32, wp.float64):

    @wp.func_native(_WARP_SUM)
    def warp_sum(v: _t) -> _t: ...

    @wp.func_native(_HALF_WARP_SUM)
    def half_warp_sum(v: _t) -> _t: ...

    @wp.func_native(_WARP_BEST_LANE)
    def warp_best_lane(v: _t, arg: wp.int32) -> wp.int32: ...

for _t in (wp.float32, wp.float64, wp.int32):

    @wp.func_native(_WARP_READ)
    def warp_read(v: _t, lane: wp.int32) -> _t: ...
