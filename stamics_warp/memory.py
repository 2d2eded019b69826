"""Memory high-water marks of a run, in MiB: what metrics.json and each frame's stats report.

Three high-water marks, because a run's memory lives in three places:
- ``torch_peak_mib``: the largest amount PyTorch's CUDA caching allocator held for tensors
  (``torch.cuda.max_memory_allocated``: the map, the optimiser's moments, the renders' outputs);
- ``warp_mempool_peak_mib``: the high-water mark of Warp's CUDA memory pool
  (``wp.get_mempool_used_mem_high``: the rasterizer's sort keys, tile ranges, staged buffers);
- ``host_peak_rss_mib``: the process's peak resident set on the host (``getrusage``), the one
  figure that means something on the CPU.
and three figures of the device at the end of each frame, which say where the rest went:
- ``device_used_mib``: the device's memory in use (total less free, ``cudaMemGetInfo``): what
  nvidia-smi shows, every pool and the CUDA context included;
- ``torch_reserved_mib``: what torch's caching allocator holds from the device, in use or cached
  (the private pools of captured CUDA graphs included);
- ``cuda_graph_mib``: the memory of CUDA graphs' allocation nodes (Warp's allocations inside a
  captured step).
The GPU figures are ``None`` on the CPU (and where Warp's mempool is off), the host's on Windows. All are peaks since the
process started (torch's since :func:`reset_peaks`), so a resumed run reports its own part.
"""
from __future__ import annotations

import sys

import torch

try:
    import resource  # POSIX only
except ImportError:  # Windows: no host figure
    resource = None

MIB = 1024.0 * 1024.0
KEYS = ("torch_peak_mib", "warp_mempool_peak_mib", "host_peak_rss_mib", "device_used_mib", "torch_reserved_mib",
        "cuda_graph_mib")
# release_cached gives torch's cached blocks back when less than this fraction of the device is free,
RELEASE_BELOW_FREE = 0.5
# or when torch caches more than this unused (MiB): the captured steps' private pools come to about
# 220 MB a frame at 600x340, so the half-free rule alone let torch's cache climb to 40 GB on an
# H100 before each release (office0, docs/benchmarks.md); this caps it on any card
RELEASE_ABOVE_CACHED_MIB = 2048.0


def reset_peaks(device: torch.device | str) -> None:
    """Start torch's peak counter afresh on a CUDA ``device`` (a no-op on the CPU)."""
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def host_peak_rss_mib() -> float | None:
    """The process's peak resident set size in MiB (ru_maxrss: KiB on Linux, bytes on macOS;
    None where there is no ``resource`` module)."""
    if resource is None:
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / MIB if sys.platform == "darwin" else peak / 1024.0


def _warp_native(name: str):
    """One of Warp's native functions (CUDA graph memory), or None in a Warp without it."""
    from warp._src.context import runtime  # noqa: PLC0415

    return getattr(getattr(runtime, "core", None), name, None)


def _graph_memory_mib(ordinal: int) -> float | None:
    """CUDA graph allocation nodes' memory in use on the device (None without Warp's native call)."""
    get = _warp_native("wp_cuda_device_get_graph_mem_current")
    return get(ordinal) / MIB if get is not None else None


def memory_peaks(device: torch.device | str) -> dict[str, float | None]:
    """The high-water marks and the device's figures now (see the module docstring) for a run on ``device``.

    Returns:
        {"torch_peak_mib", "warp_mempool_peak_mib", "host_peak_rss_mib", "device_used_mib",
        "torch_reserved_mib", "cuda_graph_mib"}: MiB, or None where the figure does not exist on
        that device.
    """
    device = torch.device(device)
    figures: dict[str, float | None] = dict.fromkeys(KEYS)
    figures["host_peak_rss_mib"] = host_peak_rss_mib()
    if device.type == "cuda":
        import warp as wp

        from stamics_warp.render import warp_device

        name = warp_device(device)
        ordinal = wp.get_device(name).ordinal
        figures["torch_peak_mib"] = torch.cuda.max_memory_allocated(device) / MIB
        figures["torch_reserved_mib"] = torch.cuda.memory_reserved(device) / MIB
        free, total = torch.cuda.mem_get_info(device)
        figures["device_used_mib"] = (total - free) / MIB
        figures["cuda_graph_mib"] = _graph_memory_mib(ordinal)
        if wp.is_mempool_enabled(name):
            figures["warp_mempool_peak_mib"] = wp.get_mempool_used_mem_high(name) / MIB
    return figures


def should_release(free: int, total: int, reserved: int, allocated: int, below_free: float = RELEASE_BELOW_FREE,
                   above_cached_mib: float = RELEASE_ABOVE_CACHED_MIB) -> bool:
    """Whether to empty torch's cache: less than ``below_free`` of the device free, or more than
    ``above_cached_mib`` reserved by torch and not in use (all sizes in bytes)."""
    return free < below_free * total or reserved - allocated > above_cached_mib * MIB


def release_cached(device: torch.device | str, below_free: float = RELEASE_BELOW_FREE,
                   above_cached_mib: float = RELEASE_ABOVE_CACHED_MIB) -> bool:
    """Run Warp's deferred frees; give torch's cached blocks back to the device when less than
    ``below_free`` of it is free or torch caches more than ``above_cached_mib`` unused (should_release).

    Warp allocates from the device, not from torch's cache, so the pools of destroyed CUDA graphs
    that torch keeps cached (it frees them only on its own out-of-memory) starve Warp: office0 ran
    out of an H100's 80 GB at frame 280 with torch using 1 GB. Called between frames (a sync
    there costs nothing). Returns whether it released (never on the CPU).
    """
    device = torch.device(device)
    if device.type != "cuda":
        return False
    import warp as wp

    from stamics_warp.render import warp_device

    name = warp_device(device)
    # Warp's deferred frees first (graphs destroyed since the last close report late; graphs.py)
    wp.synchronize_device(name)
    free, total = torch.cuda.mem_get_info(device)
    if not should_release(free, total, torch.cuda.memory_reserved(device), torch.cuda.memory_allocated(device),
                          below_free, above_cached_mib):
        return False
    torch.cuda.empty_cache()
    trim = _warp_native("wp_cuda_device_graph_mem_trim")
    if trim is not None:
        trim(wp.get_device(name).ordinal)
    return True


def run_peaks(frame_stats: list[dict], device: torch.device | str) -> dict[str, float | None]:
    """The run's peaks: the largest of its frames' (a resumed run's earlier frames included) and
    of now (after evaluation). Frames of older checkpoints without the keys are passed over."""
    now = memory_peaks(device)
    peaks = {}
    for key in KEYS:
        values = [s[key] for s in frame_stats if s.get(key) is not None]
        if now[key] is not None:
            values.append(now[key])
        peaks[key] = max(values) if values else None
    return peaks
