"""Process-level behaviour: Warp debug mode, CUDA streams, the CLI."""

import json
import subprocess
import sys
import textwrap

import pytest
import torch

from attbev_warp import cli, ops
from attbev_warp.testing import random_cloud
from conftest import requires_cuda

DEBUG_SCRIPT = textwrap.dedent(
    """
    import math, sys, torch, warp as wp
    wp.config.mode = "debug"  # bounds-checked kernels: an out-of-bounds access aborts the process
    from attbev_warp import ops
    from attbev_warp.testing import random_cloud
    device = sys.argv[1]
    pts = random_cloud(3000, seed=9, device=device)
    pts[::7, 0] = math.nan
    pts[::11, 1] = math.inf
    vs, pcr = [1.0, 1.0, 0.5], [-40.0, -40.0, -5.0, 40.0, 40.0, 3.0]
    b = torch.randint(0, 3, (3000,), device=device)
    v = ops.voxelize(pts, vs, pcr, b)
    want = ops.voxelize_reference(pts, vs, pcr, b)
    assert all(torch.equal(x, y) for x, y in zip(v, want))
    f = pts.clone().requires_grad_(True)
    ops.dynamic_scatter(f, v.point2voxel, v.coords.shape[0], "max").sum().backward()
    h = ops.hard_voxelize(pts, vs, pcr, 4, 500)
    assert all(torch.equal(x, y) for x, y in zip(h, ops.hard_voxelize_reference(pts, vs, pcr, 4, 500)))
    assert ops.unique_keys(torch.tensor([3, -1, 3], device=device)).keys.tolist() == [3]
    from attbev_warp.testing import real_frame_points, real_rig
    rig = real_rig(device)
    small = dict(image_size=(64, 176), feature_size=(8, 22), dbound=(1.0, 60.0, 4.0))
    geometry = ops.frustum_geometry(rig["cam2lidar"], rig["camera_intrinsics"], rig["img_aug"], rig["lidar_aug"], **small)
    geometry[0, 0, 0, 0, 0] = math.nan
    plan = ops.bev_pool_plan(geometry, exact_bevfusion=True)
    depth = torch.rand(geometry.shape[:5], device=device, requires_grad=True)
    feats = torch.rand((1, 6, 3, 8, 22), device=device, requires_grad=True)
    ops.bev_pool(depth, feats, plan).sum().backward()
    ops.points_to_depth([real_frame_points(device)], rig["lidar2image"], rig["img_aug"], rig["lidar_aug"])
    from attbev_warp.nn import CBAM
    fmap = torch.randn(2, 24, 7, 5, device=device, requires_grad=True)
    CBAM(24).to(device)(fmap).sum().backward()
    print("debug-ok")
    """
)


def test_debug_mode_kernels_stay_in_bounds(device):
    """Every voxel, camera and CBAM kernel under Warp's debug mode (bounds checks), in a subprocess: an OOB access kills it."""
    proc = subprocess.run([sys.executable, "-c", DEBUG_SCRIPT, str(device)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert "debug-ok" in proc.stdout


@requires_cuda
def test_runs_on_torch_current_stream():
    """Work queued on a side stream must be ordered with the op (no missing dependency)."""
    side = torch.cuda.Stream()
    pts = random_cloud(200000, seed=3, device="cuda")
    vs, pcr = [0.2, 0.2, 0.2], [-40.0, -40.0, -5.0, 40.0, 40.0, 3.0]
    want = ops.voxelize_reference(pts, vs, pcr)
    with torch.cuda.stream(side):
        shifted = pts * 1.0  # produced on the side stream, consumed at once by the op
        torch.cuda._sleep(5_000_000)
        shifted = shifted + 0.0
        v = ops.voxelize(shifted, vs, pcr)
        out = ops.dynamic_scatter(shifted, v.point2voxel, v.coords.shape[0], "mean")
    side.synchronize()
    assert all(torch.equal(a, b) for a, b in zip(v, want))
    torch.testing.assert_close(out, ops.dynamic_scatter_reference(pts, want.point2voxel, want.coords.shape[0], "mean"))


@requires_cuda
def test_plan_scans_and_sorts_run_on_torch_current_stream():
    """The plan's Warp scans and radix sorts (wp.utils, which take no stream) follow torch's current stream too."""
    from attbev_warp.testing import real_rig

    rig = real_rig("cuda")
    geometry = ops.frustum_geometry(rig["cam2lidar"], rig["camera_intrinsics"], rig["img_aug"], rig["lidar_aug"])
    want = ops.bev_pool_plan(geometry)
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        torch.cuda._sleep(5_000_000)
        moved = geometry * 1.0  # produced on the side stream behind the sleep, consumed at once by the plan
        plan = ops.bev_pool_plan(moved)
    side.synchronize()
    assert all(torch.equal(a, b) for a, b in zip(plan[:10], want[:10]))
    assert all(torch.equal(a, b) for a, b in zip(plan.segments[:6], want.segments[:6]))


@requires_cuda
def test_unordered_voxels_are_a_valid_partition_under_contention():
    """Many points per voxel hammer the CAS path: still one voxel per key, every point counted."""
    pts = random_cloud(500000, seed=1, extent=4.0, device="cuda")
    v = ops.voxelize(pts, [1.0, 1.0, 1.0], [-4.0, -4.0, -6.0, 4.0, 4.0, 4.0], ordered=False)
    assert torch.unique(v.coords, dim=0).shape[0] == v.coords.shape[0]
    assert int(v.num_points.sum()) == int((v.point2voxel >= 0).sum()) == 500000
    assert torch.equal(torch.bincount(v.point2voxel, minlength=v.coords.shape[0]).int(), v.num_points)


def test_cli_bench_ops_writes_table_and_json(tmp_path, capsys):
    path = tmp_path / "bench.json"
    assert cli.main(["bench", "ops", "--family", "voxel", "--iters", "1", "--json", str(path)]) == 0
    out = capsys.readouterr().out
    assert "voxelize+dynamic_mean" in out and "hard_voxelize 10p/160k" in out and "ratio" in out
    rows = json.loads(path.read_text())["rows"]
    assert {r["op"] for r in rows} >= {"voxelize", "dynamic_scatter mean", "hard_voxelize 10p/160k"}
    assert all(r["ours"] > 0 and r["unit"] == "us" for r in rows)  # CPU rows: wall time only


def test_cli_bench_camera_family_runs_every_case(tmp_path):
    """Every camera case and its reference runs (one call each, full size: ~30 s on 2 cores); a reference that
    fell behind an op's signature once broke only on the GPU machine."""
    path = tmp_path / "bench.json"
    assert cli.main(["bench", "ops", "--family", "camera", "--iters", "1", "--json", str(path)]) == 0
    rows = json.loads(path.read_text())["rows"]
    assert {r["op"] for r in rows} >= {"bev_pool fwd", "bev_pool fwd+bwd", "bev_pool_plan", "frustum_geometry",
                                       "points_to_depth", "bev_pool fwd cell-major out (vs C-plane writes)"}
    assert all(r["ours"] > 0 and (r["reference"] is None or r["reference"] > 0) for r in rows)


def test_bench_harness_takes_every_wall_timing_before_the_first_profiler_session(monkeypatch):
    """A torch.profiler session slows the host path for the rest of the process (H100: the fp16 encoder 8.7 ->
    9.3 ms wall), so harness.run profiles only after every case's wall and event timings (the CUDA calls faked)."""
    from attbev_warp.bench import harness

    log = []
    monkeypatch.setattr(harness, "_sync", lambda device: None)
    monkeypatch.setattr(harness, "time_wall", lambda fn, device, iters: log.append(("wall", fn())) or 10.0 * fn())
    monkeypatch.setattr(harness, "time_events", lambda fn, iters: log.append(("gpu", fn())) or 20.0 * fn())
    monkeypatch.setattr(harness, "time_kernels", lambda fn, device, iters: log.append(("kernels", fn())) or 30.0 * fn())
    monkeypatch.setattr(harness, "peak_memory", lambda fn, device: 1.0)
    cases = [harness.Case("a", "s", lambda: 1, lambda: 2), harness.Case("b", "s", lambda: 3, None)]
    rows = harness.run(cases, torch.device("cuda"), iters=2, warmup=0)
    kinds = [k for k, _ in log]
    assert kinds.index("kernels") == len(kinds) - kinds[::-1].index("gpu")  # every wall / gpu entry comes first
    assert sorted(v for k, v in log if k == "kernels") == [1, 2, 3]
    got = {(r["op"], r["metric"]): (r["ours"], r["reference"]) for r in rows}
    assert got == {("a", "wall"): (10, 20), ("a", "gpu"): (20, 40), ("a", "kernels"): (30, 60), ("a", "memory"): (1, 1),
                   ("b", "wall"): (30, None), ("b", "gpu"): (60, None), ("b", "kernels"): (90, None),
                   ("b", "memory"): (1, None)}
    assert [r["metric"] for r in rows[:4]] == ["wall", "gpu", "kernels", "memory"]


def test_cli_rejects_unknown_family(capsys):
    assert cli.main(["bench", "ops", "--family", "nope"]) == 2
    assert "unknown family" in capsys.readouterr().err


def test_descriptor_matches_from_torch():
    """Our fast kernel-argument descriptor is exactly what wp.from_torch(return_ctype=True) builds."""
    import warp as wp

    from attbev_warp.ops import _warp

    base = torch.arange(60, dtype=torch.float64).reshape(3, 4, 5)
    for t in (base, base[:, 1:, ::2], base.transpose(0, 2), torch.empty(0, 3, dtype=torch.int32)):
        ours, theirs = _warp.arg(t), wp.from_torch(t, requires_grad=False, return_ctype=True)
        for field in ("data", "grad", "ndim", "flags"):
            assert getattr(ours, field) == getattr(theirs, field), field
        assert list(ours.shape)[: t.dim()] == list(theirs.shape)[: t.dim()]
        assert list(ours.strides)[: t.dim()] == list(theirs.strides)[: t.dim()]


def test_utils_array_is_a_shared_view_of_the_tensor():
    """The wp.array that the scans and sorts take: a view of the tensor's memory (what from_torch gives), one per
    (pointer, length, dtype, device); 2-D or strided tensors are refused, not read as something else."""
    import warp as wp

    from attbev_warp.ops import _warp

    t = torch.arange(10, dtype=torch.int32)
    a = _warp.array(t)
    theirs = wp.from_torch(t, requires_grad=False)
    assert (a.ptr, a.shape, a.dtype, a.device) == (theirs.ptr, theirs.shape, theirs.dtype, theirs.device)
    assert _warp.array(t) is a and _warp.array(t[:5]) is not a
    out = torch.empty_like(t)
    _warp.scan(t, out, inclusive=True)
    assert out.tolist() == torch.cumsum(t, 0).tolist()
    for bad in (t.view(2, 5), t[::2]):
        with pytest.raises(ValueError, match="1-D and contiguous"):
            _warp.array(bad)


def test_cli_infer_on_the_bundled_frame(tmp_path, capsys):
    from PIL import Image

    from attbev_warp.data import sample

    assert cli.main(["infer", "--preset", "attbev-tiny", "--top", "3", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "weights are random" in out and "RANDOM WEIGHTS" in out and "ca9a282c9e77460f8360f564131a8af5" in out
    for stage in ("image backbone + neck", "view transform", "voxelize + VFE", "sparse encoder", "fuser",
                  "BEV decoder (SECOND + FPN)", "head", "decode"):
        assert stage in out, stage
    det = json.loads((tmp_path / "detections.json").read_text())
    assert len(det["boxes"]) == len(det["scores"]) == len(det["labels"]) > 0 and len(det["boxes"][0]) == 9
    assert det["random_weights"] and det["stage_ms"]["sparse encoder"] > 0
    assert Image.open(tmp_path / "bev.png").size[0] > 500 and Image.open(tmp_path / "cameras.png").size == (3 * 176, 2 * 64 + 22)
    # An info file named on the command line (here the bundled one, by path) works the same way.
    assert cli.main(["infer", str(sample.INFO_FILE), "--data-root", str(sample.SAMPLE_DIR), "--preset", "attbev-tiny"]) == 0


def test_cli_bench_train_smoke(capsys):
    assert cli.main(["bench", "train", "--preset", "attbev-tiny", "--iters", "1", "--workers", "0"]) == 0
    out = capsys.readouterr().out
    assert "0 workers:" in out and "samples/s" in out and "batch 1:" in out and "ms/step" in out


def test_cli_bench_model_smoke(tmp_path, capsys):
    path = tmp_path / "model.json"
    args = ["bench", "model", "--preset", "attbev-tiny", "--ops", "warp", "reference", "--sweeps", "2", "--iters", "1",
            "--json", str(path)]
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    assert out.count("Overall fps: ") == 2 and "ms / img" in out and "| sparse encoder |" in out
    assert "peak memory not measured on CPU" in out and "nan" not in out
    rows = json.loads(path.read_text())["rows"]
    assert [r["ops"] for r in rows] == ["warp", "reference"]
    assert all(r["ms"] > 0 and r["stages_ms"]["view transform"] > 0 for r in rows)


def test_cli_train_smoke_and_resume(tmp_path, capsys):
    args = ["train", "--preset", "attbev-tiny", "--steps", "2", "--warmup", "1", "--log-every", "1", "--out", str(tmp_path)]
    assert cli.main(args) == 0
    assert (tmp_path / "last.pth").exists() and "step 2/2" in capsys.readouterr().out
    assert cli.main(args[:3] + ["--steps", "3"] + args[5:] + ["--resume"]) == 0
    out = capsys.readouterr().out
    assert "resumed from" in out and "at step 2" in out and "step 3/3" in out


def test_recorded_launch_rejects_another_dtype():
    """A recorded launch swaps raw pointers: a tensor of another dtype would be read as the recorded one."""
    from attbev_warp.kernels import cbam as K
    from attbev_warp.ops import _warp

    part, out = torch.ones(2, 4), torch.empty(2)
    kernel = K.SUM_LANES[_warp.wp_dtype(torch.float32)]  # out[r] = sum of part[r]
    _warp.launch(kernel, 2, [part], [out], out)
    assert torch.equal(out, torch.full((2,), 4.0))
    with pytest.raises(TypeError, match="tensor arguments must be"):
        _warp.launch(kernel, 2, [part.double()], [out], out)


def test_recorded_launch_sets_what_changed():
    """A recorded launch re-sets only the arguments and dimensions that differ from its last launch (arg() shares
    one descriptor per pointer, shape, strides and dtype): new values behind the same descriptor, another pointer,
    another dimension and another scalar all take effect."""
    from attbev_warp.kernels import cbam as K
    from attbev_warp.ops import _warp

    x, out = torch.arange(8.0).view(2, 4), torch.zeros(2)
    lanes = K.SUM_LANES[_warp.wp_dtype(torch.float32)]  # out[r] = sum of x[r]
    _warp.launch(lanes, 2, [x], [out], out)
    assert out.tolist() == [6.0, 22.0]
    assert _warp.arg(x) is _warp.arg(x) and _warp.arg(x[1:]) is not _warp.arg(x)
    x.add_(1.0)  # same storage: the same descriptor reads the new values
    _warp.launch(lanes, 2, [x], [out], out)
    assert out.tolist() == [10.0, 26.0]
    _warp.launch(lanes, 1, [x[1:]], [out], out)  # another pointer and dimension
    assert out.tolist() == [26.0, 26.0]
    grad_avg, grad_max, arg = torch.full((1,), 4.0), torch.zeros(1), torch.full((1,), -1, dtype=torch.int32)
    rows = torch.zeros(1, 4)
    backward = K.CHANNEL_POOL_BACKWARD[_warp.wp_dtype(torch.float32)]  # rows = grad_avg / count (no arg-max)
    for count in (4, 2):
        _warp.launch(backward, (1, 1), [grad_avg, grad_max, arg, count, 1], [_warp.arg(rows, 1)], rows)
        assert rows.flatten().tolist() == [4.0 / count] * 4


def test_vector_arguments_must_be_aligned():
    """8- and 16-byte vectors are moved with one access on CUDA (kernels/common.py): a misaligned one is refused."""
    from attbev_warp.ops import _warp

    storage = torch.zeros(64)
    _warp.arg(storage[:32].view(8, 4), 1)  # 16-byte aligned
    with pytest.raises(ValueError, match="aligned"):
        _warp.arg(storage[1:33].view(8, 4), 1)  # 4 bytes off
    with pytest.raises(ValueError, match="aligned"):
        _warp.arg(storage[:60].view(10, 6)[:, :4], 1)  # rows 24 bytes apart
    halves = storage.half()
    _warp.arg(halves[4:36].view(8, 4), 1)  # half 4-vectors: 8 bytes, 8 bytes off
    with pytest.raises(ValueError, match="aligned"):
        _warp.arg(halves[2:34].view(8, 4), 1)


def test_cuda_kernels_load_whole_vectors():
    """The CUDA build (sm_90 PTX, compiled here without a GPU) moves 4-vectors with one instruction, not four:
    Warp's vectors have their scalar's alignment, so a plain vector index compiles to scalar loads."""
    import re

    import warp as wp

    from attbev_warp.kernels import cbam, frustum, sparse

    out = {}
    for module in (sparse, frustum, cbam):
        (path,) = [p for p in wp.compile_aot_module(module, arch=90, use_ptx=True) if str(p).endswith(".ptx")]
        for entry in re.split(r"\.visible \.entry ", path.read_text(errors="replace"))[1:]:
            out[entry.split("(")[0]] = entry

    def ops(name):  # every overload of the kernel
        return "".join(v for k, v in out.items() if k.startswith(name + "_"))
    for name in ("gather_rows", "gather_columns", "cbam_apply_forward", "spatial_pool_backward_x"):
        assert "ld.global.nc.v4" in ops(name) and "st.global.v4" in ops(name), name
    assert "st.global.v4" in ops("channel_pool_backward")
    for name in ("gather_conv", "bev_pool_forward", "bev_pool_backward_depth", "bev_pool_backward_feats",
                 "bev_pool_backward_warp"):
        assert "ld.global.nc.v4" in ops(name), name
    for name in ("bev_pool_backward_warp", "channel_pool_finish_warp", "sum_lanes_warp", "spatial_attention_forward"):
        assert "shfl.sync" in ops(name), name  # lanes meet through register shuffles
    assert "ld.global.nc.v2" in ops("bev_pool_forward")  # the 8-byte 4-vectors of half types


@ops._mode.custom_op("attbev_test::scaled")
def _scaled(x: torch.Tensor, factor: float = 2.0) -> torch.Tensor:
    return x * factor


def _scaled_setup(ctx, inputs, output):
    ctx.factor, ctx.inputs = inputs[1], len(inputs)


_scaled.register_fake(lambda x, factor: torch.empty_like(x))
ops._mode.register_autograd(_scaled, lambda ctx, grad: (grad * ctx.factor, None), _scaled_setup)


def _eager_calls(fn):
    """How many times ``_mode.call(_scaled, ...)`` inside ``fn`` took the op's eager implementation (and fn's result)."""
    calls, eager = [], _scaled.eager
    _scaled.eager = lambda *args: calls.append(1) or eager(*args)
    try:
        result = fn()
    finally:
        _scaled.eager = eager
    return len(calls), result


def test_call_skips_the_dispatcher_only_in_plain_eager():
    """``_mode.call`` runs the op's function directly in plain eager mode (with a gradient needed: inside the op's
    autograd formula as an autograd.Function), and the custom op wherever torch has to see it: torch.compile,
    fake tensors, the profiler."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    from attbev_warp.ops import _mode

    x, leaf = torch.arange(4.0), torch.arange(4.0, requires_grad=True)
    run = lambda t: _mode.call(_scaled, t, 3.0)  # noqa: E731
    n, out = _eager_calls(lambda: run(x))
    assert n == 1 and torch.equal(out, x * 3)
    with torch.no_grad():
        assert _eager_calls(lambda: run(leaf))[0] == 1  # no graph to record
    n, out = _eager_calls(lambda: run(leaf))
    assert n == 1 and type(out.grad_fn).__name__ == "attbev_test_scaled_directBackward"
    out.sum().backward()
    assert torch.equal(leaf.grad, torch.full((4,), 3.0))
    with torch.profiler.profile():  # the op's own autograd kernel: the same gradient
        n, out = _eager_calls(lambda: run(leaf))
        assert n == 0 and "GeneratedBackwardFor" in type(out.grad_fn).__name__
        assert torch.equal(torch.autograd.grad(out.sum(), leaf)[0], torch.full((4,), 3.0))
    out = _mode.call(_scaled, leaf)  # factor left to its default: setup_context gets it filled in, as from the op
    assert out.grad_fn.inputs == 2 and torch.equal(torch.autograd.grad(out.sum(), leaf)[0], torch.full((4,), 2.0))
    with torch.profiler.profile() as prof:
        assert _eager_calls(lambda: run(x))[0] == 0
    assert any(e.name == "attbev_test::scaled" for e in prof.events())
    with FakeTensorMode() as mode:
        n, out = _eager_calls(lambda: run(mode.from_tensor(x)))
    assert n == 0 and out.shape == (4,)
    n, out = _eager_calls(lambda: torch.compile(run, backend="eager", fullgraph=True)(x))
    assert n == 0 and torch.equal(out, x * 3)
