"""CUDA graphs for the detector's fixed-shape stages at inference.

Eager PyTorch pays host time for every kernel it launches (~5-20 µs); Swin-T on six images launches
hundreds of small kernels, so at B = 1 the GPU mostly waits for the host. A CUDA graph records a
stage's kernels once and replays them with one launch. It only fits work whose shapes, kernels and
memory do not change between calls and that never waits on the GPU (no ``.item()``, no
data-dependent sizes): the image backbone + neck, the view transform after its depth image and plan, and the
fuser + BEV decoder + head; not the voxelization, the sparse encoder or the decode, whose sizes follow the data.
"""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import Tensor
from torch.utils._pytree import tree_map


def _signature(inputs: tuple[Tensor, ...]) -> tuple:
    autocast = torch.is_autocast_enabled("cuda")
    return (tuple((tuple(t.shape), t.dtype, t.device, t.stride()) for t in inputs), autocast,
            torch.get_autocast_dtype("cuda") if autocast else None)


class CUDAGraphs:
    """Captures ``fn(*inputs)`` as a CUDA graph on its first call per (name, key, input shapes / dtypes /
    strides, autocast state) and replays it afterwards. Inputs are copied into the graph's own input
    tensors; outputs are returned as copies (a later replay overwrites the graph's). ``key`` should name
    whatever else the captured kernels read by address (the module's parameters: after ``.to()`` or
    ``.half()`` they live elsewhere). Autocast's weight-cast cache is off while capturing: a cached
    cast would be freed when the caller's autocast region ends, under a graph that still reads it.
    """

    def __init__(self) -> None:
        self._graphs: dict[tuple, tuple[torch.cuda.CUDAGraph, tuple[Tensor, ...], Any]] = {}

    def __len__(self) -> int:
        return len(self._graphs)

    def clear(self) -> None:
        self._graphs.clear()

    def __call__(self, name: str, fn: Callable[..., Any], *inputs: Tensor, key: tuple = (), replace: bool = False) -> Any:
        """``replace``: a new capture for ``name`` first frees its other graphs (a stage whose key changes with the
        data, such as the view transform's plan per calibration, would otherwise keep one graph's memory per key)."""
        sig = (name, key, *_signature(inputs))
        entry = self._graphs.get(sig)
        if entry is None:
            if replace:
                for other in [s for s in self._graphs if s[0] == name]:
                    del self._graphs[other]
            entry = self._graphs[sig] = self._capture(fn, inputs)
        graph, static_inputs, static_out = entry
        for static, x in zip(static_inputs, inputs):
            static.copy_(x)
        graph.replay()
        return tree_map(lambda t: t.clone() if isinstance(t, Tensor) else t, static_out)

    @staticmethod
    def _capture(fn: Callable[..., Any], inputs: tuple[Tensor, ...]):
        static_inputs = tuple(x.clone() for x in inputs)
        autocast = torch.is_autocast_enabled("cuda")
        dtype = torch.get_autocast_dtype("cuda")

        def call():
            with torch.autocast("cuda", dtype=dtype, enabled=autocast, cache_enabled=False):
                return fn(*static_inputs)

        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):  # warm-up off the capture: lazy inits, cuBLAS workspaces, kernel choices
            for _ in range(2):
                call()
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            static_out = call()
        return graph, static_inputs, static_out
