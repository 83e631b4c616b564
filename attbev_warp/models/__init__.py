"""Detectors assembled from attbev_warp.nn: presets, ``build_model`` and checkpoint loading."""

from attbev_warp.models.bevfusion import PRESETS, BEVFusion, BEVFusionConfig, StageTimer, build_model, preset_config
from attbev_warp.models.checkpoint import LoadReport, load_bevfusion_checkpoint, mit_to_mmdet3d

__all__ = [
    "BEVFusion", "BEVFusionConfig", "LoadReport", "PRESETS", "StageTimer", "build_model", "load_bevfusion_checkpoint",
    "mit_to_mmdet3d", "preset_config",
]
