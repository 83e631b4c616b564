"""The ``attbev`` command."""

from __future__ import annotations

import argparse
import datetime
import platform
import sys

import torch


def _bench_ops(args: argparse.Namespace) -> int:
    from attbev_warp.bench import FAMILIES, harness

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("attbev bench ops: --device cuda asked for, but torch sees no CUDA device", file=sys.stderr)
        return 2
    device = torch.device(args.device)
    families = args.family or sorted(FAMILIES)
    unknown = set(families) - set(FAMILIES)
    if unknown:
        print(f"attbev bench ops: unknown family {sorted(unknown)}; known: {sorted(FAMILIES)}", file=sys.stderr)
        return 2
    iters = args.iters or (100 if device.type == "cuda" else 5)
    rows = []
    for fam in families:
        rows += harness.run(FAMILIES[fam](device), device, iters=iters)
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
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
