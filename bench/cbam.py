"""CBAM attention benchmarks on the fused BEV map [1, 256, 180, 180] (eager and torch.compile references)."""

from __future__ import annotations

import torch

from attbev_warp import ops
from attbev_warp.bench.harness import Case
from attbev_warp.nn import CBAM, cbam_reference


def _graphed(fn, x):
    """fn(x) captured in a CUDA graph (replay: no host launch gaps), or None where capture fails."""
    try:
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(3):  # warm-up outside the capture: Warp modules load, torch caches fill
                fn(x)
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            fn(x)
        return graph.replay
    except RuntimeError as err:  # reported, not hidden: the row is left out
        print(f"cbam bench: CUDA graph capture failed: {err}")
        return None


def cases(device: torch.device) -> list[Case]:
    module = CBAM(256).to(device).eval()
    gen = torch.Generator(device=device).manual_seed(0)
    x = torch.randn((1, 256, 180, 180), generator=gen, device=device)
    xg = x.clone().requires_grad_(True)
    eager = lambda t: cbam_reference(module, t)  # noqa: E731
    compiled = torch.compile(eager)

    def fwd_bwd(fn):
        def run():
            xg.grad = None
            fn(xg).sum().backward()
        return run

    def inference(fn, t):  # forwards as a detector runs them: no autograd (the spatial BatchNorm is folded, cached)
        def run():
            with torch.no_grad():
                return fn(t)
        return run

    size = "1x256x180x180"
    pooled = ops.spatial_pool(x)
    conv_bn = lambda p: torch.sigmoid(module.spatial_bn(module.spatial(p)))  # noqa: E731
    out = [
        Case("cbam fwd fp32", size, inference(module, x), inference(eager, x)),
        Case("cbam fwd fp32 (vs compiled)", size, inference(module, x), inference(compiled, x)),
        Case("cbam spatial attention (vs conv + BN + sigmoid)", "1x2x180x180, k=7",
             inference(module.spatial_scale, pooled), inference(conv_bn, pooled)),
        Case("cbam fwd+bwd fp32", size, fwd_bwd(module), fwd_bwd(eager)),
        Case("cbam fwd+bwd fp32 (vs compiled)", size, fwd_bwd(module), fwd_bwd(compiled)),
    ]
    if device.type == "cuda":
        with torch.no_grad():
            ours, ref = _graphed(module, x), _graphed(eager, x)
        if ours is not None and ref is not None:
            out.append(Case("cbam fwd fp32 CUDA graph (vs eager graph)", size, ours, ref))
    for dtype in (torch.float16, torch.bfloat16):
        half, xh = CBAM(256).to(device, dtype).eval(), x.to(dtype)
        out.append(Case(f"cbam fwd {str(dtype)[6:]}", size, inference(half, xh),
                        inference(lambda t, m=half: cbam_reference(m, t), xh)))
    return out
