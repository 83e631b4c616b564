"""A kernel's PTX, per basic block, without a GPU.

Warp compiles a module ahead of time with NVRTC (``wp.compile_aot_module``; no CUDA driver needed), so the
instruction mix of a kernel can be read on a CPU machine: how many instructions each basic block has and which
of them load or store global memory. Static counts only (not timings): they show what a change does to a loop
or a store path before a GPU is there to time it.

    python -m attbev_warp.bench.ptx attbev_warp.kernels.frustum bev_pool_forward [--arch 90] [--min 20]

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
from typing import NamedTuple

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


class Overload(NamedTuple):
    name: str
    array_types: list[str]  # the dtypes of its array arguments, from the generated CUDA source
    blocks: "collections.OrderedDict[str, list[str]]"


def kernel_ptx(module: str, kernel: str, arch: int = 90) -> list[Overload]:
    """Every overload of ``kernel`` (defined in Python module ``module``) compiled to PTX for ``arch``."""
    wp.init()
    k = getattr(importlib.import_module(module), kernel)
    with tempfile.TemporaryDirectory() as tmp:
        (ptx_path,) = wp.compile_aot_module(k.module, arch=arch, module_dir=tmp, use_ptx=True)
        ptx = Path(ptx_path).read_text()
        cuda = next(Path(tmp).glob("*.cu")).read_text()
    out = []
    for m in re.finditer(r"\.entry (" + re.escape(kernel) + r"_\w+_cuda_kernel_forward)\(", ptx):
        signature = re.search(re.escape(m.group(1)) + r"\((.*?)\)\n", cuda, re.S)
        types = sorted(set(re.findall(r"wp::array_t<(.+?)> var_", signature.group(1)))) if signature else []
        out.append(Overload(m.group(1), types, blocks(ptx[m.end(): ptx.find("\n}", m.end())])))
    return out


def global_ops(instructions: list[str], prefix: str) -> collections.Counter:
    """Counts of the instructions starting with ``prefix`` ("ld.global", "st.global")."""
    return collections.Counter(i.split()[0] for i in instructions if i.split()[0].startswith(prefix))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("module", help="Python module that defines the kernels, e.g. attbev_warp.kernels.frustum")
    parser.add_argument("kernel", help="kernel name (every overload of it is listed)")
    parser.add_argument("--arch", type=int, default=90, help="SM architecture (90: H100 / H200)")
    parser.add_argument("--min", type=int, default=20, help="list blocks of at least this many instructions, or "
                                                             "with a global store")
    args = parser.parse_args(argv)
    for o in kernel_ptx(args.module, args.kernel, args.arch):
        print(f"{o.name}  ({sum(len(v) for v in o.blocks.values())} instructions; arrays of {', '.join(o.array_types)})")
        for label, ins in o.blocks.items():
            stores = global_ops(ins, "st.global")
            if len(ins) >= args.min or stores:
                print(f"  {label:>14} {len(ins):4d}  loads {dict(global_ops(ins, 'ld.global'))}  stores {dict(stores)}")


if __name__ == "__main__":
    main()
