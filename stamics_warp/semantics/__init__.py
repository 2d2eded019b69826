"""Semantic front end: 2D masks, per-mask latent features, and the temporal consistency graph.

    from stamics_warp.semantics import SemanticFrontEnd, SemanticsConfig
    fe = SemanticFrontEnd(SemanticsConfig())        # weight-free RGB-D segmenter + handcrafted features
    sem = fe.process(frame)                         # FrameSemantics with per-frame labels
    for upd in fe.pop_updated(): ...                # S_updated of every frame of a closed window
    for upd in fe.flush(): ...                      # the last, partial window

Network backends (SAM, SAM2, CLIP/OpenCLIP) live in :mod:`stamics_warp.semantics.backends` and
import their packages only when chosen. See docs/semantics.md.
"""
from importlib import import_module

# Exported names and the submodule that defines each; imported on first use (PEP 562), so that
# importing one submodule (a text query's vocabulary) does not pull in torch.
_EXPORTS = {
    "EdgeMode": "config", "EncoderKind": "config", "HandcraftedEncoderConfig": "config",
    "RGBDSegmenterConfig": "config", "SegmenterKind": "config", "SemanticsConfig": "config",
    "ConsistencyResult": "consistency", "update_labels": "consistency",
    "SemanticFrontEnd": "frontend",
    "FrameSemantics": "masks",
    "SegmentationMetrics": "metrics", "evaluate_sequence": "metrics",
    "InstanceTracker": "tracker", "WindowUpdate": "tracker",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(import_module(f"stamics_warp.semantics.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'stamics_warp.semantics' has no attribute {name!r}")
