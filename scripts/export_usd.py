#!/usr/bin/env python
"""Export a SLAM result (or a saved Gaussian map) to USD or PLY.

    python scripts/export_usd.py OUTDIR_OR_CHECKPOINT [--out scene.usdc] [--format usd|usda|ply]

OUTDIR is a SLAM output folder holding checkpoint.pt; a checkpoint file or a GaussianMap.save()
file works too (the latter has no trajectory, so no camera is written). Without --out the file
goes next to the input as scene.<usdc|usda|ply>. The export is levelled (upright along
--up-axis) by the dataset's gravity the checkpoint recorded, else by the map's floor plane
(docs/export.md); --no-upright keeps the SLAM frame (the first camera, y down). Every file is
written atomically: a failed export leaves an existing file as it was. Exit status 2 on a user
error (bad input or output path), with a one-line message.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from stamics_warp.export import (  # noqa: E402
    ExportFormat, PlyOptions, UpAxis, UsdLayoutOptions, check_usd, export_scene, load_checkpoint_for_export,
)
from stamics_warp.gravity import export_up  # noqa: E402
from stamics_warp.run_folder import EXPORT_STEM  # noqa: E402


def _instance_names(path: str | None) -> dict[int, str] | None:
    if path is None:
        return None
    try:
        table = json.loads(Path(path).read_text())
        return {int(k): str(v) for k, v in table.items()}
    except FileNotFoundError:
        raise FileNotFoundError(f"instance names file not found: {path}") from None
    except (ValueError, AttributeError) as exc:
        raise ValueError(f"{path}: expected a JSON object {{instance id: name}} ({exc})") from None


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("input", help="SLAM output folder, checkpoint.pt, or GaussianMap.save() file")
    p.add_argument("--out", help="output file (.usd/.usdc/.usda/.ply); default: scene.<ext> next to the input")
    p.add_argument("--format", choices=[f.value for f in ExportFormat], help="default: from --out, else usd")
    p.add_argument("--up-axis", choices=[a.value for a in UpAxis], default=UpAxis.Y.value,
                   help="the stage's up axis; the map is levelled so that up points along it")
    p.add_argument("--no-upright", dest="upright", action="store_false",
                   help="keep the SLAM world frame (the first camera, y down) instead of levelling the map")
    p.add_argument("--meters-per-unit", type=float, default=1.0)
    p.add_argument("--fps", type=float, default=30.0, help="camera time codes per second")
    p.add_argument("--sphere-sigma", type=float, default=UsdLayoutOptions.sphere_sigma,
                   help="PointInstancer sphere radius in standard deviations")
    p.add_argument("--instance-names", help="JSON file {instance id: name} for the instance labels")
    p.add_argument("--no-splats", action="store_true", help="USD: skip the ParticleField3DGaussianSplat prim")
    p.add_argument("--no-instancers", action="store_true", help="USD: skip the PointInstancer hierarchy")
    p.add_argument("--no-sh-rest", dest="sh_rest", action="store_false",
                   help="PLY: leave out the 45 zero f_rest_* fields (SH degree 3) that the 3DGS loader expects")
    p.add_argument("--check", action="store_true", help="USD: run the OpenUSD validators on the result")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        fmt = ExportFormat(args.format) if args.format else (ExportFormat.from_path(args.out) if args.out else ExportFormat.USD)
        src = Path(args.input)
        out = Path(args.out) if args.out else (src if src.is_dir() else src.parent) / f"{EXPORT_STEM}{fmt.default_suffix}"
        t0 = time.perf_counter()
        gmap, poses, intrinsics, known_up = load_checkpoint_for_export(src)
        up = export_up(known_up, gmap.means.detach().cpu().numpy(), poses) if args.upright else None
        if args.upright and up is None:
            print("export_usd: warning: no trajectory and no recorded gravity; the map is written in its own frame",
                  file=sys.stderr)
        if poses is not None and intrinsics is None:
            print("export_usd: warning: the checkpoint has poses but no intrinsics; writing no camera", file=sys.stderr)
            poses = None
        t1 = time.perf_counter()
        written = export_scene(
            gmap, out, fmt, poses_c2w=poses, intrinsics=intrinsics, instance_names=_instance_names(args.instance_names),
            meters_per_unit=args.meters_per_unit, up_axis=args.up_axis, fps=args.fps, up=up,
            usd_options=UsdLayoutOptions(sphere_sigma=args.sphere_sigma, include_splats=not args.no_splats,
                                         include_instancers=not args.no_instancers),
            ply_options=PlyOptions(include_sh_rest=args.sh_rest),
        )
        t2 = time.perf_counter()
    except (OSError, ValueError) as exc:  # FileNotFoundError and PermissionError are OSErrors
        print(f"export_usd: error: {exc}", file=sys.stderr)
        return 2
    camera = f", camera with {len(poses)} frames" if poses is not None and fmt is not ExportFormat.PLY else ""
    level = f", levelled by the {up.source.value}" if up is not None else ""
    print(f"wrote {written} ({len(gmap)} Gaussians, {gmap.num_features} feature channels{camera}{level}; "
          f"load {t1 - t0:.2f} s, export {t2 - t1:.2f} s)")
    if args.check and fmt is not ExportFormat.PLY:
        problems = check_usd(written)
        for line in problems:
            print(f"  {line}")
        print(f"validation: {'no errors' if not problems else f'{len(problems)} errors'}")
        return 1 if problems else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
