"""The command-line arguments shared by the scripts that run SLAM on one sequence
(scripts/reconstruct.py, profile_slam.py, benchmark_speed.py): so each takes them alike."""
from __future__ import annotations

import argparse


def add_run_arguments(ap: argparse.ArgumentParser) -> None:
    """Add --cfg, --data, --device, --frames and --set (collected in ``args.overrides``) to ``ap``."""
    ap.add_argument("--cfg", default="default", help="config file or bare name in configs/ (default: default)")
    ap.add_argument("--data", default=None, help="sequence folder (overrides data.root)")
    ap.add_argument("--device", default=None, help="cpu, cuda or auto (overrides device)")
    ap.add_argument("--frames", type=int, default=None, help="process at most this many frames")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key, e.g. --set tracking.iters=20 (repeatable)")


def run_overrides(args: argparse.Namespace) -> list[str]:
    """The config overrides ``args`` asks for: its --set items, then ``device=`` where --device was
    given (what ``config.load_config`` takes)."""
    return [*args.overrides, *([f"device={args.device}"] if args.device else [])]
