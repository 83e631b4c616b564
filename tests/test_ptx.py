"""The hot loops' memory accesses as the GPU will run them, checked without a GPU: Warp compiles the kernel
modules to PTX with NVRTC (no driver needed), so CI sees if a native snippet of kernels/common.py stops being one
vector instruction (the forward of bev_pool paid ~60 instructions a point and 4 channels before them)."""

from collections import Counter

import pytest
import warp as wp

from attbev_warp.bench.ptx import global_ops, kernel_ptx, kernel_registers


def _nvrtc_sm90() -> bool:
    wp.init()
    from warp._src.context import runtime  # no public query; a Warp without it skips the test

    return 90 in getattr(runtime, "nvrtc_supported_archs", ())


pytestmark = pytest.mark.skipif(not _nvrtc_sm90(), reason="Warp's NVRTC cannot compile for sm_90 here")


@pytest.fixture(scope="module")
def forward_overloads():
    """bev_pool_forward's overloads by their feature vector type, compiled once for the module's tests."""
    return {o.array_types[-1]: o for o in kernel_ptx("attbev_warp.kernels.frustum", "bev_pool_forward")}


def test_bev_pool_forward_reads_feature_rows_as_vectors(forward_overloads):
    """Each overload's unrolled 4-point loop loads its 4 feature rows with one vector load each (16 bytes for
    float32, 8 for float16 and bfloat16) through the read-only cache; 16 loads in all with the 4 depth values and
    the 8 ranks."""
    want = {"wp::vec_t<4, wp::float32>": "ld.global.nc.v4.s32", "wp::vec_t<4, wp::float16>": "ld.global.nc.v2.s32",
            "wp::vec_t<4, wp::bfloat16>": "ld.global.nc.v2.s32"}
    assert set(want) <= set(forward_overloads), sorted(forward_overloads)
    for vec, load in want.items():
        loops = [global_ops(ins, "ld.global") for ins in forward_overloads[vec].blocks.values()]
        assert any(c[load] == 4 and sum(c.values()) == 16 for c in loops), (vec, loops)


def test_bev_pool_forward_stores_cell_major_rows_as_vectors(forward_overloads):
    """A chunk's 4 channels go out with one store on the cell-major path (store_four): 16 bytes for float32
    outputs, 8 for float16 / bfloat16 outputs; the partial sums (float32) with one 16-byte store."""
    for vec, store in (("wp::vec_t<4, wp::float32>", "st.global.v4.f32"), ("wp::vec_t<4, wp::float16>", "st.global.v4.u16"),
                       ("wp::vec_t<4, wp::bfloat16>", "st.global.v4.u16")):
        stores = sum((global_ops(ins, "st.global") for ins in forward_overloads[vec].blocks.values()), start=Counter())
        want = 2 if vec.endswith("float32>") else 1
        assert stores[store] == want and stores["st.global.v4.f32"] >= 1, (vec, stores)


def test_bev_pool_forward_registers_allow_six_blocks(forward_overloads):
    """Every overload's register count is read from the cubin, and the float32 and float16 forwards take at most
    40 registers a thread, so an SM holds 6 blocks of 256 threads (75% occupancy; ncu read 40 on the H100, and
    the loop waits on loads, so fewer threads in flight cost time); 41-48 registers would leave 5 blocks."""
    registers = kernel_registers("attbev_warp.kernels.frustum", "bev_pool_forward")
    assert set(registers) == {o.name for o in forward_overloads.values()}, sorted(registers)
    assert all(0 < n <= 255 for n in registers.values()), registers
    for vec in ("wp::vec_t<4, wp::float32>", "wp::vec_t<4, wp::float16>"):
        assert registers[forward_overloads[vec].name] <= 40, (vec, registers)


def test_segment_forward_fits_four_blocks_and_loads_its_tiles_from_shared_memory():
    """The segment forward (a native snippet in kernels/frustum.py) takes at most 128 registers a thread (its launch
    bounds: 4 blocks of 128 threads an SM; 139 uncapped), one barrier, and in its row loops reads the depth values
    and feature vectors from shared memory (16-byte loads) with no global load; a cell's row goes out by streaming
    (evict-first) vector stores, a slot's by plain ones."""
    stores = {"wp::float32": "st.global.cs.v4.s32", "wp::float16": "st.global.cs.v2.s32",
              "wp::bfloat16": "st.global.cs.v2.s32"}  # by the data type (the overload's first array type)
    overloads = {o.array_types[0]: o for o in kernel_ptx("attbev_warp.kernels.frustum", "bev_pool_segments")}
    assert set(overloads) == set(stores), sorted(overloads)
    registers = kernel_registers("attbev_warp.kernels.frustum", "bev_pool_segments")
    for vec, store in stores.items():
        o = overloads[vec]
        assert 0 < registers[o.name] <= 128, (vec, registers)
        block_barriers = [i for ins in o.blocks.values() for i in ins if i.startswith("bar") and ".warp." not in i]
        assert len(block_barriers) == 1, (vec, block_barriers)  # __syncwarp is bar.warp.sync
        # the row loops (a whole pass and the partial one): per row one 4-segment and five 4-channel loads
        rows = [ins for ins in o.blocks.values() if any(i.startswith("ld.shared.v4.f32") for i in ins)]
        assert sum(i.startswith("ld.shared.v4.f32") for ins in rows for i in ins) == 12, vec
        assert all(not global_ops(ins, "ld.global") for ins in rows), vec
        assert sum(global_ops(ins, "st.global.cs")[store] for ins in o.blocks.values()) >= 1, vec
        assert sum(global_ops(ins, "st.global")["st.global.v4.f32"] for ins in o.blocks.values()) >= 1, vec