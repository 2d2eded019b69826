"""Weight-free region features for the consistency graph.

A feature is the concatenation of unit blocks, each scaled by sqrt(weight) (weights summing to
1), so the cosine of two features is the weighted mean of the blocks' cosines:

- colour: the square root of a soft CIE Lab histogram (a*b* chroma 2D, L* 1D) of the region;
  the dot product of two such vectors is the Bhattacharyya coefficient of the histograms.
  Chroma is kept apart from lightness because shading changes lightness between viewpoints.
- shape: the metric 3D extent of the region (sorted standard deviations of its back-projected
  points, log-metres, clipped at 1 cm and 0.5 m so walls and floors saturate instead of
  changing with the part in view), through random Fourier features of a Gaussian kernel.
- position (needs the camera pose): where the region is in the world, through random Fourier
  features of a Gaussian kernel of width ``position_sigma``. Compact regions use their centroid;
  large flat regions (walls, floors) the foot of their plane from the world origin, which does not
  move with the part in view; in between, both (weights ramped with flatness and size, so a
  wall sliver growing into view changes its feature smoothly). This is what keeps two
  look-alike objects apart.

The random Fourier features use paired cos/sin of fixed random frequencies, so each block has
exactly unit norm and the dot product is an unbiased estimate of the kernel.
"""
from __future__ import annotations

import warnings
from typing import Protocol

import cv2
import numpy as np
import torch

from stamics_warp.data.frame import Frame
from stamics_warp.semantics.config import (
    EncoderKind,
    HandcraftedEncoderConfig,
    SemanticsConfig,
)
from stamics_warp.semantics.geometry import backproject

_AB_RANGE = 64.0  # a*, b* histogram covers [-64, 64]; beyond is clipped into the edge bins
_FLAT_STD = (0.015, 0.03)  # metres: smallest std below the first = flat, above the second = not
_LARGE_STD = (0.15, 0.4)  # metres: largest std below the first = compact, above the second = large
_CLIP = (0.01, 0.5)


def _soft_bins(x: np.ndarray, lo: float, hi: float, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear (tent) assignment of values to n bins. Returns lower bin, upper bin, upper weight."""
    pos = np.clip((x - lo) / (hi - lo) * (n - 1), 0, n - 1)
    i0 = np.floor(pos).astype(np.int64)
    i1 = np.minimum(i0 + 1, n - 1)
    return i0, i1, (pos - i0).astype(np.float32)


class Encoder(Protocol):
    """Turns each mask of a frame into an L2-normalised latent feature."""

    def encode(self, frame: Frame, masks: torch.Tensor, c2w: np.ndarray | None = None) -> torch.Tensor:
        """Args: frame; masks [M, H, W] bool; c2w optional [4, 4] pose. Returns: [M, D] unit features."""
        ...


def build_encoder(cfg: SemanticsConfig) -> Encoder:
    """The encoder the config names; network backends are imported only when chosen."""
    if cfg.encoder == EncoderKind.HANDCRAFTED:
        return HandcraftedEncoder(cfg.handcrafted, use_pose=cfg.use_pose)
    if cfg.encoder == EncoderKind.EFFICIENTNET:
        from stamics_warp.semantics.backends.efficientnet import EfficientNetEncoder

        return EfficientNetEncoder.from_config(cfg)
    from stamics_warp.semantics.backends.clip import ClipEncoder

    return ClipEncoder.from_config(cfg)


class RandomFourierFeatures:
    """Unit-norm embedding z(x) with z(x).z(y) ~ exp(-|x - y|^2 / (2 sigma^2)).

    Args:
        in_dim: input dimension.
        out_dim: output width (even).
        sigma: kernel width, in the input's units.
        seed: frequency seed.
    """

    def __init__(self, in_dim: int, out_dim: int, sigma: float, seed: int) -> None:
        if out_dim % 2:
            raise ValueError(f"random Fourier feature width must be even, got {out_dim}")
        g = torch.Generator().manual_seed(seed)
        self.freq = torch.randn(in_dim, out_dim // 2, generator=g, dtype=torch.float64) / sigma
        self.scale = (2.0 / out_dim) ** 0.5

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Args: x [N, in_dim]. Returns: [N, out_dim] float32 unit vectors."""
        proj = x.double() @ self.freq
        return (torch.cat([proj.cos(), proj.sin()], dim=1) * self.scale).float()


class HandcraftedEncoder:
    """Colour / shape / position feature of each mask (see the module docstring)."""

    def __init__(self, cfg: HandcraftedEncoderConfig | None = None, use_pose: bool = True) -> None:
        self.cfg = cfg or HandcraftedEncoderConfig()
        self.use_pose = use_pose
        c = self.cfg
        wsum = c.colour_weight + c.shape_weight + c.position_weight
        if wsum <= 0 or min(c.colour_weight, c.shape_weight, c.position_weight) < 0:
            raise ValueError(f"handcrafted feature weights must be >= 0 with a positive sum, got {c}")
        self.weights = np.array([c.colour_weight, c.shape_weight, c.position_weight]) / wsum
        self.shape_rff = RandomFourierFeatures(3, c.rff_dim, c.shape_sigma, c.seed)
        self.pos_rff = RandomFourierFeatures(3, c.rff_dim, c.position_sigma, c.seed + 1)
        self._warned_pose = False

    @property
    def dim(self) -> int:
        b = self.cfg.colour_bins
        return b * b + b + 3 * self.cfg.rff_dim

    def encode(self, frame: Frame, masks: torch.Tensor, c2w: np.ndarray | None = None) -> torch.Tensor:
        """Features of a frame's masks.

        Args:
            frame: the frame (rgb, depth, intrinsics; c2w used when ``c2w`` is None).
            masks: [M, H, W] bool.
            c2w: [4, 4] camera pose to use for the position block (the SLAM's estimate);
                defaults to frame.c2w.
        Returns:
            [M, D] float32 unit features.
        """
        m = masks.shape[0]
        if m == 0:
            return torch.zeros((0, self.dim))
        cfg = self.cfg
        H, W = frame.depth.shape
        # a regular pixel subsample of about 160 px across: features are statistics
        step = max(1, int(round(W / 160)))
        sub = masks[:, ::step, ::step].reshape(m, -1).float()  # [M, P]
        if step > 1 and bool((sub.sum(1) == 0).any()):
            # a mask smaller than the sampling grid: use the grid cells it touches
            pooled = torch.nn.functional.max_pool2d(masks[:, None].float(), step, step, ceil_mode=True)
            pooled = pooled[:, 0, : (H + step - 1) // step, : (W + step - 1) // step].reshape(m, -1)
            empty = sub.sum(1) == 0
            sub[empty] = pooled[empty]
        rgb = np.ascontiguousarray(frame.rgb[::step, ::step]).astype(np.float32)
        lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2Lab).reshape(-1, 3)
        p = lab.shape[0]
        b = cfg.colour_bins

        # soft a*b* and L* histograms as a sparse pixel->bin matrix, reduced by one matmul
        a0, a1, aw = _soft_bins(lab[:, 1], -_AB_RANGE, _AB_RANGE, b)
        b0, b1, bw = _soft_bins(lab[:, 2], -_AB_RANGE, _AB_RANGE, b)
        l0, l1, lw = _soft_bins(lab[:, 0], 0.0, 100.0, b)
        cols = np.stack([a0 * b + b0, a0 * b + b1, a1 * b + b0, a1 * b + b1, b * b + l0, b * b + l1])
        vals = np.stack([(1 - aw) * (1 - bw), (1 - aw) * bw, aw * (1 - bw), aw * bw, 1 - lw, lw]).astype(np.float32)
        nb = b * b + b
        # dense pixel->bin matrix via bincount (duplicate (pixel, bin) pairs at clipped edges add up)
        binmat = np.bincount((np.arange(p)[None, :] * nb + cols).ravel(), weights=vals.ravel(), minlength=p * nb)
        hist = sub @ torch.from_numpy(binmat.reshape(p, nb).astype(np.float32))  # [M, nb]
        ab = hist[:, : b * b]
        ll = hist[:, b * b:]
        ab = (ab / ab.sum(1, keepdim=True).clamp(min=1e-12)).sqrt()
        ll = (ll / ll.sum(1, keepdim=True).clamp(min=1e-12)).sqrt()
        colour = torch.cat([ab * 0.8 ** 0.5, ll * 0.2 ** 0.5], 1)  # unit norm

        # 3D statistics of each region from depth
        intr = frame.intrinsics
        depth = frame.depth[::step, ::step].astype(np.float32)
        sub_intr = intr.scaled(depth.shape[1], depth.shape[0]) if step > 1 else intr
        pts = torch.from_numpy(backproject(depth, sub_intr).reshape(-1, 3))
        valid = torch.from_numpy((np.isfinite(depth) & (depth > 0)).reshape(-1))
        # centre on the frame's mean point so float32 second moments keep their precision
        origin = pts[valid].mean(0) if bool(valid.any()) else torch.zeros(3)
        pc = (pts - origin) * valid[:, None]
        wv = sub * valid[None].float()  # [M, P]
        cnt = wv.sum(1)
        has3d = cnt >= 8
        pair = torch.stack([pc[:, i] * pc[:, j] for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))], 1)
        mom = torch.cat([pc, pair], 1)  # [P, 9]
        acc = (wv @ mom).double() / cnt.clamp(min=1).double()[:, None]  # [M, 9]
        mean_c = acc[:, :3]
        second = acc[:, [3, 4, 5, 4, 6, 7, 5, 7, 8]].reshape(m, 3, 3)
        cov = second - mean_c[:, :, None] * mean_c[:, None, :]
        mean = mean_c + origin.double()
        evals, evecs = torch.linalg.eigh(cov + 1e-12 * torch.eye(3, dtype=cov.dtype))
        std = evals.clamp(min=0).sqrt()  # ascending
        shape = self.shape_rff(torch.log(std.clamp(*_CLIP)))

        pose = c2w if c2w is not None else frame.c2w
        pos_block = torch.zeros((m, 2 * self.cfg.rff_dim))
        use_pos = self.use_pose and self.weights[2] > 0
        if use_pos and pose is None:
            if not self._warned_pose:
                warnings.warn(
                    f"frame {frame.index}: no camera pose, the handcrafted feature drops its position block",
                    stacklevel=2,
                )
                self._warned_pose = True
            use_pos = False
        if use_pos:
            T = torch.as_tensor(np.asarray(pose, dtype=np.float64))
            R, t = T[:3, :3], T[:3, 3]
            centre = mean @ R.T + t
            normal_w = evecs[:, :, 0] @ R.T  # smallest-variance axis = plane normal
            foot = normal_w * (normal_w * centre).sum(1, keepdim=True)  # plane point nearest the origin
            # how much a region is a large flat surface, ramped so the feature changes smoothly as
            # a wall sliver grows into view
            flat = ((_FLAT_STD[1] - std[:, 0]) / (_FLAT_STD[1] - _FLAT_STD[0])).clamp(0, 1)
            large = ((std[:, 2] - _LARGE_STD[0]) / (_LARGE_STD[1] - _LARGE_STD[0])).clamp(0, 1)
            alpha = (flat * large).float()[:, None]
            pos_block = torch.cat([(1 - alpha).sqrt() * self.pos_rff(centre), alpha.sqrt() * self.pos_rff(foot)], 1)

        w = torch.tensor(self.weights, dtype=torch.float32)
        geo_ok = has3d.float()[:, None]
        blocks = [colour * w[0].sqrt(), shape * w[1].sqrt() * geo_ok, pos_block * w[2].sqrt() * geo_ok]
        feat = torch.cat(blocks, 1)
        # a region without depth (or pose) loses those blocks: renormalise what is left
        return feat / feat.norm(dim=1, keepdim=True).clamp(min=1e-12)
