#!/usr/bin/env python
"""Run the semantic front end over a sequence.

    python scripts/segment.py --cfg default --data PATH --out DIR [--start 0 --end 60 ...]

Writes to DIR:
    instances/instance%06d.png      S_updated per frame (uint16 ids, 0 = none)
    instances_per_frame/...         the per-frame labels (before the consistency graph), --save-per-frame
    metrics.json                    timings, and mIoU / consistency of both label sets where the data
                                    has ground-truth instances
    strip.png                       frames with their ids in stable colours (per-frame and updated rows)
    names.json, names.png           instance names from ImageNet classification of their crops, and
                                    the strip's frames with the names drawn (semantics.naming; needs the
                                    efficientnet extra, skipped with a notice without it)
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stamics_warp.atomic import write_image, write_text  # noqa: E402
from stamics_warp.config import ConfigError, load_config  # noqa: E402
from stamics_warp.data import DatasetKind, LoadOptions, open_dataset  # noqa: E402
from stamics_warp.semantics.config import SemanticsConfig  # noqa: E402
from stamics_warp.semantics.frontend import SemanticFrontEnd  # noqa: E402
from stamics_warp.semantics.map_semantics import resolve_alias  # noqa: E402
from stamics_warp.semantics.metrics import evaluate_sequence  # noqa: E402
from stamics_warp.semantics.naming import InstanceNamer, build_classifier  # noqa: E402
from stamics_warp.semantics.visualize import make_strip, save_strip  # noqa: E402
from stamics_warp.spacing import evenly_spaced  # noqa: E402


def load_semantics_config(name: str | None, overrides: list[str]) -> SemanticsConfig:
    """The ``semantics`` section of a project config (a path or a bare name in configs/), with
    ``key=value`` overrides of that section."""
    return load_config(name, [f"semantics.{item}" for item in overrides]).semantics


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cfg", default=None, help="project config (path or bare name in configs/) whose semantics section is used")
    ap.add_argument("--data", type=Path, required=True, help="sequence folder")
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--kind", default=None, help=f"{' | '.join(k.value for k in DatasetKind)} (default: detected)")
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--end", type=int, default=None)
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--strip-frames", type=int, default=6, help="columns of the strip picture")
    ap.add_argument("--strip-at", default=None, help="comma-separated frame positions for the strip (default: evenly spread)")
    ap.add_argument("--strip-width", type=int, default=240, help="width of one strip tile in pixels")
    ap.add_argument("--min-pixels", type=int, default=None,
                    help="evaluate a gt object in a frame from this many pixels (default: the config's min_mask_area)")
    ap.add_argument("--save-per-frame", action="store_true", help="also write the per-frame label maps")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    args = ap.parse_args(argv)
    try:
        return run(args)
    except (ConfigError, FileNotFoundError, ValueError) as exc:  # user errors: one line, exit code 2
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def run(args: argparse.Namespace) -> dict:
    # every argument is checked before anything is written
    cfg = load_semantics_config(args.cfg, args.set)
    if args.end is not None and args.end <= args.start:
        raise ValueError(f"--start {args.start} --end {args.end}: the end must lie after the start")
    if args.stride < 1 or args.strip_frames < 1 or args.strip_width < 8:
        raise ValueError("--stride and --strip-frames must be >= 1, --strip-width >= 8")
    ds = open_dataset(args.kind, args.data, LoadOptions(start=args.start, end=args.end, stride=args.stride))
    n = len(ds)
    if args.strip_at:
        try:
            strip_at = {int(v) for v in args.strip_at.split(",") if v.strip()}
        except ValueError:
            raise ValueError(f"--strip-at {args.strip_at!r}: expected comma-separated frame positions") from None
        if not strip_at or min(strip_at) < 0 or max(strip_at) >= n:
            raise ValueError(f"--strip-at {args.strip_at!r}: positions must lie in 0..{n - 1}")
    else:
        strip_at = set(evenly_spaced(range(n), args.strip_frames))
    out = args.out
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file")
    (out / "instances").mkdir(parents=True, exist_ok=True)
    if args.save_per_frame:
        (out / "instances_per_frame").mkdir(parents=True, exist_ok=True)

    fe = SemanticFrontEnd(cfg)
    fe.classifier = build_classifier(cfg, fe.encoder)
    namer = InstanceNamer(cfg.naming) if fe.classifier is not None else None
    aliases: dict[int, int] = {}
    strip_rgb: dict[int, np.ndarray] = {}
    gt_maps: dict[int, np.ndarray] = {}
    per_frame: dict[int, np.ndarray] = {}
    updated: dict[int, np.ndarray] = {}
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")

        def take(results) -> None:
            aliases.update(fe.pop_merges())
            for sem in results:
                updated[sem.frame_index] = sem.instance_map
                if namer is not None:
                    namer.resolve(sem.frame_index, sem.instance_map)
                write_image(out / "instances" / f"instance{sem.frame_index:06d}.png", sem.instance_map.astype(np.uint16))

        for pos in range(n):
            frame = ds[pos]
            sem = fe.process(frame)
            if namer is not None and sem.class_probs is not None:
                namer.add_views(frame.index, sem.masks, sem.class_probs)
            per_frame[frame.index] = sem.instance_map
            if args.save_per_frame:
                write_image(out / "instances_per_frame" / f"instance{frame.index:06d}.png", sem.instance_map.astype(np.uint16))
            if frame.instance_ids is not None:
                gt_maps[frame.index] = frame.instance_ids
            if pos in strip_at:
                strip_rgb[frame.index] = frame.rgb
            take(fe.pop_updated())
        take(fe.flush())
    elapsed = time.perf_counter() - t0
    messages = sorted({str(w.message) for w in caught})
    for m in messages[:20]:
        print(f"warning: {m}", file=sys.stderr)

    order = sorted(updated)
    result: dict = {
        "data": str(args.data),
        "frames": n,
        "config": cfg.to_dict(),
        "seconds": elapsed,
        "seconds_per_frame": elapsed / max(n, 1),
        "stage_seconds": fe.timings,
        "instances": len({int(i) for k in order for i in np.unique(updated[k]) if i}),
        "warnings": len(caught),
    }
    if len(gt_maps) == n:
        min_px = cfg.min_mask_area if args.min_pixels is None else args.min_pixels
        result["min_pixels"] = min_px
        for name, maps in (("per_frame", per_frame), ("updated", updated)):
            preds, gts = [maps[k] for k in order], [gt_maps[k] for k in order]
            result[name] = evaluate_sequence(preds, gts, min_pixels=min_px).to_dict()
            result[name + "_all_pixels"] = evaluate_sequence(preds, gts, min_pixels=1).to_dict()
    names = namer.names(aliases) if namer is not None else {}
    if namer is not None:
        result["named_instances"] = sum(1 for n in names.values() if n.confidence >= cfg.naming.min_confidence)
        table = {str(i): {"name": n.word, "confidence": round(n.confidence, 4), "views": n.views,
                          "candidates": [[w, round(p, 4)] for w, p in n.top]} for i, n in sorted(names.items())}
        write_text(out / "names.json", json.dumps(table, indent=1))
    write_text(out / "metrics.json", json.dumps(result, indent=1, default=str))

    cols = sorted(strip_rgb)
    rows = [("per-frame labels", [per_frame[k] for k in cols]), ("consistency graph (S_updated)", [updated[k] for k in cols])]
    if len(gt_maps) == n:
        rows.append(("ground truth", [gt_maps[k] for k in cols]))
    save_strip(out / "strip.png", make_strip([strip_rgb[k] for k in cols], rows, cols, width=args.strip_width))
    if names:
        labels = {}
        for i in {int(v) for k in cols for v in np.unique(updated[k]) if v}:
            n = names.get(resolve_alias(i, aliases))
            confident = n is not None and n.confidence >= cfg.naming.min_confidence
            labels[i] = f"{n.word} {n.confidence:.2f}" if confident else f"instance_{i}"
        save_strip(out / "names.png", make_strip([strip_rgb[k] for k in cols], [("S_updated, named", [updated[k] for k in cols])],
                                                 cols, width=max(args.strip_width, 320), labels=labels))
    summary = {k: result[k] for k in ("frames", "seconds_per_frame", "instances")}
    for name in ("per_frame", "updated"):
        if name in result:
            summary[name] = {k: round(result[name][k], 4) for k in ("miou", "frame_miou", "consistency")}
    print(json.dumps(summary))
    return result


if __name__ == "__main__":
    main()
