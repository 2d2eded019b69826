"""Long runs: seconds per frame, memory and the map's size against the frame index.

A run is flat when every window of frames after frame 0 (whose mapping runs the longer
first-frame schedule) keeps its mean seconds per frame within ``FLAT_RATIO`` of the first
window's; its memory is bounded when the peaks stop growing. The figures come from the per-frame
``stats`` a run keeps in checkpoint.pt (slam.py; memory keys: stamics_warp/memory.py).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from stamics_warp.memory import KEYS as MEMORY_KEYS  # the per-frame memory figures

FLAT_RATIO = 1.5  # the bound: within 1.5x of the first window's mean


@dataclass
class FrameWindow:
    """One window of consecutive frames.

    Attributes:
        first, last: frame indices (inclusive).
        seconds_per_frame: mean wall time per frame.
        ratio: ``seconds_per_frame`` over the first window's.
        gaussians: the map's size after ``last``.
        torch_peak_mib, warp_mempool_peak_mib, host_peak_rss_mib: the peaks reached by ``last``;
        device_used_mib, torch_reserved_mib, cuda_graph_mib: the largest end-of-frame figures of
            the window (all: None where the run did not record them; stamics_warp/memory.py).
        tracking_s, mapping_s, semantics_s: the parts of ``seconds_per_frame`` (means; the rest
            is densification and the frame's reads), which say what grows when the time does.
        tracking_iters: mean tracking iterations per frame (early stopping).
    """

    first: int
    last: int
    seconds_per_frame: float
    ratio: float
    gaussians: int
    torch_peak_mib: float | None
    warp_mempool_peak_mib: float | None
    host_peak_rss_mib: float | None
    device_used_mib: float | None = None
    torch_reserved_mib: float | None = None
    cuda_graph_mib: float | None = None
    tracking_s: float | None = None
    mapping_s: float | None = None
    semantics_s: float | None = None
    tracking_iters: float | None = None


PARTS = ("tracking_s", "mapping_s", "semantics_s", "tracking_iters")  # per-frame stats averaged per window


def frame_windows(stats: list[dict], window: int = 100) -> list[FrameWindow]:
    """Split the frames after frame 0 into consecutive windows of ``window`` (the last may be shorter).

    Args:
        stats: the run's per-frame stats, in frame order (each with ``frame``, ``frame_s``,
            ``gaussians`` and, from runs of 2026-12-21 on, the memory keys).
        window: frames per window (>= 1).
    Returns:
        The windows; empty for a run of one frame.
    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    later = [s for s in stats if s["frame"] > 0]
    rows: list[FrameWindow] = []
    for k in range(0, len(later), window):
        chunk = later[k:k + window]
        mean = float(np.mean([s["frame_s"] for s in chunk]))
        peaks = {key: (max(v) if (v := [s[key] for s in chunk if s.get(key) is not None]) else None)
                 for key in MEMORY_KEYS}
        parts = {key: (float(np.mean(v)) if (v := [s[key] for s in chunk if s.get(key) is not None]) else None)
                 for key in PARTS}
        rows.append(FrameWindow(chunk[0]["frame"], chunk[-1]["frame"], mean, mean / rows[0].seconds_per_frame
                                if rows else 1.0, int(chunk[-1]["gaussians"]), **peaks, **parts))
    return rows


def is_flat(rows: list[FrameWindow], bound: float = FLAT_RATIO) -> bool:
    """Every window within ``bound`` times the first window's seconds per frame."""
    return all(r.ratio <= bound for r in rows)


def windows_table(rows: list[FrameWindow]) -> str:
    """A markdown table of the windows."""
    def mib(v):
        return "-" if v is None else f"{v:,.0f}"

    def sec(v, digits=3):
        return "-" if v is None else f"{v:.{digits}f}"

    lines = ["| frames | s/frame | vs first window | tracking s | mapping s | semantics s | tracking iters | Gaussians "
             "| torch peak MiB | Warp mempool peak MiB | host peak RSS MiB | device used MiB | torch reserved MiB "
             "| CUDA graph MiB |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.first}-{r.last} | {r.seconds_per_frame:.3f} | {r.ratio:.2f}x | {sec(r.tracking_s)} | "
                     f"{sec(r.mapping_s)} | {sec(r.semantics_s)} | {sec(r.tracking_iters, 1)} | {r.gaussians:,} | "
                     f"{mib(r.torch_peak_mib)} | {mib(r.warp_mempool_peak_mib)} | {mib(r.host_peak_rss_mib)} | "
                     f"{mib(r.device_used_mib)} | {mib(r.torch_reserved_mib)} | {mib(r.cuda_graph_mib)} |")
    return "\n".join(lines)


def windows_json(rows: list[FrameWindow]) -> list[dict]:
    """The windows as plain dicts (long_run.json)."""
    return [asdict(r) for r in rows]


# the frames' own figures in long_run.json, to tell a window's spikes apart (keyframes, the budget)
PER_FRAME_KEYS = ("frame", "frame_s", "tracking_s", "mapping_s", "semantics_s", "tracking_iters", "gaussians", "added",
                  "over_budget_removed", "keyframe", "torch_peak_mib", "device_used_mib")


def per_frame_json(stats: list[dict]) -> dict[str, list]:
    """One list per PER_FRAME_KEYS key over the frames (None where a frame lacks it: older checkpoints)."""
    return {key: [s.get(key) for s in stats] for key in PER_FRAME_KEYS}


_COLOURS = {"s/frame": (200, 90, 30), "bound": (60, 60, 220), "torch": (40, 150, 40), "warp": (200, 60, 160),
            "host RSS": (120, 120, 120), "Gaussians": (30, 130, 200), "device used": (0, 0, 0),
            "torch reserved": (40, 200, 200), "tracking": (30, 160, 90), "mapping": (150, 40, 150)}


def _panel(title: str, frames: np.ndarray, series: list[tuple[str, np.ndarray]], width: int, height: int,
           unit: str) -> np.ndarray:
    img = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 70, 12, 26, 28
    values = [v for _, v in series if v.size and np.isfinite(v).any()]
    if not values or frames.size == 0:
        cv2.putText(img, f"{title}: not recorded", (left, height // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                    cv2.LINE_AA)
        return img
    y_max = max(float(np.nanmax(v)) for v in values) * 1.08 or 1.0
    x0, x1 = float(frames.min()), float(max(frames.max(), frames.min() + 1))
    plot_w, plot_h = width - left - right, height - top - bottom

    def px(x, y):
        return np.stack([left + (x - x0) / (x1 - x0) * plot_w, top + plot_h - y / y_max * plot_h], -1).astype(np.int32)

    cv2.rectangle(img, (left, top), (left + plot_w, top + plot_h), (180, 180, 180), 1)
    for frac in (0.0, 0.5, 1.0):
        y = top + int(plot_h * (1 - frac))
        value = y_max * frac
        cv2.putText(img, f"{value:,.0f}" if y_max >= 100 else f"{value:.3g}", (4, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.38,
                    (80, 80, 80), 1, cv2.LINE_AA)
    cv2.putText(img, f"{x0:.0f}", (left, height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (80, 80, 80), 1, cv2.LINE_AA)
    cv2.putText(img, f"frame {x1:.0f}", (width - right - 75, height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (80, 80, 80),
                1, cv2.LINE_AA)
    x_text = left + 8
    heading = f"{title} ({unit})"
    cv2.putText(img, heading, (x_text, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    x_text += cv2.getTextSize(heading, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)[0][0] + 18
    for label, v in series:
        ok = np.isfinite(v)
        if not ok.any():
            continue
        colour = _COLOURS.get(label, (0, 0, 0))
        cv2.polylines(img, [px(frames[ok], v[ok])], False, colour, 1, cv2.LINE_AA)
        cv2.putText(img, label, (x_text, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
        x_text += cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0] + 14
    return img


def long_run_picture(stats: list[dict], rows: list[FrameWindow], width: int = 960, panel_height: int = 200) -> np.ndarray:
    """Three panels against the frame index: seconds per frame (with its tracking and mapping
    parts and the flatness bound over the first window's mean), memory (the peaks and the device's end-of-frame figures), the Gaussian count. Returns: [3 * panel_height, width, 3] BGR uint8."""
    later = [s for s in stats if s["frame"] > 0]
    frames = np.array([s["frame"] for s in later], dtype=np.float64)

    def column(key):
        return np.array([np.nan if s.get(key) is None else float(s[key]) for s in later], dtype=np.float64)

    seconds = column("frame_s")
    series = [("s/frame", seconds), ("tracking", column("tracking_s")), ("mapping", column("mapping_s"))]
    if rows:
        series.append(("bound", np.full_like(seconds, FLAT_RATIO * rows[0].seconds_per_frame)))
    panels = [
        _panel("time", frames, series, width, panel_height, "s"),
        _panel("memory", frames, [("torch", column("torch_peak_mib")), ("warp", column("warp_mempool_peak_mib")),
                                  ("host RSS", column("host_peak_rss_mib")), ("device used", column("device_used_mib")),
                                  ("torch reserved", column("torch_reserved_mib"))], width, panel_height, "MiB"),
        _panel("map", frames, [("Gaussians", column("gaussians"))], width, panel_height, "count"),
    ]
    return np.concatenate(panels, axis=0)
