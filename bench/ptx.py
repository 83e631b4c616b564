"""A kernel's PTX, per basic block, without a GPU.

Warp compiles a module ahead of time with NVRTC (``wp.compile_aot_module``; no CUDA driver needed), so the
instruction mix of a kernel can be read on a CPU machine: how many instructions each basic block has and which
of them load or store global memory, and (from the compiled cubin) how many registers a thread of each overload
takes, which bounds how many threads an SM holds. Static counts only (not timings): they show what a change does
to a loop, a store path or the occupancy before a GPU is there to time it.

    python -m attbev_warp.bench.ptx attbev_warp.kernels.frustum bev_pool_forward [--arch 90] [--min 20]

Every overload whose name starts with the kernel name is listed (generic kernels have one per dtype; the
overload's argument types are printed from the generated CUDA source).
"""

from __future__ import annotations

import argparse
import collections
import importlib
import re
import struct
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


def _compile(module: str, kernel: str, arch: int, tmp: str, use_ptx: bool) -> Path:
    """The Warp module holding ``kernel`` (defined in Python module ``module``) compiled by NVRTC for ``arch`` into
    directory ``tmp``: its PTX or its cubin."""
    wp.init()
    k = getattr(importlib.import_module(module), kernel)
    (path,) = wp.compile_aot_module(k.module, arch=arch, module_dir=tmp, use_ptx=use_ptx)
    return Path(path)


def _entry(kernel: str) -> str:
    """The pattern of the CUDA entry names of ``kernel``'s overloads: Warp appends a hex hash per overload (so a
    kernel's name does not match the entries of another whose name it begins, as ``sum_chunk`` would not match
    ``sum_chunk_partials``)."""
    return re.escape(kernel) + r"_[0-9a-f]+_cuda_kernel_forward"


def kernel_ptx(module: str, kernel: str, arch: int = 90) -> list[Overload]:
    """Every overload of ``kernel`` (defined in Python module ``module``) compiled to PTX for ``arch``."""
    with tempfile.TemporaryDirectory() as tmp:
        ptx = _compile(module, kernel, arch, tmp, use_ptx=True).read_text()
        cuda = next(Path(tmp).glob("*.cu")).read_text()
    out = []
    for m in re.finditer(r"\.entry (" + _entry(kernel) + r")\(", ptx):
        signature = re.search(re.escape(m.group(1)) + r"\((.*?)\)\n", cuda, re.S)
        types = sorted(set(re.findall(r"wp::array_t<(.+?)> var_", signature.group(1)))) if signature else []
        out.append(Overload(m.group(1), types, blocks(ptx[m.end(): ptx.find("\n}", m.end())])))
    return out


EIATTR_REGCOUNT = 0x2F  # a .nv.info attribute of the cubin: (kernel's symbol index, registers per thread)


def _cubin_registers(data: bytes) -> dict[str, int]:
    """Registers per thread of each kernel in a cubin (an ELF64 file), from its .nv.info section's REGCOUNT entries.
    An entry starts (format u8, attribute u8): format 4 (sized) follows with a u16 size and that many bytes,
    format 1 (no value) is those 2 bytes alone, the others 4 bytes in all."""
    shoff, = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)
    # Elf64_Shdr: name, type, flags, addr, offset, size, link, info, addralign, entsize
    sections = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * shentsize) for i in range(shnum)]

    def string(table: int, offset: int) -> str:
        start = sections[table][4] + offset
        return data[start:data.index(b"\0", start)].decode()

    symtab = next(i for i, s in enumerate(sections) if s[1] == 2)  # SHT_SYMTAB; its link is its string table

    def symbol(index: int) -> str:  # Elf64_Sym entries are 24 bytes, their name offset first
        return string(sections[symtab][6], struct.unpack_from("<I", data, sections[symtab][4] + 24 * index)[0])

    out = {}
    for sec in sections:
        if string(shstrndx, sec[0]) != ".nv.info":
            continue
        o, end = sec[4], sec[4] + sec[5]
        while o < end:
            fmt, attr, size = struct.unpack_from("<BBH", data, o)
            if fmt == 4 and attr == EIATTR_REGCOUNT:
                index, registers = struct.unpack_from("<II", data, o + 4)
                out[symbol(index)] = registers
            o += 4 + size if fmt == 4 else 2 if fmt == 1 else 4
    return out


def kernel_registers(module: str, kernel: str, arch: int = 90) -> dict[str, int]:
    """Registers per thread of every overload of ``kernel`` compiled for ``arch`` (NVRTC's cubin; the GPU's own
    driver may compile the PTX differently), by the overload's entry name as in :func:`kernel_ptx`."""
    with tempfile.TemporaryDirectory() as tmp:
        registers = _cubin_registers(_compile(module, kernel, arch, tmp, use_ptx=False).read_bytes())
    return {name: n for name, n in registers.items() if re.fullmatch(_entry(kernel), name)}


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
    registers = kernel_registers(args.module, args.kernel, args.arch)
    for o in kernel_ptx(args.module, args.kernel, args.arch):
        print(f"{o.name}  ({sum(len(v) for v in o.blocks.values())} instructions, {registers.get(o.name, '?')} "
              f"registers; arrays of {', '.join(o.array_types)})")
        for label, ins in o.blocks.items():
            stores = global_ops(ins, "st.global")
            if len(ins) >= args.min or stores:
                print(f"  {label:>14} {len(ins):4d}  loads {dict(global_ops(ins, 'ld.global'))}  stores {dict(stores)}")


if __name__ == "__main__":
    main()
