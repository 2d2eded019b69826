#!/usr/bin/env python
"""Time USD (usdc) and PLY export and read-back of a large random Gaussian map.

    python scripts/benchmark_export.py [--num 1000000] [--features 16] [--classes 20] [--instances 10]

Gaussians are uniform in a 5 m cube with random colours, radii, opacities and features; class ids
are drawn from -1..classes-1 and instance ids independently from -1..instances-1, so the USD
hierarchy has (classes + 1) x (instances + 1) PointInstancers, one per pair. Files are
written to a temporary folder (or --dir) and removed afterwards unless --keep.
"""
from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from stamics_warp.camera import Intrinsics  # noqa: E402
from stamics_warp.export import export_ply, export_usd, read_ply, read_usd  # noqa: E402
from stamics_warp.gaussians import GaussianMap  # noqa: E402


def random_map(n: int, c: int, classes: int, instances: int, seed: int = 0) -> GaussianMap:
    """N random Gaussians with C feature channels (see the module docstring)."""
    g = torch.Generator().manual_seed(seed)
    gmap = GaussianMap.from_points(
        torch.rand(n, 3, generator=g) * 5.0, torch.rand(n, 3, generator=g), torch.rand(n, generator=g) * 0.02 + 0.002,
        features=torch.randn(n, c, generator=g),
        instance_ids=torch.randint(-1, instances, (n,), generator=g),
        class_ids=torch.randint(-1, classes, (n,), generator=g),
    )
    gmap.opacity_logits = torch.randn(n, generator=g) * 2.0
    gmap.class_names = {k: f"class_{k}" for k in range(classes)}
    return gmap


def _cpu_name() -> str:
    try:  # Linux names the CPU model here; platform.processor() is often empty
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _timed(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Benchmark Gaussian map export.")
    p.add_argument("--num", type=int, default=1_000_000)
    p.add_argument("--features", type=int, default=16)
    p.add_argument("--classes", type=int, default=20)
    p.add_argument("--instances", type=int, default=10)
    p.add_argument("--frames", type=int, default=2000, help="camera poses written to the USD file")
    p.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    p.add_argument("--dir", help="where to write (default: a temporary folder)")
    p.add_argument("--keep", action="store_true", help="keep the files")
    args = p.parse_args(argv)

    torch.set_num_threads(max(1, os.cpu_count() or 1))
    gmap = random_map(args.num, args.features, args.classes, args.instances)
    poses = np.tile(np.eye(4), (args.frames, 1, 1))
    poses[:, 0, 3] = np.linspace(0.0, 5.0, args.frames)
    K = Intrinsics(600.0, 600.0, 599.5, 339.5, 1200, 680)
    folder = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="stamics_export_bench_"))
    folder.mkdir(parents=True, exist_ok=True)
    usd_path, ply_path = folder / "bench.usdc", folder / "bench.ply"
    try:
        rows = [
            ("USD (usdc) write", _timed(lambda: export_usd(gmap, usd_path, trajectory_c2w=poses, intrinsics=K), args.repeat), usd_path),
            ("USD (usdc) read", _timed(lambda: read_usd(usd_path), args.repeat), usd_path),
            ("PLY write", _timed(lambda: export_ply(gmap, ply_path), args.repeat), ply_path),
            ("PLY read", _timed(lambda: read_ply(ply_path), args.repeat), ply_path),
        ]
        print(f"{args.num:,} Gaussians, {args.features} feature channels, {args.classes} classes x {args.instances} "
              f"instances, {args.frames} camera frames; best of {args.repeat}")
        print(f"machine: {_cpu_name()}, {os.cpu_count()} cores, Python {platform.python_version()}")
        print(f"{'step':<18} {'seconds':>8} {'M Gaussians/s':>14} {'file MB':>8}")
        for name, secs, path in rows:
            print(f"{name:<18} {secs:8.2f} {args.num / secs / 1e6:14.2f} {path.stat().st_size / 1e6:8.1f}")
    finally:
        if args.keep:
            print(f"files kept in {folder}")
        elif args.dir:
            usd_path.unlink(missing_ok=True)
            ply_path.unlink(missing_ok=True)
        else:
            shutil.rmtree(folder)
    return 0


if __name__ == "__main__":
    sys.exit(main())
