"""Small building blocks shared by the modules, with mmcv's key names."""

from __future__ import annotations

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
