"""Warp kernels as torch ops (``torch.ops.attbev.*``), each with a pure-torch ``*_reference``."""

from attbev_warp.ops.scatter import dynamic_scatter, dynamic_scatter_reference
from attbev_warp.ops.voxelize import (
    HardVoxels,
    UniqueKeys,
    Voxels,
    hard_voxelize,
    hard_voxelize_reference,
    unique_keys,
    unique_keys_reference,
    voxelize,
    voxelize_reference,
)

__all__ = [
    "HardVoxels",
    "UniqueKeys",
    "Voxels",
    "dynamic_scatter",
    "dynamic_scatter_reference",
    "hard_voxelize",
    "hard_voxelize_reference",
    "unique_keys",
    "unique_keys_reference",
    "voxelize",
    "voxelize_reference",
]
