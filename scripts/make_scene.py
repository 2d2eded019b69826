#!/usr/bin/env python
"""Write a generated RGB-D scene (Replica layout + instance ids + labels) to a folder.

Procedural mode (default):
    python scripts/make_scene.py OUT --seed 0 --frames 200 --width 640 --height 480 [--noise]
Mesh mode (render a coloured PLY along a traj.txt):
    python scripts/make_scene.py OUT --mesh ../shared/data/replica/office0_mesh.ply \
        --traj ../shared/data/replica/office0/traj.txt --frames 300 [--width 600 --height 340]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from stamics_warp.data.generated import (  # noqa: E402
    ImageFormat, SceneSpec, generate_scene, mesh_sequence_camera, render_mesh_sequence)
from stamics_warp.data.sensor_noise import NoiseSpec  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path, help="output folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=None, help="frames to render (procedural default 200; mesh: all poses)")
    p.add_argument("--width", type=int, default=None, help="image width (procedural default 640)")
    p.add_argument("--height", type=int, default=None, help="image height (procedural default 480)")
    p.add_argument("--noise", action="store_true", help="add sensor noise (depth noise, edge holes, RGB noise)")
    p.add_argument("--png", action="store_true", help="lossless PNG colour instead of JPEG")
    p.add_argument("--mesh", type=Path, default=None, help="mesh mode: vertex-coloured PLY to render")
    p.add_argument("--traj", type=Path, default=None, help="mesh mode: traj.txt with the camera poses")
    p.add_argument("--stride", type=int, default=1, help="mesh mode: use every n-th pose")
    args = p.parse_args(argv)
    fmt = ImageFormat.PNG if args.png else ImageFormat.JPG
    noise = NoiseSpec(enabled=args.noise)
    start = time.perf_counter()
    try:
        out = _run(p, args, fmt, noise)
    except (FileNotFoundError, ValueError) as exc:
        print(f"make_scene.py: error: {exc}", file=sys.stderr)
        return 2
    n = len(list((out / "results").glob("depth*.png")))
    print(f"wrote {n} frames to {out} in {time.perf_counter() - start:.1f} s")
    return 0


def _run(p: argparse.ArgumentParser, args: argparse.Namespace, fmt: ImageFormat, noise: NoiseSpec) -> Path:
    if args.mesh is not None or args.traj is not None:
        if args.mesh is None or args.traj is None:
            p.error("mesh mode needs both --mesh and --traj")
        intr = mesh_sequence_camera(args.traj, args.width, args.height)
        end = None if args.frames is None else args.frames * args.stride
        return render_mesh_sequence(args.mesh, args.traj, args.out, intr, end=end, stride=args.stride, noise=noise,
                                    seed=args.seed, rgb_format=fmt, progress=True)
    spec = SceneSpec(seed=args.seed, num_frames=args.frames or 200, width=args.width or 640,
                     height=args.height or 480, noise=noise, rgb_format=fmt)
    return generate_scene(args.out, spec, progress=True)


if __name__ == "__main__":
    raise SystemExit(main())
