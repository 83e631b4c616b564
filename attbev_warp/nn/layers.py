"""Small building blocks shared by the modules, with mmcv's key names."""

from __future__ import annotations

from typing import Iterable

import torch
from torch import Tensor, nn


class ConvModule(nn.Module):
    """mmcv's ConvModule as BEVFusion configures it: conv (no bias: a norm follows) + BN + ReLU.

    Keys ``conv.*`` / ``bn.*``; ``dims`` 2 for images and BEV maps, 1 for query sequences.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, padding: int = 0, dims: int = 2):
        super().__init__()
        conv, norm = (nn.Conv2d, nn.BatchNorm2d) if dims == 2 else (nn.Conv1d, nn.BatchNorm1d)
        self.conv = conv(in_channels, out_channels, kernel_size, padding=padding, bias=False)
        self.bn = norm(out_channels)
        self.activate = nn.ReLU()

    def forward(self, x: Tensor) -> Tensor:
        return self.activate(self.bn(self.conv(x)))


def fold_batchnorm(weight: Tensor, bias: Tensor | None, bn: nn.modules.batchnorm._BatchNorm,
                   dtype: torch.dtype | None = None) -> tuple[Tensor, Tensor]:
    """(weight, bias) of a map whose output channels are ``weight``'s dim 0 with the eval-mode ``bn`` that follows it
    folded in: each output channel scaled by gamma / sqrt(running_var + eps) and shifted by beta - running_mean *
    scale (gamma 1, beta 0 without affine), all in ``dtype`` (default: as they are). Differentiable where autograd is
    on. Inference of the sparse convolutions (``nn.sparse``) and of CBAM's spatial attention use it."""
    def cast(t: Tensor) -> Tensor:
        return t if dtype is None else t.to(dtype)

    scale = torch.rsqrt(cast(bn.running_var) + bn.eps)
    if bn.affine:
        scale = cast(bn.weight) * scale
        shift = cast(bn.bias) - cast(bn.running_mean) * scale
    else:
        shift = -(cast(bn.running_mean) * scale)
    weight = cast(weight) * scale.view(-1, *([1] * (weight.dim() - 1)))
    return weight, shift if bias is None else cast(bias) * scale + shift


def versions(tensors: Iterable[Tensor | None]) -> tuple:
    """(storage address, in-place version) of each tensor given (None skipped): a cache key that changes when any of
    them is replaced or modified in place."""
    return tuple((t.data_ptr(), t._version) for t in tensors if t is not None)
