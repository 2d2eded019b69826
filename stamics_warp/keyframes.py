"""Keyframes and their selection by overlap with the current frame.

Overlap of keyframe k with the current frame = |P_cur ∩ P_k| / |P_cur|: the fraction of sampled
valid-depth pixels of the current frame that, back-projected with the current pose, land inside
keyframe k's image (20 px border, in front of the camera). With a cap on the keyframes held
(``MappingConfig.max_keyframes``), a new keyframe evicts the one it overlaps most.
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


def keyframe_overlaps(
    depth: torch.Tensor,  # [H, W] current frame
    w2c: torch.Tensor,  # [4, 4] current pose
    keyframes: list[Keyframe],
    intrinsics: Intrinsics,
    num_samples: int,
    generator: torch.Generator,
) -> torch.Tensor:
    """Overlap fraction of each keyframe with the current frame. Returns [len(keyframes)]."""
    if not keyframes:
        return torch.zeros(0)
    valid = torch.nonzero(depth > 0)  # [V, 2] (y, x)
    if valid.shape[0] == 0:
        return torch.zeros(len(keyframes))
    pick = torch.randint(0, valid.shape[0], (min(num_samples, valid.shape[0]),), generator=generator)
    pixels = valid[pick.to(valid.device)].flip(1)  # (x, y)
    pts_cam = backproject(depth, intrinsics, pixels)
    c2w = torch.linalg.inv(w2c)
    pts_world = pts_cam @ c2w[:3, :3].T + c2w[:3, 3]  # [M, 3]
    # every keyframe at once: one batched product whatever their number (a loop over them took
    # a few small launches per keyframe, growing with the sequence)
    poses = torch.stack([kf.w2c for kf in keyframes])  # [K, 4, 4]
    p = torch.matmul(pts_world.unsqueeze(0), poses[:, :3, :3].transpose(1, 2)) + poses[:, None, :3, 3]  # [K, M, 3]
    z = p[..., 2]
    zs = z.clamp_min(1e-6)
    K = intrinsics
    u = K.fx * p[..., 0] / zs + K.cx
    v = K.fy * p[..., 1] / zs + K.cy
    inside = (z > 0) & (u >= BORDER_PX) & (u < K.width - BORDER_PX) & (v >= BORDER_PX) & (v < K.height - BORDER_PX)
    return inside.float().mean(dim=1).cpu()  # [K]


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


def keyframe_to_evict(overlaps: torch.Tensor) -> int:
    """Position of the keyframe a new one replaces when the store is full: the one the new
    keyframe's view overlaps most (its view is the most redundant), the oldest among equals
    (keyframes are in time order; with no overlap anywhere, the oldest).

    Args:
        overlaps: [K] the new keyframe's overlap with each held keyframe (``keyframe_overlaps``).
    Raises:
        ValueError: when there is no keyframe to evict.
    """
    if overlaps.numel() == 0:
        raise ValueError("no keyframe to evict")
    return int(torch.argmax(overlaps))  # the first of equal maxima
