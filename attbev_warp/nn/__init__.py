"""Modules built from attbev_warp.ops."""

from attbev_warp.nn.bev import SECOND, SECONDFPN
from attbev_warp.nn.camera import DepthLSSTransform, GeneralizedLSSFPN
from attbev_warp.nn.swin import SwinTransformer
from attbev_warp.nn.head import Detections, TransFusionHead
from attbev_warp.nn.fuser import CBAM, CBAMFuser, ConvFuser, cbam_reference
from attbev_warp.nn.vfe import DynamicSimpleVFE, HardSimpleVFE

__all__ = [
    "CBAM",
    "CBAMFuser",
    "ConvFuser",
    "DepthLSSTransform",
    "DynamicSimpleVFE",
    "GeneralizedLSSFPN",
    "HardSimpleVFE",
    "SECOND",
    "SECONDFPN",
    "SwinTransformer",
    "TransFusionHead",
    "Detections",
    "cbam_reference",
]
