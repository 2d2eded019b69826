"""A weight-free RGB-D object segmenter.

Objects, not superpixels: the image is cut where the geometry says two surfaces belong to
different things, then fragments that only a colour edge separated are merged back.

1. Cuts (a per-pixel edge map, at about ``working_width`` pixels across):
   - depth discontinuities: neighbouring depths differ by more than ``depth_jump`` x depth;
   - concave creases: the normals on either side of a pixel differ by more than
     ``concave_angle_deg`` and the surface bends towards its normals ((n_B - n_A).(B - A) < 0),
     where an object meets the floor or a wall. Convex creases (the edges of a box) are NOT cut,
     so each convex object stays whole (the local convexity criterion of LCCP-style
     segmentation, Stein et al. 2014; the edge map of Tateno et al. 2015);
   - colour edges: the mean CIE Lab colours of the two windows (half-size ``colour_window``)
     either side of a pixel differ by more than ``colour_edge``; for flat things on flat things
     (a picture on a wall) that geometry cannot see. Comparing window means rather than
     neighbouring pixels lets textures finer than the window pass without cuts.
2. Fragments: connected components of the uncut, valid-depth pixels; cut pixels are then given to
   the nearest fragment.
3. Merge: two touching fragments merge when their shared border is mostly not a geometric cut
   and either their mean colours are within ``merge_colour`` or both lie on one plane (a
   patterned floor or wall that the colour cuts split into cells). The price: a flat thing on a
   flat thing of the same plane (a picture on a wall) merges into it; SAM is the backend for those.
4. Masks below ``min_area_frac`` of the image are dropped; the rest are upsampled (nearest).

At the default 320 px working width a 640x480 frame takes about 0.1-0.2 s on one CPU core.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from stamics_warp.data.frame import Frame
from stamics_warp.semantics.config import RGBDSegmenterConfig
from stamics_warp.semantics.geometry import (
    backproject,
    normals_from_points,
    smooth_points,
)


@dataclass
class RGBDSegmentation:
    """Intermediate maps of one segmentation (for inspection and tests).

    Attributes:
        labels: [h, w] int32 region id at working resolution (0 = none).
        depth_cut, concave_cut, colour_cut: [h, w] bool edge maps.
        normals: [h, w, 3] float32.
    """

    labels: np.ndarray
    depth_cut: np.ndarray
    concave_cut: np.ndarray
    colour_cut: np.ndarray
    normals: np.ndarray


class _UnionFind:
    def __init__(self, n: int) -> None:
        self.parent = np.arange(n)

    def find(self, a: int) -> int:
        root = a
        while self.parent[root] != root:
            root = self.parent[root]
        while self.parent[a] != root:
            self.parent[a], a = root, self.parent[a]
        return root

    def union(self, a: int, b: int) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[max(ra, rb)] = min(ra, rb)


def _pair_cut(a: np.ndarray, b: np.ndarray, axis: int, shape: tuple[int, int]) -> np.ndarray:
    """Mark both pixels of every neighbouring pair (along ``axis``) where the pair mask is True."""
    out = np.zeros(shape, dtype=bool)
    if axis == 1:
        out[:, :-1] |= a
        out[:, 1:] |= b
    else:
        out[:-1, :] |= a
        out[1:, :] |= b
    return out


class RGBDSegmenter:
    """Weight-free object segmentation of an RGB-D frame (see the module docstring)."""

    def __init__(self, cfg: RGBDSegmenterConfig | None = None) -> None:
        self.cfg = cfg or RGBDSegmenterConfig()

    def factor(self, width: int) -> int:
        """Downsampling factor that brings ``width`` to about cfg.working_width."""
        return max(1, int(round(width / max(int(self.cfg.working_width), 1))))

    def analyse(self, frame: Frame) -> RGBDSegmentation:
        """Run the segmentation and return its intermediate maps at working resolution."""
        cfg = self.cfg
        H, W = frame.depth.shape
        s = self.factor(W)
        h, w = H // s, W // s
        rgb = cv2.resize(frame.rgb.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
        depth = np.ascontiguousarray(frame.depth[: h * s : s, : w * s : s]).astype(np.float32)
        intr = frame.intrinsics.scaled(w, h) if s > 1 else frame.intrinsics
        valid = np.isfinite(depth) & (depth > 0) & (depth < cfg.max_depth)
        depth = np.where(valid, depth, 0.0).astype(np.float32)

        pts = backproject(depth, intr)
        k = max(int(cfg.normal_window), 1)
        spts = smooth_points(pts, valid, k)
        normals, nvalid = normals_from_points(spts, valid, k)

        # depth discontinuities between 4-neighbours
        z = depth
        thr = cfg.depth_jump
        jx = valid[:, 1:] & valid[:, :-1] & (np.abs(z[:, 1:] - z[:, :-1]) > thr * np.minimum(z[:, 1:], z[:, :-1]))
        jy = valid[1:, :] & valid[:-1, :] & (np.abs(z[1:, :] - z[:-1, :]) > thr * np.minimum(z[1:, :], z[:-1, :]))
        depth_cut = _pair_cut(jx, jx, 1, (h, w)) | _pair_cut(jy, jy, 0, (h, w))
        # a cut must be wide enough to separate: grow it by one pixel
        depth_cut = cv2.dilate(depth_cut.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & valid

        # concave creases, comparing the two sides of each pixel at distance k
        cos_thr = np.cos(np.deg2rad(cfg.concave_angle_deg))
        concave = np.zeros((h, w), dtype=bool)
        for axis in (0, 1):
            if axis == 1:
                A, B = spts[:, : -2 * k], spts[:, 2 * k:]
                nA, nB = normals[:, : -2 * k], normals[:, 2 * k:]
                ok = nvalid[:, : -2 * k] & nvalid[:, 2 * k:]
            else:
                A, B = spts[: -2 * k], spts[2 * k:]
                nA, nB = normals[: -2 * k], normals[2 * k:]
                ok = nvalid[: -2 * k] & nvalid[2 * k:]
            bend = (nA * nB).sum(-1) < cos_thr
            conc = ((nB - nA) * (B - A)).sum(-1) < 0
            hit = ok & bend & conc
            if axis == 1:
                concave[:, k:-k] |= hit
            else:
                concave[k:-k, :] |= hit

        # colour edges between the mean colours of the two windows either side of a pixel: a
        # texture finer than the window (a checkerboard, wood grain) averages out, the border
        # between two differently coloured things does not
        lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2Lab)
        r = max(int(cfg.colour_window), 1)
        wgt = valid.astype(np.float32)
        box = (2 * r + 1, 2 * r + 1)
        den = cv2.blur(wgt, box)
        lab_m = cv2.blur(lab * wgt[..., None], box) / np.maximum(den, 1e-6)[..., None]
        has = den > 0.5  # at least half the window has depth (same surface side)
        colour_cut = np.zeros((h, w), dtype=bool)
        if w > 2 * r and h > 2 * r:
            dx = np.linalg.norm(lab_m[:, 2 * r:] - lab_m[:, : -2 * r], axis=-1)
            colour_cut[:, r:-r] |= (dx > cfg.colour_edge) & has[:, 2 * r:] & has[:, : -2 * r]
            dy = np.linalg.norm(lab_m[2 * r:] - lab_m[: -2 * r], axis=-1)
            colour_cut[r:-r, :] |= (dy > cfg.colour_edge) & has[2 * r:] & has[: -2 * r]

        geo_cut = depth_cut | concave
        # pixels without a normal (image border, depth holes) are not seeds: a cut that stops k pixels
        # short of the border must not leak around its end; they are grown into afterwards
        free = valid & nvalid & ~geo_cut & ~colour_cut
        n_cc, cc = cv2.connectedComponents(free.astype(np.uint8), connectivity=4)
        cc = cc.astype(np.int32)
        # drop crumbs before growing so they do not claim cut pixels
        min_frag = max(4, int(0.0002 * h * w))
        counts = np.bincount(cc.ravel(), minlength=n_cc)
        small = counts < min_frag
        small[0] = True
        cc[small[cc]] = 0
        cc = _grow_into(cc, valid, max_dist=2 * k + 3)

        labels = _merge_fragments(cc, lab, spts, valid, geo_cut, cfg)
        # final filtering by area
        n = int(labels.max()) + 1
        area = np.bincount(labels.ravel(), minlength=n)
        keep = (area >= cfg.min_area_frac * h * w) & (area <= cfg.max_area_frac * h * w)
        keep[0] = False
        remap = np.zeros(n, dtype=np.int32)
        remap[keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.int32)
        labels = remap[labels]
        return RGBDSegmentation(labels, depth_cut, concave, colour_cut, normals)

    def segment(self, frame: Frame) -> torch.Tensor:
        """Masks of one frame.

        Args:
            frame: an RGB-D frame.
        Returns:
            [M, H, W] bool masks, disjoint.
        """
        H, W = frame.depth.shape
        seg = self.analyse(frame)
        lab = seg.labels
        s = self.factor(W)
        full = np.repeat(np.repeat(lab, s, axis=0), s, axis=1) if s > 1 else lab
        if full.shape != (H, W):  # odd sizes: the last rows/columns copy their neighbours
            full = np.pad(full, ((0, H - full.shape[0]), (0, W - full.shape[1])), mode="edge")
        valid = np.isfinite(frame.depth) & (frame.depth > 0)
        full = np.where(valid, full, 0)
        n = int(full.max())
        if n == 0:
            return torch.zeros((0, H, W), dtype=torch.bool)
        ids = np.arange(1, n + 1)
        present = np.bincount(full.ravel(), minlength=n + 1)[1:] > 0
        ids = ids[present]
        return torch.from_numpy(full[None] == ids[:, None, None])


def _grow_into(cc: np.ndarray, valid: np.ndarray, max_dist: int) -> np.ndarray:
    """Give unlabelled valid pixels the label of the nearest labelled pixel (within max_dist)."""
    if not (cc > 0).any():
        return cc
    src = (cc == 0).astype(np.uint8)
    dist, nearest = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL)
    seeds = cc > 0
    lut = np.zeros(int(nearest.max()) + 1, dtype=np.int32)
    lut[nearest[seeds]] = cc[seeds]
    grown = lut[nearest]
    fill = (cc == 0) & valid & (dist <= max_dist)
    out = cc.copy()
    out[fill] = grown[fill]
    return out


def _region_planes(cc: np.ndarray, pts: np.ndarray, valid: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plane fit of every region. Returns centroid [n, 3], unit normal [n, 3], thickness std [n]."""
    lab = np.where(valid, cc, 0).ravel()
    p = pts.reshape(-1, 3).astype(np.float64)
    cnt = np.bincount(lab, minlength=n).astype(np.float64)
    cnt_safe = np.maximum(cnt, 1)
    mean = np.stack([np.bincount(lab, weights=p[:, i], minlength=n) for i in range(3)], 1) / cnt_safe[:, None]
    cov = np.empty((n, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            m = np.bincount(lab, weights=p[:, i] * p[:, j], minlength=n) / cnt_safe - mean[:, i] * mean[:, j]
            cov[:, i, j] = cov[:, j, i] = m
    evals, evecs = np.linalg.eigh(cov)
    thick = np.sqrt(np.maximum(evals[:, 0], 0))
    thick[cnt < 10] = np.inf  # too few points to call it a plane
    return mean, evecs[:, :, 0], thick


def _merge_fragments(cc: np.ndarray, lab: np.ndarray, pts: np.ndarray, valid: np.ndarray, geo_cut: np.ndarray,
                     cfg: RGBDSegmenterConfig) -> np.ndarray:
    """Merge touching fragments whose shared border is not geometric, when their mean colours
    agree or they lie on one plane (a textured floor or wall cut into cells by its pattern)."""
    n = int(cc.max()) + 1
    if n <= 2:
        return cc
    flat = cc.ravel()
    area = np.bincount(flat, minlength=n).astype(np.float64)
    mean = np.stack([np.bincount(flat, weights=lab[..., c].ravel(), minlength=n) for c in range(3)], 1)
    mean /= np.maximum(area, 1)[:, None]
    centre, normal, thick = _region_planes(cc, pts, valid, n)
    planar = thick < cfg.plane_thickness
    cos_plane = np.cos(np.deg2rad(cfg.plane_angle_deg))
    pairs = []
    geo = []
    for a, b, ga, gb in (
        (cc[:, :-1], cc[:, 1:], geo_cut[:, :-1], geo_cut[:, 1:]),
        (cc[:-1, :], cc[1:, :], geo_cut[:-1, :], geo_cut[1:, :]),
    ):
        m = (a != b) & (a > 0) & (b > 0)
        lo, hi = np.minimum(a[m], b[m]), np.maximum(a[m], b[m])
        pairs.append(lo.astype(np.int64) * n + hi)
        geo.append((ga[m] | gb[m]).astype(np.float64))
    keys = np.concatenate(pairs)
    if keys.size == 0:
        return cc
    g = np.concatenate(geo)
    uk, inv = np.unique(keys, return_inverse=True)
    total = np.bincount(inv)
    geo_frac = np.bincount(inv, weights=g) / total
    ia, ib = uk // n, uk % n
    colour_ok = np.linalg.norm(mean[ia] - mean[ib], axis=1) < cfg.merge_colour
    d = centre[ib] - centre[ia]
    coplanar = (
        planar[ia] & planar[ib]
        & (np.abs((normal[ia] * normal[ib]).sum(1)) > cos_plane)
        & (np.abs((normal[ia] * d).sum(1)) < cfg.plane_offset)
        & (np.abs((normal[ib] * d).sum(1)) < cfg.plane_offset)
    )
    ok = (geo_frac < 0.3) & (colour_ok | coplanar)
    uf = _UnionFind(n)
    for idx in np.nonzero(ok)[0][np.argsort(-total[ok])]:  # long shared borders first
        uf.union(int(ia[idx]), int(ib[idx]))
    roots = np.array([uf.find(i) for i in range(n)])
    roots[0] = 0
    _, dense = np.unique(roots, return_inverse=True)
    return dense.reshape(-1)[flat].reshape(cc.shape).astype(np.int32)
