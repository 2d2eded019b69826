#!/usr/bin/env python
"""Re-evaluate a finished (or interrupted) reconstruct output folder.

    python scripts/evaluate.py outputs/default [--data FOLDER] [--device cpu]

Reads OUT/checkpoint.pt and OUT/config.yaml, renders the map at every estimated pose, and
rewrites OUT/metrics.json, the trajectories and the pictures.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", help="output folder of scripts/reconstruct.py")
    ap.add_argument("--data", default=None, help="sequence folder (default: the one in OUT/config.yaml)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)

    from stamics_warp.config import ConfigError, load_config
    from stamics_warp.outputs import evaluate_run
    from stamics_warp.resume import check_same_data, data_identity
    from stamics_warp.run_folder import CHECKPOINT_NAME, CONFIG_NAME
    from stamics_warp.slam import choose_device, load_checkpoint, open_sequence

    out = Path(args.out)
    try:
        if not (out / CONFIG_NAME).is_file():
            raise FileNotFoundError(f"{out / CONFIG_NAME} not found: is {out} a reconstruct output folder?")
        cfg = load_config(out / CONFIG_NAME)
        device = choose_device(args.device)
        state, _ = load_checkpoint(out / CHECKPOINT_NAME, device)
        if args.data is not None:
            cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, root=args.data))
        check_same_data(out / CHECKPOINT_NAME, state.data, data_identity(cfg), what="evaluate")
        ds = open_sequence(cfg, progress=not args.no_progress)
        check_same_data(out / CHECKPOINT_NAME, state.data, data_identity(cfg, ds), what="evaluate")
        metrics = evaluate_run(out, cfg, ds, state.gmap, state.w2c, device, state.stats, progress=not args.no_progress,
                               exposures=state.exposures, codes=state.instance_codes())
    except (ConfigError, FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(metrics, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
