"""Mask sets: validation, instance maps and the per-frame result type."""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class FrameSemantics:
    """What the front end knows about one frame.

    Attributes:
        frame_index: the frame's index.
        masks: [M, H, W] bool masks (M may be 0).
        features: [M, D] float32 unit features of the masks.
        labels: [M] int64 instance id of every mask (> 0).
        instance_map: [H, W] int32 per-pixel instance id, 0 = no mask. With ``updated`` False these
            are the per-frame labels; with True the consistency-graph labels S_updated.
        updated: whether ``labels`` went through the window's consistency update.
        scores: [M] float32 consistency scores (NaN: no neighbour or not yet updated).
        class_probs: [M, K] ImageNet class probabilities of the masks' crops, on the frames the
            front end classifies (semantics.naming), else None.
    """

    frame_index: int
    masks: torch.Tensor
    features: torch.Tensor
    labels: torch.Tensor
    instance_map: np.ndarray
    updated: bool = False
    scores: torch.Tensor | None = None
    class_probs: torch.Tensor | None = None


def validate_masks(masks: torch.Tensor | np.ndarray, height: int, width: int, frame_index: int, min_area: int = 1) -> torch.Tensor:
    """Check a mask stack and drop empty/tiny masks with a warning naming the frame.

    Args:
        masks: [M, H, W] bool-like.
        height, width: the frame's size.
        frame_index: for messages.
        min_area: masks with fewer pixels are dropped.
    Returns:
        [M', H, W] bool tensor.
    """
    m = torch.as_tensor(masks)
    if m.ndim != 3:
        raise ValueError(f"frame {frame_index}: masks must be [M, H, W], got shape {tuple(m.shape)}")
    if tuple(m.shape[1:]) != (height, width):
        raise ValueError(
            f"frame {frame_index}: masks are {m.shape[2]}x{m.shape[1]} but the frame is {width}x{height}"
        )
    m = m.bool()
    if m.shape[0] == 0:
        return m
    area = m.flatten(1).sum(1)
    keep = area >= max(min_area, 1)
    if not bool(keep.all()):
        n_empty = int((area == 0).sum())
        n_small = int((~keep).sum()) - n_empty
        warnings.warn(
            f"frame {frame_index}: dropped {n_empty} empty and {n_small} masks under {min_area} px",
            stacklevel=2,
        )
        m = m[keep]
    return m


def mask_index_map(masks: torch.Tensor) -> np.ndarray:
    """Which mask each pixel shows: a smaller mask wins where masks overlap.

    Args:
        masks: [M, H, W] bool.
    Returns:
        [H, W] int32 index into ``masks``, -1 where no mask covers the pixel.
    """
    h, w = masks.shape[1:]
    out = np.full((h, w), -1, dtype=np.int32)
    if masks.shape[0] == 0:
        return out
    area = masks.flatten(1).sum(1)
    order = torch.argsort(area, descending=True, stable=True)  # paint large first so small ones stay visible
    m = masks[order].cpu().numpy()
    for mi, k in zip(m, order.tolist()):
        out[mi] = k
    return out


def paint_instance_map(masks: torch.Tensor, labels: torch.Tensor) -> np.ndarray:
    """Per-pixel ids from possibly overlapping masks; a smaller mask wins where they overlap.

    Args:
        masks: [M, H, W] bool.
        labels: [M] int ids.
    Returns:
        [H, W] int32, 0 where no mask.
    """
    return paint_from_index(mask_index_map(masks), labels)


def paint_from_index(index_map: np.ndarray, labels: torch.Tensor) -> np.ndarray:
    """[H, W] int32 ids of an index map (:func:`mask_index_map`) given each mask's label [M]."""
    lut = np.concatenate([[0], labels.cpu().numpy().astype(np.int32)]).astype(np.int32)
    return lut[index_map + 1]


def mask_overlaps(index_map: np.ndarray, num_masks: int, ids: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Share of each mask's pixels on each id of an id image (the map's prior for the tracker).

    Args:
        index_map: [H, W] int32 winning mask per pixel (-1 none), :func:`mask_index_map`.
        num_masks: M.
        ids: [H, W] int ids shown there (0 = none, ignored as an id but counted in the area).
    Returns:
        ids [K] int64 (the non-zero ids present) and overlap [M, K] float32 in [0, 1].
    """
    if ids.shape != index_map.shape:
        raise ValueError(f"id image {ids.shape} and masks {index_map.shape} differ in size")
    uniq, slot = np.unique(np.asarray(ids).astype(np.int64), return_inverse=True)
    slot = slot.reshape(index_map.shape)
    covered = index_map >= 0
    counts = np.bincount(index_map[covered].astype(np.int64) * uniq.size + slot[covered],
                         minlength=num_masks * uniq.size).reshape(num_masks, uniq.size)
    area = np.maximum(counts.sum(1, keepdims=True), 1)
    keep = uniq != 0
    return torch.from_numpy(uniq[keep]), torch.from_numpy((counts[:, keep] / area).astype(np.float32))


def masks_from_instance_map(ids: np.ndarray, min_area: int = 1) -> tuple[torch.Tensor, np.ndarray]:
    """One mask per non-zero id of an instance map.

    Args:
        ids: [H, W] int.
        min_area: ids covering fewer pixels are skipped.
    Returns:
        masks [M, H, W] bool and the ids [M] they came from.
    """
    ids = np.asarray(ids)
    uniq, counts = np.unique(ids[ids != 0], return_counts=True)
    uniq = uniq[counts >= min_area]
    if uniq.size == 0:
        return torch.zeros((0,) + ids.shape, dtype=torch.bool), uniq
    masks = torch.from_numpy(ids[None] == uniq[:, None, None])
    return masks, uniq
