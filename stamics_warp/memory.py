"""Memory high-water marks of a run, in MiB: what metrics.json and each frame's stats report.

Three figures, because a run's memory lives in three places:
- ``torch_peak_mib``: the largest amount PyTorch's CUDA caching allocator held for tensors
  (``torch.cuda.max_memory_allocated``: the map, the optimiser's moments, the renders' outputs);
- ``warp_mempool_peak_mib``: the high-water mark of Warp's CUDA memory pool
  (``wp.get_mempool_used_mem_high``: the rasterizer's sort keys, tile ranges, staged buffers);
- ``host_peak_rss_mib``: the process's peak resident set on the host (``getrusage``), the one
  figure that means something on the CPU.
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
KEYS = ("torch_peak_mib", "warp_mempool_peak_mib", "host_peak_rss_mib")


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


def memory_peaks(device: torch.device | str) -> dict[str, float | None]:
    """The three high-water marks (see the module docstring) for a run on ``device``.

    Returns:
        {"torch_peak_mib", "warp_mempool_peak_mib", "host_peak_rss_mib"}: MiB, or None where the
        figure does not exist on that device.
    """
    device = torch.device(device)
    torch_peak = warp_peak = None
    if device.type == "cuda":
        torch_peak = torch.cuda.max_memory_allocated(device) / MIB
        import warp as wp

        name = f"cuda:{device.index if device.index is not None else torch.cuda.current_device()}"
        if wp.is_mempool_enabled(name):
            warp_peak = wp.get_mempool_used_mem_high(name) / MIB
    return {"torch_peak_mib": torch_peak, "warp_mempool_peak_mib": warp_peak, "host_peak_rss_mib": host_peak_rss_mib()}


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
