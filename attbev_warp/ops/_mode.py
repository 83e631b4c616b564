"""Which implementation the public ops run, and how they reach it.

``with ops.reference_ops(): model(batch)`` runs a whole model on the pure-torch references (for
side-by-side benchmarks and for checking a model end to end against them); each public op starts with
``if _mode.reference(): return <op>_reference(...)``. Otherwise it runs its Warp kernels through a
``torch.library`` custom op (:func:`custom_op`, :func:`call`): the op is what ``torch.compile``, export,
fake tensors, functorch and the profiler see; plain eager calls that need none of them skip its dispatch,
and those that need a gradient record the op's own autograd formula as a ``torch.autograd.Function``
(:func:`register_autograd`).
"""

from __future__ import annotations

import contextlib
import inspect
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


def register_autograd(op: CustomOpDef, backward: Callable, setup_context: Callable) -> None:
    """``op.register_autograd(backward, setup_context=setup_context)``, and the same formula as a
    ``torch.autograd.Function`` (``op.function``) that :func:`call` applies in plain eager mode when a tensor
    argument needs a gradient. It does what the op's autograd kernel does (torch._library.autograd: the
    implementation with autograd off, ``setup_context`` with the defaults filled in, ``backward`` on the way
    back) without the dispatcher's trips into and out of the op: bev_pool's forward with gradients on a 2-core
    CPU, 254 -> 122 us of host time a call."""
    op.register_autograd(backward, setup_context=setup_context)
    defaults = tuple(p.default for p in inspect.signature(op.eager).parameters.values())

    def forward(ctx, *args):
        output = op.eager(*args)
        setup_context(ctx=ctx, inputs=args + defaults[len(args):], output=output)
        return output

    name = f"{op._namespace}_{op._name}_direct"  # grad_fn: <name>Backward
    op.function = type(name, (torch.autograd.Function,), {"forward": staticmethod(forward),
                                                         "backward": staticmethod(backward)})


_PLAIN = (torch.Tensor, torch.nn.Parameter)


def _route(args, grad: bool) -> str:
    """"eager": every tensor of ``args`` plain and none needing a gradient; "function": plain, and a gradient
    needed by a tensor argument itself (not inside a list: an autograd.Function tracks only those); "op": else."""
    route = "eager"
    for a in args:
        if isinstance(a, torch.Tensor):
            if type(a) not in _PLAIN:
                return "op"
            if grad and a.requires_grad:
                route = "function"
        elif isinstance(a, (list, tuple)) and _route(a, grad) != "eager":
            return "op"
    return route


def call(op: CustomOpDef, *args):
    """``op(*args)``, or the same result without the dispatcher's host cost (~10 us a call on a 2-core CPU, a
    no-op custom op against a function call; ~130 us more with autograd) where no tensor argument is a subclass
    (fake, functional, ...), and no compiler, tracer, torch dispatch mode, functorch transform or profiler (which
    names the ops) is active: ``op.eager(*args)`` (its implementation) where no gradient is needed,
    ``op.function.apply(*args)`` (:func:`register_autograd`) where one is."""
    if (torch.compiler.is_compiling() or torch._C._len_torch_dispatch_stack() or torch.autograd._profiler_enabled()
            or torch._C._are_functorch_transforms_active() or torch._C._get_tracing_state() is not None):
        return op(*args)
    route = _route(args, torch.is_grad_enabled())
    if route == "eager":
        return op.eager(*args)
    if route == "function" and hasattr(op, "function"):
        return op.function.apply(*args)
    return op(*args)
