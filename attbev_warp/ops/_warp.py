"""The one bridge between torch tensors and Warp launches, shared by every op.

Rules it enforces, so that no op has to remember them:

* Warp is initialised once, quietly, before any ``from_torch``.
* Tensors are wrapped with ``requires_grad=False`` (a grad-requiring tensor would
  otherwise get a ``.grad`` allocated behind the caller's back) and, for kernel
  arguments, as the cheap ctypes descriptor.
* Launches of one op run on torch's current CUDA stream (``stream_scope``), so
  they are ordered with the torch work around them without any synchronisation.
* torch allocates every output; Warp only ever sees views of torch memory.
"""

from __future__ import annotations

import contextlib
import functools

import torch
import warp as wp


@functools.cache
def init() -> None:
    wp.config.log_level = wp.LOG_WARNING  # no "Module ... load" lines on every first launch
    wp.init()


@functools.cache
def _device(torch_device: torch.device):
    init()
    return wp.device_from_torch(torch_device)


def device(t: torch.Tensor):
    """The Warp device holding tensor ``t``."""
    return _device(t.device)


def stream_scope(t: torch.Tensor):
    """Context that puts this op's Warp launches on torch's current stream of ``t``'s device.

    One scope per op, not per launch: building it costs a few microseconds.
    """
    if not t.is_cuda:
        return contextlib.nullcontext()
    init()
    return wp.ScopedStream(wp.stream_from_torch(t.device), sync_enter=False)


_WP_DTYPES = {
    torch.float32: wp.float32,
    torch.float64: wp.float64,
    torch.int32: wp.int32,
    torch.int64: wp.int64,
}


def wp_dtype(dtype: torch.dtype):
    return _WP_DTYPES[dtype]


def arg(t: torch.Tensor, dtype=None):
    """``t`` as a kernel argument (ctypes descriptor; keeps torch's strides)."""
    return wp.from_torch(t, dtype=dtype, requires_grad=False, return_ctype=True)


def array(t: torch.Tensor, dtype=None) -> wp.array:
    """``t`` as a full ``wp.array`` (needed by ``wp.utils`` routines)."""
    return wp.from_torch(t, dtype=dtype, requires_grad=False)


def launch(kernel, dim, inputs, outputs, like: torch.Tensor) -> None:
    """Launch ``kernel``; ``inputs``/``outputs`` may mix tensors (wrapped here) and scalars."""
    wp.launch(
        kernel,
        dim=dim,
        inputs=[arg(a) if isinstance(a, torch.Tensor) else a for a in inputs],
        outputs=[arg(a) for a in outputs],
        device=device(like),
    )


def radix_sort_pairs(keys: torch.Tensor, values: torch.Tensor, count: int, end_bit: int) -> None:
    """Stable in-place sort of ``keys[:count]`` carrying ``values[:count]``.

    Both tensors are contiguous with at least ``2 * count`` entries (the upper
    half is scratch); only bits ``[0, end_bit)`` of the non-negative keys are used.
    """
    if count > 1:
        wp.utils.radix_sort_pairs(array(keys), array(values), count, 0, max(end_bit, 1))


def scan(values: torch.Tensor, out: torch.Tensor, inclusive: bool) -> None:
    """Prefix sum of a 1-D tensor into ``out`` (same length and dtype)."""
    if values.numel() > 0:
        wp.utils.array_scan(array(values), array(out), inclusive=inclusive)
