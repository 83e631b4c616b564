"""Which implementation the public ops run, and how they reach it.

``with ops.reference_ops(): model(batch)`` runs a whole model on the pure-torch references (for
side-by-side benchmarks and for checking a model end to end against them); each public op starts with
``if _mode.reference(): return <op>_reference(...)``. Otherwise it runs its Warp kernels through a
``torch.library`` custom op (:func:`custom_op`, :func:`call`): the op is what ``torch.compile``, export,
fake tensors, functorch, the profiler and autograd see; plain eager calls that need none of them skip
its dispatch.
"""

from __future__ import annotations

import contextlib
from typing import Callable

import torch
from torch._library.custom_ops import CustomOpDef

_REFERENCE = False


def reference() -> bool:
    """True inside :func:`reference_ops`."""
    return _REFERENCE


@contextlib.contextmanager
def reference_ops(enabled: bool = True):
    """Route the public ops to their pure-torch ``*_reference`` twins inside this block (not thread-safe:
    it is a process-wide switch, meant for benchmarks and tests)."""
    global _REFERENCE
    before, _REFERENCE = _REFERENCE, bool(enabled)
    try:
        yield
    finally:
        _REFERENCE = before


def custom_op(name: str) -> Callable[[Callable], CustomOpDef]:
    """Decorator: ``torch.library.custom_op(name, mutates_args=())`` (every op here is functional) that keeps
    the undecorated function as the op's ``eager`` attribute, for :func:`call`."""

    def register(fn: Callable) -> CustomOpDef:
        op = torch.library.custom_op(name, fn, mutates_args=())
        op.eager = fn
        return op

    return register


_PLAIN = (torch.Tensor, torch.nn.Parameter)


def _needs_dispatch(args, grad: bool) -> bool:
    """Whether a tensor of ``args`` (or of a list among them) is a subclass or needs a gradient."""
    for a in args:
        if isinstance(a, torch.Tensor):
            if type(a) not in _PLAIN or grad and a.requires_grad:
                return True
        elif isinstance(a, (list, tuple)) and _needs_dispatch(a, grad):
            return True
    return False


def call(op: CustomOpDef, *args):
    """``op(*args)``, or ``op.eager(*args)`` (its implementation: the same result) where the dispatcher would add
    only its host cost, ~10 us a call (2-core CPU, a no-op custom op against a function call): no tensor argument
    is a subclass (fake, functional, ...) or needs a gradient, and no compiler, tracer, torch dispatch mode,
    functorch transform or profiler (which names the ops) is active."""
    if (torch.compiler.is_compiling() or torch._C._len_torch_dispatch_stack() or torch.autograd._profiler_enabled()
            or torch._C._are_functorch_transforms_active() or torch._C._get_tracing_state() is not None):
        return op(*args)
    return op(*args) if _needs_dispatch(args, torch.is_grad_enabled()) else op.eager(*args)
