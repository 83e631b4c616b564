"""Sparse-conv benchmarks on the 10-sweep cloud's voxels (BEVFusion grid 1440 x 1440 x 41)."""

from __future__ import annotations

import torch
from torch.nn import functional as F

from attbev_warp.bench.harness import Case
from attbev_warp.nn import DynamicSimpleVFE
from attbev_warp.nn.sparse import BEVFusionSparseEncoder, SparseTensor, SubMConv3d
from attbev_warp.ops import sparse as sparse_ops
from attbev_warp.testing import BEVFUSION_RANGE, BEVFUSION_VOXEL_SIZE, sweeps_cloud

SHAPE = (1440, 1440, 41)


def _levels(coords: torch.Tensor) -> list[tuple[torch.Tensor, list[int]]]:
    """The sites and grid of each resolution of the encoder (its three stride-2 convolutions)."""
    levels = [(coords, list(SHAPE))]
    for padding in (1, 1, (1, 1, 0)):
        levels.append(sparse_ops.output_sites(*levels[-1], 3, 2, padding))
    return levels


def _encode(encoder: BEVFusionSparseEncoder, feats: torch.Tensor, coords: torch.Tensor, dtype=None):
    """Inference as the detector runs it: no autograd graph, optionally under autocast."""
    with torch.no_grad(), torch.autocast(coords.device.type, dtype or torch.float32, enabled=dtype is not None):
        return encoder(feats, coords, 1)


def cases(device: torch.device) -> list[Case]:
    feats, coords = DynamicSimpleVFE(BEVFUSION_VOXEL_SIZE, BEVFUSION_RANGE)(sweeps_cloud(10, device))
    m = coords.shape[0]
    x16 = SparseTensor(torch.randn((m, 16), device=device), coords, SHAPE, 1)
    subm = SubMConv3d(16, 16, 3, padding=1).to(device)
    encoders = {a: BEVFusionSparseEncoder(algorithm=a).to(device).eval() for a in ("auto", "fused", "pairs", "gather_gemm")}
    for e in encoders.values():
        e.load_state_dict(encoders["auto"].state_dict())
    # A 128 x 128 window around the ego, where the dense conv3d is a fair reference.
    window = ((coords[:, 1] - 720).abs() < 64) & ((coords[:, 2] - 720).abs() < 64)
    small = coords[window] - torch.tensor([0, 656, 656, 0], dtype=torch.int32, device=device)
    xs = SparseTensor(torch.randn((small.shape[0], 16), device=device), small, (128, 128, 41), 1)
    dense = xs.dense()
    weight = subm.weight.permute(0, 4, 1, 2, 3)
    size = f"{m // 1000}k sites"
    kmap = sparse_ops.kernel_map(coords, SHAPE, coords, 3, 1, 1)
    w = subm.weight.detach().reshape(16, 27, 16)
    layers = []  # each resolution's SubM 3x3x3 convolution at its encoder width, on its real sites
    for level, ((sites, shape), c) in enumerate(zip(_levels(coords), (16, 32, 64, 128)), 1):
        lmap = sparse_ops.kernel_map(sites, shape, sites, 3, 1, 1)
        pairs = sparse_ops.kernel_pairs(lmap)  # built once per map, as the layers do
        x, lw = torch.randn((sites.shape[0], c), device=device), torch.randn((c, 27, c), device=device) * 0.02
        label = f"{sites.shape[0] // 1000}k sites, {pairs.outputs.shape[0] // 1000}k pairs"
        run = {a: (lambda a=a, x=x, lw=lw, lmap=lmap, pairs=pairs: sparse_ops.sparse_conv(x, lw, lmap, a, pairs))
               for a in ("pairs", "fused", "gather_gemm")}
        layers.append(Case(f"sparse_conv {c}->{c} subm3 level {level} pairs (vs fused)", label, run["pairs"], run["fused"]))
        layers.append(Case(f"sparse_conv {c}->{c} subm3 level {level} gather_gemm (vs pairs)", label, run["gather_gemm"],
                           run["pairs"]))
    return [
        Case("sparse kernel_map subm3", size, lambda: sparse_ops.kernel_map(coords, SHAPE, coords, 3, 1, 1), None),
        Case("SubMConv3d 16->16", size, lambda: subm(x16), None),
        Case("sparse_conv 16->16 subm3 fused (vs gather_gemm)", size, lambda: sparse_ops.sparse_conv(x16.features, w, kmap, "fused"),
             lambda: sparse_ops.sparse_conv(x16.features, w, kmap, "gather_gemm")),
        *layers,
        Case("SubMConv3d 16->16 (vs dense)", f"{small.shape[0]} sites, 128x128x41",
             lambda: subm(xs), lambda: F.conv3d(dense, weight, padding=1)),
        Case("BEVFusionSparseEncoder fwd", size, lambda: _encode(encoders["auto"], feats, coords), None),
        Case("BEVFusionSparseEncoder fwd all pairs (vs all fused)", size, lambda: _encode(encoders["pairs"], feats, coords),
             # the fused kernel on CPU is one Warp thread: minutes per call
             (lambda: _encode(encoders["fused"], feats, coords)) if device.type == "cuda" else None),
        Case("BEVFusionSparseEncoder fwd all gather_gemm (vs all pairs)", size,
             lambda: _encode(encoders["gather_gemm"], feats, coords), lambda: _encode(encoders["pairs"], feats, coords)),
        Case("BEVFusionSparseEncoder fwd fp16 autocast (vs fp32)", size,
             lambda: _encode(encoders["auto"], feats, coords, torch.float16), lambda: _encode(encoders["auto"], feats, coords)),
    ]
