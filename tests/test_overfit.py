"""The tiny detector overfits the synthetic nuScenes-format scenes on CPU: the loss falls and DetectionEval sees it."""

import pytest
import torch

nuscenes = pytest.importorskip("nuscenes")


def test_tiny_detector_overfits_synthetic_scenes(tmp_path):
    from attbev_warp.data.infos import collate
    from attbev_warp.data.nuscenes import NuScenesDataset
    from attbev_warp.data.synthetic import build_synthetic_nuscenes
    from attbev_warp.eval import evaluate, to_nuscenes_results
    from attbev_warp.models import build_model
    from attbev_warp.train.trainer import TrainConfig, Trainer

    root = build_synthetic_nuscenes(tmp_path / "nusc")
    ds = NuScenesDataset(root, "v1.0-mini", "mini_val", sweeps=0, image_size=(64, 176))  # 12 samples
    torch.manual_seed(0)
    model = build_model("attbev-tiny")
    cfg = TrainConfig(steps=600, warmup_steps=10, lr=2e-3, log_every=10**9, checkpoint_every=10**9)
    history = Trainer(model, ds, cfg).train(tmp_path / "train", log=lambda _: None)
    first, last = history[0]["loss"], sum(h["loss"] for h in history[-12:]) / 12
    assert last < first / 20, (first, last)
    model.eval()
    detections, samples = [], []
    for i in range(len(ds)):
        batch = collate([ds[i]])
        (det,) = model.predict(batch)
        detections.append(det._asdict())
        samples.append(batch["samples"][0])
    report = evaluate(to_nuscenes_results(detections, samples), root, "v1.0-mini", "mini_val", tmp_path / "eval")
    # Measured on the 2-core CI machine after these 600 steps (~4 min): mAP 0.41 / NDS 0.53 (seed 0), 0.46 / 0.48
    # (data seed 1). At 300 steps the result swung between mAP 0.04 and 0.22 with float-order changes in the kernels
    # (the trajectory is chaotic that early), so the test trains longer and the floor sits at half the measured
    # values: it fails when training or the detection -> nuScenes path breaks, not on numeric drift.
    assert report["mAP"] > 0.2 and report["NDS"] > 0.25, report
