"""Where the time goes: a torch.profiler table (host and device) for each benchmark case.

    python -m attbev_warp.bench.profile --device cuda [--family voxel] [--case voxelize]
"""

from __future__ import annotations

import argparse
import re

import torch
from torch.profiler import ProfilerActivity, profile

from attbev_warp.bench import FAMILIES


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--family", default="voxel", choices=sorted(FAMILIES))
    parser.add_argument("--case", default="", help="only cases whose op name matches this regular expression")
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--rows", type=int, default=15)
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    sort = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
    for case in FAMILIES[args.family](device):
        if not re.search(args.case, case.op):
            continue
        for _ in range(3):
            case.ours()
        with profile(activities=activities) as prof:
            for _ in range(args.iters):
                case.ours()
            if device.type == "cuda":
                torch.cuda.synchronize()
        print(f"\n=== {case.op} [{case.size}] on {device}, {args.iters} calls")
        print(prof.key_averages().table(sort_by=sort, row_limit=args.rows))


if __name__ == "__main__":
    main()
