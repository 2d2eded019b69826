#!/usr/bin/env python
"""The paper's ablation: the SLAM loop without semantics, with semantics (per-frame labels), and
with semantics and the temporal consistency (S_updated and L_sc), on each scene; one table.
A fourth variant, "with semantics and consistency, joint", lets the semantic terms move the
geometry as the paper's joint optimisation does (semantics.geometry_grad=true).

    python scripts/ablation.py                                   # default and seed-4 scenes, CPU
    python scripts/ablation.py --scenes tum --data-tum ../shared/data/tum_fr1_rpy --set data.resize=[160,120]
    python scripts/ablation.py --scenes default --seeds 0 1 2    # run-to-run spread (mapping draws)
    python scripts/ablation.py --scenes default --set semantics.segmenter=gt

Scenes: ``default`` (the embedded generated scene, configs/default.yaml), ``seed4`` (a busier
generated scene: seed 4, 60 frames at 200x150, written to outputs/scenes/seed4), ``tum``
(configs/tum.yaml on ``--data-tum``), ``replica`` (configs/replica.yaml on ``--data-replica``).
Each run writes its own folder under ``--out``; the table (markdown) is printed and written to
``OUT/ablation.md`` with every run's figures in ``OUT/ablation.json``. Every run's folder is
checked before the first run starts: one that already holds a run is refused unless
``--overwrite`` (scripts/reconstruct.py's rule, stamics_warp.run_folder).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

VARIANTS = {
    "without semantics": ["semantics.enabled=false"],
    "with semantics": ["semantics.enabled=true", "semantics.consistency=false"],
    "with semantics and consistency": ["semantics.enabled=true", "semantics.consistency=true"],
    # the paper optimises the map jointly: its semantic terms move the geometry too
    "with semantics and consistency, joint": ["semantics.enabled=true", "semantics.consistency=true",
                                              "semantics.geometry_grad=true"],
}
DEFAULT_VARIANTS = ["without semantics", "with semantics", "with semantics and consistency"]
COLUMNS = [("ate_rmse_cm", "ATE RMSE cm", 3), ("psnr_db", "PSNR dB", 2), ("ssim", "SSIM", 3), ("lpips", "LPIPS", 3),
           ("depth_l1_cm", "depth L1 cm", 2), ("semantic_miou", "mIoU", 3), ("semantic_consistency", "consistency", 3),
           ("semantic_target_consistency", "consistency (vs S_updated)", 3),
           ("seconds_per_frame", "s/frame", 2)]


def scene_args(scene: str, args) -> tuple[str, list[str]]:
    """(config, overrides) of a scene."""
    if scene == "default":
        return "default", []
    if scene == "seed4":
        # the demo's config on a busier scene, with the semantic term at the shipped default (every
        # 2nd iteration): at the demo's every 4th its map mIoU measured 0.790 against 0.802
        return "default", ["data.root=outputs/scenes/seed4", "data.scene_seed=4", "data.scene_frames=60",
                           "semantics.mapping_every=2"]
    if scene == "tum":
        return "tum", [f"data.root={args.data_tum}"]
    if scene == "replica":
        return "replica", [f"data.root={args.data_replica}"]
    raise ValueError(f"unknown scene {scene!r}: use default, seed4, tum or replica")


def cell(values: list[float | None], digits: int) -> str:
    vals = [v for v in values if v is not None]
    if not vals:
        return "-"
    if len(vals) == 1:
        return f"{vals[0]:.{digits}f}"
    return f"{statistics.mean(vals):.{digits}f} ({min(vals):.{digits}f}-{max(vals):.{digits}f})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=["default", "seed4"])
    ap.add_argument("--variants", nargs="+", default=DEFAULT_VARIANTS, choices=list(VARIANTS), metavar="VARIANT",
                    help=f"any of {list(VARIANTS)}")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0], help="cfg.seed of repeated runs (run-to-run spread)")
    ap.add_argument("--out", type=Path, default=Path("outputs/ablation"))
    ap.add_argument("--data-tum", default="../shared/data/tum_fr1_rpy")
    ap.add_argument("--data-replica", default="../shared/data/replica/room0")
    ap.add_argument("--frames", type=int, default=None, help="process at most this many frames")
    ap.add_argument("--device", default=None, help="cpu, cuda or auto")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override for every run (repeatable)")
    ap.add_argument("--overwrite", action="store_true", help="replace earlier runs in the runs' folders")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)

    from stamics_warp.atomic import write_text
    from stamics_warp.config import ConfigError, load_config
    from stamics_warp.run_folder import check_run_folder
    from stamics_warp.slam import SLAMDiverged, run_slam

    results: list[dict] = []
    try:
        runs = []  # every config and folder checked before the first run: no failure hours in
        for scene in args.scenes:
            name, scene_overrides = scene_args(scene, args)
            for variant in args.variants:
                for seed in args.seeds:
                    overrides = [*scene_overrides, *VARIANTS[variant], f"seed={seed}", *args.overrides]
                    if args.device:
                        overrides.append(f"device={args.device}")
                    out = args.out / f"{scene}_{variant.replace(' ', '_')}_seed{seed}"
                    check_run_folder(out, overwrite=args.overwrite)
                    runs.append((scene, variant, seed, overrides, load_config(name, overrides), out))
        for scene, variant, seed, overrides, cfg, out in runs:
            print(f"== {scene} / {variant} / seed {seed} -> {out}", flush=True)
            res = run_slam(cfg, out, max_frames=args.frames, progress=not args.no_progress, overwrite=args.overwrite)
            results.append({"scene": scene, "variant": variant, "seed": seed, "out": str(out),
                            "overrides": overrides, "metrics": res.metrics})
    except (ConfigError, FileNotFoundError, ValueError, SLAMDiverged) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    header = "| scene | variant | " + " | ".join(title for _, title, _ in COLUMNS) + " |"
    lines = [header, "|" + "---|" * (len(COLUMNS) + 2)]
    for scene in args.scenes:
        for variant in args.variants:
            runs = [r["metrics"] for r in results if r["scene"] == scene and r["variant"] == variant]
            cells = [cell([m.get(key) for m in runs], digits) for key, _, digits in COLUMNS]
            lines.append(f"| {scene} | {variant} | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    note = (f"\n\n{len(args.seeds)} run(s) per row (seeds {args.seeds}: mean (min-max)); overrides for every run: "
            f"{args.overrides or 'none'}; frames: {args.frames or 'all'}.\n")
    args.out.mkdir(parents=True, exist_ok=True)
    write_text(args.out / "ablation.md", table + note)
    write_text(args.out / "ablation.json", json.dumps(results, indent=1))
    print(table + note)
    return 0


if __name__ == "__main__":
    sys.exit(main())
