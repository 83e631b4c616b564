"""The trainer's data path: shuffled epochs over a DistributedSampler, keyed augmentation, workers, exact resume."""

import numpy as np
import pytest
import torch

from attbev_warp.data import sample
from attbev_warp.data.infos import InfoPklDataset
from attbev_warp.models import build_model
from attbev_warp.train.trainer import TrainConfig, Trainer, epoch_batches


class Jittered:
    """The bundled frame as n distinct samples: sample i shifted by i metres; get() adds rng jitter to the points."""

    def __init__(self, n: int):
        self.base, self.n = InfoPklDataset(sample.INFO_FILE, sample.SAMPLE_DIR, (64, 176))[0], n

    def __len__(self):
        return self.n

    def __getitem__(self, index):
        return self.get(index, None)

    def get(self, index, rng):
        item = dict(self.base)
        shift = np.array([index, -index, 0], dtype=np.float32)
        item["points"] = self.base["points"].copy()
        item["points"][:, :3] += shift + (0 if rng is None else rng.normal(0, 0.05, (len(item["points"]), 3)))
        item["gt_boxes"] = self.base["gt_boxes"].copy()
        item["gt_boxes"][:, :3] += shift
        return item


def test_epoch_batches_shard_and_shuffle():
    cfg = TrainConfig(batch_size=2, seed=3)
    ranks = [epoch_batches(7, cfg, epoch=1, rank=r, world=2) for r in range(2)]
    assert [len(b) for b in ranks] == [2, 2]  # 7 samples padded to 8: 4 per rank, 2 batches of 2
    seen = [i for b in ranks for batch in b for i, e in batch if e == 1]
    assert set(seen) == set(range(7))
    assert epoch_batches(7, cfg, 1) != epoch_batches(7, cfg, 2)  # reshuffled each epoch
    assert epoch_batches(7, cfg, 1) == epoch_batches(7, cfg, 1)
    unshuffled = TrainConfig(batch_size=3, shuffle=False)
    assert epoch_batches(7, unshuffled, 0) == [[(0, 0), (1, 0), (2, 0)], [(3, 0), (4, 0), (5, 0)]]


def test_resume_mid_epoch_and_workers_reproduce_the_run(tmp_path):
    # warm-up covers the first 2 steps, so the 2-step run that is resumed has the full run's learning rates.
    cfg = dict(lr=1e-3, warmup_steps=2, checkpoint_every=2, log_every=100, augment=True, batch_size=1, steps=5)
    ds = Jittered(3)  # 3 steps per epoch: checkpoints at step 2 (epoch 0) and 4 (epoch 1)

    def run(out, **kw):
        torch.manual_seed(0)
        return Trainer(build_model("attbev-tiny"), ds, TrainConfig(**{**cfg, **kw})).train(out, log=lambda _: None)

    full = [h["loss"] for h in run(tmp_path / "a")]
    assert len(set(full)) == 5  # distinct samples and jitter: every step differs
    assert [h["loss"] for h in run(tmp_path / "w", workers=2)] == full
    run(tmp_path / "b", steps=2)
    torch.manual_seed(1)
    resumed = Trainer(build_model("attbev-tiny"), ds, TrainConfig(**cfg))
    assert [h["loss"] for h in resumed.train(tmp_path / "b", resume=True, log=lambda _: None)] == full[2:]


def test_batches_of_two_and_bad_configs(tmp_path):
    torch.manual_seed(0)
    trainer = Trainer(build_model("attbev-tiny"), Jittered(4), TrainConfig(steps=1, warmup_steps=1, batch_size=2))
    assert trainer.steps_per_epoch == 2 and len(next(trainer.batches())["points"]) == 2
    with pytest.raises(ValueError, match="make no batch of 5"):
        Trainer(build_model("attbev-tiny"), Jittered(4), TrainConfig(batch_size=5))
    with pytest.raises(TypeError, match="get\\(index, rng\\)"):
        Trainer(build_model("attbev-tiny"), [Jittered(1)[0]], TrainConfig(augment=True))
