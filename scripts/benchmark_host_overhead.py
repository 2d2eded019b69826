#!/usr/bin/env python
"""Host time of one tracking and one mapping iteration, and of one view of the Gaussian budget's
scoring (``mapping.contributions``): a frame so small (64 Gaussians, 16x16 pixels) that the
kernels cost next to nothing, leaving Python, Warp launches, array allocations and autograd.

    python scripts/benchmark_host_overhead.py --device cpu

On the GPU a TUM tracking iteration is about 1.5 ms of kernels inside 5.4-5.9 ms
(docs/benchmarks.md): this overhead is what bounds it. Prints the best of --repeats runs of
``track_frame`` / ``map_frames`` with --iters iterations each, in ms per iteration, and of
``contributions`` over --iters views, in ms per view.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-cuda-graphs", action="store_true",
                    help="launch every operation from the host (RenderSettings.cuda_graphs=False)")
    args = ap.parse_args()

    from stamics_warp.camera import Intrinsics
    from stamics_warp.config import MappingConfig, TrackingConfig
    from stamics_warp.gaussians import GaussianMap
    from stamics_warp.keyframes import Keyframe
    from stamics_warp.mapping import contributions, map_frames
    from stamics_warp.render import RenderSettings, render_map
    from stamics_warp.tracking import track_frame

    torch.set_num_threads(1)
    device = torch.device(args.device)
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(64, 3, generator=g) * torch.tensor([1.0, 1.0, 0.2]) + torch.tensor([-0.5, -0.5, 2.0])
    gmap = GaussianMap.from_points(pts.to(device), torch.rand(64, 3, generator=g).to(device),
                                   torch.full((64,), 0.1, device=device), opacity=0.9)
    K = Intrinsics(fx=16.0, fy=16.0, cx=7.5, cy=7.5, width=16, height=16)
    eye = torch.eye(4, device=device)
    out = render_map(gmap, eye, K)
    rgb, depth = out.color.detach(), out.normalized_depth.detach()
    settings = RenderSettings(check_inputs=False, cuda_graphs=not args.no_cuda_graphs)
    track_cfg = TrackingConfig(iters=args.iters, early_stop_patience=0, silhouette_threshold=0.0)
    map_cfg = MappingConfig(iters=args.iters)
    frames = [Keyframe(0, eye, rgb, depth)]

    def best_of(fn) -> float:
        fn()  # warm-up: kernels loaded, caches filled
        times = []
        for _ in range(args.repeats):
            if device.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            fn()
            if device.type == "cuda":
                torch.cuda.synchronize()
            times.append(time.perf_counter() - t0)
        return 1e3 * min(times) / args.iters

    tracking = best_of(lambda: track_frame(gmap, rgb, depth, K, eye, track_cfg, settings))
    mapping = best_of(lambda: map_frames(gmap, frames, K, map_cfg, settings, torch.Generator().manual_seed(0)))
    scoring = best_of(lambda: contributions(gmap, [eye] * args.iters, K, RenderSettings()))
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    graphs = "" if device.type == "cpu" else (", eager" if args.no_cuda_graphs else ", CUDA graphs")
    print(f"\n{name}, 64 Gaussians, 16x16 pixels, best of {args.repeats} x {args.iters} iterations{graphs}\n")
    print("| iteration | ms (host-bound) |")
    print("|---|---|")
    print(f"| tracking | {tracking:.3f} |")
    print(f"| mapping | {mapping:.3f} |")
    print(f"| budget scoring, per view | {scoring:.3f} |")


if __name__ == "__main__":
    main()
