"""TransFusionHead (BEVFusion's detection head) and its box decoding, mmdet3d semantics and key names.

Inference path (spec §6): shared conv -> dense class heatmap -> local-max peaks (3x3, borders
zeroed; pedestrian and traffic cone keep every cell) -> top-k queries over all classes with a
class encoding -> one transformer decoder layer (position-augmented values) -> FFN prediction
heads -> decode: score = sigmoid(query logit) * heatmap peak * one-hot, no score threshold, no
NMS, post_center_range filter. Training losses and target assignment live with the trainer.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from attbev_warp.nn.layers import ConvModule

CLASSES = ("car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle", "bicycle",
           "pedestrian", "traffic_cone")
HEADS = (("center", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2))


class PositionEmbeddingLearned(nn.Module):
    """[B, P, 2] grid positions -> [B, P, C]: Conv1d(2, C) -> BN1d -> ReLU -> Conv1d(C, C)."""

    def __init__(self, channels: int):
        super().__init__()
        self.position_embedding_head = nn.Sequential(
            nn.Conv1d(2, channels, 1), nn.BatchNorm1d(channels), nn.ReLU(inplace=True), nn.Conv1d(channels, channels, 1)
        )

    def forward(self, xy: Tensor) -> Tensor:
        return self.position_embedding_head(xy.transpose(1, 2)).transpose(1, 2)


class _Attention(nn.Module):
    """mmcv MultiheadAttention: ``identity + MHA(q + q_pos, k + k_pos, v)`` (keys ``attn.*``)."""

    def __init__(self, channels: int, heads: int, dropout: float):
        super().__init__()
        self.attn = nn.MultiheadAttention(channels, heads, dropout=dropout, batch_first=True)
        self.drop = nn.Dropout(dropout)

    def forward(self, query: Tensor, key: Tensor, value: Tensor) -> Tensor:
        return self.drop(self.attn(query, key, value, need_weights=False)[0])


class _FFN(nn.Module):
    def __init__(self, channels: int, hidden: int, dropout: float):
        super().__init__()
        self.layers = nn.Sequential(
            nn.Sequential(nn.Linear(channels, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout)),
            nn.Linear(hidden, channels), nn.Dropout(dropout),
        )

    def forward(self, x: Tensor) -> Tensor:
        return x + self.layers(x)


class TransformerDecoderLayer(nn.Module):
    """BEVFusion's decoder layer, batch first: self-attn -> LN -> cross-attn -> LN -> FFN -> LN.

    Self-attention takes q + qpe as query, key *and value*; cross-attention's value is key + kpe.
    """

    def __init__(self, channels: int = 128, heads: int = 8, hidden: int = 256, dropout: float = 0.1):
        super().__init__()
        self.self_attn = _Attention(channels, heads, dropout)
        self.cross_attn = _Attention(channels, heads, dropout)
        self.ffn = _FFN(channels, hidden, dropout)
        self.norms = nn.ModuleList(nn.LayerNorm(channels) for _ in range(3))
        self.self_posembed = PositionEmbeddingLearned(channels)
        self.cross_posembed = PositionEmbeddingLearned(channels)

    def forward(self, query: Tensor, key: Tensor, query_pos: Tensor, key_pos: Tensor) -> Tensor:
        qpe = self.self_posembed(query_pos)
        q = query + qpe
        x = self.norms[0](query + self.self_attn(q, q, q))
        k = key + self.cross_posembed(key_pos)
        x = self.norms[1](x + self.cross_attn(x + qpe, k, k))
        return self.norms[2](self.ffn(x))


class SeparateHead(nn.Module):
    """Per output: ConvModule1d(C -> head_conv) -> Conv1d(head_conv -> n) on the query features [B, C, Q]."""

    def __init__(self, channels: int, head_conv: int, heads: Sequence[tuple[str, int]]):
        super().__init__()
        self.names = [name for name, _ in heads]
        for name, out in heads:
            self.add_module(name, nn.Sequential(ConvModule(channels, head_conv, 1, dims=1), nn.Conv1d(head_conv, out, 1)))

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        return {name: getattr(self, name)(x) for name in self.names}


class Detections(NamedTuple):
    """Per sample: boxes [K, 9] (x, y, z_bottom, dx, dy, dz, yaw, vx, vy) in the LiDAR frame, scores [K], labels [K]."""

    boxes: Tensor
    scores: Tensor
    labels: Tensor


class TransFusionHead(nn.Module):
    """The BEVFusion head on the fused BEV features ``[B, in_channels, X, Y]`` (rows x, columns y).

    ``forward(x) -> dict`` of per-query predictions ``[B, k, num_proposals]`` (center in grid
    units, height, log dims, (sin, cos) yaw, velocity, class logits ``heatmap``), plus
    ``query_heatmap_score`` [B, classes, Q], ``query_labels`` [B, Q] and ``dense_heatmap`` logits.
    ``decode(preds) -> [Detections]`` per sample.
    """

    def __init__(
        self,
        in_channels: int = 512,
        hidden_channel: int = 128,
        num_classes: int = 10,
        num_proposals: int = 200,
        num_heads: int = 8,
        ffn_channel: int = 256,
        head_conv: int = 64,
        dropout: float = 0.1,
        nms_kernel_size: int = 3,
        identity_nms_classes: Sequence[int] = (8, 9),
        out_size_factor: int = 8,
        voxel_size: Sequence[float] = (0.075, 0.075),
        pc_range: Sequence[float] = (-54.0, -54.0),
        post_center_range: Sequence[float] = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0),
    ):
        super().__init__()
        self.num_classes, self.num_proposals, self.nms_kernel_size = num_classes, num_proposals, nms_kernel_size
        self.identity_nms_classes = tuple(identity_nms_classes)
        self.out_size_factor, self.voxel_size, self.pc_range = out_size_factor, tuple(voxel_size), tuple(pc_range)
        self.post_center_range = tuple(post_center_range)
        self.shared_conv = nn.Conv2d(in_channels, hidden_channel, 3, padding=1, bias=True)
        self.heatmap_head = nn.Sequential(
            ConvModule(hidden_channel, hidden_channel, 3, padding=1), nn.Conv2d(hidden_channel, num_classes, 3, padding=1)
        )
        self.class_encoding = nn.Conv1d(num_classes, hidden_channel, 1)
        self.decoder = nn.ModuleList([TransformerDecoderLayer(hidden_channel, num_heads, ffn_channel, dropout)])
        self.prediction_heads = nn.ModuleList(
            [SeparateHead(hidden_channel, head_conv, (*HEADS, ("heatmap", num_classes)))]
        )

    @staticmethod
    def bev_positions(x: int, y: int, device) -> Tensor:
        """[1, X*Y, 2] cell centres (ix + 0.5, iy + 0.5) in grid units, flat index ix * Y + iy."""
        gx, gy = torch.meshgrid(torch.arange(x, device=device), torch.arange(y, device=device), indexing="ij")
        return (torch.stack([gx, gy], -1).reshape(1, -1, 2) + 0.5).float()

    def peaks(self, heatmap: Tensor) -> Tensor:
        """Keep local maxima of the sigmoid heatmap (3x3, borders zeroed) except for the identity classes."""
        k = self.nms_kernel_size
        local_max = torch.zeros_like(heatmap)
        local_max[:, :, k // 2 : -(k // 2), k // 2 : -(k // 2)] = F.max_pool2d(heatmap, k, stride=1, padding=0)
        for c in self.identity_nms_classes:
            local_max[:, c] = heatmap[:, c]
        return heatmap * (heatmap == local_max)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        b, _, gx, gy = x.shape
        fusion = self.shared_conv(x)
        flat = fusion.flatten(2)  # [B, C, X*Y]
        bev_pos = self.bev_positions(gx, gy, x.device).expand(b, -1, -1)
        with torch.autocast(device_type=x.device.type, enabled=False):
            dense = self.heatmap_head(fusion.float())
        heat = self.peaks(dense.detach().sigmoid()).flatten(2)  # [B, classes, X*Y]
        top = heat.flatten(1).argsort(dim=-1, descending=True)[:, : self.num_proposals]
        labels, pos = top // (gx * gy), top % (gx * gy)
        query = flat.gather(2, pos[:, None].expand(-1, flat.shape[1], -1))
        one_hot = F.one_hot(labels, self.num_classes).permute(0, 2, 1).to(query.dtype)
        query = query + self.class_encoding(one_hot)
        query_pos = bev_pos.gather(1, pos[..., None].expand(-1, -1, 2))
        query = self.decoder[0](query.transpose(1, 2), flat.transpose(1, 2), query_pos, bev_pos).transpose(1, 2)
        preds = self.prediction_heads[0](query)
        preds["center"] = preds["center"] + query_pos.transpose(1, 2)
        preds["query_heatmap_score"] = heat.gather(2, pos[:, None].expand(-1, self.num_classes, -1))
        preds["query_labels"] = labels
        preds["dense_heatmap"] = dense
        return preds

    def decode_boxes(self, preds: dict[str, Tensor]) -> Tensor:
        """[B, Q, 9] LiDAR-frame boxes (x, y, z_bottom, dx, dy, dz, yaw, vx, vy) of every query, unfiltered."""
        center = preds["center"]
        x = center[:, 0] * self.out_size_factor * self.voxel_size[0] + self.pc_range[0]
        y = center[:, 1] * self.out_size_factor * self.voxel_size[1] + self.pc_range[1]
        dims = preds["dim"].exp()
        z = preds["height"][:, 0] - dims[:, 2] * 0.5
        yaw = torch.atan2(preds["rot"][:, 0], preds["rot"][:, 1])
        return torch.stack([x, y, z, dims[:, 0], dims[:, 1], dims[:, 2], yaw, preds["vel"][:, 0], preds["vel"][:, 1]], -1)

    def decode(self, preds: dict[str, Tensor]) -> list[Detections]:
        """TransFusionBBoxCoder.decode with filtering: boxes inside post_center_range, no threshold, no NMS."""
        one_hot = F.one_hot(preds["query_labels"], self.num_classes).permute(0, 2, 1)
        scores = preds["heatmap"].sigmoid() * preds["query_heatmap_score"] * one_hot
        score, label = scores.max(dim=1)
        boxes = self.decode_boxes(preds)
        lo = torch.tensor(self.post_center_range[:3], device=boxes.device)
        hi = torch.tensor(self.post_center_range[3:], device=boxes.device)
        out = []
        for i in range(boxes.shape[0]):
            keep = ((boxes[i, :, :3] >= lo) & (boxes[i, :, :3] <= hi)).all(1)
            out.append(Detections(boxes[i][keep], score[i][keep], label[i][keep]))
        return out
