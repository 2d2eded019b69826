"""The segmenter interface, the ground-truth segmenter and the factory."""
from __future__ import annotations

from typing import Protocol

import torch

from stamics_warp.data.frame import Frame
from stamics_warp.semantics.config import SegmenterKind, SemanticsConfig
from stamics_warp.semantics.masks import masks_from_instance_map


class Segmenter(Protocol):
    """Turns a frame into 2D masks."""

    def segment(self, frame: Frame) -> torch.Tensor:
        """Args: frame. Returns: [M, H, W] bool masks (may overlap, M may be 0)."""
        ...


class GTSegmenter:
    """The dataset's own instance masks (Frame.instance_ids), one mask per non-zero id.

    Measures the consistency machinery apart from segmentation quality. The dataset's ids are
    NOT passed on: the front end assigns its own ids, as with any other segmenter.
    """

    def __init__(self, min_area: int = 1) -> None:
        self.min_area = min_area

    def segment(self, frame: Frame) -> torch.Tensor:
        if frame.instance_ids is None:
            raise ValueError(
                f"frame {frame.index}: segmenter 'gt' needs instance ids, but this dataset has none "
                "(use segmenter: rgbd, sam or sam2)"
            )
        masks, _ = masks_from_instance_map(frame.instance_ids, self.min_area)
        return masks


def build_segmenter(cfg: SemanticsConfig) -> Segmenter:
    """The segmenter the config names; network backends are imported only when chosen."""
    if cfg.segmenter == SegmenterKind.RGBD:
        from stamics_warp.semantics.segment_rgbd import RGBDSegmenter

        return RGBDSegmenter(cfg.rgbd)
    if cfg.segmenter == SegmenterKind.GT:
        return GTSegmenter(cfg.min_mask_area)
    if cfg.segmenter == SegmenterKind.SAM:
        from stamics_warp.semantics.backends.sam import SamSegmenter

        return SamSegmenter.from_config(cfg)
    from stamics_warp.semantics.backends.sam import Sam2Segmenter

    return Sam2Segmenter.from_config(cfg)
