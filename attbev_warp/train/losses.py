"""TransFusionHead targets and losses (spec §6): dense heatmap targets, Hungarian assignment, focal / L1 losses.

Boxes are LiDAR-frame ``(x, y, z_bottom, dx, dy, dz, yaw, vx, vy)``; the head's grid has cells of
``out_size_factor * voxel_size`` metres from ``pc_range``; heatmaps are laid out (class, x, y).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor
from torch.nn import functional as F

CODE_WEIGHTS = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)  # velocity weighted 0.2


def gaussian_radius(height: float, width: float, min_overlap: float = 0.1) -> float:
    """CenterNet's radius (the smallest of its three cases), as mmdet3d computes it."""
    a1, b1 = 1, height + width
    c1 = width * height * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(b1**2 - 4 * a1 * c1)) / 2
    a2, b2 = 4, 2 * (height + width)
    c2 = (1 - min_overlap) * width * height
    r2 = (b2 + math.sqrt(b2**2 - 4 * a2 * c2)) / 2
    a3, b3 = 4 * min_overlap, -2 * min_overlap * (height + width)
    c3 = (min_overlap - 1) * width * height
    r3 = (b3 + math.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def draw_gaussian(heatmap: Tensor, centre: tuple[int, int], radius: int) -> None:
    """Element-wise max of a (2r+1)^2 Gaussian (sigma = diameter / 6) into heatmap [rows, cols] at (row, col)."""
    diameter = 2 * radius + 1
    sigma = diameter / 6
    y, x = torch.meshgrid(torch.arange(-radius, radius + 1.0), torch.arange(-radius, radius + 1.0), indexing="ij")
    g = torch.exp(-(x * x + y * y) / (2 * sigma * sigma))
    g[g < torch.finfo(g.dtype).eps * g.max()] = 0
    row, col = centre
    rows, cols = heatmap.shape
    top, bottom = min(row, radius), min(rows - row, radius + 1)
    left, right = min(col, radius), min(cols - col, radius + 1)
    patch = heatmap[row - top : row + bottom, col - left : col + right]
    torch.maximum(patch, g[radius - top : radius + bottom, radius - left : radius + right].to(heatmap), out=patch)


def heatmap_targets(
    boxes: Tensor, labels: Tensor, grid: Sequence[int], num_classes: int = 10, cell: Sequence[float] = (0.6, 0.6),
    pc_range: Sequence[float] = (-54.0, -54.0), min_radius: int = 2,
) -> Tensor:
    """[classes, X, Y] dense target: one Gaussian per GT at its cell, rows = x (BEVFusion's center_int[[1, 0]])."""
    target = torch.zeros((num_classes, *grid))
    for box, label in zip(boxes.cpu().double(), labels.cpu()):
        dx, dy = float(box[3]), float(box[4])
        if dx <= 0 or dy <= 0:
            continue
        radius = max(min_radius, int(gaussian_radius(dy / cell[1], dx / cell[0])))
        ix = int((float(box[0]) - pc_range[0]) / cell[0])
        iy = int((float(box[1]) - pc_range[1]) / cell[1])
        if 0 <= ix < grid[0] and 0 <= iy < grid[1]:
            draw_gaussian(target[int(label)], (ix, iy), radius)
    return target


def gaussian_focal_loss(pred: Tensor, target: Tensor, alpha: float = 2.0, gamma: float = 4.0) -> Tensor:
    """CenterNet focal loss on sigmoid heatmaps (pred clipped to [1e-4, 1 - 1e-4]), normalised by the peaks."""
    pred = pred.clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    pos_loss = -(pred + 1e-12).log() * (1 - pred).pow(alpha) * pos
    neg_loss = -(1 - pred + 1e-12).log() * pred.pow(alpha) * (1 - target).pow(gamma) * (1 - pos)
    return (pos_loss + neg_loss).sum() / pos.sum().clamp(min=1)


def encode_boxes(boxes: Tensor, cell: Sequence[float] = (0.6, 0.6), pc_range: Sequence[float] = (-54.0, -54.0)) -> Tensor:
    """TransFusionBBoxCoder.encode: [(x - x0) / cell, (y - y0) / cell, z_centre, log dx, log dy, log dz, sin, cos, vx, vy]."""
    x, y, zb, dx, dy, dz, yaw, vx, vy = boxes.unbind(-1)
    return torch.stack([(x - pc_range[0]) / cell[0], (y - pc_range[1]) / cell[1], zb + dz / 2, dx.log(), dy.log(),
                        dz.log(), yaw.sin(), yaw.cos(), vx, vy], -1)


def bev_intersection(a: Tensor, b: Tensor) -> Tensor:
    """[Na, Nb] overlap areas of rotated BEV rectangles (columns x, y, dx, dy, yaw = 0, 1, 3, 4, 6), via shapely (CPU)."""
    from shapely.geometry import Polygon

    def polygons(boxes):
        out = []
        for x, y, dx, dy, yaw in boxes[:, [0, 1, 3, 4, 6]].detach().cpu().double().tolist():
            c, s = math.cos(yaw), math.sin(yaw)
            half = ((dx / 2, dy / 2), (-dx / 2, dy / 2), (-dx / 2, -dy / 2), (dx / 2, -dy / 2))
            out.append(Polygon([(x + c * u - s * v, y + s * u + c * v) for u, v in half]))
        return out

    pa, pb = polygons(a), polygons(b)
    return torch.tensor([[p.intersection(q).area for q in pb] for p in pa], dtype=torch.float64).reshape(len(pa), len(pb))


def iou_3d(a: Tensor, b: Tensor) -> Tensor:
    """[Na, Nb] 3D IoU of LiDAR boxes: rotated BEV overlap area times the z overlap, over the union volume."""
    a, b = a.detach().cpu().double(), b.detach().cpu().double()
    z_overlap = (torch.minimum(a[:, None, 2] + a[:, None, 5], b[None, :, 2] + b[None, :, 5])
                 - torch.maximum(a[:, None, 2], b[None, :, 2])).clamp(min=0)
    inter = bev_intersection(a, b) * z_overlap
    vol_a, vol_b = (a[:, 3] * a[:, 4] * a[:, 5])[:, None], (b[:, 3] * b[:, 4] * b[:, 5])[None, :]
    return inter / (vol_a + vol_b - inter).clamp(min=1e-12)


def assign(
    pred_logits: Tensor, pred_boxes: Tensor, gt_boxes: Tensor, gt_labels: Tensor,
    pc_size: Sequence[float] = (108.0, 108.0), alpha: float = 0.25, gamma: float = 2.0,
    weights: tuple[float, float, float] = (0.15, 0.25, 0.25),
) -> tuple[Tensor, Tensor]:
    """Hungarian matching (scipy) of Q predictions to G GT: cost = focal * 0.15 + BEV L1 * 0.25 - IoU3D * 0.25.

    pred_logits [Q, classes], pred_boxes [Q, 9] decoded (LiDAR frame). Returns (pred index [G'], gt index [G']).
    """
    from scipy.optimize import linear_sum_assignment

    if gt_boxes.shape[0] == 0:
        empty = torch.zeros(0, dtype=torch.long)
        return empty, empty
    p = pred_logits.detach().float().sigmoid().cpu()
    pos = -(p + 1e-12).log() * alpha * (1 - p).pow(gamma)
    neg = -(1 - p + 1e-12).log() * (1 - alpha) * p.pow(gamma)
    cls_cost = (pos - neg)[:, gt_labels.cpu()]
    scale = torch.tensor(pc_size, dtype=torch.float32)
    l1 = torch.cdist(pred_boxes[:, :2].detach().float().cpu() / scale, gt_boxes[:, :2].float().cpu() / scale, p=1)
    iou = iou_3d(pred_boxes.detach(), gt_boxes).float()
    cost = weights[0] * cls_cost + weights[1] * l1 - weights[2] * iou
    rows, cols = linear_sum_assignment(cost.numpy())
    return torch.as_tensor(rows, dtype=torch.long), torch.as_tensor(cols, dtype=torch.long)


def sigmoid_focal_loss(logits: Tensor, labels: Tensor, num_classes: int, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Summed sigmoid focal loss; label == num_classes is background (all-zero target)."""
    target = F.one_hot(labels, num_classes + 1)[:, :num_classes].to(logits.dtype)
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    a_t = alpha * target + (1 - alpha) * (1 - target)
    return (a_t * (1 - p_t).pow(gamma) * ce).sum()


def box_l1_loss(pred: Tensor, target: Tensor, positive: Tensor, weight: float = 0.25) -> Tensor:
    """L1 over encoded boxes [Q, 10] of the positive (matched) queries, code-weighted, / max(#positives, 1) * weight."""
    w = torch.tensor(CODE_WEIGHTS, dtype=pred.dtype, device=pred.device) * positive[:, None].to(pred.dtype)
    return (pred - target).abs().mul(w).sum() / positive.sum().clamp(min=1) * weight


def head_loss(head, preds: dict[str, Tensor], gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor]) -> dict[str, Tensor]:
    """TransFusionHead's training losses (spec §6) for a batch: heatmap, classification and box terms.

    ``head`` supplies the grid geometry; ``preds`` is its forward output; GT per sample in the LiDAR frame.
    """
    cell = (head.out_size_factor * head.voxel_size[0], head.out_size_factor * head.voxel_size[1])
    grid = tuple(preds["dense_heatmap"].shape[2:])
    pc_size = (grid[0] * cell[0], grid[1] * cell[1])
    boxes = head.decode_boxes(preds)
    encoded = torch.cat([preds[k] for k in ("center", "height", "dim", "rot", "vel")], dim=1).transpose(1, 2)  # [B, Q, 10]
    logits = preds["heatmap"].transpose(1, 2)  # [B, Q, classes]
    cls, box, num_pos = logits.new_zeros(()), logits.new_zeros(()), 0
    targets = []
    for b, (gtb, gtl) in enumerate(zip(gt_boxes, gt_labels)):
        targets.append(heatmap_targets(gtb, gtl, grid, head.num_classes, cell, head.pc_range))
        rows, cols = assign(logits[b], boxes[b], gtb, gtl, pc_size)
        labels = torch.full((logits.shape[1],), head.num_classes, dtype=torch.long, device=logits.device)
        labels[rows.to(labels.device)] = gtl[cols].to(labels.device)
        positive = labels < head.num_classes
        target = torch.zeros_like(encoded[b])
        target[rows] = encode_boxes(gtb[cols].to(encoded), cell, head.pc_range)
        cls = cls + sigmoid_focal_loss(logits[b], labels, head.num_classes)
        box = box + box_l1_loss(encoded[b], target, positive) * max(int(positive.sum()), 1)
        num_pos += int(positive.sum())
    heat = torch.stack(targets).to(preds["dense_heatmap"])
    return {
        "loss_heatmap": gaussian_focal_loss(preds["dense_heatmap"].sigmoid(), heat),
        "loss_cls": cls / max(num_pos, 1),
        "loss_bbox": box / max(num_pos, 1),
    }
