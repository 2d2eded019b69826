"""A tiny analytic RGB-D scene (floor, two walls, boxes, spheres) raycast in numpy, for the
semantic front-end tests: fast (no mesh), exact instance ids, any camera pose."""
from __future__ import annotations

import numpy as np

from stamics_warp.camera import Intrinsics
from stamics_warp.data.frame import Frame

# id: (kind, params, rgb)
OBJECTS = {
    1: ("plane", (np.array([0.0, 0.0, 1.0]), 0.0), (0.55, 0.50, 0.45)),  # floor z = 0
    2: ("plane", (np.array([-1.0, 0.0, 0.0]), -3.0), (0.80, 0.80, 0.75)),  # wall x = 3
    3: ("plane", (np.array([0.0, -1.0, 0.0]), -2.5), (0.60, 0.70, 0.80)),  # wall y = 2.5
    4: ("box", (np.array([1.2, -0.6, 0.0]), np.array([1.7, -0.1, 0.45])), (0.80, 0.20, 0.15)),
    5: ("box", (np.array([1.5, 0.5, 0.0]), np.array([1.9, 0.9, 0.30])), (0.20, 0.35, 0.80)),
    6: ("sphere", (np.array([0.9, 0.25, 0.18]), 0.18), (0.20, 0.70, 0.25)),
    7: ("sphere", (np.array([2.2, -0.2, 0.20]), 0.20), (0.20, 0.70, 0.25)),  # a look-alike of 6
    8: ("box", (np.array([2.4, 1.4, 0.0]), np.array([2.9, 2.0, 0.8])), (0.85, 0.75, 0.20)),
}
CLASSES = {1: "floor", 2: "wall", 3: "wall", 4: "box", 5: "box", 6: "ball", 7: "ball", 8: "cabinet"}


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """c2w for an OpenCV camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, y, z, eye
    return c2w


def render(c2w: np.ndarray, intr: Intrinsics, index: int = 0, hide: tuple[int, ...] = (), noise: float = 0.0,
           seed: int = 0) -> Frame:
    """Raycast the scene. Args: c2w [4, 4]; hide: object ids left out. Returns: a Frame."""
    h, w = intr.height, intr.width
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, dtype=float)], -1)
    R, o = c2w[:3, :3], c2w[:3, 3]
    d = d_cam @ R.T
    best_t = np.full((h, w), np.inf)
    ids = np.zeros((h, w), np.int32)
    nrm = np.zeros((h, w, 3))
    for oid, (kind, p, _) in OBJECTS.items():
        if oid in hide:
            continue
        if kind == "plane":
            n, c = p
            den = d @ n
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (c - o @ n) / den
            t = np.where((den < 0) & (t > 1e-6), t, np.inf)
            nn = np.broadcast_to(n, d.shape)
        elif kind == "box":
            lo, hi = p
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (lo - o) / d, (hi - o) / d
            tmin = np.nanmax(np.minimum(t1, t2), -1)
            tmax = np.nanmin(np.maximum(t1, t2), -1)
            t = np.where((tmax >= tmin) & (tmin > 1e-6), tmin, np.inf)
            x = o + d * t[..., None]
            cen, half = (lo + hi) / 2, (hi - lo) / 2
            q = (x - cen) / half
            ax = np.argmax(np.abs(np.nan_to_num(q, nan=0, posinf=0, neginf=0)), -1)
            nn = np.zeros(d.shape)
            np.put_along_axis(nn, ax[..., None], np.sign(np.take_along_axis(q, ax[..., None], -1)), -1)
        else:
            cen, r = p
            oc = o - cen
            b = (d * oc).sum(-1)
            a = (d * d).sum(-1)
            disc = b * b - a * ((oc * oc).sum() - r * r)
            t = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
            t = np.where(t > 1e-6, t, np.inf)
            x = o + d * t[..., None]
            nn = (x - cen) / r
        closer = t < best_t
        best_t = np.where(closer, t, best_t)
        ids = np.where(closer, oid, ids)
        nrm = np.where(closer[..., None], nn, nrm)
    light = np.array([0.3, 0.5, 0.8])
    light /= np.linalg.norm(light)
    shade = 0.45 + 0.55 * np.clip(nrm @ light, 0, 1)
    col = np.zeros((h, w, 3))
    for oid, (_, _, rgb) in OBJECTS.items():
        col[ids == oid] = rgb
    rng = np.random.default_rng(seed + index)
    rgb = np.clip(col * shade[..., None] + noise * rng.standard_normal((h, w, 3)), 0, 1).astype(np.float32)
    depth = np.where(np.isfinite(best_t), best_t, 0.0)  # ray length with d_cam z = 1 -> z depth
    depth = depth.astype(np.float32)
    return Frame(index=index, timestamp=index / 30.0, rgb=rgb, depth=depth, intrinsics=intr, c2w=c2w,
                 instance_ids=ids, instance_classes=dict(CLASSES))


def orbit(n: int, intr: Intrinsics, hide_schedule=None) -> list[Frame]:
    """n frames on an arc around the objects, looking at the scene centre."""
    frames = []
    for i in range(n):
        a = np.deg2rad(-35 + 70 * i / max(n - 1, 1))
        eye = np.array([1.6 - 1.9 * np.cos(a), 0.3 - 1.9 * np.sin(a) * 0.8, 1.3])
        hide = hide_schedule(i) if hide_schedule else ()
        frames.append(render(look_at(eye, (1.7, 0.3, 0.2)), intr, index=i, hide=hide))
    return frames
