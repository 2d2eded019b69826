"""Semantic front end: 2D masks, per-mask latent features, and the temporal consistency graph.

    from stamics_warp.semantics import SemanticFrontEnd, SemanticsConfig
    fe = SemanticFrontEnd(SemanticsConfig())        # weight-free RGB-D segmenter + handcrafted features
    sem = fe.process(frame)                         # FrameSemantics with per-frame labels
    for upd in fe.pop_updated(): ...                # S_updated of every frame of a closed window
    for upd in fe.flush(): ...                      # the last, partial window

Network backends (SAM, SAM2, CLIP/OpenCLIP) live in :mod:`stamics_warp.semantics.backends` and
import their packages only when chosen. See docs/semantics.md.
"""
from stamics_warp.semantics.config import (
    EdgeMode,
    EncoderKind,
    HandcraftedEncoderConfig,
    RGBDSegmenterConfig,
    SegmenterKind,
    SemanticsConfig,
)
from stamics_warp.semantics.consistency import ConsistencyResult, update_labels
from stamics_warp.semantics.frontend import SemanticFrontEnd
from stamics_warp.semantics.masks import FrameSemantics
from stamics_warp.semantics.metrics import SegmentationMetrics, evaluate_sequence
from stamics_warp.semantics.tracker import InstanceTracker, WindowUpdate

__all__ = [
    "ConsistencyResult",
    "EdgeMode",
    "EncoderKind",
    "FrameSemantics",
    "HandcraftedEncoderConfig",
    "InstanceTracker",
    "RGBDSegmenterConfig",
    "SegmentationMetrics",
    "SegmenterKind",
    "SemanticFrontEnd",
    "SemanticsConfig",
    "WindowUpdate",
    "evaluate_sequence",
    "update_labels",
]
