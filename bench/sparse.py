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


def cases(device: torch.device) -> list[Case]:
    feats, coords = DynamicSimpleVFE(BEVFUSION_VOXEL_SIZE, BEVFUSION_RANGE)(sweeps_cloud(10, device))
    m = coords.shape[0]
    x16 = SparseTensor(torch.randn((m, 16), device=device), coords, SHAPE, 1)
    subm = SubMConv3d(16, 16, 3, padding=1).to(device)
    encoder = BEVFusionSparseEncoder().to(device).eval()
    # A 128 x 128 window around the ego, where the dense conv3d is a fair reference.
    window = ((coords[:, 1] - 720).abs() < 64) & ((coords[:, 2] - 720).abs() < 64)
    small = coords[window] - torch.tensor([0, 656, 656, 0], dtype=torch.int32, device=device)
    xs = SparseTensor(torch.randn((small.shape[0], 16), device=device), small, (128, 128, 41), 1)
    dense = xs.dense()
    weight = subm.weight.permute(0, 4, 1, 2, 3)
    size = f"{m // 1000}k sites"
    kmap = sparse_ops.kernel_map(coords, SHAPE, coords, 3, 1, 1)
    pairs = sparse_ops.kernel_pairs(kmap)  # built once per map, as the layers do
    w = subm.weight.detach().reshape(16, 27, 16)
    wide = {c: (torch.randn((m, c), device=device), torch.randn((c, 27, c), device=device) * 0.02) for c in (16, 64, 128)}
    return [
        Case("sparse kernel_map subm3", size, lambda: sparse_ops.kernel_map(coords, SHAPE, coords, 3, 1, 1), None),
        Case("SubMConv3d 16->16", size, lambda: subm(x16), None),
        Case("sparse_conv 16->16 subm3 fused (vs gather_gemm)", size, lambda: sparse_ops.sparse_conv(x16.features, w, kmap, "fused"),
             lambda: sparse_ops.sparse_conv(x16.features, w, kmap, "gather_gemm")),
        *[Case(f"sparse_conv {c}->{c} subm3 pairs (vs fused)", size, lambda x=x, w=w: sparse_ops.sparse_conv(x, w, kmap, "pairs", pairs),
               lambda x=x, w=w: sparse_ops.sparse_conv(x, w, kmap, "fused")) for c, (x, w) in wide.items()],
        Case("SubMConv3d 16->16 (vs dense)", f"{small.shape[0]} sites, 128x128x41",
             lambda: subm(xs), lambda: F.conv3d(dense, weight, padding=1)),
        Case("BEVFusionSparseEncoder fwd", size, lambda: encoder(feats, coords, 1), None),
    ]
