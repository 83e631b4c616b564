"""The shared benchmark harness: every op family contributes ``Case``s; one table, one JSON.

Per case and device it measures, after warm-up (the first calls compile Warp modules):

* ``wall``: per-call wall time including all host work (Python, launches, the
  op's own host syncs), synchronised after each call; median of ``iters`` calls.
* ``gpu`` (CUDA only): CUDA events recorded on the current stream around each
  call; median of ``iters`` calls. For ops that sync mid-way this includes the GPU
  idling while the host launches, so it is bounded below by launch overhead.
* ``kernels`` (CUDA only): the device time of every kernel and memcpy/memset the
  call issued (torch.profiler / CUPTI), summed per call, mean of ``iters`` calls:
  what the GPU itself spends, with no host gaps.

* ``memory`` (CUDA only): MB one call allocates above what was allocated before it, at its
  peak, its outputs included (``torch.cuda.max_memory_allocated``).

The ratio is reference / ours: above 1 means ours is faster (or, for memory, smaller).
"""

from __future__ import annotations

import json
import statistics
import time
from dataclasses import dataclass
from typing import Any, Callable

import torch


@dataclass
class Case:
    """One benchmark: ``ours`` and ``reference`` are zero-argument callables doing the same work."""

    op: str
    size: str
    ours: Callable[[], Any]
    reference: Callable[[], Any] | None


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_wall(fn: Callable[[], Any], device: torch.device, iters: int) -> float:
    samples = []
    for _ in range(iters):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        samples.append((time.perf_counter() - t0) * 1e6)
    return statistics.median(samples)


def time_events(fn: Callable[[], Any], iters: int) -> float:
    samples = []
    for _ in range(iters):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        end.synchronize()
        samples.append(start.elapsed_time(end) * 1e3)
    return statistics.median(samples)


def time_kernels(fn: Callable[[], Any], device: torch.device, iters: int,
                 keep: Callable[[str], bool] | None = None) -> float:
    """µs of CUDA kernels per call (torch.profiler sums); ``keep``: only the kernels whose name it accepts."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(iters):
            fn()
        _sync(device)
    total = sum(e.time_range.elapsed_us() for e in prof.events()
                if e.device_type == torch.autograd.DeviceType.CUDA and (keep is None or keep(e.name)))
    return total / iters


def measure(fn: Callable[[], Any], device: torch.device, iters: int, warmup: int) -> dict[str, float]:
    """``wall``, and on CUDA ``gpu`` and ``memory``: the metrics taken before any profiler session (see :func:`run`)."""
    for _ in range(warmup):
        fn()
    _sync(device)
    out = {"wall": time_wall(fn, device, iters)}
    if device.type == "cuda":
        out["gpu"] = time_events(fn, iters)
        out["memory"] = peak_memory(fn, device)
    return out


def peak_memory(fn: Callable[[], Any], device: torch.device) -> float:
    """MB allocated by one call above what was allocated before it, at its peak (the call's outputs included)."""
    _sync(device)
    torch.cuda.reset_peak_memory_stats(device)
    base = torch.cuda.memory_allocated(device)
    fn()
    _sync(device)
    return (torch.cuda.max_memory_allocated(device) - base) / 2**20


UNITS = {"wall": "us", "gpu": "us", "kernels": "us", "memory": "MB"}


def steps(fn: Callable[[], Any], device: torch.device, iters: int, warmup: int) -> tuple[float, float]:
    """Whole-step timing (model and training benches): median ms of ``iters`` synchronised calls after ``warmup``
    calls, and the peak GPU memory over the timed calls in MB (everything allocated, weights included; nan on CPU)."""
    for _ in range(warmup):
        fn()
    _sync(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append((time.perf_counter() - t0) * 1e3)
    peak = torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else float("nan")
    return statistics.median(times), peak


def run(cases: list[Case], device: torch.device, iters: int, warmup: int = 3) -> list[dict]:
    """Time every case; one row per (case, metric).

    The ``kernels`` metric (torch.profiler) comes after every case's wall and event timings: a profiler session
    leaves the host path slower for the rest of the process (H100, the fp16 sparse encoder: 8.76 / 8.56 ms wall in a
    fresh process, 9.32 / 9.28 ms after one), which would tax every case measured after the first."""
    timed = [(measure(c.ours, device, iters, warmup), measure(c.reference, device, iters, warmup) if c.reference else {})
             for c in cases]
    if device.type == "cuda":
        for case, (ours, ref) in zip(cases, timed):
            ours["kernels"] = time_kernels(case.ours, device, iters)
            if case.reference:
                ref["kernels"] = time_kernels(case.reference, device, iters)
    rows = []
    for case, (ours, ref) in zip(cases, timed):
        for metric in UNITS:
            if metric not in ours:
                continue
            value, r = ours[metric], ref.get(metric)
            rows.append(
                {
                    "op": case.op,
                    "size": case.size,
                    "device": str(device),
                    "metric": metric,
                    "unit": UNITS[metric],
                    "ours": round(value, 1),
                    "reference": None if r is None else round(r, 1),
                    "ratio": None if r is None or value == 0 else round(r / value, 2),
                }
            )
    return rows


def format_table(rows: list[dict]) -> str:
    head = f"{'op':<32} {'size':<26} {'device':<7} {'metric':<11} {'ours':>11} {'reference':>11} {'ratio':>7}"
    lines = [head, "-" * len(head)]
    for r in rows:
        ref = "-" if r["reference"] is None else f"{r['reference']:.1f}"
        ratio = "-" if r["ratio"] is None else f"{r['ratio']:.2f}"
        metric = f"{r['metric']} {r['unit']}"
        lines.append(f"{r['op']:<32} {r['size']:<26} {r['device']:<7} {metric:<11} {r['ours']:>11.1f} {ref:>11} {ratio:>7}")
    return "\n".join(lines)


def write_json(rows: list[dict], path: str, meta: dict) -> None:
    with open(path, "w") as f:
        json.dump({"meta": meta, "rows": rows}, f, indent=1)
