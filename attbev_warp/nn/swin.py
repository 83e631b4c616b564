"""Swin Transformer image backbone with mmdet's semantics and key names (BEVFusion's Swin-T).

The details that change results, as mmdet implements them (spec §2.1): after norm1 the map is
zero-padded at the bottom/right to a multiple of the window and the padded tokens are not
masked; shifted windows roll by -shift with a -100 mask between regions; a relative position
bias from a (2w-1)^2 x heads table; PatchMerging samples 2x2 patches with ``nn.Unfold`` (channel
order c * 4 + ki * 2 + kj) after 'corner' padding; GELU is the exact (erf) form.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn
from torch.nn import functional as F


def _pad_to(x: Tensor, multiple: int) -> Tensor:
    """Zero-pad [B, C, H, W] at the bottom/right to multiples of ``multiple`` (mmdet's 'corner' AdaptivePadding)."""
    h, w = x.shape[-2:]
    return F.pad(x, (0, -w % multiple, 0, -h % multiple))


class WindowMSA(nn.Module):
    def __init__(self, dims: int, heads: int, window: int):
        super().__init__()
        self.heads, self.window, self.scale = heads, window, (dims // heads) ** -0.5
        self.relative_position_bias_table = nn.Parameter(torch.zeros((2 * window - 1) ** 2, heads))
        seq = torch.arange(0, (2 * window - 1) * window, 2 * window - 1)[:, None] + torch.arange(window)[None, :]
        seq = seq.reshape(1, -1)
        self.register_buffer("relative_position_index", (seq + seq.T).flip(1).contiguous())
        self.qkv = nn.Linear(dims, dims * 3)
        self.proj = nn.Linear(dims, dims)

    def forward(self, x: Tensor, mask: Tensor | None) -> Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        bias = self.relative_position_bias_table[self.relative_position_index.view(-1)].view(n, n, -1).permute(2, 0, 1)
        logits = (q * self.scale) @ k.transpose(-2, -1) + bias.to(q.dtype)
        if mask is not None:  # the shift mask of each window: logits as [images, windows, heads, n, n]
            windows = mask.shape[0]
            logits = (logits.view(b // windows, windows, self.heads, n, n) + mask[:, None].to(q.dtype)).view(b, -1, n, n)
        # mmdet's explicit softmax: scaled_dot_product_attention has no fused kernel for this mask (49 tokens, one
        # per window and head) and fell back to its math path, slower (H200: 12.1 vs 11.3 ms fp32, 14.4 vs 12.3 bf16)
        out = logits.softmax(-1) @ v
        return self.proj(out.reshape(b, self.heads, n, -1).transpose(1, 2).reshape(b, n, c))


class ShiftWindowMSA(nn.Module):
    def __init__(self, dims: int, heads: int, window: int, shift: int):
        super().__init__()
        self.window, self.shift = window, shift
        self.w_msa = WindowMSA(dims, heads, window)

    def _partition(self, x: Tensor) -> Tensor:
        b, h, w, c = x.shape
        s = self.window
        return x.view(b, h // s, s, w // s, s, c).permute(0, 1, 3, 2, 4, 5).reshape(-1, s * s, c)

    def _reverse(self, windows: Tensor, h: int, w: int) -> Tensor:
        s = self.window
        x = windows.view(-1, h // s, w // s, s, s, windows.shape[-1])
        return x.permute(0, 1, 3, 2, 4, 5).reshape(-1, h, w, windows.shape[-1])

    def attention_mask(self, h: int, w: int, device) -> Tensor | None:
        """[windows, s*s, s*s]: 0 within a region of the rolled map, -100 across regions (None unshifted)."""
        if self.shift == 0:
            return None
        s, t = self.window, self.shift
        region = torch.zeros((1, h, w, 1), device=device)
        cuts = (slice(0, -s), slice(-s, -t), slice(-t, None))
        for i, (hs, ws) in enumerate((a, b) for a in cuts for b in cuts):
            region[:, hs, ws, :] = i
        ids = self._partition(region).squeeze(-1)
        diff = ids[:, None, :] - ids[:, :, None]
        return diff.masked_fill(diff != 0, -100.0).masked_fill(diff == 0, 0.0)

    def forward(self, x: Tensor, hw: tuple[int, int]) -> Tensor:
        b, _, c = x.shape
        h, w = hw
        x = _pad_to(x.view(b, h, w, c).permute(0, 3, 1, 2), self.window).permute(0, 2, 3, 1)  # padded tokens stay unmasked
        hp, wp = x.shape[1:3]
        if self.shift:
            x = torch.roll(x, shifts=(-self.shift, -self.shift), dims=(1, 2))
        x = self._reverse(self.w_msa(self._partition(x), self.attention_mask(hp, wp, x.device)), hp, wp)
        if self.shift:
            x = torch.roll(x, shifts=(self.shift, self.shift), dims=(1, 2))
        return x[:, :h, :w, :].reshape(b, h * w, c)


class DropPath(nn.Module):
    """Stochastic depth per sample (training only)."""

    def __init__(self, p: float):
        super().__init__()
        self.p = p

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(1 - self.p)
        return x * keep / (1 - self.p)


class FFN(nn.Module):
    """mmcv's FFN (keys ``layers.0.0`` / ``layers.1``): Linear -> exact GELU -> Linear, added to the identity."""

    def __init__(self, dims: int, hidden: int, drop_path: float):
        super().__init__()
        self.layers = nn.Sequential(nn.Sequential(nn.Linear(dims, hidden), nn.GELU(), nn.Dropout(0.0)), nn.Linear(hidden, dims), nn.Dropout(0.0))
        self.drop_path = DropPath(drop_path)

    def forward(self, x: Tensor, identity: Tensor) -> Tensor:
        return identity + self.drop_path(self.layers(x))


class SwinBlock(nn.Module):
    def __init__(self, dims: int, heads: int, window: int, shift: bool, drop_path: float, mlp_ratio: int = 4):
        super().__init__()
        self.norm1 = nn.LayerNorm(dims)
        self.attn = ShiftWindowMSA(dims, heads, window, window // 2 if shift else 0)
        self.drop_path = DropPath(drop_path)
        self.norm2 = nn.LayerNorm(dims)
        self.ffn = FFN(dims, mlp_ratio * dims, drop_path)

    def forward(self, x: Tensor, hw: tuple[int, int]) -> Tensor:
        x = x + self.drop_path(self.attn(self.norm1(x), hw))
        return self.ffn(self.norm2(x), identity=x)


class PatchMerging(nn.Module):
    """2x2 patches via nn.Unfold (channel order c * 4 + ki * 2 + kj) -> LayerNorm(4C) -> Linear(4C, 2C, no bias)."""

    def __init__(self, dims: int):
        super().__init__()
        self.sampler = nn.Unfold(kernel_size=2, stride=2)
        self.norm = nn.LayerNorm(4 * dims)
        self.reduction = nn.Linear(4 * dims, 2 * dims, bias=False)

    def forward(self, x: Tensor, hw: tuple[int, int]) -> tuple[Tensor, tuple[int, int]]:
        b, _, c = x.shape
        x = _pad_to(x.view(b, hw[0], hw[1], c).permute(0, 3, 1, 2), 2)
        out_hw = (x.shape[2] // 2, x.shape[3] // 2)
        return self.reduction(self.norm(self.sampler(x).transpose(1, 2))), out_hw


class SwinStage(nn.Module):
    def __init__(self, dims: int, depth: int, heads: int, window: int, drop_paths: Sequence[float], downsample: bool):
        super().__init__()
        self.blocks = nn.ModuleList(SwinBlock(dims, heads, window, i % 2 == 1, drop_paths[i]) for i in range(depth))
        self.downsample = PatchMerging(dims) if downsample else None

    def forward(self, x: Tensor, hw: tuple[int, int]):
        for block in self.blocks:
            x = block(x, hw)
        if self.downsample is None:
            return x, hw, x, hw
        down, down_hw = self.downsample(x, hw)
        return down, down_hw, x, hw


class PatchEmbed(nn.Module):
    def __init__(self, in_channels: int, dims: int, patch: int):
        super().__init__()
        self.patch = patch
        self.projection = nn.Conv2d(in_channels, dims, patch, stride=patch)
        self.norm = nn.LayerNorm(dims)

    def forward(self, x: Tensor) -> tuple[Tensor, tuple[int, int]]:
        x = self.projection(_pad_to(x, self.patch))
        return self.norm(x.flatten(2).transpose(1, 2)), (x.shape[2], x.shape[3])


class SwinTransformer(nn.Module):
    """mmdet's SwinTransformer (defaults: Swin-T as BEVFusion configures it).

    ``forward(images [B, 3, H, W]) -> tuple`` of the normed stage outputs in ``out_indices``
    (BEVFusion, 256 x 704 input: [B, 192, 32, 88], [B, 384, 16, 44], [B, 768, 8, 22]).
    """

    def __init__(
        self,
        embed_dims: int = 96,
        depths: Sequence[int] = (2, 2, 6, 2),
        num_heads: Sequence[int] = (3, 6, 12, 24),
        window_size: int = 7,
        patch_size: int = 4,
        in_channels: int = 3,
        out_indices: Sequence[int] = (1, 2, 3),
        drop_path_rate: float = 0.2,
    ):
        super().__init__()
        self.out_indices = tuple(out_indices)
        self.patch_embed = PatchEmbed(in_channels, embed_dims, patch_size)
        rates = torch.linspace(0, drop_path_rate, sum(depths)).tolist()
        self.stages = nn.ModuleList()
        start = 0
        for i, (depth, heads) in enumerate(zip(depths, num_heads)):
            dims = embed_dims * 2**i
            self.stages.append(
                SwinStage(dims, depth, heads, window_size, rates[start : start + depth], i < len(depths) - 1)
            )
            start += depth
        self.num_features = [embed_dims * 2**i for i in range(len(depths))]
        for i in self.out_indices:
            self.add_module(f"norm{i}", nn.LayerNorm(self.num_features[i]))

    def forward(self, x: Tensor) -> tuple[Tensor, ...]:
        x, hw = self.patch_embed(x)
        outs = []
        for i, stage in enumerate(self.stages):
            x, hw, out, out_hw = stage(x, hw)
            if i in self.out_indices:
                out = getattr(self, f"norm{i}")(out)
                outs.append(out.view(-1, *out_hw, self.num_features[i]).permute(0, 3, 1, 2).contiguous())
        return tuple(outs)

