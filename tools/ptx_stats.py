"""Developer tool: a kernel's PTX, per basic block, without a GPU.

Warp compiles a module ahead of time with NVRTC (``wp.compile_aot_module``; no CUDA driver needed), so the
instruction mix of a kernel can be read on a CPU machine: how many instructions each basic block has and which
of them load or store global memory. Static counts only (not timings): they show what a change does to a loop
or a store path before a GPU is there to time it.

    python tools/ptx_stats.py attbev_warp.kernels.frustum bev_pool_forward [--arch 90] [--min 20]

Every overload whose name starts with the kernel name is listed (generic kernels have one per dtype; the
overload's argument types are printed from the generated CUDA source).
"""

from __future__ import annotations

import argparse
import collections
import importlib
import re
import tempfile
from pathlib import Path

import warp as wp


def blocks(body: str) -> "collections.OrderedDict[str, list[str]]":
    """PTX instructions of a kernel body, by basic block label (the entry block first)."""
    out, label = collections.OrderedDict(entry=[]), "entry"
    for line in (s.strip() for s in body.split("\n")):
        if line.startswith("$L__"):
            label = line.rstrip(":")
            out[label] = []
        elif line and not line.startswith(("//", ".", "{", "}")):
            out[label].append(line)
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("module", help="Python module that defines the kernels, e.g. attbev_warp.kernels.frustum")
    parser.add_argument("kernel", help="kernel name (every overload of it is listed)")
    parser.add_argument("--arch", type=int, default=90, help="SM architecture (90: H100 / H200)")
    parser.add_argument("--min", type=int, default=20, help="list blocks of at least this many instructions, or "
                                                             "with a global store")
    args = parser.parse_args(argv)
    wp.init()
    kernel = getattr(importlib.import_module(args.module), args.kernel)
    with tempfile.TemporaryDirectory() as tmp:
        (ptx_path,) = wp.compile_aot_module(kernel.module, arch=args.arch, module_dir=tmp, use_ptx=True)
        ptx = Path(ptx_path).read_text()
        cuda = next(Path(tmp).glob("*.cu")).read_text()
    for m in re.finditer(r"\.entry (" + re.escape(args.kernel) + r"_\w+_cuda_kernel_forward)\(", ptx):
        name = m.group(1)
        signature = re.search(re.escape(name) + r"\((.*?)\)\n", cuda, re.S)
        types = sorted(set(re.findall(r"wp::array_t<(.+?)> var_", signature.group(1)))) if signature else []
        per_block = blocks(ptx[m.end(): ptx.find("\n}", m.end())])
        total = sum(len(v) for v in per_block.values())
        print(f"{name}  ({total} instructions; arrays of {', '.join(types)})")
        for label, ins in per_block.items():
            loads = collections.Counter(i.split()[0] for i in ins if i.split()[0].startswith("ld.global"))
            stores = collections.Counter(i.split()[0] for i in ins if i.split()[0].startswith("st.global"))
            if len(ins) >= args.min or stores:
                print(f"  {label:>14} {len(ins):4d}  loads {dict(loads)}  stores {dict(stores)}")


if __name__ == "__main__":
    main()
