"""BEV fusers: BEVFusion's ConvFuser and AttBEV's CBAM-Fuser (ConvFuser followed by CBAM attention)."""

from __future__ import annotations

import functools
from collections import OrderedDict
from typing import Sequence

import torch
from torch import Tensor, nn

from attbev_warp import ops
from attbev_warp.nn.layers import fold_batchnorm, versions

POOLS = ("avg", "max")


class CBAM(nn.Module):
    """Convolutional Block Attention Module (Woo et al., 2018) on the fused Warp pools.

    Channel attention ``Mc = sigmoid(sum over pools of MLP(pool(x)))`` with one shared
    MLP ``C -> C // reduction -> C``; then spatial attention
    ``Ms = sigmoid(conv_k([mean_c(x * Mc), max_c(x * Mc)]))``; output ``x * Mc * Ms``.

    Args:
        channels: C.
        reduction: MLP bottleneck ratio (hidden = max(C // reduction, 1)).
        spatial_kernel: k of the 2 -> 1 spatial conv (padding k // 2).
        pool: channel-attention pools, ("avg", "max") as in the paper's text, or ("avg",)
            as in the only public AttBEV code.
        mlp_bias: biases in the shared MLP (the original CBAM has them).
        spatial_bn: BatchNorm after the spatial conv, whose bias it replaces (the original CBAM has it).

    ``forward(x [B, C, H, W]) -> [B, C, H, W]``. Three Warp passes over x (channel pool,
    spatial pool of x * Mc without materialising it, apply) instead of eager PyTorch's ~7. The spatial
    convolution, its BatchNorm and the sigmoid are one Warp kernel (``ops.spatial_attention``) with the
    BatchNorm folded into the convolution, except while the BatchNorm trains (batch statistics: torch's
    convolution and BatchNorm).
    """

    def __init__(
        self,
        channels: int,
        reduction: int = 16,
        spatial_kernel: int = 7,
        pool: Sequence[str] = POOLS,
        mlp_bias: bool = True,
        spatial_bn: bool = True,
    ):
        super().__init__()
        pool = tuple(pool)
        if not pool or any(p not in POOLS for p in pool) or len(set(pool)) != len(pool):
            raise ValueError(f"pool must be a non-empty subset of {POOLS}, got {pool}")
        if spatial_kernel % 2 != 1:
            raise ValueError(f"spatial_kernel must be odd (same-size output), got {spatial_kernel}")
        hidden = max(channels // reduction, 1)
        self.channels, self.reduction, self.spatial_kernel, self.pool = channels, reduction, spatial_kernel, pool
        self.mlp = nn.Sequential(nn.Linear(channels, hidden, bias=mlp_bias), nn.ReLU(inplace=True),
                                 nn.Linear(hidden, channels, bias=mlp_bias))
        self.spatial = nn.Conv2d(2, 1, spatial_kernel, padding=spatial_kernel // 2, bias=not spatial_bn)
        self.spatial_bn = nn.BatchNorm2d(1) if spatial_bn else nn.Identity()
        self._folded = None  # (key, (weight, bias)): the spatial BatchNorm folded in, cached for inference

    def channel_scale(self, x: Tensor) -> Tensor:
        pooled = ops.channel_pool(x)
        # The pools go through the shared MLP as one batch (one launch per layer, not one per pool).
        logits = self.mlp(torch.cat([getattr(pooled, p) for p in self.pool]))
        # one add per extra pool (a reduction kernel took 3.9 us on the H100 for two [1, 256] rows)
        return torch.sigmoid(functools.reduce(torch.add, logits.view(len(self.pool), x.shape[0], -1).unbind(0)))

    def spatial_scale(self, pooled: Tensor) -> Tensor:
        """sigmoid(bn(conv(pooled))) of the spatial pool [B, 2, H, W] -> [B, 1, H, W]."""
        bn = self.spatial_bn
        if isinstance(bn, nn.BatchNorm2d) and (bn.training or bn.running_var is None):  # batch statistics
            return torch.sigmoid(bn(self.spatial(pooled)))
        return ops.spatial_attention(pooled, *self._spatial_weights())

    def _spatial_weights(self) -> tuple[Tensor, Tensor | None]:
        """The spatial convolution's (weight, bias) with an eval-mode BatchNorm folded in (``fold_batchnorm``):
        differentiable with autograd on, cached without it until a parameter or buffer involved changes (its storage
        or in-place version)."""
        conv, bn = self.spatial, self.spatial_bn
        if not isinstance(bn, nn.BatchNorm2d):
            return conv.weight, conv.bias
        cache = not torch.is_grad_enabled() and not torch.compiler.is_compiling()
        key = versions((conv.weight, conv.bias, bn.weight, bn.bias, bn.running_mean, bn.running_var)) if cache else None
        if cache and self._folded is not None and self._folded[0] == key:
            return self._folded[1]
        folded = fold_batchnorm(conv.weight, conv.bias, bn)
        if cache:
            self._folded = (key, folded)
        return folded

    def forward(self, x: Tensor) -> Tensor:
        if x.dim() != 4 or x.shape[1] != self.channels:
            raise ValueError(f"x must be [B, {self.channels}, H, W], got {list(x.shape)}")
        scale = self.channel_scale(x)
        return ops.cbam_apply(x, scale, self.spatial_scale(ops.spatial_pool(x, scale)))

    def extra_repr(self) -> str:
        return f"channels={self.channels}, reduction={self.reduction}, spatial_kernel={self.spatial_kernel}, pool={self.pool}"


def cbam_reference(module: CBAM, x: Tensor) -> Tensor:
    """``module``'s forward in plain PyTorch (same parameters, products materialised). For tests and benchmarks."""
    pooled = {"avg": x.mean(dim=(2, 3)), "max": x.amax(dim=(2, 3))}
    scale = torch.sigmoid(sum(module.mlp(pooled[p]) for p in module.pool))
    y = x * scale[:, :, None, None]
    s = torch.cat([y.mean(dim=1, keepdim=True), y.amax(dim=1, keepdim=True)], dim=1)
    return y * torch.sigmoid(module.spatial_bn(module.spatial(s)))


def _conv_bn_relu(in_channels: Sequence[int], out_channels: int) -> list[tuple[str, nn.Module]]:
    # Index names "0", "1", "2" keep BEVFusion's fusion_layer.0.* (conv) and fusion_layer.1.* (BN) keys.
    return [
        ("0", nn.Conv2d(sum(in_channels), out_channels, 3, padding=1, bias=False)),
        ("1", nn.BatchNorm2d(out_channels)),
        ("2", nn.ReLU(inplace=True)),
    ]


class ConvFuser(nn.Sequential):
    """BEVFusion's fuser: cat(inputs) -> Conv3x3 (no bias) + BN + ReLU. Key-compatible with ``fusion_layer.*``.

    ``forward([camera_bev [B, 80, X, Y], lidar_bev [B, 256, X, Y]]) -> [B, out_channels, X, Y]``.
    """

    def __init__(self, in_channels: Sequence[int] = (80, 256), out_channels: int = 256):
        super().__init__(OrderedDict(_conv_bn_relu(in_channels, out_channels)))
        self.in_channels, self.out_channels = tuple(in_channels), out_channels

    def forward(self, inputs: Sequence[Tensor]) -> Tensor:
        return super().forward(torch.cat(list(inputs), dim=1))


class CBAMFuser(nn.Sequential):
    """AttBEV's fuser: ConvFuser followed by :class:`CBAM` (``attention``).

    The conv/BN keys are ConvFuser's (``0.*``, ``1.*``), so a public BEVFusion checkpoint's
    ``fusion_layer.*`` initialises them (``load_state_dict(..., strict=False)`` reports only the
    ``attention.*`` keys missing); the attention weights start fresh. ``cbam`` holds CBAM's options.
    """

    def __init__(self, in_channels: Sequence[int] = (80, 256), out_channels: int = 256, **cbam):
        super().__init__(OrderedDict([*_conv_bn_relu(in_channels, out_channels), ("attention", CBAM(out_channels, **cbam))]))
        self.in_channels, self.out_channels = tuple(in_channels), out_channels

    def forward(self, inputs: Sequence[Tensor]) -> Tensor:
        return super().forward(torch.cat(list(inputs), dim=1))
