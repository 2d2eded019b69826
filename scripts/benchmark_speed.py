#!/usr/bin/env python
"""Speed against accuracy: the SLAM loop on one sequence under several sets of overrides
(iteration counts, early stopping), one run each, one table.

Each variant is one ``scripts/reconstruct.py`` run in its own process and folder
(``OUT/<n>``), so each pays the same start-up and nothing carries over between them; the
first variant is the config as it is (the baseline) unless ``--no-baseline``.

    python scripts/benchmark_speed.py --cfg replica --data ../shared/data/replica/room0 --device cuda \\
        --variant "tracking.iters=20" --variant "tracking.iters=20 mapping.iters=30"
    python scripts/benchmark_speed.py --cfg default --frames 10 --variant "mapping.iters=20"

``--set`` applies to every run (e.g. ``output.export_usd=false``). The table (markdown) is
printed and written to ``OUT/speed.md``, every run's metrics to ``OUT/speed.json``.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stamics_warp.atomic import write_text  # noqa: E402
from stamics_warp.cli import add_run_arguments  # noqa: E402

COLUMNS = [("ate_rmse_cm", "ATE RMSE cm", 3), ("psnr_db", "PSNR dB", 2), ("splatam_psnr_db", "PSNR dB (SplaTAM's frames)", 2),
           ("depth_l1_cm", "depth L1 cm", 2), ("semantic_agreement", "agreement with S_updated", 3),
           ("seconds_per_frame", "s/frame", 3), ("seconds_per_frame_after_first", "after frame 0", 3),
           ("first_frame_seconds", "frame 0 s", 2), ("startup_seconds", "start-up s", 1),
           ("tracking_seconds_per_frame", "tracking s/frame", 3), ("tracking_iters_mean", "tracking iters", 1),
           ("mapping_seconds_per_frame", "mapping s/frame", 3), ("semantics_seconds_per_frame", "semantics s/frame", 3)]


def variant_overrides(text: str) -> list[str]:
    """``"a.b=1 c.d=2"`` -> ``["a.b=1", "c.d=2"]``; each must be KEY=VALUE."""
    items = text.split()
    bad = [item for item in items if "=" not in item]
    if bad:
        raise ValueError(f"--variant {text!r}: {bad[0]!r} is not KEY=VALUE")
    return items


def fail(message: str) -> None:
    """A user error: one line, exit 2 (the CLIs' convention, docs/reliability.md)."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


def table(rows: list[tuple[str, dict]]) -> str:
    header = ["variant"] + [title for _, title, _ in COLUMNS]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, m in rows:
        cells = [name]
        for key, _, digits in COLUMNS:
            value = m.get(key)
            cells.append("" if value is None else f"{value:.{digits}f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(ap)  # --set: for every run
    ap.add_argument("--variant", action="append", default=[], metavar="'KEY=VALUE ...'",
                    help="one run's overrides, space-separated (repeatable)")
    ap.add_argument("--no-baseline", action="store_true", help="do not run the config as it is first")
    ap.add_argument("--out", type=Path, default=Path("outputs/speed"))
    args = ap.parse_args()
    variants = ([] if args.no_baseline else [""]) + args.variant
    if not variants:
        fail("nothing to run: give --variant, or drop --no-baseline")
    from stamics_warp.config import ConfigError, load_config

    parsed = []
    for text in variants:  # every variant's config built before the first run
        try:
            overrides = variant_overrides(text)
            load_config(args.cfg, args.overrides + overrides)
        except (ConfigError, FileNotFoundError, ValueError) as exc:
            fail(f"variant {text or 'baseline'!r}: {exc}")
        parsed.append(overrides)
    rows: list[tuple[str, dict]] = []
    for i, (text, overrides) in enumerate(zip(variants, parsed)):
        out = args.out / str(i)
        cmd = [sys.executable, str(ROOT / "scripts" / "reconstruct.py"), "--cfg", args.cfg, "--out", str(out),
               "--overwrite", "--no-progress"]
        for flag, value in (("--data", args.data), ("--device", args.device), ("--frames", args.frames)):
            if value is not None:
                cmd += [flag, str(value)]
        for item in args.overrides + overrides:
            cmd += ["--set", item]
        name = text or "baseline (the config as it is)"
        print(f"[{i + 1}/{len(variants)}] {name}", flush=True)
        done = subprocess.run(cmd, cwd=ROOT)
        if done.returncode != 0:
            fail(f"the run of variant {name!r} failed (exit {done.returncode}); its folder: {out}")
        rows.append((name, json.loads((out / "metrics.json").read_text())))
        print(table(rows[-1:]).splitlines()[-1], flush=True)
    text = table(rows)
    print()
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    write_text(args.out / "speed.md", text + "\n")
    write_text(args.out / "speed.json", json.dumps([{"variant": n, "metrics": m} for n, m in rows], indent=1))


if __name__ == "__main__":
    main()
