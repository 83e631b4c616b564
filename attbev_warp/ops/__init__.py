"""Warp kernels as torch ops (``torch.ops.attbev.*``), each with a pure-torch ``*_reference``.

``with reference_ops(): ...`` routes every public op to its reference (whole-model comparisons).
"""

from attbev_warp.ops._mode import reference as reference_enabled, reference_ops

from attbev_warp.ops.camera import (
    BEVPoolPlan,
    bev_pool,
    bev_pool_plan,
    bev_pool_reference,
    frustum_geometry,
    frustum_geometry_reference,
    points_to_depth,
    points_to_depth_reference,
)
from attbev_warp.ops.cbam import (
    ChannelPool,
    cbam_apply,
    cbam_apply_reference,
    channel_pool,
    channel_pool_reference,
    spatial_attention,
    spatial_attention_reference,
    spatial_pool,
    spatial_pool_reference,
)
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
    "reference_enabled",
    "reference_ops",
    "BEVPoolPlan",
    "ChannelPool",
    "bev_pool",
    "bev_pool_plan",
    "bev_pool_reference",
    "cbam_apply",
    "cbam_apply_reference",
    "channel_pool",
    "channel_pool_reference",
    "frustum_geometry",
    "frustum_geometry_reference",
    "points_to_depth",
    "points_to_depth_reference",
    "spatial_attention",
    "spatial_attention_reference",
    "spatial_pool",
    "spatial_pool_reference",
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
