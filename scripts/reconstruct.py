#!/usr/bin/env python
"""Run STAMICS SLAM on a sequence and write trajectories, metrics, pictures and the map.

    python scripts/reconstruct.py --cfg default                 # generated scene, no download
    python scripts/reconstruct.py --cfg replica.yaml --data ../shared/data/replica/room0
    python scripts/reconstruct.py --cfg tum --set tracking.iters=100 --frames 50
    python scripts/reconstruct.py --cfg default --resume        # continue an interrupted run
    python scripts/reconstruct.py --cfg default --overwrite     # replace the run in outputs/default

An output folder that is not empty is refused unless --resume (continue the run in it) or
--overwrite (remove that run's own files first; a folder holding other files is refused).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stamics_warp.cli import add_run_arguments, run_overrides  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(ap)
    ap.add_argument("--out", default=None, help="output folder (default: outputs/<config name>)")
    ap.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    ap.add_argument("--overwrite", action="store_true",
                    help="replace the run in OUT (removes only the files a run writes; other files are refused)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)

    from stamics_warp.config import ConfigError, load_config
    from stamics_warp.run_folder import interrupted_message, sigterm_as_interrupt
    from stamics_warp.slam import SLAMDiverged, run_slam

    out = None
    try:
        cfg = load_config(args.cfg, run_overrides(args))
        out = Path(args.out) if args.out else Path("outputs") / cfg.name
        with sigterm_as_interrupt():
            result = run_slam(cfg, out, data_root=args.data, max_frames=args.frames, resume=args.resume,
                              progress=not args.no_progress, overwrite=args.overwrite)
    except (ConfigError, FileNotFoundError, ValueError, SLAMDiverged) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\n" + (interrupted_message(out) if out is not None else "interrupted"), file=sys.stderr)
        return 130
    print(json.dumps(result.metrics, indent=2))
    # the folder as it stands, not a fixed list (the map exports are optional: output.export_usd / export_ply)
    print(f"outputs in {out}/: {', '.join(sorted(p.name for p in out.iterdir()))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
