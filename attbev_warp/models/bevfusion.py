"""The BEVFusion / AttBEV detector assembled from the modules, with presets.

Presets (``build_model(name, **overrides)``):

* ``bevfusion``: mmdet3d's lidar-cam config: hard voxelization (10 points, 120k/160k voxels)
  and the mean VFE, ConvFuser.
* ``attbev``: dynamic voxelization + DynamicSimpleVFE (mean of all points) and CBAM-Fuser.
* ``bevfusion-tiny`` / ``attbev-tiny``: the same graphs with small channels, a coarse grid and
  small images, for CPU tests.

``model.predict(batch)`` returns per sample ``Detections(boxes [K, 9], scores [K], labels [K])``
in the LiDAR frame (x, y, z_bottom, dx, dy, dz, yaw, vx, vy), BEVFusion's class order. ``batch``
holds ``points`` (B clouds [N, 5]), ``images`` [B, 6, 3, H, W] (normalised) and the
calibration ``lidar2image``, ``camera_intrinsics``, ``camera2lidar``, ``img_aug_matrix`` [B, 6, 4, 4],
``lidar_aug_matrix`` [B, 4, 4].

``model.cuda_graphs = True`` replays the fixed-shape stages (image backbone + neck, the view transform after its
depth image and plan, fuser, BEV decoder, head) as CUDA graphs at CUDA inference (see :mod:`attbev_warp.nn.graphs`): the first call
per input shape and autocast dtype captures them, later calls replay. Off by default.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import torch
import yaml
from torch import Tensor, nn

from attbev_warp import ops
from attbev_warp.nn import (
    SECOND,
    SECONDFPN,
    CBAMFuser,
    ConvFuser,
    DepthLSSTransform,
    Detections,
    DynamicSimpleVFE,
    GeneralizedLSSFPN,
    HardSimpleVFE,
    SwinTransformer,
    TransFusionHead,
)
from attbev_warp.nn.graphs import CUDAGraphs
from attbev_warp.nn.sparse import BEVFusionSparseEncoder


@dataclass
class BEVFusionConfig:
    """Every size that differs between the presets; the rest is fixed by BEVFusion's architecture."""

    voxelization: str = "hard"  # "hard" (BEVFusion) or "dynamic" (AttBEV)
    fuser: str = "conv"  # "conv" (BEVFusion) or "cbam" (AttBEV)
    point_cloud_range: Sequence[float] = (-54.0, -54.0, -5.0, 54.0, 54.0, 3.0)
    voxel_size: Sequence[float] = (0.075, 0.075, 0.2)
    max_points: int = 10
    max_voxels: Sequence[int] = (120000, 160000)
    point_features: int = 5
    image_size: Sequence[int] = (256, 704)
    swin_embed_dims: int = 96
    swin_depths: Sequence[int] = (2, 2, 6, 2)
    swin_heads: Sequence[int] = (3, 6, 12, 24)
    camera_channels: int = 256  # FPN output
    camera_bev_channels: int = 80
    camera_bev_cell: float = 0.3  # xbound / ybound step
    dbound: Sequence[float] = (1.0, 60.0, 0.5)
    sparse_base_channels: int = 16
    sparse_encoder_channels: Sequence[Sequence[int]] = ((16, 16, 32), (32, 32, 64), (64, 64, 128), (128, 128))
    lidar_bev_channels: int = 128  # sparse encoder output channels (x 2 z slices)
    fused_channels: int = 256
    second_channels: Sequence[int] = (128, 256)
    second_layers: Sequence[int] = (5, 5)
    neck_channels: Sequence[int] = (256, 256)
    head_hidden: int = 128
    num_proposals: int = 200
    cbam: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    def dump(self, path: str | Path) -> None:
        """Write the config as JSON (``.json``) or YAML (``.yaml`` / ``.yml``)."""
        path = Path(path)
        text = json.dumps(self.to_dict(), indent=1) if path.suffix == ".json" else yaml.safe_dump(self.to_dict(), sort_keys=False)
        path.write_text(text)

    @classmethod
    def from_dict(cls, values: Mapping) -> "BEVFusionConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - names
        if unknown:
            raise ValueError(f"unknown config fields {sorted(unknown)}; known: {sorted(names)}")
        return cls(**values)

    @classmethod
    def load(cls, path: str | Path) -> "BEVFusionConfig":
        """Read a config written by :meth:`dump` (JSON or YAML; missing fields keep their defaults)."""
        text = Path(path).read_text()
        return cls.from_dict(json.loads(text) if Path(path).suffix == ".json" else yaml.safe_load(text) or {})

    def override(self, assignments: Sequence[str]) -> "BEVFusionConfig":
        """A copy with ``field=value`` or dotted ``field.key=value`` assignments (values parsed as YAML)."""
        values = self.to_dict()
        for item in assignments:
            key, sep, raw = item.partition("=")
            if not sep:
                raise ValueError(f"override {item!r} must look like field=value or field.key=value")
            *parents, leaf = key.strip().split(".")
            target = values
            for part in parents:
                if not isinstance(target.get(part), dict):
                    raise ValueError(f"override {item!r}: {part!r} is not a mapping field")
                target = target[part]
            if not parents and leaf not in values:
                raise ValueError(f"unknown config field {leaf!r} in override {item!r}")
            target[leaf] = yaml.safe_load(raw)
        return self.from_dict(values)

    @property
    def grid(self) -> list[int]:
        lo, hi = self.point_cloud_range[:3], self.point_cloud_range[3:]
        return [round((h - l) / s) for l, h, s in zip(lo, hi, self.voxel_size)]


PRESETS: dict[str, dict] = {
    "bevfusion": {},
    "attbev": dict(voxelization="dynamic", fuser="cbam"),
}
_TINY = dict(
    point_cloud_range=(-51.2, -51.2, -5.0, 51.2, 51.2, 3.0), voxel_size=(0.8, 0.8, 0.2), max_voxels=(30000, 30000),
    image_size=(64, 176), swin_embed_dims=24, swin_depths=(2, 2, 2, 2), swin_heads=(1, 2, 4, 8), camera_channels=32,
    camera_bev_channels=16, camera_bev_cell=3.2, dbound=(1.0, 60.0, 4.0), sparse_base_channels=8,
    sparse_encoder_channels=((8, 8, 16), (16, 16, 16), (16, 16, 32), (32, 32)), lidar_bev_channels=32,
    fused_channels=32, second_channels=(32, 64), second_layers=(1, 1), neck_channels=(32, 32), head_hidden=32,
    num_proposals=50,
)
PRESETS["bevfusion-tiny"] = dict(_TINY)
PRESETS["attbev-tiny"] = dict(_TINY, voxelization="dynamic", fuser="cbam")


class BEVFusion(nn.Module):
    """BEVFusion / AttBEV (see module doc). Attribute names are mmdet3d's state_dict prefixes."""

    def __init__(self, cfg: BEVFusionConfig):
        super().__init__()
        self.cfg = cfg
        gx, gy, gz = cfg.grid
        pcr = cfg.point_cloud_range
        if cfg.voxelization == "hard":
            self.pts_voxel_encoder: nn.Module = HardSimpleVFE(cfg.voxel_size, pcr, cfg.max_points, cfg.max_voxels)
        elif cfg.voxelization == "dynamic":
            self.pts_voxel_encoder = DynamicSimpleVFE(cfg.voxel_size, pcr)
        else:
            raise ValueError(f"voxelization must be 'hard' or 'dynamic', got {cfg.voxelization!r}")
        self.pts_middle_encoder = BEVFusionSparseEncoder(
            cfg.point_features, (gx, gy, gz + 1), cfg.sparse_base_channels, cfg.lidar_bev_channels,
            cfg.sparse_encoder_channels,
        )
        dims = [cfg.swin_embed_dims * 2**i for i in range(4)]
        self.img_backbone = SwinTransformer(cfg.swin_embed_dims, cfg.swin_depths, cfg.swin_heads)
        self.img_neck = GeneralizedLSSFPN(dims[1:], cfg.camera_channels)
        h, w = cfg.image_size
        cell = cfg.camera_bev_cell
        self.view_transform = DepthLSSTransform(
            cfg.camera_channels, cfg.camera_bev_channels, cfg.image_size, (h // 8, w // 8),
            (pcr[0], pcr[3], cell), (pcr[1], pcr[4], cell), (-10.0, 10.0, 20.0), cfg.dbound,
        )
        fuser_in = (cfg.camera_bev_channels, 2 * cfg.lidar_bev_channels)
        if cfg.fuser == "conv":
            self.fusion_layer: nn.Module = ConvFuser(fuser_in, cfg.fused_channels)
        elif cfg.fuser == "cbam":
            self.fusion_layer = CBAMFuser(fuser_in, cfg.fused_channels, **cfg.cbam)
        else:
            raise ValueError(f"fuser must be 'conv' or 'cbam', got {cfg.fuser!r}")
        self.pts_backbone = SECOND(cfg.fused_channels, cfg.second_channels, cfg.second_layers)
        self.pts_neck = SECONDFPN(cfg.second_channels, cfg.neck_channels)
        self.bbox_head = TransFusionHead(
            sum(cfg.neck_channels), cfg.head_hidden, num_proposals=cfg.num_proposals,
            voxel_size=cfg.voxel_size[:2], pc_range=pcr[:2],
        )
        self._graphs = CUDAGraphs()
        self.cuda_graphs = False

    @property
    def cuda_graphs(self) -> bool:
        """Replay the fixed-shape stages as CUDA graphs at CUDA inference (see the module doc). Setting it to False
        also frees the graphs captured so far (each input signature and autocast dtype holds its own memory)."""
        return self._cuda_graphs

    @cuda_graphs.setter
    def cuda_graphs(self, on: bool) -> None:
        self._cuda_graphs = bool(on)
        if not on:
            self._graphs.clear()

    def _replays(self, x: Tensor) -> bool:
        return self.cuda_graphs and not self.training and not torch.is_grad_enabled() and x.is_cuda

    def _fixed(self, name: str, fn, *inputs: Tensor, key: tuple = (), replace: bool = False):
        """fn(*inputs) for a fixed-shape stage: replayed from a CUDA graph when ``cuda_graphs`` is on at CUDA
        inference, else eager. ``key``: what else the stage reads by address, besides the parameters."""
        if self._replays(inputs[0]):
            return self._graphs(name, fn, *inputs, key=(next(self.parameters()).data_ptr(), *key), replace=replace)
        return fn(*inputs)

    def _view_transform(self, cam: Tensor, batch: dict) -> Tensor:
        vt = self.view_transform
        if not self._replays(cam) or ops.reference_enabled():
            return vt(cam, batch["points"], batch["lidar2image"], batch["camera_intrinsics"], batch["camera2lidar"],
                      batch["img_aug_matrix"], batch["lidar_aug_matrix"])
        # the depth image (launch sizes follow the points) and the plan (host waits) stay eager; the graph reads
        # the plan's tensors by address, so it is keyed on them and replaced when the calibration changes
        depth_image = ops.points_to_depth(batch["points"], batch["lidar2image"], batch["img_aug_matrix"],
                                          batch["lidar_aug_matrix"], vt.image_size)
        plan = vt.plan(batch["camera2lidar"], batch["camera_intrinsics"], batch["img_aug_matrix"], batch["lidar_aug_matrix"])
        return self._fixed("view", lambda f, d: vt.lift(f, d, plan), cam, depth_image, key=plan.storage_key(),
                           replace=True)

    def extract_feat(self, batch: dict, timer: StageTimer | None = None) -> Tensor:
        stage = timer or _untimed
        images = batch["images"]
        b, n = images.shape[:2]
        with stage("image backbone + neck"):
            cam = self._fixed("image", lambda x: self.img_neck(self.img_backbone(x))[0], images.flatten(0, 1))
            cam = cam.view(b, n, *cam.shape[1:])
        with stage("view transform"):
            cam_bev = self._view_transform(cam, batch)
        with stage("voxelize + VFE"):
            feats, coords = self.pts_voxel_encoder(batch["points"])
        with stage("sparse encoder"):
            lidar_bev = self.pts_middle_encoder(feats, coords, len(batch["points"]))
        with stage("fuser"):
            fused = self._fixed("fuser", lambda c, lidar: self.fusion_layer([c, lidar]), cam_bev, lidar_bev)
        with stage("BEV decoder (SECOND + FPN)"):
            return self._fixed("decoder", lambda x: self.pts_neck(self.pts_backbone(x)), fused)

    def forward(self, batch: dict, timer: StageTimer | None = None) -> dict[str, Tensor]:
        feats = self.extract_feat(batch, timer)
        with (timer or _untimed)("head"):
            return self._fixed("head", self.bbox_head, feats)

    @torch.no_grad()
    def predict(self, batch: dict, timer: StageTimer | None = None) -> list[Detections]:
        """Detections per sample; with a :class:`StageTimer`, the time of each stage is recorded in it."""
        preds = self(batch, timer)
        with (timer or _untimed)("decode"):
            return self.bbox_head.decode(preds)


@contextlib.contextmanager
def _untimed(name: str):
    yield


class StageTimer:
    """Seconds per detector stage (``times``, in run order). On CUDA each stage is synchronised at both ends,
    so its GPU work falls inside its span (this serialises the stages: use it to see where time goes)."""

    def __init__(self, device) -> None:
        self.device, self.times = torch.device(device), {}

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @contextlib.contextmanager
    def __call__(self, name: str):
        self._sync()
        t0 = time.perf_counter()
        yield
        self._sync()
        self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - t0


def _plain(value):
    """Tuples -> lists (JSON/YAML round trip), recursively."""
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def preset_config(preset: str) -> BEVFusionConfig:
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    return BEVFusionConfig(**PRESETS[preset])


def build_model(preset: str | BEVFusionConfig = "attbev", **overrides) -> BEVFusion:
    """A model from a preset name (``PRESETS``) or a config, with field overrides,
    e.g. ``build_model("attbev", num_proposals=100)``."""
    cfg = preset if isinstance(preset, BEVFusionConfig) else preset_config(preset)
    return BEVFusion(BEVFusionConfig.from_dict({**dataclasses.asdict(cfg), **overrides}))
