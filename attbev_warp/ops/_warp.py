"""The one bridge between torch tensors and Warp launches, shared by every op.

Rules it enforces, so that no op has to remember them:

* Warp is initialised once, quietly, before any ``from_torch``.
* Tensors are wrapped with ``requires_grad=False`` (a grad-requiring tensor would
  otherwise get a ``.grad`` allocated behind the caller's back) and, for kernel
  arguments, as the cheap ctypes descriptor.
* Every launch, scan and sort runs on torch's current CUDA stream of its tensors'
  device (``launch`` passes that stream; ``scan`` / ``radix_sort_pairs`` switch
  Warp's for the call), so it is ordered with the torch work around it without
  any synchronisation, and ops need no stream handling of their own.
* torch allocates every output; Warp only ever sees views of torch memory.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import math
import threading

import torch
import warp as wp

# The descriptor type wp.from_torch(..., return_ctype=True) returns; not re-exported by Warp
# 1.19. tests/test_runtime.py checks that ours matches from_torch's field by field.
from warp._src.types import array_t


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


@functools.lru_cache(maxsize=16)
def _warp_stream(index: int, handle: int) -> wp.Stream:
    # Wrapping a stream costs tens of microseconds. The handle is torch's: torch never destroys the streams of its
    # pools (an ExternalStream is its owner's to keep alive), and an op only launches on the current stream.
    return wp.Stream(_device(torch.device("cuda", index)), cuda_stream=handle)


def _current_handle(index: int) -> int:
    """torch's current CUDA stream on device ``index``, as its raw handle, without the Stream object that
    torch.cuda.current_stream builds (24 calls a plan build, ~17 us each under cProfile on an H200)."""
    return torch._C._cuda_getCurrentRawStream(index)


def _torch_stream(t: torch.Tensor) -> wp.Stream | None:
    """Warp's wrapper of torch's current stream on ``t``'s device (None on CPU)."""
    if not t.is_cuda:
        return None
    index = t.get_device()
    return _warp_stream(index, _current_handle(index))


def _stream_scope(t: torch.Tensor):
    """Context that makes torch's current stream of ``t``'s device Warp's current stream, for the wp.utils
    routines (which take no stream); a no-op on CPU and where Warp already uses that stream.
    """
    stream = _torch_stream(t)
    if stream is None or device(t).stream.cuda_stream == stream.cuda_stream:
        return contextlib.nullcontext()
    return wp.ScopedStream(stream, sync_enter=False)


_WP_DTYPES = {
    torch.float16: wp.float16,
    torch.bfloat16: wp.bfloat16,
    torch.float32: wp.float32,
    torch.float64: wp.float64,
    torch.int32: wp.int32,
    torch.int64: wp.int64,
}


def wp_dtype(dtype: torch.dtype):
    return _WP_DTYPES[dtype]


_descriptors: dict = {}  # (pointer, shape, strides, dtype, inner) -> descriptor: a pure function of the key
_MAX_DESCRIPTORS = 4096


def arg(t: torch.Tensor, inner: int = 0) -> array_t:
    """``t`` as a kernel argument descriptor; its last ``inner`` dims (contiguous) form
    the element (e.g. 2 for a ``wp.mat33`` array from a [..., 3, 3] tensor).

    What ``wp.from_torch(t, requires_grad=False, return_ctype=True)`` builds, in a
    third of its host time: a pointer, the shape and torch's strides in bytes (at
    most 4 dims remain). The descriptor does not keep ``t`` alive; the op holds its
    tensors until its launches are queued, and torch's allocator orders any reuse on
    the same stream. A descriptor depends only on the pointer, shape, strides, dtype and
    ``inner``, so it is built once per such key and shared (not to be modified): a plan's
    tensors, and the buffers torch's allocator hands out again, cost a dict lookup (2-core
    CPU: ~1 us against 4.2 us to build one, 6.8 with a vector element), and :func:`launch`
    skips re-setting an argument that is the same descriptor as last time.
    """
    return _memo(_descriptors, (t.data_ptr(), t.shape, t.stride(), t.dtype, inner), _describe, t, inner)


def _memo(table: dict, key, build, *args):
    """table[key], built as build(*args) on a miss; the table (at most _MAX_DESCRIPTORS entries) is emptied when
    full."""
    value = table.get(key)
    if value is None:
        if len(table) >= _MAX_DESCRIPTORS:
            table.clear()
        value = table[key] = build(*args)
    return value


def _describe(t: torch.Tensor, inner: int) -> array_t:
    half_vec4 = inner == 1 and t.dtype in (torch.float16, torch.bfloat16) and t.shape[-1] == 4  # 8-byte vectors
    if inner and t.dtype not in (torch.float32, torch.float64, torch.int32) and not half_vec4:
        raise TypeError(f"a [..., {', '.join(['n'] * inner)}] vector/matrix argument must be float32, float64 or int32 "
                        f"(or 4-vectors of a half type), got {t.dtype}")
    size = t.element_size()
    ndim = t.dim() - inner
    strides = [s * size for s in t.stride()[:ndim]]
    if inner == 1 and t.shape[-1] * size in (8, 16) and not aligned(t, t.shape[-1] * size):
        # the kernels move such vectors with one 8- or 16-byte access at data + i (kernels/common.py load_vector),
        # which faults on a misaligned address
        raise ValueError(f"a vector argument of {t.shape[-1] * size} bytes must be contiguous and aligned to them, "
                         f"got pointer {t.data_ptr():#x} and byte strides {strides}")
    return array_t(t.data_ptr(), 0, ndim, t.shape[:ndim], strides)


def aligned(t: torch.Tensor, nbytes: int) -> bool:
    """Whether t can be read as vectors of nbytes at data + i (kernels/common.py load_vector): contiguous, its base
    pointer and the byte strides of its leading dims (all but the last) multiples of nbytes."""
    return (t.is_contiguous() and t.data_ptr() % nbytes == 0
            and all(s * t.element_size() % nbytes == 0 for s in t.stride()[:-1]))


def flat(t: torch.Tensor) -> torch.Tensor:
    """A 1-D view of t's storage in memory order (t is dense in some dimension order)."""
    return t.as_strided((t.numel(),), (1,))


def span(t: torch.Tensor) -> torch.Tensor:
    """A 1-D view of t's storage from its first element to its last (strides >= 0, any order): what a kernel that
    takes t's strides indexes."""
    return t.as_strided((1 + sum((n - 1) * st for n, st in zip(t.shape, t.stride())) if t.numel() else 0,), (1,))


def vec4_rows(t: torch.Tensor, width: int) -> torch.Tensor:
    """Dense t holding rows of ``width`` values in memory order (channels-last feats, cell-major gradients, a map's
    pixel rows) as [rows * ceil(width / 4), 4]: in place when width % 4 == 0 and the vectors are aligned, else a copy
    (rows zero-padded to a multiple of 4: the kernels read 4 values per load)."""
    rows = flat(t).view(-1, width)
    if width % 4:
        rows = torch.nn.functional.pad(rows, (0, -width % 4))
    rows = rows.view(-1, 4)
    # one 8- or 16-byte access per vector (kernels/common.py load_vector) needs them aligned: copy a view that is not
    return rows if aligned(rows, min(rows.shape[1] * rows.element_size(), 16)) else rows.clone()


_arrays: dict = {}  # (pointer, length, dtype, device) -> wp.array view: a pure function of the key, as _descriptors


def array(t: torch.Tensor) -> wp.array:
    """1-D contiguous ``t`` as a ``wp.array`` view, what the ``wp.utils`` scans and sorts take. Like :func:`arg`, it
    does not keep ``t`` alive (the caller holds ``t`` for the call) and is shared per (pointer, length, dtype,
    device): a dict lookup (2-core CPU: ~0.8 us) where ``wp.from_torch`` took ~10.7 us, for each of the ~20 arrays
    of a plan build (see camera.bev_pool_plan)."""
    if t.dim() != 1 or not t.is_contiguous():
        raise ValueError(f"a wp.utils array must be 1-D and contiguous, got shape {tuple(t.shape)}, "
                         f"strides {t.stride()}")
    return _memo(_arrays, (t.data_ptr(), t.shape[0], t.dtype, t.device), _view, t)


def _view(t: torch.Tensor) -> wp.array:
    return wp.array(ptr=t.data_ptr(), dtype=wp_dtype(t.dtype), shape=t.shape[0], device=device(t))


_recorded = threading.local()  # per thread: a recorded launch is mutated on every call


def launch(kernel, dim, inputs, outputs, like: torch.Tensor, block_dim: int = 256) -> None:
    """Launch ``kernel`` on ``like``'s device; ``inputs``/``outputs`` mix tensors (wrapped here) and scalars;
    ``block_dim`` threads a CUDA block.

    The first launch of a kernel on a device goes through ``wp.launch`` (which
    checks every argument's type) and is recorded; later ones only swap the
    arguments and launch dimensions of that record that differ from its last launch
    (2-core CPU: 12.5 us against 15.0 us for ``wp.launch`` with the same descriptors, 4 arrays,
    before the unchanged ones were skipped). Arrays go in as descriptors, unconverted, so a later
    call must pass the tensor dtypes of the first: a different one raises
    TypeError (read as the recorded dtype, it would be garbage or misaligned).
    """
    if (dim if isinstance(dim, int) else math.prod(dim)) == 0:
        return
    dev = device(like)
    values = (*inputs, *outputs)
    dtypes = tuple(a.dtype for a in values if isinstance(a, torch.Tensor))
    args = [arg(a) if isinstance(a, torch.Tensor) else a for a in values]
    cache = _recorded.__dict__.setdefault("launches", {})
    key = (kernel, dev.alias, block_dim)
    entry = cache.get(key)
    if entry is None:
        cmd = wp.launch(kernel, dim=dim, inputs=args[: len(inputs)], outputs=args[len(inputs) :], device=dev,
                        block_dim=block_dim, record_cmd=True)
        cache[key] = [cmd, dtypes, dim, args]
    else:
        cmd, recorded, last_dim, last = entry
        if dtypes != recorded:
            raise TypeError(f"kernel {kernel.key}: tensor arguments must be {[str(d) for d in recorded]}, got "
                            f"{[str(d) for d in dtypes]}")
        if dim != last_dim:
            cmd.set_dim(dim)
            entry[2] = dim
        for i, a in enumerate(args):  # last[i] follows each set, so a failed call leaves the record consistent
            if isinstance(a, ctypes.Structure):
                if a is not last[i]:  # arg() shares one descriptor per (pointer, shape, strides, dtype)
                    cmd.set_param_at_index_from_ctype(i, a)
                    last[i] = a
            elif type(a) is not type(last[i]) or a != last[i]:
                cmd.set_param_at_index(i, a)
                last[i] = a
    cmd.launch(_torch_stream(like))


def radix_sort_pairs(keys: torch.Tensor, values: torch.Tensor, count: int, end_bit: int) -> None:
    """Stable in-place sort of ``keys[:count]`` carrying ``values[:count]``.

    Both tensors are contiguous with at least ``2 * count`` entries (the upper
    half is scratch); only bits ``[0, end_bit)`` of the non-negative keys are used.
    """
    if count > 1:
        with _stream_scope(keys):
            wp.utils.radix_sort_pairs(array(keys), array(values), count, 0, max(end_bit, 1))


def scan(values: torch.Tensor, out: torch.Tensor, inclusive: bool) -> None:
    """Prefix sum of a 1-D tensor into ``out`` (same length and dtype)."""
    if values.numel() > 0:
        with _stream_scope(values):
            wp.utils.array_scan(array(values), array(out), inclusive=inclusive)
