"""Modules built from attbev_warp.ops."""

from attbev_warp.nn.vfe import DynamicSimpleVFE, HardSimpleVFE

__all__ = ["DynamicSimpleVFE", "HardSimpleVFE"]
