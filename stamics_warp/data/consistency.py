"""Checks that a sequence's depth, intrinsics and poses agree: warp one frame into another.

Back-project frame A's depth with its intrinsics, move the points with the relative pose
A -> B, project them into frame B and compare the predicted depth and intensity with B's.
With correct ground truth the residual is near the sensor noise; with a wrong depth scale,
wrong intrinsics or wrong poses it grows to the size of the motion.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stamics_warp.data.frame import Frame


@dataclass(frozen=True)
class WarpResidual:
    """Residuals of warping one frame into another.

    Attributes:
        depth_median: median |z_pred - z_B| over co-visible pixels, metres.
        depth_mean: mean of the same, metres.
        photometric_mean: mean |I_A - I_B(warped)| of grey intensities in [0, 1].
        photometric_median: median of the same.
        valid_fraction: share of A's pixels that land inside B with valid depth on both sides.
        brightness_ratio: median grey of B at the warped pixels over the median grey of A's
            pixels: 1 when the camera's exposure stayed, above 1 when B saw the surfaces brighter
            (auto exposure turning up).
    """

    depth_median: float
    depth_mean: float
    photometric_mean: float
    photometric_median: float
    valid_fraction: float
    brightness_ratio: float


def _grey(rgb: np.ndarray) -> np.ndarray:
    return (rgb @ np.array([0.299, 0.587, 0.114], dtype=np.float32)).astype(np.float32)


def warp_residual(src: Frame, dst: Frame, src_to_dst: np.ndarray, max_depth_diff: float = 0.1,
                  border: int = 0, mask: np.ndarray | None = None) -> WarpResidual:
    """Warp ``src`` into ``dst`` with the rigid transform ``src_to_dst`` (T_dst<-src).

    Args:
        src, dst: frames with depth and intrinsics.
        src_to_dst: [4, 4] maps points in src camera coordinates to dst camera coordinates,
            i.e. ``inv(dst_c2w) @ src_c2w``; the identity means "no motion".
        max_depth_diff: pixels whose depth disagrees by more than this (occlusions) are left
            out of the photometric residual (metres).
        border: ignore this many pixels at the image borders of both frames.
        mask: [H, W] bool, the src pixels to use (all with depth when None).
    Returns:
        WarpResidual.
    """
    K = src.intrinsics
    h, w = src.depth.shape
    v, u = np.mgrid[0:h, 0:w]
    z = src.depth
    ok = z > 0
    if mask is not None:
        ok &= mask
    if border:
        ok[:border], ok[-border:], ok[:, :border], ok[:, -border:] = False, False, False, False
    zs = z[ok].astype(np.float64)
    pts = np.stack([(u[ok] - K.cx) / K.fx * zs, (v[ok] - K.cy) / K.fy * zs, zs], axis=1)
    pts = pts @ src_to_dst[:3, :3].T + src_to_dst[:3, 3]
    Kd = dst.intrinsics
    front = pts[:, 2] > 1e-6
    pz = np.where(front, pts[:, 2], 1.0)
    pu = Kd.fx * pts[:, 0] / pz + Kd.cx
    pv = Kd.fy * pts[:, 1] / pz + Kd.cy
    inside = front & (pu >= border) & (pu <= Kd.width - 1 - border) & (pv >= border) & (pv <= Kd.height - 1 - border)
    iu, iv = np.round(pu[inside]).astype(int), np.round(pv[inside]).astype(int)
    zd = dst.depth[iv, iu]
    has = zd > 0
    dz = np.abs(pts[inside, 2][has] - zd[has])
    if dz.size == 0:
        return WarpResidual(np.inf, np.inf, np.inf, np.inf, 0.0, np.nan)
    # photometric: bilinear sample of dst grey at the projected positions, on depth-consistent pixels
    consistent = dz < max_depth_diff
    grey_d = _grey(dst.rgb)
    sampled = bilinear(grey_d, pu[inside][has][consistent], pv[inside][has][consistent])
    grey_s = _grey(src.rgb)[ok][inside][has][consistent]
    photo = np.abs(grey_s - sampled) if sampled.size else np.array([np.inf])
    return WarpResidual(
        depth_median=float(np.median(dz)),
        depth_mean=float(dz.mean()),
        photometric_mean=float(photo.mean()),
        photometric_median=float(np.median(photo)),
        valid_fraction=float(dz.size / (h * w)),
        brightness_ratio=float(np.median(sampled) / max(float(np.median(grey_s)), 1e-6)) if sampled.size else np.nan,
    )


def bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear sample of ``img`` [H, W] at pixel coordinates ``x``, ``y`` [N] (inside the image). Returns: [N]."""
    h, w = img.shape
    x0 = np.clip(np.floor(x).astype(int), 0, w - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, h - 2)
    fx, fy = x - x0, y - y0
    top = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
    bottom = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def relative_pose(src_c2w: np.ndarray, dst_c2w: np.ndarray) -> np.ndarray:
    """T_dst<-src = inv(dst_c2w) @ src_c2w. Args: [4, 4] each. Returns: [4, 4]."""
    return np.linalg.inv(dst_c2w) @ src_c2w
