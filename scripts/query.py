#!/usr/bin/env python
"""Ask a finished run's semantic map for an object, and export the answer.

    python scripts/query.py OUTDIR "keyboard"                 # by name (with synonyms)
    python scripts/query.py OUTDIR --pixel 12 320 240          # the instance under pixel (u, v) of frame 12
    python scripts/query.py OUTDIR "a red mug" --clip          # CLIP relevancy (runs made with encoder clip/openclip)
    python scripts/query.py OUTDIR --list                      # every instance with its name

Prints the matching instances ranked with their scores and Gaussian counts, and writes to
OUTDIR/queries/<query>/ (or --out): render.png (the map at the view that sees the best match
most, the matches tinted and labelled), matches.usdc and matches.ply (just their Gaussians),
matches.json. A query without a match says so and lists the names the map knows (exit 1).
User errors (missing run, empty query, pixel outside the image) are one line, exit 2.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path, help="a SLAM output folder (checkpoint.pt, semantics/instances.json)")
    p.add_argument("query", nargs="?", default=None, help="text: an object's name ('keyboard', 'sofa', 'the ball')")
    p.add_argument("--pixel", nargs=3, type=int, metavar=("FRAME", "U", "V"), help="query by example: the instance at this pixel")
    p.add_argument("--clip", action="store_true", help="rank by CLIP relevancy (needs the run's CLIP checkpoint, "
                                                       "semantics.clip_checkpoint in its config.yaml, or --clip-checkpoint)")
    p.add_argument("--clip-checkpoint", default=None, help="CLIP weights (default: the run's semantics.clip_checkpoint)")
    p.add_argument("--list", action="store_true", help="list every instance with its name, confidence and candidates")
    p.add_argument("--top", type=int, default=5, help="matches shown and exported")
    p.add_argument("--min-score", type=float, default=0.05, help="text matches scoring less are left out")
    p.add_argument("--out", type=Path, default=None, help="folder of the answer (default: RUN/queries/<query>)")
    p.add_argument("--no-render", action="store_true", help="skip render.png")
    p.add_argument("--no-export", action="store_true", help="skip matches.usdc / matches.ply")
    p.add_argument("--device", default="cpu", help="torch device of the render (cpu, cuda)")
    return p.parse_args(argv)


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:48] or "query"


def _clip_encoder(run, checkpoint: str | None):
    from stamics_warp.config import load_config
    from stamics_warp.semantics.backends.clip import ClipEncoder

    cfg_path = run.folder / "config.yaml"
    cfg = load_config(str(cfg_path)).semantics if cfg_path.is_file() else None
    if cfg is None:
        raise FileNotFoundError(f"{cfg_path} not found: the run's CLIP model is unknown")
    if checkpoint is not None:
        cfg.clip_checkpoint = checkpoint
    return ClipEncoder.from_config(cfg)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    # a text query reads the instance table only (no torch: it answers in a fraction of a second);
    # the map is loaded for what needs it: pixels, CLIP, the render and the export
    from stamics_warp.atomic import write_image, write_text
    from stamics_warp.semantics.query import load_instance_table, load_run, pixel_query, text_query

    t0 = time.perf_counter()
    run = None
    try:
        if args.top < 1:
            raise ValueError(f"--top must be >= 1, got {args.top}")
        if args.query is None and args.pixel is None and not args.list:
            raise ValueError("give a text query, --pixel FRAME U V, or --list")
        if args.query is not None and not args.query.strip():
            raise ValueError("empty query: give a word such as 'keyboard', or --pixel FRAME U V")
        instances = load_instance_table(args.run)
        if args.list:
            for r in sorted(instances.values(), key=lambda r: -r.gaussians):
                cands = ", ".join(f"{w} {p:.2f}" for w, p in r.candidates[:3])
                print(f"{r.id:5d}  {r.name:28s} {r.source:8s} conf {r.confidence:.2f}  {r.gaussians:8,d} Gaussians  [{cands}]")
            return 0
        if args.pixel is not None:
            run = load_run(args.run, instances)
            frame, u, v = args.pixel
            m = pixel_query(run, frame, u, v, args.device)
            matches = [m] if m is not None else []
            label = f"pixel_{frame}_{u}_{v}"
            if m is None:
                print(f"no instance at pixel ({u}, {v}) of frame {frame}: the map shows nothing labelled there")
                return 1
        elif args.clip:
            from stamics_warp.semantics.query import clip_query

            run = load_run(args.run, instances)
            matches = clip_query(run, args.query, _clip_encoder(run, args.clip_checkpoint))
            label = args.query
        else:
            matches = text_query(instances, args.query, min_score=args.min_score)
            label = args.query
    except (OSError, ValueError, ImportError) as exc:
        print(f"query: error: {exc}", file=sys.stderr)
        return 2
    t_answer = time.perf_counter() - t0
    if not matches:
        known = sorted({r.class_name for r in instances.values()})
        print(f"no instance matches {args.query!r}. The map knows: {', '.join(known) or 'no named instance'}")
        return 1
    matches = matches[: args.top]
    print(f"{'rank':>4}  {'instance':28s} {'score':>6} {'Gaussians':>10}  why")
    for k, m in enumerate(matches, 1):
        print(f"{k:4d}  {m.instance.name:28s} {m.score:6.2f} {m.instance.gaussians:10,d}  {m.reason}")
    sys.stdout.flush()  # the answer is on screen before the render and the exports import torch

    out = args.out or args.run / "queries" / _slug(label)
    try:
        out.mkdir(parents=True, exist_ok=True)
        ids = [m.instance.id for m in matches]
        written = []
        frame = args.pixel[0] if args.pixel is not None else None
        if run is None and not (args.no_render and args.no_export):
            run = load_run(args.run, instances)
        if not args.no_render:
            from stamics_warp.semantics.query import best_view, highlight, render_instances

            frame = frame if frame is not None else best_view(run, ids[:1])
            import numpy as np

            # at least 640 px across, so the names stay readable on small runs
            rendered, colour = render_instances(run, frame, args.device, width=max(640, run.intrinsics.width))
            write_image(out / "render.png", np.ascontiguousarray(highlight(colour, rendered, matches)[..., ::-1]))  # RGB -> BGR
            written.append("render.png")
        if not args.no_export:
            from stamics_warp.export import ExportFormat, export_scene
            from stamics_warp.gravity import export_up

            sub = run.gmap.select(run.gaussians_of(ids))
            if len(sub):
                # levelled like the run's own map.usdc (the whole map's floor, not the matches')
                up = export_up(run.known_up, run.gmap.means.detach().cpu().numpy(), run.poses_c2w)
                export_scene(sub, out / "matches.usdc", ExportFormat.USD, up=up)
                export_scene(sub, out / "matches.ply", ExportFormat.PLY, up=up)
                written += ["matches.usdc", "matches.ply"]
        table = {"query": label, "view_frame": frame,
                 "matches": [{"id": m.instance.id, "name": m.instance.name, "score": m.score, "reason": m.reason,
                              "gaussians": m.instance.gaussians} for m in matches]}
        write_text(out / "matches.json", json.dumps(table, indent=1))
        written.append("matches.json")
    except (OSError, ValueError) as exc:
        print(f"query: error: {exc}", file=sys.stderr)
        return 2
    print(f"answered in {t_answer:.2f} s; wrote {out}/: {', '.join(written)} (total {time.perf_counter() - t0:.2f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
