"""Keyframes and their selection by overlap with the current frame.

Overlap of keyframe k with the current frame = |P_cur ∩ P_k| / |P_cur|: the fraction of sampled
valid-depth pixels of the current frame that, back-projected with the current pose, land inside
keyframe k's image (20 px border, in front of the camera). With a cap on the keyframes held
(``MappingConfig.max_keyframes``), a new keyframe evicts the one whose view another keyframe
covers best: the share of its sampled points some other keyframe sees.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from stamics_warp.camera import Intrinsics

if TYPE_CHECKING:
    from stamics_warp.semantics.map_semantics import SemanticTarget

BORDER_PX = 20


@dataclass
class Keyframe:
    """A frame kept for mapping.

    Attributes:
        index: frame index in the sequence.
        w2c: [4, 4] estimated world-to-camera.
        rgb: [H, W, 3]; depth: [H, W] (on the map's device).
        target: its semantic target (shared with stamics_warp.semantics.map_semantics, which
            replaces it with S_updated when the frame's window closes), or None.
    """

    index: int
    w2c: torch.Tensor
    rgb: torch.Tensor
    depth: torch.Tensor
    target: SemanticTarget | None = None


def backproject(depth: torch.Tensor, intrinsics: Intrinsics, pixels: torch.Tensor) -> torch.Tensor:
    """Camera-space points of ``pixels`` [M, 2] (x, y integer) of ``depth`` [H, W]. Returns [M, 3]."""
    K = intrinsics
    z = depth[pixels[:, 1], pixels[:, 0]]
    x = (pixels[:, 0].to(depth.dtype) - K.cx) * z / K.fx
    y = (pixels[:, 1].to(depth.dtype) - K.cy) * z / K.fy
    return torch.stack([x, y, z], dim=1)


def sample_points(depth: torch.Tensor, w2c: torch.Tensor, intrinsics: Intrinsics, num_samples: int,
                  generator: torch.Generator) -> torch.Tensor:
    """World points of ``num_samples`` valid-depth pixels of a frame drawn with ``generator``
    (all of them where there are fewer). Returns [M, 3] on the depth's device (M = 0: no depth)."""
    valid = torch.nonzero(depth > 0)  # [V, 2] (y, x)
    if valid.shape[0] == 0:
        return torch.zeros(0, 3, device=depth.device, dtype=depth.dtype)
    pick = torch.randint(0, valid.shape[0], (min(num_samples, valid.shape[0]),), generator=generator)
    pixels = valid[pick.to(valid.device)].flip(1)  # (x, y)
    c2w = torch.linalg.inv(w2c)
    return backproject(depth, intrinsics, pixels) @ c2w[:3, :3].T + c2w[:3, 3]


def share_in_views(points: torch.Tensor, poses: torch.Tensor, intrinsics: Intrinsics) -> torch.Tensor:
    """The share of ``points`` [M, 3] (world) that each camera of ``poses`` [K, 4, 4]
    (world-to-camera) sees BORDER_PX inside its image and in front of it. Returns [K] (0 for no points).

    All cameras at once, one batched product whatever their number."""
    if points.shape[0] == 0:
        return torch.zeros(poses.shape[0], device=poses.device)
    p = torch.matmul(points.unsqueeze(0), poses[:, :3, :3].transpose(1, 2)) + poses[:, None, :3, 3]  # [K, M, 3]
    z = p[..., 2]
    zs = z.clamp_min(1e-6)
    K = intrinsics
    u = K.fx * p[..., 0] / zs + K.cx
    v = K.fy * p[..., 1] / zs + K.cy
    inside = (z > 0) & (u >= BORDER_PX) & (u < K.width - BORDER_PX) & (v >= BORDER_PX) & (v < K.height - BORDER_PX)
    return inside.float().mean(dim=1)


def keyframe_overlaps(
    depth: torch.Tensor,  # [H, W] current frame
    w2c: torch.Tensor,  # [4, 4] current pose
    keyframes: list[Keyframe],
    intrinsics: Intrinsics,
    num_samples: int,
    generator: torch.Generator,
) -> torch.Tensor:
    """Overlap fraction of each keyframe with the current frame. Returns [len(keyframes)], on the host."""
    if not keyframes:
        return torch.zeros(0)
    points = sample_points(depth, w2c, intrinsics, num_samples, generator)
    return share_in_views(points, torch.stack([kf.w2c for kf in keyframes]), intrinsics).cpu()


def select_keyframes(overlaps: torch.Tensor, window: int) -> list[int]:
    """Positions of the best-overlapping keyframes (overlap > 0), at most ``window - 2`` of them,
    plus the most recent keyframe: the current frame fills the window's last place."""
    if overlaps.numel() == 0:
        return []
    order = torch.argsort(overlaps, descending=True).tolist()
    chosen = [i for i in order if overlaps[i] > 0][: max(window - 2, 0)]
    last = overlaps.numel() - 1
    if last not in chosen:
        chosen.append(last)
    return chosen


def keyframe_points(kf: Keyframe, intrinsics: Intrinsics, num_samples: int) -> torch.Tensor:
    """The world points a keyframe's view is judged by when the store is full: ``num_samples``
    of its valid-depth pixels, drawn from a generator seeded with its frame index (the same
    points again when a run resumes). Returns [M, 3]."""
    return sample_points(kf.depth, kf.w2c, intrinsics, num_samples, torch.Generator().manual_seed(kf.index))


def keyframe_to_evict(points: list[torch.Tensor], poses: torch.Tensor, intrinsics: Intrinsics) -> int:
    """Position of the keyframe to drop when the store is one over its cap: the one whose view
    another keyframe covers best (the most redundant), the oldest among equals; never the newest.

    Args:
        points: per keyframe, in time order, the points its view is judged by ([M_k, 3],
            ``keyframe_points``); the last is the new keyframe.
        poses: [K, 4, 4] their world-to-camera poses.
    Returns:
        a position in 0..K-2.
    Raises:
        ValueError: with fewer than two keyframes, or points and poses of different counts.
    """
    if len(points) < 2 or poses.shape[0] != len(points):
        raise ValueError(f"need two keyframes or more and a pose for each, got {len(points)} point sets and "
                         f"{poses.shape[0]} poses")
    covered = []
    for k, pts in enumerate(points[:-1]):
        shares = share_in_views(pts, poses, intrinsics)  # [K]: how much of k each keyframe sees
        shares[k] = -1.0  # not itself
        covered.append(shares.max())
    return int(torch.argmax(torch.stack(covered)))  # the first of equal maxima
