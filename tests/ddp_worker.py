"""Worker of tests/test_ddp.py: one training step under a 2-process gloo group (run by torch.multiprocessing)."""

import os

import torch
import torch.distributed as dist


def worker(rank: int, world: int, port: int, root: str, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        params = one_step(root, out)
        torch.save(params, f"{out}/rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def one_step(root: str, out: str) -> dict:
    from attbev_warp.data.nuscenes import NuScenesDataset
    from attbev_warp.models import build_model
    from attbev_warp.train.trainer import TrainConfig, Trainer

    torch.manual_seed(0)
    dataset = NuScenesDataset(root, "v1.0-mini", "mini_val", sweeps=0, image_size=(64, 176))
    model = build_model("attbev-tiny", swin_depths=(2, 2, 2, 2))
    trainer = Trainer(model, dataset, TrainConfig(steps=1, warmup_steps=1, lr=1e-3, checkpoint_every=1))
    trainer.train(out, log=lambda _: None)
    # Parameters only: BatchNorm running statistics are per-rank buffers, updated from each rank's own batch.
    return {k: v.detach().clone() for k, v in trainer.model.named_parameters()}


def eval_worker(rank: int, world: int, port: int, root: str, out: str) -> None:
    """``attbev eval`` as torchrun would start it (the CLI initialises the gloo group from the environment)."""
    from attbev_warp import cli

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    assert cli.main(["eval", "--dataroot", root, "--preset", "attbev-tiny", "--sweeps", "0", "--out", out]) == 0
