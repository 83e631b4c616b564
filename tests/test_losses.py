import math

import pytest
import torch

from attbev_warp.train import losses


def box(x, y, zb=0.0, dx=4.0, dy=2.0, dz=1.5, yaw=0.0, vx=0.0, vy=0.0):
    return [x, y, zb, dx, dy, dz, yaw, vx, vy]


def test_iou():
    a = torch.tensor([box(0, 0), box(0, 0, dx=2, dy=2), box(10, 0)], dtype=torch.float64)
    b = torch.tensor([box(0, 0), box(0, 0, dx=2, dy=2, yaw=math.pi / 2), box(2, 0), box(0, 0, zb=0.75)], dtype=torch.float64)
    iou = losses.iou_3d(a, b)
    assert iou[0, 0] == pytest.approx(1.0) and iou[1, 1] == pytest.approx(1.0)  # a square rotated 90 degrees is itself
    assert iou[0, 2] == pytest.approx(1 / 3)  # half of each box overlaps
    assert iou[0, 3] == pytest.approx(1 / 3)  # half the height overlaps
    assert iou[2].abs().max() == 0


def test_heatmap_targets_layout_and_peaks():
    boxes = torch.tensor([box(-54 + 0.6 * 10.5, -54 + 0.6 * 3.5)])
    target = losses.heatmap_targets(boxes, torch.tensor([4]), (180, 180))
    assert target.shape == (10, 180, 180) and target[4, 10, 3] == 1.0  # rows = x, columns = y
    assert target[4].sum() > 1 and target[[0, 1, 2, 3, 5, 6, 7, 8, 9]].abs().max() == 0
    assert torch.allclose(target[4, 10, 1:6], target[4, 10, 1:6].flip(0))  # symmetric around the peak
    r = losses.gaussian_radius(4 / 0.6, 2 / 0.6)
    assert 0 < r < 4


def test_focal_losses():
    target = torch.zeros(1, 4, 4)
    target[0, 1, 1] = 1.0
    good, bad = target.clamp(1e-4, 1 - 1e-4), 1 - target
    assert losses.gaussian_focal_loss(good, target) < 1e-3 < losses.gaussian_focal_loss(bad, target)
    logits, labels = torch.tensor([[2.0, -1.0]]), torch.tensor([0])
    p = torch.sigmoid(logits[0])
    want = -0.25 * (1 - p[0]) ** 2 * torch.log(p[0]) - 0.75 * p[1] ** 2 * torch.log(1 - p[1])
    assert losses.sigmoid_focal_loss(logits, labels, 2) == pytest.approx(float(want), rel=1e-5)
    assert losses.sigmoid_focal_loss(logits, torch.tensor([2]), 2) > 0  # background: both classes negative


def test_assignment_recovers_the_permutation():
    gt = torch.tensor([box(0, 0), box(10, 5, dx=1, dy=1), box(-20, 3, yaw=1.0)])
    gt_labels = torch.tensor([0, 8, 1])
    perm = torch.tensor([2, 0, 1, 3])
    preds = torch.cat([gt, torch.tensor([box(40, 40)])])[perm]
    logits = torch.full((4, 10), -4.0)
    logits[torch.arange(3), torch.cat([gt_labels, torch.tensor([0])])[perm][:3]] = 4.0
    rows, cols = losses.assign(logits, preds, gt, gt_labels)
    assert sorted(zip(cols.tolist(), rows.tolist())) == [(0, 1), (1, 2), (2, 0)]
    assert losses.assign(logits, preds, gt[:0], gt_labels[:0])[0].numel() == 0


def test_encode_boxes():
    enc = losses.encode_boxes(torch.tensor([box(0.6, -53.4, zb=1.0, dz=2.0, yaw=math.pi / 2, vx=3.0)]))
    assert enc[0].tolist() == pytest.approx([91.0, 1.0, 2.0, math.log(4), math.log(2), math.log(2), 1.0, 0.0, 3.0, 0.0], abs=1e-5)


def test_box_l1_loss_weights_velocity_and_ignores_negatives():
    pred, target = torch.zeros(3, 10), torch.ones(3, 10)
    positive = torch.tensor([True, False, True])
    # per positive query: 8 * 1 + 2 * 0.2 = 8.4; two positives, divided by 2, times 0.25
    assert losses.box_l1_loss(pred, target, positive) == pytest.approx(8.4 * 0.25)
    assert losses.box_l1_loss(pred, target, torch.zeros(3, dtype=torch.bool)) == 0


def test_training_steps_on_the_bundled_frame_lower_the_loss():
    """A few AdamW steps of the tiny preset on the real frame and its GT: the total loss goes down."""
    from attbev_warp.data import sample
    from attbev_warp.models import build_model

    torch.manual_seed(0)
    model = build_model("attbev-tiny").train()
    batch = sample.sample_batch(model.cfg.image_size)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=0.01)
    history = []
    for _ in range(6):
        terms = losses.head_loss(model.bbox_head, model(batch), batch["gt_boxes"], batch["gt_labels"])
        loss = sum(terms.values())
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 35)
        opt.step()
        history.append(float(loss.detach()))
    assert all(math.isfinite(v) for v in history) and history[-1] < 0.8 * history[0], history


def test_trainer_checkpoints_atomically_and_resumes_exactly(tmp_path):
    from attbev_warp.data import sample
    from attbev_warp.data.infos import InfoPklDataset
    from attbev_warp.models import build_model
    from attbev_warp.train.trainer import TrainConfig, Trainer

    ds = InfoPklDataset(sample.INFO_FILE, sample.SAMPLE_DIR, (64, 176))
    cfg = dict(lr=1e-3, warmup_steps=2, checkpoint_every=2, log_every=100)
    torch.manual_seed(0)
    full = Trainer(build_model("attbev-tiny"), ds, TrainConfig(steps=4, **cfg)).train(tmp_path / "a", log=lambda _: None)
    torch.manual_seed(0)
    Trainer(build_model("attbev-tiny"), ds, TrainConfig(steps=2, **cfg)).train(tmp_path / "b", log=lambda _: None)
    assert (tmp_path / "b" / "last.pth").exists() and not list((tmp_path / "b").glob("last.pth.*"))  # no temp left
    torch.manual_seed(123)  # a different model init: resume must overwrite everything
    resumed = Trainer(build_model("attbev-tiny"), ds, TrainConfig(steps=4, **cfg))
    rest = resumed.train(tmp_path / "b", resume=True, log=lambda _: None)
    assert resumed.step == 4 and [h["loss"] for h in rest] == [h["loss"] for h in full[2:]]
    assert full[-1]["loss"] < full[0]["loss"]


def test_lr_schedule():
    from attbev_warp.train.trainer import TrainConfig, lr_factor, momentum_factor

    cfg = TrainConfig(steps=100, warmup_steps=10, min_lr_ratio=0.01)
    assert lr_factor(0, cfg) == pytest.approx(0.1) and lr_factor(9, cfg) == pytest.approx(1.0)
    assert lr_factor(100, cfg) == pytest.approx(0.01) and 0.01 < lr_factor(55, cfg) < 1.0
    assert momentum_factor(50, cfg) == 1.0
    # mmdet3d's cyclic policy over 20 "epochs" of 5 steps: up to x10 at epoch 8, down to x1e-4 at 20.
    cyc = TrainConfig(steps=100, schedule="cyclic")
    lrs = [lr_factor(s, cyc) for s in range(101)]
    assert lrs[0] == pytest.approx(1.0) and lrs[40] == pytest.approx(10.0) and lrs[100] == pytest.approx(1e-4)
    assert lrs.index(max(lrs)) == 40 and all(a <= b for a, b in zip(lrs[:40], lrs[1:41]))
    assert momentum_factor(40, cyc) == pytest.approx(0.85 / 0.95) and momentum_factor(100, cyc) == pytest.approx(1.0)
