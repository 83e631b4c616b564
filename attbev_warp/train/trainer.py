"""The trainer: AdamW, gradient clipping, warm-up + cosine schedule, AMP, atomic checkpoints, exact resume.

Samples come through a ``DataLoader`` (``workers`` processes, ``batch_size`` samples per process and
step) over a ``DistributedSampler``: shuffled per epoch from ``seed`` and padded so every process
gets the same number of batches. Under ``torchrun`` (or any initialised ``torch.distributed`` process
group) the model is wrapped in DistributedDataParallel, each rank reads its share of every epoch,
gradients are all-reduced, and only rank 0 logs and writes checkpoints.

With ``augment=True`` a sample is ``dataset.get(index, rng)`` (training augmentations) with
``rng = numpy.random.default_rng([seed, epoch, index])``: what a step sees depends on the step alone,
not on the number of workers, so a resumed run continues exactly.
"""

from __future__ import annotations

import math
import os
import random
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from attbev_warp.data.infos import collate
from attbev_warp.models import BEVFusion
from attbev_warp.train.losses import head_loss


@dataclass
class TrainConfig:
    lr: float = 2e-4
    weight_decay: float = 0.01
    grad_clip: float = 35.0
    steps: int = 1000
    schedule: str = "cosine"  # "cosine": warm-up + cosine (fusion stage); "cyclic": BEVFusion's LiDAR-only stage
    warmup_steps: int = 100
    min_lr_ratio: float = 1e-3
    amp: str = "none"  # "none", "bf16" or "fp16" (fp16 uses a GradScaler; CUDA only)
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 100
    batch_size: int = 1  # samples per process and step
    workers: int = 0  # DataLoader worker processes
    shuffle: bool = True
    augment: bool = False  # dataset.get(index, rng): the training augmentations


CYCLIC_UP = 0.4  # the cyclic schedule's rising part: epochs 0 -> 8 of 20
CYCLIC_PEAK, CYCLIC_END = 10.0, 1e-4  # lr x 10 at the top, lr x 1e-4 at the end
CYCLIC_MOMENTUM = 0.85 / 0.95  # beta1 x this at the top of the cycle, back to x 1 at the end


def _cosine(a: float, b: float, t: float) -> float:
    """From a (t = 0) to b (t = 1) along half a cosine."""
    return b + (a - b) * 0.5 * (1 + math.cos(math.pi * min(max(t, 0.0), 1.0)))


def lr_factor(step: int, cfg: TrainConfig) -> float:
    """cosine: linear warm-up, then cosine decay to min_lr_ratio. cyclic (mmdet3d's cyclic policy, iteration
    based): cosine up to CYCLIC_PEAK over the first CYCLIC_UP of the steps, then down to CYCLIC_END."""
    if cfg.schedule == "cyclic":
        up = max(1, round(CYCLIC_UP * cfg.steps))
        if step < up:
            return _cosine(1.0, CYCLIC_PEAK, step / up)
        return _cosine(CYCLIC_PEAK, CYCLIC_END, (step - up) / max(1, cfg.steps - up))
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return _cosine(1.0, cfg.min_lr_ratio, progress)


def momentum_factor(step: int, cfg: TrainConfig) -> float:
    """beta1 multiplier: 1 for cosine; cyclic: down to CYCLIC_MOMENTUM while the lr rises, back to 1 after."""
    if cfg.schedule != "cyclic":
        return 1.0
    up = max(1, round(CYCLIC_UP * cfg.steps))
    if step < up:
        return _cosine(1.0, CYCLIC_MOMENTUM, step / up)
    return _cosine(CYCLIC_MOMENTUM, 1.0, (step - up) / max(1, cfg.steps - up))


def _rng_state() -> dict:
    """RNG states as tensors and plain lists, so checkpoints load with ``weights_only=True``."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss = random.getstate()
    return {"torch": torch.get_rng_state(), "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached],
            "python": [version, list(internal), gauss]}


def _set_rng_state(rng: dict) -> None:
    torch.set_rng_state(rng["torch"])
    kind, keys, pos, has_gauss, cached = rng["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    version, internal, gauss = rng["python"]
    random.setstate((version, tuple(internal), gauss))


def save_checkpoint(path: str | Path, state: dict) -> None:
    """Write atomically: a temporary file in the same folder, then a rename (no half-written checkpoints)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".")
    os.close(fd)
    torch.save(state, tmp)
    os.replace(tmp, path)


class TrainSamples(torch.utils.data.Dataset):
    """A dataset's items keyed by (index, epoch); with augment, ``dataset.get(index, rng)`` with an rng of
    (seed, epoch, index) only (see module doc)."""

    def __init__(self, dataset, seed: int, augment: bool):
        if augment and not callable(getattr(dataset, "get", None)):
            raise TypeError(f"augment=True needs a dataset with get(index, rng); {type(dataset).__name__} has none")
        self.dataset, self.seed, self.augment = dataset, seed, augment

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int]) -> dict:
        index, epoch = key
        if not self.augment:
            return self.dataset[index]
        return self.dataset.get(index, np.random.default_rng([self.seed, epoch, index]))


def epoch_batches(samples: int, cfg: TrainConfig, epoch: int, rank: int = 0, world: int = 1) -> list[list[tuple[int, int]]]:
    """This rank's batches of one epoch: lists of (index, epoch) keys, the last partial batch dropped."""
    sampler = torch.utils.data.DistributedSampler(
        range(samples), num_replicas=world, rank=rank, shuffle=cfg.shuffle, seed=cfg.seed, drop_last=False
    )
    sampler.set_epoch(epoch)
    order = list(sampler)
    return [[(i, epoch) for i in order[j : j + cfg.batch_size]] for j in range(0, len(order) - cfg.batch_size + 1, cfg.batch_size)]


def map_tensors(batch: dict, fn) -> dict:
    """A collated batch with ``fn`` applied to its tensors and lists of tensors; other values as they are."""
    def apply(v):
        if isinstance(v, torch.Tensor):
            return fn(v)
        if isinstance(v, list) and v and isinstance(v[0], torch.Tensor):
            return [fn(t) for t in v]
        return v
    return {k: apply(v) for k, v in batch.items()}


def to_device(batch: dict, device) -> dict:
    """A collated batch (tensors and lists of tensors) on device; other values as they are."""
    return map_tensors(batch, lambda t: t.to(device, non_blocking=True))


class Trainer:
    """``Trainer(model, dataset, cfg).train(out_dir)``: epochs of shuffled batches (see module doc),
    resumable from ``out_dir/last.pth`` with the model, optimizer, scheduler, step and RNG states."""

    def __init__(self, model: BEVFusion, dataset, cfg: TrainConfig, device="cpu"):
        if cfg.amp not in ("none", "bf16", "fp16"):
            raise ValueError(f"amp must be 'none', 'bf16' or 'fp16', got {cfg.amp!r}")
        if cfg.schedule not in ("cosine", "cyclic"):
            raise ValueError(f"schedule must be 'cosine' or 'cyclic', got {cfg.schedule!r}")
        self.model, self.dataset, self.cfg, self.device = model.to(device), dataset, cfg, torch.device(device)
        dist = torch.distributed
        self.rank, self.world = (dist.get_rank(), dist.get_world_size()) if dist.is_available() and dist.is_initialized() else (0, 1)
        self.net = model
        if dist.is_available() and dist.is_initialized():  # also for one process (torchrun --nproc_per_node=1)
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.net = torch.nn.parallel.DistributedDataParallel(model, device_ids=ids)
        self.optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.beta1 = self.optimizer.param_groups[0]["betas"][0]
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lambda s: lr_factor(s, cfg))
        self.scaler = torch.amp.GradScaler(enabled=cfg.amp == "fp16" and self.device.type == "cuda")
        self.samples = TrainSamples(dataset, cfg.seed, cfg.augment)
        self.steps_per_epoch = len(epoch_batches(len(dataset), cfg, 0, self.rank, self.world))
        if self.steps_per_epoch == 0:
            raise ValueError(f"the dataset's {len(dataset)} samples make no batch of {cfg.batch_size} for each of "
                             f"{self.world} processes")
        self.step = 0
        random.seed(cfg.seed)
        np.random.seed(cfg.seed)
        torch.manual_seed(cfg.seed)

    def state(self) -> dict:
        return {
            "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(), "scaler": self.scaler.state_dict(), "step": self.step,
            "train_config": asdict(self.cfg), "model_config": self.model.cfg.to_dict(),
            "rng": _rng_state(),
        }

    def load(self, path: str | Path) -> None:
        state = torch.load(path, map_location="cpu", weights_only=True)
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        self.step = state["step"]
        # The stored learning rate follows the saved run's schedule; continue on this run's (its steps may differ).
        for group, base in zip(self.optimizer.param_groups, self.scheduler.base_lrs):
            group["lr"] = base * lr_factor(self.step, self.cfg)
        self.scheduler._last_lr = [g["lr"] for g in self.optimizer.param_groups]
        _set_rng_state(state["rng"])

    def batches(self):
        """Collated batches from the current step on (the rest of its epoch, then further epochs)."""
        while True:
            epoch, offset = divmod(self.step, self.steps_per_epoch)
            keys = epoch_batches(len(self.dataset), self.cfg, epoch, self.rank, self.world)[offset:]
            # Its own generator: a new loader iterator draws a seed, which must not advance the global RNG
            # (dropout's), or a resumed run would diverge from the one it continues.
            generator = torch.Generator().manual_seed(self.cfg.seed * 1_000_003 + epoch)
            loader = torch.utils.data.DataLoader(self.samples, batch_sampler=keys, num_workers=self.cfg.workers,
                                                 collate_fn=collate, pin_memory=self.device.type == "cuda",
                                                 generator=generator)
            for batch in loader:
                yield to_device(batch, self.device)

    def train_step(self, batch: dict) -> dict[str, float]:
        dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(self.cfg.amp)
        self.model.train()
        with torch.autocast(self.device.type, dtype=dtype, enabled=dtype is not None):
            terms = head_loss(self.model.bbox_head, self.net(batch), batch["gt_boxes"], batch["gt_labels"])
            loss = sum(terms.values())
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.unscale_(self.optimizer)
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        for group in self.optimizer.param_groups:
            group["betas"] = (self.beta1 * momentum_factor(self.step, self.cfg), group["betas"][1])
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        self.step += 1
        return {"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in terms.items()}}

    def train(self, out_dir: str | Path, resume: bool = False, log=print) -> list[dict[str, float]]:
        out = Path(out_dir)
        if resume and (out / "last.pth").exists():
            self.load(out / "last.pth")
            log(f"resumed from {out / 'last.pth'} at step {self.step}")
        history = []
        batches = self.batches()
        while self.step < self.cfg.steps:
            terms = self.train_step(next(batches))
            history.append(terms)
            if self.rank == 0 and (self.step % self.cfg.log_every == 0 or self.step == self.cfg.steps):
                log(f"step {self.step}/{self.cfg.steps} lr {self.scheduler.get_last_lr()[0]:.2e} "
                    + " ".join(f"{k} {v:.4f}" for k, v in terms.items()))
            if self.rank == 0 and (self.step % self.cfg.checkpoint_every == 0 or self.step == self.cfg.steps):
                save_checkpoint(out / "last.pth", self.state())
        return history
