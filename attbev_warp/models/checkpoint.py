"""Load mmdet3d's public BEVFusion checkpoint into a :class:`~attbev_warp.models.BEVFusion`."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, NamedTuple

import torch
from torch import Tensor, nn


class LoadReport(NamedTuple):
    """Keys by name: what the checkpoint lacked, what it had that the model does not, which were converted."""

    missing: list[str]
    unexpected: list[str]
    converted: list[str]


# The original mit-han-lab/bevfusion names (spec §7) -> mmdet3d's.
MIT_PREFIXES = (
    ("encoders.camera.backbone.", "img_backbone."),
    ("encoders.camera.neck.", "img_neck."),
    ("encoders.camera.vtransform.", "view_transform."),
    ("encoders.lidar.backbone.", "pts_middle_encoder."),
    ("fuser.", "fusion_layer."),
    ("decoder.backbone.", "pts_backbone."),
    ("decoder.neck.", "pts_neck."),
    ("heads.object.", "bbox_head."),
)
MIT_DECODER = (
    (".self_attn.in_proj_", ".self_attn.attn.in_proj_"),
    (".self_attn.out_proj.", ".self_attn.attn.out_proj."),
    (".multihead_attn.", ".cross_attn.attn."),
    (".linear1.", ".ffn.layers.0.0."),
    (".linear2.", ".ffn.layers.1."),
    (".norm1.", ".norms.0."),
    (".norm2.", ".norms.1."),
    (".norm3.", ".norms.2."),
)


def mit_to_mmdet3d(name: str) -> str:
    """Rename one key of an original (MIT) BEVFusion checkpoint to mmdet3d's scheme; others pass unchanged."""
    for old, new in MIT_PREFIXES:
        if name.startswith(old):
            name = new + name[len(old):]
            if new == "bbox_head." and ".decoder." in name:
                for a, b in MIT_DECODER:
                    name = name.replace(a, b)
            return name
    return name


def _sparse_weight(name: str, value: Tensor, target: Tensor) -> Tensor | None:
    """spconv 1 / mmcv layout [kx, ky, kz, Cin, Cout] -> ours (spconv 2) [Cout, kx, ky, kz, Cin], decided by shape."""
    if value.dim() == 5 and value.shape != target.shape and value.permute(4, 0, 1, 2, 3).shape == target.shape:
        return value.permute(4, 0, 1, 2, 3).contiguous()
    return None


def load_bevfusion_checkpoint(
    model: nn.Module, path_or_state_dict: str | Path | Mapping[str, Tensor], strict: bool = True
) -> LoadReport:
    """Load mmdet3d BEVFusion weights (``torch.load(weights_only=True)``; a ``state_dict`` entry is unwrapped).

    Keys of the original MIT repo (``encoders.camera.backbone.*`` ...) are renamed to mmdet3d's
    (:func:`mit_to_mmdet3d`). Sparse-conv weights in the spconv 1 layout are permuted by shape. Into an AttBEV model the
    ConvFuser's ``fusion_layer.0/1`` initialise the CBAM-Fuser's conv/BN and the CBAM weights stay
    fresh: they are reported as missing and never fail ``strict``. Any other missing or unexpected
    key fails ``strict=True`` with every name listed.
    """
    if isinstance(path_or_state_dict, (str, Path)):
        state = torch.load(path_or_state_dict, map_location="cpu", weights_only=True)
    else:
        state = path_or_state_dict
    state = state.get("state_dict", state)
    own = model.state_dict()
    loaded, converted, unexpected = {}, [], []
    for name, value in state.items():
        name = mit_to_mmdet3d(name.removeprefix("module."))
        if name not in own:
            unexpected.append(name)
            continue
        fixed = _sparse_weight(name, value, own[name])
        if fixed is not None:
            converted.append(name)
            value = fixed
        loaded[name] = value
    missing = sorted(set(own) - set(loaded))
    fresh = [k for k in missing if k.startswith("fusion_layer.attention.")]
    problems = [k for k in missing if k not in fresh]
    if strict and (problems or unexpected):
        raise KeyError(f"checkpoint does not match the model: missing {problems}, unexpected {sorted(unexpected)}")
    model.load_state_dict(loaded, strict=False)
    return LoadReport(missing, sorted(unexpected), converted)
