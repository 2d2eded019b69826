"""Back-projection and normals of depth images (numpy, shared by the segmenter and features)."""
from __future__ import annotations

import cv2
import numpy as np

from stamics_warp.camera import Intrinsics


def backproject(depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Camera-frame points of every pixel.

    Args:
        depth: [H, W] metres (0 = none).
        intr: matching intrinsics.
    Returns:
        [H, W, 3] float32 points (OpenCV camera axes); zero where depth is 0.
    """
    h, w = depth.shape
    u = (np.arange(w, dtype=np.float32) - np.float32(intr.cx)) / np.float32(intr.fx)
    v = (np.arange(h, dtype=np.float32) - np.float32(intr.cy)) / np.float32(intr.fy)
    z = depth.astype(np.float32)
    return np.stack([u[None, :] * z, v[:, None] * z, z], axis=-1)


def smooth_points(points: np.ndarray, valid: np.ndarray, radius: int) -> np.ndarray:
    """Box-filter points over valid pixels only (normalised convolution), to tame depth noise.

    Args:
        points: [H, W, 3]; valid: [H, W] bool; radius: half window in pixels.
    Returns:
        [H, W, 3] float32.
    """
    if radius <= 0:
        return points
    k = (2 * radius + 1, 2 * radius + 1)
    wgt = valid.astype(np.float32)
    num = cv2.blur(points * wgt[..., None], k)
    den = cv2.blur(wgt, k)[..., None]
    return np.where(den > 1e-6, num / np.maximum(den, 1e-6), 0.0).astype(np.float32)


def normals_from_points(points: np.ndarray, valid: np.ndarray, offset: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals by the cross product of central differences, facing the camera.

    Args:
        points: [H, W, 3] (ideally smoothed).
        valid: [H, W] bool.
        offset: stencil half-width in pixels.
    Returns:
        normals [H, W, 3] float32 and their validity [H, W] bool.
    """
    k = max(int(offset), 1)
    h, w, _ = points.shape
    n = np.zeros_like(points)
    ok = np.zeros((h, w), dtype=bool)
    if h <= 2 * k or w <= 2 * k:
        return n, ok
    dx = points[k:-k, 2 * k:] - points[k:-k, : -2 * k]
    dy = points[2 * k:, k:-k] - points[: -2 * k, k:-k]
    c = np.cross(dx, dy)
    norm = np.linalg.norm(c, axis=-1, keepdims=True)
    cn = c / np.maximum(norm, 1e-12)
    p = points[k:-k, k:-k]
    flip = (cn * p).sum(-1, keepdims=True) > 0  # face the camera: n . p < 0
    cn = np.where(flip, -cn, cn)
    good = (
        (norm[..., 0] > 1e-12)
        & valid[k:-k, k:-k]
        & valid[k:-k, 2 * k:]
        & valid[k:-k, : -2 * k]
        & valid[2 * k:, k:-k]
        & valid[: -2 * k, k:-k]
    )
    n[k:-k, k:-k] = cn
    ok[k:-k, k:-k] = good
    return n.astype(np.float32), ok
