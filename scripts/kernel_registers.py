#!/usr/bin/env python
"""Registers per thread of the rasterizer's kernels on a CUDA architecture, and what they allow.

No GPU needed: Warp's NVRTC compiles each kernel to a cubin for ``--arch`` (90: H100/H200) and
the register count is read from the cubin's attributes (EIATTR_REGCOUNT). A CUDA block of the
raster kernels is one 16x16 tile, 256 threads; an SM holds 64K registers, so a kernel of
R registers fits floor(65536 / (256 * R')) blocks per SM (R' rounded up to a multiple of 8),
at most 8 (2048 threads). Fewer resident blocks hide less memory latency. The frame-bytes
column is each thread's stack frame: register spills (what a launch bound that asks for more
blocks than the registers allow costs) and arrays the compiler could not keep in registers.

    python scripts/kernel_registers.py                       # 3 and 3 + 16 channels, CUDA's staged form
    python scripts/kernel_registers.py --channels 3 11 19 --forms staged per-pixel
"""
from __future__ import annotations

import argparse
import struct
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import warp as wp  # noqa: E402

REGISTERS_PER_SM = 65536
THREADS_PER_SM = 2048
BLOCK_THREADS = 256  # one 16x16 tile
_EIATTR_REGCOUNT = 0x2F
_EIATTR_FRAME_SIZE = 0x11
_EIFMT_SVAL = 0x04


def cubin_resources(cubin: bytes) -> dict[str, dict[str, int]]:
    """Registers and stack-frame bytes per thread of every function in a CUDA cubin (an ELF64
    file): {symbol: {"registers": count, "frame bytes": bytes}}.

    Raises ValueError when ``cubin`` is not a 64-bit little-endian ELF file."""
    if cubin[:4] != b"\x7fELF" or cubin[4] != 2 or cubin[5] != 1:
        raise ValueError("not a 64-bit little-endian ELF file (a cubin)")
    shoff = struct.unpack_from("<Q", cubin, 0x28)[0]
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", cubin, 0x3A)
    # (name, type, flags, addr, offset, size, link, info, addralign, entsize)
    sections = [struct.unpack_from("<IIQQQQIIQQ", cubin, shoff + i * shentsize) for i in range(shnum)]

    def string(table: int, offset: int) -> str:
        start = sections[table][4] + offset
        return cubin[start: cubin.index(b"\0", start)].decode()

    names = [string(shstrndx, s[0]) for s in sections]
    symtab = next(i for i, n in enumerate(names) if n == ".symtab")
    sym_off, sym_size, sym_strtab = sections[symtab][4], sections[symtab][5], sections[symtab][6]
    symbols = [string(sym_strtab, struct.unpack_from("<I", cubin, sym_off + 24 * i)[0]) for i in range(sym_size // 24)]
    attrs = {_EIATTR_REGCOUNT: "registers", _EIATTR_FRAME_SIZE: "frame bytes"}
    resources: dict[str, dict[str, int]] = {}
    for sec, name in zip(sections, names):
        if name != ".nv.info":  # the global attribute section: every function's REGCOUNT and FRAME_SIZE
            continue
        data = cubin[sec[4]: sec[4] + sec[5]]
        i = 0
        while i + 4 <= len(data):
            fmt, attr, size = data[i], data[i + 1], struct.unpack_from("<H", data, i + 2)[0]
            if fmt == _EIFMT_SVAL:
                if attr in attrs:
                    sym, value = struct.unpack_from("<II", data, i + 4)
                    resources.setdefault(symbols[sym], {"registers": 0, "frame bytes": 0})[attrs[attr]] = value
                i += 4 + size
            else:  # the value fits in the 4-byte header
                i += 4
    return resources


def blocks_per_sm(registers: int, threads: int = BLOCK_THREADS) -> int:
    """Resident blocks of ``threads`` threads per SM that a kernel of ``registers`` allows."""
    per_thread = -(-registers // 8) * 8  # allocated in units of 256 per warp
    return min(REGISTERS_PER_SM // (per_thread * threads), THREADS_PER_SM // threads)


def kernel_resources(kernel, arch: int) -> dict[str, int]:
    """Registers and stack-frame bytes per thread of a Warp kernel's entry point compiled for
    sm_``arch``: {"registers": count, "frame bytes": bytes}."""
    with tempfile.TemporaryDirectory() as tmp:
        wp.compile_aot_module(kernel.module, arch=arch, module_dir=tmp, use_ptx=False)
        cubins = list(Path(tmp).glob(f"*.sm{arch}.cubin"))
        if len(cubins) != 1:
            raise RuntimeError(f"expected one cubin for {kernel.key}, found {[p.name for p in cubins]}")
        resources = cubin_resources(cubins[0].read_bytes())
    entry = [r for name, r in resources.items() if name.endswith("_cuda_kernel_forward")]
    if len(entry) != 1:
        raise RuntimeError(f"expected one kernel entry in {kernel.key}'s cubin, found {sorted(resources)}")
    return entry[0]


def rows(channels: list[int], forms: list[str], arch: int) -> list[dict]:
    from stamics_warp.kernels.rasterize import make_pose_backward_kernel, make_rasterize_kernels

    out = []
    for c in channels:
        for form in forms:
            staged = form == "staged"
            _, forward, _ = make_rasterize_kernels(c, 16, staged)
            out.append({"kernel": "forward", "values": c, "form": form, "features move geometry": "", "one scale": "",
                        **kernel_resources(forward, arch)})
            for feature_geometry in ([True, False] if c > 3 else [True]):
                for one_scale in (True, False):
                    _, _, backward = make_rasterize_kernels(c, 16, staged, feature_geometry=feature_geometry,
                                                            one_scale=one_scale)
                    out.append({"kernel": "backward", "values": c, "form": form,
                                "features move geometry": ("yes" if feature_geometry else "no") if c > 3 else "",
                                "one scale": "yes" if one_scale else "no (dilation)",
                                **kernel_resources(backward, arch)})
            out.append({"kernel": "pose backward", "values": c, "form": form, "features move geometry": "",
                        "one scale": "", **kernel_resources(make_pose_backward_kernel(c, 16, staged), arch)})
    for r in out:
        r["blocks of 256 / SM"] = blocks_per_sm(r["registers"])
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--channels", type=int, nargs="*", default=[3, 19],
                        help="colour + feature values (3 + C; default: 3 and 19, the SLAM map's 16 channels)")
    parser.add_argument("--forms", nargs="*", choices=["staged", "per-pixel"], default=["staged"],
                        help="compositing kernels (staged: CUDA's default)")
    parser.add_argument("--arch", type=int, default=90, help="CUDA architecture (default 90: H100/H200)")
    args = parser.parse_args(argv)
    if any(c < 3 for c in args.channels):
        parser.error(f"--channels: each must be >= 3 (colour + features), got {args.channels}")
    wp.config.quiet = True
    wp.init()
    try:
        table = rows(args.channels, args.forms, args.arch)
    except Exception as exc:  # NVRTC missing from this Warp build, an unknown architecture
        print(f"kernel_registers: cannot compile for sm_{args.arch}: {exc}", file=sys.stderr)
        return 1
    keys = list(table[0])
    print(f"sm_{args.arch}, warp-lang {wp.__version__}")
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in table:
        print("| " + " | ".join(str(r[k]) for k in keys) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
