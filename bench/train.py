"""Training throughput: data loading (samples/s per worker count) and the training step (ms, peak memory).

    attbev bench train [--device cuda] [--preset attbev] [--batch 1 2 4] [--amp bf16] [--workers 0 2 4]

Data: the bundled real frame through the training pipeline (augmentations on), read again and again
through the trainer's own DataLoader path. Step: forward, losses, backward, clipping and AdamW on a
batch of copies of the bundled frame (random weights), synchronised, median of ``--iters`` steps
after two warm-up steps.
"""

from __future__ import annotations

import time

import torch

from attbev_warp.bench import harness
from attbev_warp.data import sample
from attbev_warp.data.infos import InfoPklDataset, collate
from attbev_warp.models import build_model
from attbev_warp.train.losses import head_loss
from attbev_warp.train.trainer import TrainSamples


class Repeated:
    """The bundled frame as ``n`` samples (for loader throughput)."""

    def __init__(self, n: int, image_size):
        self.ds, self.n = InfoPklDataset(sample.INFO_FILE, sample.SAMPLE_DIR, image_size), n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, index: int) -> dict:
        return self.ds[0]

    def get(self, index: int, rng) -> dict:
        return self.ds.get(0, rng)


def loading_rate(workers: int, image_size, samples: int = 24) -> float:
    """Samples per second through the trainer's DataLoader path (augmented), after the workers start."""
    data = TrainSamples(Repeated(samples, image_size), seed=0, augment=True)
    keys = [[(i, 0)] for i in range(samples)]
    loader = torch.utils.data.DataLoader(data, batch_sampler=keys, num_workers=workers, collate_fn=collate)
    it = iter(loader)
    next(it)  # worker start-up and the first sample are not throughput
    t0 = time.perf_counter()
    n = sum(1 for _ in it)
    return n / (time.perf_counter() - t0)


def step_time(preset: str, batch: int, amp: str, device: torch.device, iters: int) -> tuple[float, float]:
    """(median ms per training step, peak GPU memory in MB or nan on CPU)."""
    torch.manual_seed(0)
    model = build_model(preset).to(device).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=2e-4, weight_decay=0.01)
    data = InfoPklDataset(sample.INFO_FILE, sample.SAMPLE_DIR, model.cfg.image_size)
    inputs = collate([data[0]] * batch, device)
    dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(amp)
    scaler = torch.amp.GradScaler(enabled=amp == "fp16" and device.type == "cuda")

    def step():
        with torch.autocast(device.type, dtype=dtype, enabled=dtype is not None):
            loss = sum(head_loss(model.bbox_head, model(inputs), inputs["gt_boxes"], inputs["gt_labels"]).values())
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.unscale_(optimizer)
        torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
        scaler.step(optimizer)
        scaler.update()

    return harness.steps(step, device, iters, warmup=2)


def main(args) -> int:
    device = torch.device(args.device)
    image_size = build_model(args.preset).cfg.image_size
    print(f"data loading ({args.preset} input {image_size[0]}x{image_size[1]}, augmented, bundled frame)")
    for w in args.workers:
        print(f"  {w} workers: {loading_rate(w, image_size):.2f} samples/s")
    print(f"training step ({args.preset}, {device}, amp {args.amp}, random weights, median of {args.iters})")
    for b in args.batch:
        ms, peak = step_time(args.preset, b, args.amp, device, args.iters)
        print(f"  batch {b}: {ms:.1f} ms/step, {b * 1000 / ms:.2f} samples/s, peak memory {peak:.0f} MB")
    return 0
