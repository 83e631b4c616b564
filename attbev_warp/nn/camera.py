"""Camera branch modules of BEVFusion after the image backbone: GeneralizedLSSFPN and DepthLSSTransform.

Key names follow mmdet3d's ``projects/BEVFusion`` (``img_neck.*``, ``view_transform.*``), so the
public checkpoint's tensors load as they are.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from attbev_warp import ops
from attbev_warp.nn.layers import ConvModule
from attbev_warp.ops.camera import frustum_grid


class GeneralizedLSSFPN(nn.Module):
    """BEVFusion's camera neck: top-down, each level = cat(level, upsampled coarser level) -> 1x1 -> 3x3.

    ``forward((c3 [.., 192, 32, 88], c4 [.., 384, 16, 44], c5 [.., 768, 8, 22])) -> (p3, p4)``, each with
    ``out_channels``; BEVFusion uses only p3. Upsampling is bilinear with align_corners=False.
    """

    def __init__(self, in_channels: Sequence[int] = (192, 384, 768), out_channels: int = 256):
        super().__init__()
        levels = len(in_channels) - 1
        self.lateral_convs = nn.ModuleList(
            ConvModule(in_channels[i] + (in_channels[i + 1] if i == levels - 1 else out_channels), out_channels, 1)
            for i in range(levels)
        )
        self.fpn_convs = nn.ModuleList(ConvModule(out_channels, out_channels, 3, padding=1) for _ in range(levels))

    def forward(self, inputs: Sequence[Tensor]) -> tuple[Tensor, ...]:
        if len(inputs) != len(self.lateral_convs) + 1:
            raise ValueError(f"expected {len(self.lateral_convs) + 1} feature maps, got {len(inputs)}")
        laterals = list(inputs)
        for i in range(len(self.lateral_convs) - 1, -1, -1):
            up = F.interpolate(laterals[i + 1], size=laterals[i].shape[2:], mode="bilinear", align_corners=False)
            laterals[i] = self.fpn_convs[i](self.lateral_convs[i](torch.cat([laterals[i], up], dim=1)))
        return tuple(laterals[:-1])


def _conv_bn_relu(cin: int, cout: int, k: int, stride: int = 1, bias: bool = True) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, bias=bias), nn.BatchNorm2d(cout), nn.ReLU(True)]


class DepthLSSTransform(nn.Module):
    """BEVFusion's camera view transform on the Warp ops, never materialising the lifted frustum.

    LiDAR depth image (:func:`~attbev_warp.ops.points_to_depth`) -> ``dtransform`` -> cat with the
    image features -> ``depthnet`` -> softmax depth (D bins) x context (C channels) -> Warp
    ``bev_pool`` over a plan cached per calibration -> ``downsample``.

    ``forward(img_feats [B, N, in_channels, fH, fW], points [B clouds], lidar2image, camera_intrinsics,
    camera2lidar, img_aug_matrix, lidar_aug_matrix) -> [B, out_channels, X / 2, Y / 2]`` (rows x, columns y).
    ``exact_bevfusion_index=True`` reproduces BEVFusion's truncating cell index (see ``ops.camera``).
    """

    def __init__(
        self,
        in_channels: int = 256,
        out_channels: int = 80,
        image_size: Sequence[int] = (256, 704),
        feature_size: Sequence[int] = (32, 88),
        xbound: Sequence[float] = (-54.0, 54.0, 0.3),
        ybound: Sequence[float] = (-54.0, 54.0, 0.3),
        zbound: Sequence[float] = (-10.0, 10.0, 20.0),
        dbound: Sequence[float] = (1.0, 60.0, 0.5),
        downsample: int = 2,
        exact_bevfusion_index: bool = False,
    ):
        super().__init__()
        if downsample not in (1, 2):
            raise ValueError(f"downsample must be 1 or 2 (BEVFusion uses 2), got {downsample}")
        self.image_size, self.feature_size = tuple(image_size), tuple(feature_size)
        self.bounds = (tuple(xbound), tuple(ybound), tuple(zbound))
        self.dbound, self.exact_bevfusion_index = tuple(dbound), exact_bevfusion_index
        bounds = torch.tensor(self.bounds, dtype=torch.float32)
        # BEVFusion keeps these as frozen parameters, so they are in its checkpoint.
        self.dx = nn.Parameter(bounds[:, 2].clone(), requires_grad=False)
        self.bx = nn.Parameter(bounds[:, 0] + bounds[:, 2] / 2, requires_grad=False)
        self.nx = nn.Parameter(((bounds[:, 1] - bounds[:, 0]) / bounds[:, 2]).round().long(), requires_grad=False)
        self.frustum = nn.Parameter(frustum_grid(self.image_size, self.feature_size, self.dbound), requires_grad=False)
        d = self.frustum.shape[0]
        self.depth_bins, self.out_channels = d, out_channels
        self.dtransform = nn.Sequential(
            *_conv_bn_relu(1, 8, 1), *_conv_bn_relu(8, 32, 5, stride=4), *_conv_bn_relu(32, 64, 5, stride=2)
        )
        self.depthnet = nn.Sequential(
            *_conv_bn_relu(in_channels + 64, in_channels, 3), *_conv_bn_relu(in_channels, in_channels, 3),
            nn.Conv2d(in_channels, d + out_channels, 1),
        )
        if downsample == 2:
            c = out_channels
            self.downsample = nn.Sequential(
                *_conv_bn_relu(c, c, 3, bias=False), *_conv_bn_relu(c, c, 3, stride=2, bias=False), *_conv_bn_relu(c, c, 3, bias=False)
            )
        else:
            self.downsample = nn.Identity()
        self._plan: tuple[tuple[Tensor, ...], ops.BEVPoolPlan] | None = None

    def plan(self, camera2lidar: Tensor, camera_intrinsics: Tensor, img_aug: Tensor, lidar_aug: Tensor) -> ops.BEVPoolPlan:
        """The bev_pool plan of this calibration; rebuilt only when a matrix changes (fixed rigs reuse it)."""
        calib = (camera2lidar, camera_intrinsics, img_aug, lidar_aug)
        if self._plan is not None:
            cached, plan = self._plan
            if all(a.shape == b.shape and a.device == b.device and torch.equal(a, b) for a, b in zip(cached, calib)):
                return plan
        geometry = ops.frustum_geometry(*calib, self.image_size, self.feature_size, self.dbound)
        xb, yb, zb = self.bounds
        plan = ops.bev_pool_plan(geometry, xb, yb, zb, exact_bevfusion=self.exact_bevfusion_index)
        self._plan = (tuple(t.detach().clone() for t in calib), plan)
        return plan

    def forward(
        self,
        img_feats: Tensor,
        points: Sequence[Tensor],
        lidar2image: Tensor,
        camera_intrinsics: Tensor,
        camera2lidar: Tensor,
        img_aug_matrix: Tensor,
        lidar_aug_matrix: Tensor,
    ) -> Tensor:
        depth_image = ops.points_to_depth(points, lidar2image, img_aug_matrix, lidar_aug_matrix, self.image_size)
        if ops.reference_enabled():  # the materialised lift + index_add that BEVFusion's design replaces
            depth, context = self._depth_context(img_feats, depth_image)
            geometry = ops.frustum_geometry(camera2lidar, camera_intrinsics, img_aug_matrix, lidar_aug_matrix,
                                            self.image_size, self.feature_size, self.dbound)
            bev = ops.bev_pool_reference(depth, context, geometry, *self.bounds, exact_bevfusion=self.exact_bevfusion_index)
            return self.downsample(bev)
        return self.lift(img_feats, depth_image, self.plan(camera2lidar, camera_intrinsics, img_aug_matrix, lidar_aug_matrix))

    def lift(self, img_feats: Tensor, depth_image: Tensor, plan: ops.BEVPoolPlan) -> Tensor:
        """The BEV features from the image features [B, N, C, fH, fW] and the depth image [B, N, 1, H, W] with a
        plan: forward after its data-dependent steps (the depth image's projection, the plan's build), so fixed
        sizes and no host waits: what a CUDA graph can replay (:class:`attbev_warp.models.BEVFusion`)."""
        depth, context = self._depth_context(img_feats, depth_image)
        return self.downsample(ops.bev_pool(depth, context, plan))

    def _depth_context(self, img_feats: Tensor, depth_image: Tensor) -> tuple[Tensor, Tensor]:
        b, n, c, fh, fw = img_feats.shape
        d = self.dtransform(depth_image.view(b * n, 1, *self.image_size).to(img_feats.dtype))
        x = self.depthnet(torch.cat([d, img_feats.view(b * n, c, fh, fw)], dim=1))
        depth = x[:, : self.depth_bins].softmax(dim=1).view(b, n, self.depth_bins, fh, fw)
        context = x[:, self.depth_bins : self.depth_bins + self.out_channels].view(b, n, self.out_channels, fh, fw)
        return depth, context
