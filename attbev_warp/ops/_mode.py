"""Which implementation the public ops run: the Warp kernels (default) or their pure-torch references.

``with ops.reference_ops(): model(batch)`` runs a whole model on the references (for side-by-side
benchmarks and for checking a model end to end against them); each public op starts with
``if _mode.reference(): return <op>_reference(...)``.
"""

from __future__ import annotations

import contextlib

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
