"""End-to-end detector latency, per stage, with peak memory: ``attbev bench model``.

    attbev bench model [--device cuda] [--preset attbev] [--amp none bf16] [--ops warp reference]
                       [--sweeps 10] [--graphs off on] [--iters 20]

Input: the bundled real frame (6 cameras, B = 1) with its cloud replicated into ``--sweeps`` sweeps
(10 sweeps = 346,880 points, :func:`attbev_warp.testing.sweeps_cloud`), random weights (timing does not
depend on them). The batch waits in pinned host memory and every timed call uploads it, then runs
``model.predict`` (depth map, voxelization, both branches, fuser, decoder, head and decode): latency =
upload + predict, synchronised, median of ``--iters`` after warm-up. The bev_pool plan is built on the
first call and reused, as for a fixed rig. ``--ops reference`` runs the same model on the pure-torch
reference ops (:func:`attbev_warp.ops.reference_ops`: torch.unique voxelization, the materialised lift
+ index_add, torch kernel maps). Peak memory = ``torch.cuda.max_memory_allocated`` over one call
(weights included). The stage split comes from a separate pass with :class:`StageTimer`, which
synchronises around every stage. ``--graphs on`` sets ``model.cuda_graphs`` (the fixed-shape stages
replayed as CUDA graphs, captured during the warm-up).
"""

from __future__ import annotations

import contextlib
import json
import statistics

import torch

from attbev_warp import ops
from attbev_warp.bench import harness
from attbev_warp.data import sample
from attbev_warp.models import StageTimer, build_model
from attbev_warp.testing import sweeps_cloud
from attbev_warp.train.trainer import map_tensors, to_device

DTYPES = {"none": None, "bf16": torch.bfloat16, "fp16": torch.float16}


def host_batch(image_size, sweeps: int, pin: bool) -> dict:
    """The bundled frame as a B = 1 batch on the host, its cloud replicated into ``sweeps`` sweeps."""
    batch = sample.sample_batch(image_size)
    batch["points"] = [sweeps_cloud(sweeps)]
    return map_tensors(batch, torch.Tensor.pin_memory) if pin else batch


def run(model, batch: dict, device: torch.device, amp: str, reference: bool, iters: int, warmup: int = 3) -> dict:
    """Latency (ms, median), peak memory (MB; nan on CPU) and the stage split (ms) of upload + predict."""
    dtype = DTYPES[amp]

    def call(timer=None):
        with (ops.reference_ops() if reference else contextlib.nullcontext()), \
                torch.autocast(device.type, dtype=dtype, enabled=dtype is not None):
            if timer is None:
                return model.predict(to_device(batch, device))
            with timer("upload"):
                on_device = to_device(batch, device)
            return model.predict(on_device, timer)

    ms, peak = harness.steps(call, device, iters, warmup)
    stages: dict[str, list[float]] = {}
    for _ in range(max(1, min(iters, 5))):
        timer = StageTimer(device)
        call(timer)
        for name, seconds in timer.times.items():
            stages.setdefault(name, []).append(seconds * 1e3)
    return {"ms": ms, "peak_mb": peak,
            "stages_ms": {k: statistics.median(v) for k, v in stages.items()}}


def main(args) -> int:
    device = torch.device(args.device)
    if "on" in args.graphs and device.type != "cuda":
        print("--graphs on needs --device cuda (CUDA graphs)")
        return 2
    torch.manual_seed(0)
    model = build_model(args.preset).eval().to(device)
    batch = host_batch(model.cfg.image_size, args.sweeps, pin=device.type == "cuda")
    iters = args.iters or (20 if device.type == "cuda" else 2)
    npts = batch["points"][0].shape[0]
    print(f"{args.preset} on {device}, B = 1, 6 cameras, {npts:,} points ({args.sweeps} sweeps), random weights "
          f"(timing only), upload + predict, median of {iters}")
    rows, measured = [], device.type == "cuda"  # peak memory: CUDA only (nan on CPU)
    for which in args.ops:
        for amp in args.amp:
            for graphs in args.graphs:
                model.cuda_graphs = graphs == "on"
                r = run(model, batch, device, amp, which == "reference", iters)
                label = f"{which} ops, amp {amp}" + (", CUDA graphs" if model.cuda_graphs else "")
                rows.append({"ops": which, "amp": amp, "graphs": graphs, "label": label, **r})
                memory = f"{r['peak_mb']:.0f} MB" if measured else "not measured on CPU"
                print(f"\n[{label}] {r['ms']:.1f} ms, peak memory {memory}")
                print(f"Overall fps: {1000 / r['ms']:.2f} img / s, times per image: {r['ms']:.1f} ms / img")
    names = list(rows[0]["stages_ms"])
    head = " | ".join(r["label"] for r in rows)
    print(f"\n| stage (ms, StageTimer) | {head} |\n| --- |" + " ---: |" * len(rows))
    for name in names + ["sum of stages", "latency"] + (["peak memory MB"] if measured else []):
        if name == "sum of stages":
            vals = [sum(r["stages_ms"].values()) for r in rows]
        elif name == "latency":
            vals = [r["ms"] for r in rows]
        elif name == "peak memory MB":
            vals = [r["peak_mb"] for r in rows]
        else:
            vals = [r["stages_ms"].get(name, float("nan")) for r in rows]
        print(f"| {name} | " + " | ".join(f"{v:.1f}" for v in vals) + " |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"preset": args.preset, "device": str(device), "points": npts, "iters": iters, "rows": rows}, f,
                      indent=1)
    return 0
