#!/usr/bin/env python
"""Time scripts/query.py on a map of a given size (a finished run's map, its Gaussians replicated).

    python scripts/benchmark_query.py outputs/default --gaussians 100000 [--query ball] [--repeats 3]

The run's Gaussians are replicated (each copy jittered by a tenth of its radius) until the map
has --gaussians of them, into a scratch copy of the run; then, per stage: the command's whole wall
time in a fresh process (Python and torch start-up included), and in-process the loading, the
answer (ranked matches), the render and the USD/PLY export. Prints a markdown table.
"""
from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ROOT = Path(__file__).resolve().parents[1]


def replicate_run(src: Path, dst: Path, n: int) -> int:
    """Copy a run's checkpoint and instance table to ``dst`` with its map grown to ``n`` Gaussians."""
    payload = torch.load(str(src / "checkpoint.pt"), map_location="cpu", weights_only=True)
    m = payload["map"]
    size = m["means"].shape[0]
    idx = torch.arange(n) % size
    gen = torch.Generator().manual_seed(0)
    grown = {}
    for key, value in m.items():
        grown[key] = value[idx].clone() if isinstance(value, torch.Tensor) and value.ndim >= 1 and value.shape[0] == size else value
    jitter = torch.randn((n, 3), generator=gen) * grown["log_radii"].exp()[:, None] * 0.1
    jitter[:size] = 0
    grown["means"] = grown["means"] + jitter
    payload["map"] = grown
    (dst / "semantics").mkdir(parents=True, exist_ok=True)
    torch.save(payload, str(dst / "checkpoint.pt"))
    import json

    table = json.loads((src / "semantics" / "instances.json").read_text())
    counts = torch.bincount(grown["instance_ids"].clamp(min=0))
    for row in table["instances"]:
        row["gaussians"] = int(counts[row["id"]]) if row["id"] < counts.numel() else 0
    (dst / "semantics" / "instances.json").write_text(json.dumps(table))
    for extra in ("config.yaml",):
        if (src / extra).is_file():
            shutil.copy(src / extra, dst / extra)
    return n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a finished run (checkpoint.pt, semantics/instances.json)")
    ap.add_argument("--gaussians", type=int, default=100_000)
    ap.add_argument("--query", default=None, help="text query (default: the class of the run's largest instance)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)

    from stamics_warp.semantics.query import best_view, load_run, render_instances, text_query

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / "run"
        n = replicate_run(args.run, work, args.gaussians)
        run = load_run(work)
        query = args.query or max(run.instances.values(), key=lambda r: r.gaussians).class_name
        rows: dict[str, list[float]] = {"load (checkpoint + table)": [], "answer (ranked matches)": [],
                                        "render (best view, decoded)": [], "export (USD + PLY of the matches)": [],
                                        "whole command, fresh process, --no-render --no-export": [],
                                        "whole command, fresh process": []}
        from stamics_warp.export import ExportFormat, export_scene
        from stamics_warp.gravity import export_up

        render_instances(run, 0)  # kernel compilation / loading is not query time
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            run = load_run(work)
            t1 = time.perf_counter()
            matches = text_query(run.instances, query)
            t2 = time.perf_counter()
            ids = [m.instance.id for m in matches[:5]]
            render_instances(run, best_view(run, ids[:1]))
            t3 = time.perf_counter()
            sub = run.gmap.select(run.gaussians_of(ids))
            up = export_up(run.known_up, run.gmap.means.numpy(), run.poses_c2w)
            export_scene(sub, Path(tmp) / "m.usdc", ExportFormat.USD, up=up)
            export_scene(sub, Path(tmp) / "m.ply", ExportFormat.PLY, up=up)
            t4 = time.perf_counter()
            rows["load (checkpoint + table)"].append(t1 - t0)
            rows["answer (ranked matches)"].append(t2 - t1)
            rows["render (best view, decoded)"].append(t3 - t2)
            rows["export (USD + PLY of the matches)"].append(t4 - t3)
            for key, extra in (("whole command, fresh process, --no-render --no-export", ["--no-render", "--no-export"]),
                               ("whole command, fresh process", [])):
                t = time.perf_counter()
                subprocess.run([sys.executable, str(ROOT / "scripts" / "query.py"), str(work), query,
                                "--out", str(Path(tmp) / "q"), *extra], check=True, capture_output=True)
                rows[key].append(time.perf_counter() - t)
    print(f"query {query!r} on {n:,} Gaussians ({len(run.instances)} instances, {len(matches)} matches, "
          f"{run.intrinsics.width}x{run.intrinsics.height} render), median of {args.repeats}:\n")
    print("| stage | seconds |\n|---|---|")
    for key, values in rows.items():
        print(f"| {key} | {statistics.median(values):.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
