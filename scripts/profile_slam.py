#!/usr/bin/env python
"""Where a SLAM run's time goes, phase by phase: one table.

    python scripts/profile_slam.py --cfg replica --data ../shared/data/replica/room0 --device cuda
    python scripts/profile_slam.py --cfg default --frames 3 --kernels

Runs ``slam.run_slam`` once with its phases (tracking, densification, mapping, the semantic front
end, pruning, the Gaussian budget, checkpoints, ...) and the optimisation steps inside them (a
StepGraph's replay, capture or eager call) wrapped in timers that synchronise the device at both
ends. Each row gives the phase's calls, its wall time in all and per frame, and its self time
(what is left once the phases inside it are taken out). The synchronisations cost the pipeline
its overlap (the host no longer runs ahead of the GPU), so the run is somewhat slower than
without them: the total is printed beside the run's own frame time. ``--kernels`` adds the GPU
kernels by total time (torch.profiler over the frames; Warp's kernels included).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stamics_warp.cli import add_run_arguments, run_overrides  # noqa: E402

# the phases: functions slam.py calls by these names, and the front end's MapSemantics methods
SLAM_PHASES = ("frame_tensors", "track_frame", "check_step", "render_map", "densify", "keyframe_overlaps", "map_frames",
               "prune", "map_budget", "map_is_finite", "save_checkpoint", "release_cached", "memory_peaks", "warm_up")
SEMANTIC_PHASES = ("prefetch", "begin", "finish", "label_unlabelled", "recode_merged", "initial_features", "pop_closed",
                   "flush", "release")


@dataclass
class Phase:
    calls: int = 0
    total: float = 0.0  # seconds, the phases inside it included
    inner: float = 0.0  # seconds of the phases inside it


@dataclass
class PhaseTimer:
    """Inclusive and self times of nested phases, each timed between two device synchronisations."""

    sync: Callable[[], None]
    phases: dict[str, Phase] = field(default_factory=lambda: defaultdict(Phase))
    stack: list[str] = field(default_factory=list)

    def wrap(self, name: str, fn: Callable) -> Callable:
        def timed(*args, **kwargs):
            return self.time(name, fn, *args, **kwargs)
        timed.__wrapped__ = fn
        return timed

    def time(self, name: str, fn: Callable, *args, **kwargs):
        key = " > ".join([*self.stack, name]) if self.stack else name
        self.sync()
        t0 = time.perf_counter()
        self.stack.append(name)
        try:
            return fn(*args, **kwargs)
        finally:
            self.stack.pop()
            self.sync()
            dt = time.perf_counter() - t0
            phase = self.phases[key]
            phase.calls += 1
            phase.total += dt
            if self.stack:
                self.phases[" > ".join(self.stack)].inner += dt


def table(phases: dict[str, Phase], frames: int) -> str:
    lines = ["| phase | calls | s | ms a call | s per frame | self s per frame |", "|---|---|---|---|---|---|"]

    def order(key: str) -> list[float]:  # parents before children, the dearest first at each level
        parts = key.split(" > ")
        return [-phases[" > ".join(parts[: i + 1])].total for i in range(len(parts))]

    for key, p in sorted(phases.items(), key=lambda kv: order(kv[0])):
        lines.append(f"| {key} | {p.calls} | {p.total:.3f} | {1e3 * p.total / p.calls:.2f} | {p.total / frames:.4f} | "
                     f"{(p.total - p.inner) / frames:.4f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(ap)
    ap.add_argument("--kernels", action="store_true", help="also list the GPU kernels by total time (CUDA only)")
    ap.add_argument("--out", type=Path, default=None, help="run folder (default: a temporary one)")
    args = ap.parse_args()

    import torch

    from stamics_warp import slam
    from stamics_warp.config import ConfigError, load_config
    from stamics_warp.graphs import StepGraph
    from stamics_warp.semantics.map_semantics import MapSemantics

    try:
        cfg = load_config(args.cfg, run_overrides(args))
    except (ConfigError, FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    device = slam.choose_device(cfg.device)
    cuda = device.type == "cuda"
    timer = PhaseTimer(sync=(lambda: torch.cuda.synchronize(device)) if cuda else (lambda: None))
    for name in SLAM_PHASES:
        setattr(slam, name, timer.wrap(name, getattr(slam, name)))
    for name in SEMANTIC_PHASES:
        setattr(MapSemantics, name, timer.wrap(f"semantics.{name}", getattr(MapSemantics, name)))
    step_call = StepGraph.__call__

    def timed_step(graph: StepGraph) -> None:
        kind = "replay" if graph._graph is not None else ("eager" if not graph.enabled or graph._calls == 0 else "capture")
        timer.time(f"step ({kind})", step_call, graph)

    StepGraph.__call__ = timed_step

    prof = None
    if args.kernels and cuda:
        from torch.profiler import ProfilerActivity, profile
        prof = profile(activities=[ProfilerActivity.CUDA])
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "run"
        t0 = time.perf_counter()
        if prof is not None:
            prof.__enter__()
        try:
            result = slam.run_slam(cfg, out, data_root=args.data, max_frames=args.frames, progress=False, overwrite=True)
        finally:
            if prof is not None:
                prof.__exit__(None, None, None)
        wall = time.perf_counter() - t0
    metrics = result.metrics
    frames = len(result.est_c2w)
    name = torch.cuda.get_device_name(device) if cuda else "CPU"
    print(f"\n{name}, {args.cfg}, {frames} frames, {len(result.gmap):,} Gaussians at the end; run with the "
          f"synchronised timers {metrics.get('seconds_per_frame', float('nan')):.3f} s/frame "
          f"({wall:.1f} s in all, evaluation and start-up included)\n")
    print(table(timer.phases, frames))
    if prof is not None:
        print("\nGPU kernels over the run (evaluation included)\n")
        averages = prof.key_averages()
        busy = sum(e.self_device_time_total for e in averages) / 1e6
        print(f"kernels' GPU time in all: {busy:.2f} s of the run's {wall:.2f} s\n")
        print(averages.table(sort_by="cuda_time_total", row_limit=40, max_name_column_width=110))


if __name__ == "__main__":
    main()
