"""BEV backbone and neck of BEVFusion: SECOND and SECONDFPN (mmdet3d semantics and key names)."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

BN_EPS, BN_MOMENTUM = 1e-3, 0.01  # SECOND / SECONDFPN BatchNorm in the BEVFusion config


def _bn(channels: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(channels, eps=BN_EPS, momentum=BN_MOMENTUM)


class SECOND(nn.Module):
    """SECOND BEV backbone: per stage one strided Conv3x3 + ``layer_nums[i]`` Conv3x3, each with BN + ReLU, no biases.

    ``forward(x [B, in_channels, X, Y]) -> tuple`` of every stage's output (BEVFusion: [B, 128, 180, 180]
    and [B, 256, 90, 90]). Keys ``blocks.{i}.{3j}.weight`` (conv) and ``blocks.{i}.{3j+1}.*`` (BN), as mmdet3d.
    """

    def __init__(
        self,
        in_channels: int = 256,
        out_channels: Sequence[int] = (128, 256),
        layer_nums: Sequence[int] = (5, 5),
        layer_strides: Sequence[int] = (1, 2),
    ):
        super().__init__()
        if not len(out_channels) == len(layer_nums) == len(layer_strides):
            raise ValueError("out_channels, layer_nums and layer_strides must have one entry per stage")
        blocks, cin = [], in_channels
        for cout, num, stride in zip(out_channels, layer_nums, layer_strides):
            layers: list[nn.Module] = [nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False), _bn(cout), nn.ReLU(inplace=True)]
            for _ in range(num):
                layers += [nn.Conv2d(cout, cout, 3, padding=1, bias=False), _bn(cout), nn.ReLU(inplace=True)]
            blocks.append(nn.Sequential(*layers))
            cin = cout
        self.blocks = nn.ModuleList(blocks)

    def forward(self, x: Tensor) -> tuple[Tensor, ...]:
        outs = []
        for block in self.blocks:
            x = block(x)
            outs.append(x)
        return tuple(outs)


class SECONDFPN(nn.Module):
    """SECOND FPN neck: upsample each stage to the first stage's size and concatenate.

    Stride 1 uses a Conv1x1 (mmdet3d's ``use_conv_for_no_stride``), stride s > 1 a
    ConvTranspose2d(k=s, stride=s); each with BN + ReLU, no biases. ``forward(tuple) -> [B, sum(out_channels), X, Y]``
    (BEVFusion: [B, 512, 180, 180]). Keys ``deblocks.{i}.0.weight`` and ``deblocks.{i}.1.*``.
    """

    def __init__(
        self,
        in_channels: Sequence[int] = (128, 256),
        out_channels: Sequence[int] = (256, 256),
        upsample_strides: Sequence[int] = (1, 2),
    ):
        super().__init__()
        if not len(in_channels) == len(out_channels) == len(upsample_strides):
            raise ValueError("in_channels, out_channels and upsample_strides must have one entry per stage")
        deblocks = []
        for cin, cout, stride in zip(in_channels, out_channels, upsample_strides):
            if stride > 1:
                up: nn.Module = nn.ConvTranspose2d(cin, cout, stride, stride=stride, bias=False)
            else:
                up = nn.Conv2d(cin, cout, 1, bias=False)
            deblocks.append(nn.Sequential(up, _bn(cout), nn.ReLU(inplace=True)))
        self.deblocks = nn.ModuleList(deblocks)

    def forward(self, x: Sequence[Tensor]) -> Tensor:
        if len(x) != len(self.deblocks):
            raise ValueError(f"expected {len(self.deblocks)} feature maps, got {len(x)}")
        return torch.cat([deblock(f) for deblock, f in zip(self.deblocks, x)], dim=1)
