"""Sparse 3D convolution (spconv-like API) on Warp kernel maps and torch GEMMs.

Convolution is output-stationary: for each kernel offset k (in a fixed order) the output
rows gather their input row through the kernel map and add ``gathered @ W_k``. No scatter
is needed in the forward, so its sum order is fixed (bit-identical run to run).
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from attbev_warp.ops import sparse as sparse_ops


class SparseTensor:
    """Active sites of a [B, C, X, Y, Z] grid: ``features [M, C]``, ``indices int32 [M, 4]`` as (b, x, y, z),
    distinct rows. ``indice_dict`` caches kernel maps per ``indice_key`` across layers."""

    def __init__(self, features: Tensor, indices: Tensor, spatial_shape: Sequence[int], batch_size: int, indice_dict=None):
        if features.dim() != 2 or indices.shape != (features.shape[0], 4) or indices.dtype != torch.int32:
            raise ValueError(
                f"features must be [M, C] and indices int32 [M, 4]; got {tuple(features.shape)} and "
                f"{tuple(indices.shape)} {indices.dtype}"
            )
        self.features, self.indices = features, indices
        self.spatial_shape, self.batch_size = [int(s) for s in spatial_shape], int(batch_size)
        self.indice_dict = {} if indice_dict is None else indice_dict

    def replace_feature(self, features: Tensor) -> "SparseTensor":
        return SparseTensor(features, self.indices, self.spatial_shape, self.batch_size, self.indice_dict)

    def dense(self) -> Tensor:
        """[B, C, X, Y, Z] with inactive sites exactly 0."""
        out = self.features.new_zeros((self.batch_size, *self.spatial_shape, self.features.shape[1]))
        i = self.indices.long()
        out[i[:, 0], i[:, 1], i[:, 2], i[:, 3]] = self.features
        return out.permute(0, 4, 1, 2, 3).contiguous()


class _SparseConv(nn.Module):
    subm = False

    def __init__(self, in_channels: int, out_channels: int, kernel_size, stride=1, padding=0, bias: bool = False,
                 indice_key: str | None = None):
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size = sparse_ops._triple("kernel_size", kernel_size, 1)
        self.stride = [1, 1, 1] if self.subm else sparse_ops._triple("stride", stride, 1)
        # A submanifold kernel is centred on its site whatever padding says, as in spconv.
        self.padding = [k // 2 for k in self.kernel_size] if self.subm else sparse_ops._triple("padding", padding, 0)
        self.indice_key = indice_key
        # spconv 2 layout [Cout, kx, ky, kz, Cin]: spconv and mmdet3d BEVFusion weights load as they are.
        self.weight = nn.Parameter(torch.empty(out_channels, *self.kernel_size, in_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        fan_in = in_channels * self.kernel_size[0] * self.kernel_size[1] * self.kernel_size[2]
        nn.init.uniform_(self.weight, -fan_in**-0.5, fan_in**-0.5)

    def _sites(self, x: SparseTensor) -> tuple[Tensor, list[int], Tensor]:
        key = (self.indice_key, self.subm, tuple(self.kernel_size), tuple(self.stride), tuple(self.padding))
        if self.indice_key is not None and key in x.indice_dict:
            return x.indice_dict[key]
        if self.subm:
            out_coords, out_shape = x.indices, x.spatial_shape
        else:
            out_coords, out_shape = sparse_ops.output_sites(x.indices, x.spatial_shape, self.kernel_size, self.stride, self.padding)
        kmap = sparse_ops.kernel_map(x.indices, x.spatial_shape, out_coords, self.kernel_size, self.stride, self.padding)
        if self.indice_key is not None:
            x.indice_dict[key] = (out_coords, out_shape, kmap)
        return out_coords, out_shape, kmap

    def forward(self, x: SparseTensor) -> SparseTensor:
        out_coords, out_shape, kmap = self._sites(x)
        feats = torch.cat([x.features, x.features.new_zeros((1, self.in_channels))])  # row M: the missing input
        rows = torch.where(kmap < 0, x.features.shape[0], kmap).long()
        w = self.weight.reshape(self.out_channels, -1, self.in_channels).to(feats.dtype)
        out = feats.new_zeros((out_coords.shape[0], self.out_channels))
        for k in range(rows.shape[0]):
            out = out + feats[rows[k]] @ w[:, k].T
        if self.bias is not None:
            out = out + self.bias.to(out.dtype)
        return SparseTensor(out, out_coords, out_shape, x.batch_size, x.indice_dict)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
                f"padding={self.padding}, indice_key={self.indice_key!r}")


class SubMConv3d(_SparseConv):
    """Submanifold convolution: output sites = input sites; out[p] = sum_k W_k x[p - k_size // 2 + k].

    ``padding`` is accepted for spconv's signature and ignored (the kernel is centred), as spconv does.
    """

    subm = True

    def __init__(self, in_channels: int, out_channels: int, kernel_size, padding=0, bias: bool = False,
                 indice_key: str | None = None):
        super().__init__(in_channels, out_channels, kernel_size, 1, padding, bias, indice_key)


class SparseConv3d(_SparseConv):
    """Sparse convolution: output sites = every in-range site an active input reaches; size (n + 2p - k) // s + 1."""
