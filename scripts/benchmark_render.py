#!/usr/bin/env python
"""Benchmark the Warp rasterizer: forward and forward+backward milliseconds and peak memory.

Scenes: N isotropic Gaussians inside the view frustum at 1-5 m, radii chosen so that they are
0.5-3 px on screen (the setting of the gsplat reference in docs/benchmarks.md). With
``--gsplat`` and gsplat importable, gsplat's ``rasterization`` (RGB + expected depth) is timed on
the same Gaussians in the same process.

    python scripts/benchmark_render.py                       # every device present
    python scripts/benchmark_render.py --devices cuda --gsplat
    python scripts/benchmark_render.py --devices cpu --cpu-threads 1 0   # one thread, every core
"""
from __future__ import annotations

import argparse
import itertools
import math
import resource
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import warp as wp  # noqa: E402

from stamics_warp.camera import Intrinsics  # noqa: E402
from stamics_warp.render import RenderSettings, render, usable_cores  # noqa: E402

KERNELS = {"default": None, "staged": True, "per-pixel": False}  # RenderSettings.staged
RESOLUTIONS = {"640x480": Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480),
               "1200x680": Intrinsics(600.0, 600.0, 599.5, 339.5, 1200, 680)}


def make_scene(n: int, K: Intrinsics, device: str, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    z = 1.0 + 4.0 * torch.rand(n, generator=g)
    u = torch.rand(n, generator=g) * K.width
    v = torch.rand(n, generator=g) * K.height
    x = (u - K.cx) * z / K.fx
    y = (v - K.cy) * z / K.fy
    r_px = 0.5 + 2.5 * torch.rand(n, generator=g)
    scene = {
        "means": torch.stack([x, y, z], 1),
        "log_radii": torch.log(r_px * z / K.fx),
        "opacity_logits": torch.randn(n, generator=g),
        "colors": torch.rand(n, 3, generator=g),
        "features": torch.zeros(n, 0),
    }
    return {k: v.to(device).contiguous() for k, v in scene.items()}


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_ms(fn, device: str, repeats: int) -> float:
    fn()  # warm-up (kernel compilation, allocator)
    sync(device)
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync(device)
        best = min(best, (time.perf_counter() - t0) * 1e3)
    return best


def ours(scene, K, settings, backward: bool):
    w2c = torch.eye(4, device=scene["means"].device)
    if not backward:
        with torch.no_grad():
            return render(**scene, w2c=w2c, intrinsics=K, settings=settings)
    params = {k: v.detach().requires_grad_(True) for k, v in scene.items()}
    out = render(**params, w2c=w2c, intrinsics=K, settings=settings)
    (out.color.sum() + out.depth.sum()).backward()
    return out


def gsplat_fn(scene, K, backward: bool):
    from gsplat import rasterization

    dev = scene["means"].device
    n = scene["means"].shape[0]
    params = {k: v.detach().requires_grad_(backward) for k, v in scene.items()}
    quats = torch.zeros(n, 4, device=dev)
    quats[:, 0] = 1
    Kmat = torch.tensor([[K.fx, 0, K.cx], [0, K.fy, K.cy], [0, 0, 1]], device=dev)[None]
    img, alpha, _ = rasterization(params["means"], quats, torch.exp(params["log_radii"])[:, None].expand(n, 3),
                                  torch.sigmoid(params["opacity_logits"]), params["colors"],
                                  torch.eye(4, device=dev)[None], Kmat, K.width, K.height, render_mode="RGB+ED")
    if backward:
        img.sum().backward()
    return img


def peak_memory_mb(device: str) -> float:
    if device.startswith("cuda"):
        return wp.get_mempool_used_mem_high(device) / 2**20 if wp.is_mempool_enabled(device) else float("nan")
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # process peak RSS


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--devices", nargs="*", default=None, help="cpu and/or cuda (default: all present)")
    ap.add_argument("--counts", nargs="*", type=int, default=[10_000, 100_000, 1_000_000])
    ap.add_argument("--resolutions", nargs="*", default=list(RESOLUTIONS))
    ap.add_argument("--repeats", type=int, default=None, help="timed runs, best taken (default: 20 cuda, 2 cpu)")
    ap.add_argument("--gsplat", action="store_true", help="also time gsplat.rasterization where importable")
    ap.add_argument("--tiles", nargs="*", type=int, default=[0],
                    help="tile sizes to time (0: the device default, 16 on CUDA and 4 on the CPU)")
    ap.add_argument("--kernels", nargs="*", choices=list(KERNELS), default=["default"],
                    help="compositing kernels to time: staged (shared memory, CUDA's default), per-pixel "
                         "(the CPU's), default (the device's)")
    ap.add_argument("--cpu-threads", nargs="*", type=int, default=[0],
                    help="threads compositing a CPU render to time (0: one per usable core, the default)")
    args = ap.parse_args()
    wp.init()
    devices = args.devices or (["cpu"] + (["cuda"] if torch.cuda.is_available() and wp.is_cuda_available() else []))
    rows = []
    for device in devices:
        name = torch.cuda.get_device_name() if device.startswith("cuda") else f"CPU ({usable_cores()} cores)"
        threads = args.cpu_threads if device == "cpu" else [0]
        repeats = args.repeats or (20 if device.startswith("cuda") else 2)
        for res in args.resolutions:
            K = RESOLUTIONS[res]
            for n, tile, kernels, cpu_threads in itertools.product(args.counts, args.tiles, args.kernels, threads):
                if KERNELS[kernels] and not device.startswith("cuda"):
                    print(f"skipping staged kernels on {device}: they are CUDA's (Warp's CPU blocks are experimental)")
                    continue
                first = tile == args.tiles[0] and kernels == args.kernels[0] and cpu_threads == threads[0]
                if first:
                    scene = make_scene(n, K, device)
                # inputs unchecked, as inside the SLAM loops
                settings = RenderSettings(check_inputs=False, tile_size=tile or None, staged=KERNELS[kernels],
                                          cpu_threads=cpu_threads or None)
                f = time_ms(lambda: ours(scene, K, settings, False), device, repeats)
                fb = time_ms(lambda: ours(scene, K, settings, True), device, repeats)
                kind = "staged" if settings.staged_for(device) else "per-pixel"
                row = [name, res, f"{n:,}", str(settings.tile_for(device)), kind, str(settings.threads_for(device)),
                       f"{f:.2f}", f"{fb:.2f}",
                       f"{peak_memory_mb(device):.0f}"]
                if args.gsplat and device.startswith("cuda") and first:
                    try:
                        gf = time_ms(lambda: gsplat_fn(scene, K, False), device, repeats)
                        gfb = time_ms(lambda: gsplat_fn(scene, K, True), device, repeats)
                        row += [f"{gf:.2f}", f"{gfb:.2f}"]
                    except Exception as exc:  # gsplat absent or failed to build
                        row += [f"n/a ({type(exc).__name__})", ""]
                rows.append(row)
                print(" | ".join(row), flush=True)
    header = ["device", "resolution", "Gaussians", "tile", "kernels", "threads", "forward ms", "fwd+bwd ms", "peak MB"]
    if args.gsplat:
        header += ["gsplat fwd ms", "gsplat fwd+bwd ms"]
    print()
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for row in rows:
        row = row + [""] * (len(header) - len(row))
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
