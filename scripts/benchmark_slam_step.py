#!/usr/bin/env python
"""Where the time of one tracking and one mapping iteration goes, on a real first-frame map.

    python scripts/benchmark_slam_step.py --data ../shared/data/replica/room0 --cfg replica

Prints milliseconds per phase (render forward, loss, backward, optimiser step), synchronised
on the GPU, averaged over --iters iterations after a warm-up; the time per iteration of an
unsynchronised loop, with renders sized exactly (a host sync each) and by an IntersectionBudget
(no sync, as in the SLAM loop); and the time per iteration of the tracker and mapper themselves
(tracking.track_frame from a perturbed pose, mapping.map_frames on the frame; on CUDA also with
the graphs kept from a previous call, as the SLAM loop runs every frame after the first); and the time per
view of the Gaussian budget's scoring (mapping.contributions over --iters views). --profile adds
the GPU kernels that take the time (torch.profiler, Warp's kernels included).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cfg", default="replica")
    ap.add_argument("--data", default=None)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--profile", action="store_true", help="print the top GPU kernels per iteration kind")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override, e.g. --set render.tile_size=8 (repeatable)")
    args = ap.parse_args()

    from stamics_warp.camera import pose_matrix
    from stamics_warp.config import load_config
    from stamics_warp.keyframes import Keyframe
    from stamics_warp.mapping import MappingGraphs, contributions, initial_map, learning_rates, map_frames, mapping_loss
    from stamics_warp.optim import adam
    from stamics_warp.render import IntersectionBudget, render
    from stamics_warp.slam import choose_device, frame_tensors, open_sequence
    from stamics_warp.tracking import (TrackingGraphs, quat_trans_from_w2c, track_frame, tracking_loss, tracking_mask,
                                       tracking_weights)

    cfg = load_config(args.cfg, [f"device={args.device}", *args.set])
    device = choose_device(cfg.device)
    ds = open_sequence(cfg, args.data, progress=False)
    rgb, depth = frame_tensors(ds[0], device)
    K = ds.intrinsics
    gmap = initial_map(rgb, depth, torch.eye(4, device=device), K, cfg.init)
    settings = cfg.render.settings()

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize()

    def timed(fn):
        """(fn(), its wall seconds), the device synchronised before and after."""
        sync(); t0 = time.perf_counter()
        out = fn()
        sync()
        return out, time.perf_counter() - t0

    def time_phases(render_fn, loss_fn, opt) -> dict[str, float]:
        """Mean seconds per phase over args.iters iterations, after 3 warm-up ones."""
        times = {"render": 0.0, "loss": 0.0, "backward": 0.0, "step": 0.0}
        for i in range(args.iters + 3):
            sync(); t0 = time.perf_counter()
            out = render_fn()
            sync(); t1 = time.perf_counter()
            loss = loss_fn(out)
            sync(); t2 = time.perf_counter()
            opt.zero_grad(); loss.backward()
            sync(); t3 = time.perf_counter()
            opt.step()
            sync(); t4 = time.perf_counter()
            if i >= 3:
                for k, v in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                    times[k] += v / args.iters
        for key, budget in (("loop", None), ("loop_budget", IntersectionBudget())):
            if budget is not None:
                budget.begin()
            sync(); t0 = time.perf_counter()
            for _ in range(args.iters):
                loss = loss_fn(render_fn(budget))
                opt.zero_grad(); loss.backward(); opt.step()
            sync()
            times[key] = (time.perf_counter() - t0) / args.iters
            if budget is not None and not budget.end():
                raise RuntimeError("intersection budget overflowed in the benchmark loop")
        return times

    def profile(label, render_fn, loss_fn, opt) -> None:
        from torch.profiler import ProfilerActivity
        from torch.profiler import profile as torch_profile

        with torch_profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
            for _ in range(5):
                loss = loss_fn(render_fn())
                opt.zero_grad(); loss.backward(); opt.step()
            sync()
        print(f"\n{label}: top kernels over 5 iterations")
        print(prof.key_averages().table(sort_by="cuda_time_total", row_limit=18, max_name_column_width=60))

    frozen = {n: getattr(gmap, n).detach() for n in ("means", "log_radii", "opacity_logits", "colors", "features")}
    # tracking: pose only, the pixel set fixed at the first iteration as in the tracker
    q, t = quat_trans_from_w2c(torch.eye(4, device=device))
    q.requires_grad_(True)
    t.requires_grad_(True)
    weights: list = []

    def track_render(budget=None):
        return render(*frozen.values(), pose_matrix(q, t), K, settings, budget)

    def track_loss(out):
        if not weights:
            weights.append(tracking_weights(tracking_mask(out, depth, cfg.tracking), depth, cfg.tracking))
        return tracking_loss(out, rgb, depth, cfg.tracking, weights[0])

    # the loops' optimiser (stamics_warp.optim.adam) and learning rates
    track_opt = adam([{"params": [q], "lr": cfg.tracking.lr_rotation}, {"params": [t], "lr": cfg.tracking.lr_translation}],
                     1e-15, device)
    rows = [("tracking", time_phases(track_render, track_loss, track_opt))]
    # mapping: every Gaussian parameter
    params = {n: v.clone().requires_grad_(True) for n, v in frozen.items()}
    eye = torch.eye(4, device=device)

    def map_render(budget=None):
        return render(*params.values(), eye, K, settings, budget)

    def map_loss(out):
        return mapping_loss(out, rgb, depth, cfg.mapping)

    lrs = learning_rates(cfg.mapping)
    map_opt = adam([{"params": [p], "lr": lrs[n]} for n, p in params.items() if p.numel()], 1e-15, device)
    rows.append(("mapping", time_phases(map_render, map_loss, map_opt)))
    if args.profile and device.type == "cuda":
        profile("tracking", track_render, track_loss, track_opt)
        profile("mapping", map_render, map_loss, map_opt)
    name = torch.cuda.get_device_name() if device.type == "cuda" else "CPU"
    # the tracker and the mapper as the SLAM loop calls them
    tracker_cfg = dataclasses.replace(cfg.tracking, early_stop_patience=0)  # a fixed count, to time it
    init = pose_matrix(torch.tensor([1.0, 0.002, -0.001, 0.001], device=device), torch.tensor([0.01, -0.005, 0.005], device=device))
    frame = [Keyframe(0, eye, rgb, depth)]
    copy = gmap.select(torch.ones(len(gmap), dtype=torch.bool, device=device))

    def track(graphs=None):
        return track_frame(gmap, rgb, depth, K, init, tracker_cfg, settings, graphs=graphs)

    def map_copy(graphs=None, iters=None):
        return map_frames(copy, frame, K, cfg.mapping, settings, torch.Generator().manual_seed(0), iters=iters,
                          graphs=graphs)

    track()  # warm-up
    res, seconds = timed(track)
    rows[0][1]["module"] = seconds / res.iterations
    map_copy(iters=3)  # warm-up
    rows[1][1]["module"] = timed(map_copy)[1] / cfg.mapping.iters
    kept = device.type == "cuda" and settings.cuda_graphs
    if kept:  # the SLAM loop's later frames: every iteration a replay of the graphs kept from the last call
        tracking_graphs, mapping_graphs = TrackingGraphs(), MappingGraphs()
        track(tracking_graphs)  # builds, captures
        res, seconds = timed(lambda: track(tracking_graphs))
        rows[0][1]["kept"] = seconds / res.iterations
        map_copy(mapping_graphs)
        rows[1][1]["kept"] = timed(lambda: map_copy(mapping_graphs))[1] / cfg.mapping.iters
    views = [eye] * args.iters
    contributions(gmap, views[:2], K, settings)  # warm-up
    scoring = timed(lambda: contributions(gmap, views, K, settings))[1] / len(views)
    print(f"\n{name}, {ds.name} {K.width}x{K.height}, {len(gmap):,} Gaussians, {settings.tile_for(str(device))}px tiles\n")
    print("| iteration | render fwd ms | loss ms | backward ms | optimiser ms | sum of phases ms | loop ms, exact sizes "
          "| loop ms, budget | track_frame / map_frames ms |" + (" the same, kept graphs ms |" if kept else ""))
    print("|---|---|---|---|---|---|---|---|---|" + ("---|" if kept else ""))
    for label, t in rows:
        phases = [t[k] for k in ("render", "loss", "backward", "step")]
        print(f"| {label} | " + " | ".join(f"{1e3 * v:.2f}" for v in phases) + f" | {1e3 * sum(phases):.2f} | "
              f"{1e3 * t['loop']:.2f} | {1e3 * t['loop_budget']:.2f} | {1e3 * t['module']:.2f} |"
              + (f" {1e3 * t['kept']:.2f} |" if kept else ""))
    print(f"\nthe Gaussian budget's scoring (mapping.contributions): {1e3 * scoring:.2f} ms a view ({len(views)} views)")


if __name__ == "__main__":
    main()
