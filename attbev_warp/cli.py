"""The ``attbev`` command."""

from __future__ import annotations

import argparse
import datetime
import platform
import sys

import torch


def _bench_ops(args: argparse.Namespace) -> int:
    from attbev_warp.bench import FAMILIES, harness

    if _no_cuda(args, "bench ops"):
        return 2
    device = torch.device(args.device)
    families = args.family or sorted(FAMILIES)
    unknown = set(families) - set(FAMILIES)
    if unknown:
        print(f"attbev bench ops: unknown family {sorted(unknown)}; known: {sorted(FAMILIES)}", file=sys.stderr)
        return 2
    iters = args.iters or (100 if device.type == "cuda" else 5)
    # one run over every family's cases: all wall timings come before the first profiler session (harness.run)
    rows = harness.run([case for fam in families for case in FAMILIES[fam](device)], device, iters=iters)
    print(harness.format_table(rows))
    if args.json:
        meta = {
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "device": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu",
            "torch": torch.__version__,
            "iters": iters,
        }
        harness.write_json(rows, args.json, meta)
        print(f"wrote {args.json}")
    return 0


def _config(args: argparse.Namespace):
    """The model config of --config (a file) or --preset, with the --set overrides applied."""
    from attbev_warp.models import BEVFusionConfig, preset_config

    cfg = BEVFusionConfig.load(args.config) if args.config else preset_config(args.preset)
    return cfg.override(args.set or [])


def _model(args: argparse.Namespace, what: str):
    """The eval-mode model of --config/--preset/--set on --device, with --checkpoint loaded (or a warning)."""
    from attbev_warp.models import build_model, load_bevfusion_checkpoint

    torch.manual_seed(0)
    model = build_model(_config(args)).eval().to(args.device)
    if args.checkpoint:
        report = load_bevfusion_checkpoint(model, args.checkpoint)
        print(f"loaded {args.checkpoint}: {len(report.missing)} keys left fresh, {len(report.converted)} converted")
    else:
        print(f"no --checkpoint: the weights are random, so {what}")
    return model


def _bench_model(args: argparse.Namespace) -> int:
    from attbev_warp.bench import model

    return model.main(args)


def _bench_train(args: argparse.Namespace) -> int:
    from attbev_warp.bench import train

    if _no_cuda(args, "bench train"):
        return 2
    return train.main(args)


def _init_distributed(device: str) -> tuple[str, int, int]:
    """Under torchrun (it sets RANK and WORLD_SIZE, also for one process): one process per device, NCCL on
    CUDA, gloo on CPU. Returns (this process's device, rank, world size)."""
    import os

    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        return device, 0, 1
    if device.startswith("cuda"):
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
        torch.cuda.set_device(device)
    torch.distributed.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return device, torch.distributed.get_rank(), torch.distributed.get_world_size()


def _no_cuda(args: argparse.Namespace, command: str) -> bool:
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print(f"attbev {command}: --device cuda asked for, but torch sees no CUDA device", file=sys.stderr)
        return True
    return False


def _print_config(args: argparse.Namespace) -> int:
    import yaml

    print(yaml.safe_dump(_config(args).to_dict(), sort_keys=False), end="")
    return 0


def _infer(args: argparse.Namespace) -> int:
    """One sample (the bundled real frame, or sample --index of an mmdet3d info file): per-stage timings,
    the top boxes, and with --out: detections.json, bev.png and cameras.png."""
    import json
    from pathlib import Path

    from attbev_warp.data import sample
    from attbev_warp.data.infos import InfoPklDataset, collate
    from attbev_warp.models import StageTimer
    from attbev_warp.nn.head import CLASSES

    if _no_cuda(args, "infer"):
        return 2
    random = args.checkpoint is None
    model = _model(args, "the boxes below are meaningless (they show the pipeline runs)")
    info = Path(args.sample) if args.sample else sample.INFO_FILE
    dataset = InfoPklDataset(info, args.data_root or (info.parent if args.sample else sample.SAMPLE_DIR), model.cfg.image_size)
    item = dataset[args.index]
    batch = collate([item], args.device)
    model.predict(batch)  # warm-up: Warp modules load and compile, the bev_pool plan is built
    timer = StageTimer(args.device)
    (det,) = model.predict(batch, timer)
    total = sum(timer.times.values())
    label = " (RANDOM WEIGHTS: NOT DETECTIONS)" if random else ""
    print(f"{args.preset} on {batch['token']} ({args.device}): {det.boxes.shape[0]} boxes in {total * 1e3:.1f} ms{label}")
    print(f"{'stage':<28}{'ms':>9}")
    for name, seconds in timer.times.items():
        print(f"{name:<28}{seconds * 1e3:>9.1f}")
    print(f"{'class':<22}{'score':>7}   x, y, z_bottom, dx, dy, dz, yaw, vx, vy (LiDAR frame)")
    order = det.scores.argsort(descending=True)[: args.top]
    for i in order.tolist():
        box = ", ".join(f"{v:.2f}" for v in det.boxes[i].tolist())
        print(f"{CLASSES[int(det.labels[i])]:<22}{float(det.scores[i]):>7.3f}   {box}")
    if args.out:
        from attbev_warp import viz

        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        boxes, scores, labels = (t.cpu().numpy() for t in (det.boxes, det.scores, det.labels))
        with open(out / "detections.json", "w") as f:
            json.dump({"token": batch["token"], "preset": args.preset, "checkpoint": args.checkpoint,
                       "random_weights": random, "boxes": boxes.tolist(), "scores": scores.tolist(),
                       "labels": labels.tolist(), "stage_ms": {k: v * 1e3 for k, v in timer.times.items()}}, f)
        title = f"{args.preset} on {batch['token']}" + (" - RANDOM WEIGHTS: THESE BOXES ARE NOT DETECTIONS" if random else "")
        viz.draw_bev(out / "bev.png", item["points"], boxes, scores, labels, item["gt_boxes"], title + " (GT green)")
        viz.camera_mosaic(out / "cameras.png", item["images"], item["lidar2image"], item["img_aug_matrix"], boxes,
                          scores, labels, item["gt_boxes"], title + " (GT green)")
        print(f"wrote {out / 'detections.json'}, {out / 'bev.png'}, {out / 'cameras.png'}")
    return 0


def _eval(args: argparse.Namespace) -> int:
    """Inference over the split (under torchrun: rank r takes samples r, r + world, ...; rank 0 gathers
    everything in split order), then DetectionEval on rank 0."""
    import time
    from pathlib import Path

    from tqdm import tqdm

    from attbev_warp.data.infos import collate
    from attbev_warp.data.nuscenes import NuScenesDataset
    from attbev_warp.eval import evaluate, format_report, to_nuscenes_results

    if _no_cuda(args, "eval"):
        return 2
    args.device, rank, world = _init_distributed(args.device)
    model = _model(args, "the metrics only show that the pipeline runs")
    dataset = NuScenesDataset(args.dataroot, args.version, args.split, args.sweeps, model.cfg.image_size)
    mine = []
    t0 = time.perf_counter()
    for i in tqdm(range(rank, len(dataset), world), desc=f"{args.preset} on {args.split}", unit="sample", disable=rank > 0):
        batch = collate([dataset[i]], args.device)
        (det,) = model.predict(batch)
        mine.append((i, {k: v.cpu() for k, v in det._asdict().items()}, batch["samples"][0]))
    seconds = time.perf_counter() - t0
    if torch.distributed.is_initialized():
        parts = [None] * world
        torch.distributed.all_gather_object(parts, mine)
        torch.distributed.destroy_process_group()
        if rank > 0:
            return 0
        mine = sorted((item for part in parts for item in part), key=lambda item: item[0])
    _, detections, samples = zip(*mine) if mine else ((), (), ())
    print(f"{len(dataset)} samples in {seconds:.1f} s on {world} process(es): {len(dataset) / seconds:.2f} samples/s "
          "(data loading included)")
    out = Path(args.out)
    report = evaluate(to_nuscenes_results(list(detections), list(samples)), args.dataroot, args.version, args.split, out)
    print(format_report(report), end="")
    print(f"wrote {out / 'results_nusc.json'}, {out / 'report.md'}, {out / 'report.json'}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from attbev_warp.data import sample
    from attbev_warp.data.infos import InfoPklDataset
    from attbev_warp.data.nuscenes import NuScenesDataset
    from attbev_warp.models import build_model, load_bevfusion_checkpoint
    from attbev_warp.train.trainer import TrainConfig, Trainer

    device, _, _ = _init_distributed(args.device)
    torch.manual_seed(args.seed)
    model = build_model(_config(args))
    if args.init:
        report = load_bevfusion_checkpoint(model, args.init, strict=False)
        print(f"initialised from {args.init}: {len(report.missing)} keys fresh, {len(report.unexpected)} unused")
    size = model.cfg.image_size
    if args.dataroot:
        dataset = NuScenesDataset(args.dataroot, args.version, args.split, args.sweeps, size)
    else:
        print("no --dataroot: training on the bundled frame (a smoke test, not a training run)")
        dataset = InfoPklDataset(sample.INFO_FILE, sample.SAMPLE_DIR, size)
    cfg = TrainConfig(lr=args.lr, steps=args.steps, warmup_steps=min(args.warmup, args.steps), amp=args.amp,
                      seed=args.seed, log_every=args.log_every, checkpoint_every=args.checkpoint_every,
                      batch_size=args.batch_size, workers=args.workers, augment=not args.no_augment,
                      schedule=args.schedule)
    Trainer(model, dataset, cfg, device).train(args.out, resume=args.resume)
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="attbev", description="AttBEV / BEVFusion with NVIDIA Warp kernels")
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="what", required=True)
    p = bench.add_parser("ops", help="time every op against its torch reference (bundled real nuScenes frame)")
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda[:i]")
    p.add_argument("--family", action="append", help="only this op family (repeatable)")
    p.add_argument("--iters", type=int, default=0, help="timed calls per case (default 100 on CUDA, 5 on CPU)")
    p.add_argument("--json", metavar="PATH", help="also write the rows as JSON")
    p.set_defaults(func=_bench_ops)
    p = bench.add_parser("train", help="data-loading throughput and training step time / peak memory")
    p.add_argument("--device", default="cpu")
    p.add_argument("--preset", default="attbev")
    p.add_argument("--batch", type=int, nargs="+", default=[1])
    p.add_argument("--amp", default="none", choices=["none", "bf16", "fp16"])
    p.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    p.add_argument("--iters", type=int, default=5)
    p.set_defaults(func=_bench_train)
    p = bench.add_parser("model", help="end-to-end detector latency per stage and peak memory, Warp vs reference ops")
    p.add_argument("--device", default="cpu")
    p.add_argument("--preset", default="attbev")
    p.add_argument("--amp", nargs="+", default=["none"], choices=["none", "bf16", "fp16"])
    p.add_argument("--ops", nargs="+", default=["warp"], choices=["warp", "reference"],
                   help="warp (ours) and/or reference (the same model on the pure-torch reference ops)")
    p.add_argument("--sweeps", type=int, default=10, help="the bundled cloud replicated into this many sweeps")
    p.add_argument("--graphs", nargs="+", default=["off"], choices=["off", "on"],
                   help="on: replay the fixed-shape stages as CUDA graphs (model.cuda_graphs; CUDA only)")
    p.add_argument("--iters", type=int, default=0, help="timed calls (default 20 on CUDA, 2 on CPU)")
    p.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    p.set_defaults(func=_bench_model)

    def model_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--preset", default="attbev", help="attbev (default), bevfusion, attbev-tiny, bevfusion-tiny")
        p.add_argument("--config", help="a config file (YAML or JSON, as print-config writes) instead of --preset")
        p.add_argument("--set", action="append", metavar="FIELD=VALUE", help="override a field (repeatable; dotted for cbam.*)")

    p = sub.add_parser("print-config", help="print a preset's (or a file's) config with overrides, as YAML")
    model_args(p)
    p.set_defaults(func=_print_config)
    def run_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--checkpoint", help="mmdet3d BEVFusion weights (.pth); without it the weights are random")
        p.add_argument("--device", default="cpu")

    p = sub.add_parser("infer", help="run a detector on one sample (default: the bundled real nuScenes frame)")
    p.add_argument("sample", nargs="?", help="an mmdet3d v1.1 info .pkl (default: the bundled frame's)")
    p.add_argument("--data-root", help="folder holding the info file's LiDAR and image files (default: its folder)")
    p.add_argument("--index", type=int, default=0, help="which sample of the info file")
    model_args(p)
    run_args(p)
    p.add_argument("--top", type=int, default=10, help="boxes to print")
    p.add_argument("--out", metavar="DIR", help="write detections.json, bev.png and cameras.png there")
    p.set_defaults(func=_infer)
    p = sub.add_parser("eval", help="run a detector over a nuScenes split and evaluate it (nuscenes-devkit)")
    p.add_argument("--dataroot", required=True)
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument("--split", default="mini_val")
    model_args(p)
    run_args(p)
    p.add_argument("--sweeps", type=int, default=9, help="earlier LiDAR sweeps added to each key frame")
    p.add_argument("--out", default="eval_out", help="folder for results and reports")
    p.set_defaults(func=_eval)
    p = sub.add_parser("train", help="train a detector (torchrun for several processes), checkpointing to --out/last.pth")
    model_args(p)
    p.add_argument("--dataroot", help="nuScenes root; without it the bundled frame is used (smoke test)")
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument("--split", default="mini_train")
    p.add_argument("--sweeps", type=int, default=9)
    p.add_argument("--init", help="initialise from a BEVFusion checkpoint (non-strict)")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--lr", type=float, default=2e-4)
    p.add_argument("--warmup", type=int, default=100)
    p.add_argument("--amp", default="none", choices=["none", "bf16", "fp16"])
    p.add_argument("--schedule", default="cosine", choices=["cosine", "cyclic"],
                   help="warm-up + cosine (BEVFusion's fusion stage) or cyclic (its LiDAR-only stage)")
    p.add_argument("--batch-size", type=int, default=1, help="samples per process and step")
    p.add_argument("--workers", type=int, default=2, help="DataLoader worker processes")
    p.add_argument("--no-augment", action="store_true", help="train on the test pipeline (no augmentation)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--checkpoint-every", type=int, default=100)
    p.add_argument("--out", default="train_out")
    p.add_argument("--resume", action="store_true", help="continue from --out/last.pth")
    p.set_defaults(func=_train)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
