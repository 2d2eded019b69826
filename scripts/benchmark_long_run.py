#!/usr/bin/env python
"""Long runs: seconds per frame, memory and the Gaussian count against the frame index.

Renders a mesh along its trajectory (make_scene's mesh mode; Warp's ray caster on a GPU, so no
Open3D is needed there), runs the SLAM loop on it into OUT/run, and writes beside it:
long_run.png (three panels against the frame index), long_run.md (a table per window of frames and
the verdicts) and long_run.json.

    python scripts/benchmark_long_run.py --device cuda                         # office0, 2000 frames, 600x340, replica_long
    python scripts/benchmark_long_run.py --frames 40 --width 150 --height 85 --device cpu --window 10
    python scripts/benchmark_long_run.py --device cuda --resume                # continue an interrupted run
    python scripts/benchmark_long_run.py --report                              # the report of the frames run so far

Flat: every window of frames after frame 0 within 1.5x of the first window's mean s/frame (frame
0 runs the longer first-frame mapping). The scene is rendered once into --scene and reused while
its mesh, trajectory, size and frame count are the same.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "replica"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mesh", type=Path, default=DATA / "office0_mesh.ply", help="vertex-coloured triangle mesh (PLY)")
    ap.add_argument("--traj", type=Path, default=DATA / "office0" / "traj.txt",
                    help="camera-to-world poses (Replica traj.txt), cam_params.json beside it or one folder up")
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--width", type=int, default=600)
    ap.add_argument("--height", type=int, default=340)
    ap.add_argument("--scene", type=Path, default=None, help="where the rendered scene goes (default outputs/scenes/<mesh>_<W>x<H>_<frames>)")
    ap.add_argument("--cfg", default="replica_long", help="SLAM config (default: replica_long, the keyframes and Gaussians capped)")
    ap.add_argument("--out", type=Path, default=Path("outputs/long_run"))
    ap.add_argument("--device", default=None, help="cpu, cuda or auto")
    ap.add_argument("--window", type=int, default=100, help="frames per row of the table")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--resume", action="store_true", help="continue the run in OUT/run")
    ap.add_argument("--overwrite", action="store_true", help="replace the run in OUT/run")
    ap.add_argument("--report", action="store_true",
                    help="run nothing: write the report from OUT/run/checkpoint.pt (an unfinished run's frames so far)")
    ap.add_argument("--no-progress", action="store_true")
    return ap.parse_args(argv)


def scene_for(args) -> Path:
    """The rendered scene: reused when its scene.json describes this mesh, trajectory, size and length."""
    from stamics_warp.data.generated import mesh_sequence_camera, render_mesh_sequence
    from stamics_warp.data.replica import read_cam_params

    for path, what in ((args.mesh, "--mesh"), (args.traj, "--traj")):
        if not path.is_file():
            raise FileNotFoundError(f"{what} {path} not found")
    scene = args.scene or Path("outputs/scenes") / f"{args.mesh.stem}_{args.width}x{args.height}_{args.frames}"
    description = scene / "scene.json"
    if description.is_file():
        old = json.loads(description.read_text())
        if (old.get("mesh"), old.get("traj"), old.get("end")) == (str(args.mesh), str(args.traj), args.frames):
            intr, _ = read_cam_params(scene / "cam_params.json")
            if (intr.width, intr.height) == (args.width, args.height):
                return scene
    return render_mesh_sequence(args.mesh, args.traj, scene, mesh_sequence_camera(args.traj, args.width, args.height),
                                end=args.frames, progress=not args.no_progress)


def write_report(out: Path, stats: list[dict], window: int, heading: str, metrics: dict | None, budget: int = 0) -> None:
    """Print the summary and the table of windows; write long_run.md, long_run.json and long_run.png into ``out``.

    ``metrics``: the finished run's metrics.json (None for an unfinished run: no ATE or PSNR yet,
    the memory peaks are the frames' own); ``budget``: the run's mapping.max_gaussians (0: none).
    """
    from stamics_warp.atomic import write_image, write_text
    from stamics_warp.eval.long_run import (FLAT_RATIO, MEMORY_KEYS, frame_windows, is_flat, long_run_picture, per_frame_json,
                                           windows_json, windows_table)

    rows = frame_windows(stats, window)
    flat = is_flat(rows)
    if metrics is not None:
        peak = {k: metrics.get(k) for k in MEMORY_KEYS}
    else:
        peak = {k: (max(v) if (v := [s[k] for s in stats if s.get(k) is not None]) else None) for k in MEMORY_KEYS}
    later = [s["frame_s"] for s in stats if s["frame"] > 0]
    summary = [heading]
    if metrics is not None:
        summary.append(f"ATE RMSE {metrics.get('ate_rmse_cm', float('nan')):.3f} cm, PSNR {metrics.get('psnr_db', float('nan')):.2f} dB, "
                       f"{metrics['seconds_per_frame']:.3f} s/frame")
    elif later:
        summary.append(f"{sum(later) / len(later):.3f} s/frame over frames 1-{stats[-1]['frame']} (no evaluation yet)")
    summary += [
        f"time per frame {'flat' if flat else 'NOT flat'}: the slowest window is "
        f"{max((r.ratio for r in rows), default=1.0):.2f}x the first (bound {FLAT_RATIO}x)",
        "memory (MiB, the largest of the run): " + ", ".join(f"{k} {'-' if v is None else f'{v:,.0f}'}" for k, v in peak.items()),
        (f"Gaussians: {rows[0].gaussians:,} after frame {rows[0].last}, {rows[-1].gaussians:,} at the end, "
         f"{max(s['gaussians'] for s in stats):,} at most; "
         + (f"budget (mapping.max_gaussians) {budget:,}, {sum(s.get('over_budget_removed', 0) for s in stats):,} removed by it"
            if budget else "no budget (mapping.max_gaussians 0)")) if rows else "",
    ]
    table = windows_table(rows)
    print("\n".join(summary) + "\n\n" + table)
    write_text(out / "long_run.md", "\n\n".join(["\n".join(f"- {s}" for s in summary if s), table]) + "\n")
    write_text(out / "long_run.json", json.dumps({"flat": flat, "bound": FLAT_RATIO, "window": window, "frames": len(stats),
                                                  "finished": metrics is not None, "peaks_mib": peak,
                                                  "max_gaussians": budget,
                                                  "windows": windows_json(rows), "per_frame": per_frame_json(stats)},
                                                 indent=2))
    write_image(out / "long_run.png", long_run_picture(stats, rows))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.frames < 2 or args.window < 1:
        print("error: --frames must be >= 2 and --window >= 1", file=sys.stderr)
        return 2

    import torch

    from stamics_warp.config import ConfigError, load_config
    from stamics_warp.run_folder import CHECKPOINT_NAME, interrupted_message, sigterm_as_interrupt
    from stamics_warp.slam import SLAMDiverged, run_slam

    ckpt = args.out / "run" / CHECKPOINT_NAME
    if args.report:
        if not ckpt.is_file():
            print(f"error: --report: no checkpoint at {ckpt}", file=sys.stderr)
            return 2
        payload = torch.load(ckpt, weights_only=True)
        frames = len(payload["stats"])
        heading = (f"{frames} of {args.frames} frames run so far (checkpoint), config {payload['config'].get('name')}, "
                   f"device {payload['config'].get('device')}")
        write_report(args.out, payload["stats"], args.window, heading, metrics=None,
                     budget=int(payload["config"].get("mapping", {}).get("max_gaussians", 0)))
        return 0
    try:
        scene = scene_for(args)
        overrides = [f"data.root={scene}", "data.kind=replica", *args.overrides]
        cfg = load_config(args.cfg, overrides + ([f"device={args.device}"] if args.device else []))
        with sigterm_as_interrupt():
            result = run_slam(cfg, args.out / "run", max_frames=args.frames, resume=args.resume, overwrite=args.overwrite,
                              progress=not args.no_progress)
    except (ConfigError, FileNotFoundError, ValueError, SLAMDiverged) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\n{interrupted_message(args.out / 'run')} (--report writes the report of the frames so far)",
              file=sys.stderr)
        return 130
    stats = torch.load(ckpt, weights_only=True)["stats"]
    heading = f"{len(stats)} frames of {scene} ({args.width}x{args.height}), config {args.cfg}, device {result.metrics.get('device', cfg.device)}"
    write_report(args.out, stats, args.window, heading, metrics=result.metrics, budget=cfg.mapping.max_gaussians)
    return 0


if __name__ == "__main__":
    sys.exit(main())
