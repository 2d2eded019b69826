"""The semantic front end: frame -> masks -> features -> persistent instance ids.

    fe = SemanticFrontEnd(SemanticsConfig())
    for frame in dataset:
        sem = fe.process(frame)          # per-frame labels, available at once
        for upd in fe.pop_updated():     # S_updated of every frame of a window that just closed
            ...                          # upd.instance_map is the training target of that frame
    for upd in fe.flush():               # the last, partial window
        ...
"""
from __future__ import annotations

import time
import warnings
from collections.abc import Iterable, Iterator
from contextlib import contextmanager

import numpy as np
import torch

from stamics_warp.data.frame import Frame
from stamics_warp.semantics.config import SemanticsConfig
from stamics_warp.semantics.features import Encoder, build_encoder
from stamics_warp.semantics.masks import (
    FrameSemantics,
    mask_index_map,
    mask_overlaps,
    paint_from_index,
    validate_masks,
)
from stamics_warp.semantics.segmenters import Segmenter, build_segmenter
from stamics_warp.semantics.tracker import InstanceTracker, WindowUpdate


class SemanticFrontEnd:
    """Runs segmenter, encoder and the instance tracker frame by frame.

    Args:
        cfg: the semantics config.
        segmenter: overrides the segmenter the config names (any object with ``segment``).
        encoder: overrides the encoder the config names (any object with ``encode``).
        classifier: classifies the masks of every ``naming.every``-th frame (``classify(frame,
            masks) -> [M, K]`` probabilities, semantics.naming.build_classifier); None: no class
            probabilities.
    """

    def __init__(self, cfg: SemanticsConfig | None = None, segmenter: Segmenter | None = None,
                 encoder: Encoder | None = None, classifier=None) -> None:
        self.cfg = cfg or SemanticsConfig()
        self.segmenter = segmenter if segmenter is not None else build_segmenter(self.cfg)
        self.encoder = encoder if encoder is not None else build_encoder(self.cfg)
        self.classifier = classifier
        self.tracker = InstanceTracker(self.cfg)
        self._pending: dict[int, FrameSemantics] = {}
        self._index: dict[int, np.ndarray] = {}  # [H, W] winning mask per pixel of each pending frame
        self._ready: list[FrameSemantics] = []
        self.timings: dict[str, float] = {"segment": 0.0, "encode": 0.0, "track": 0.0}  # encode includes classify
        self.frames_seen = 0

    def segment(self, frame: Frame) -> torch.Tensor:
        """The frame's masks alone ([M, H, W] bool, checked; tiny ones dropped with a warning).

        Needs no pose and touches no state: the SLAM loop runs it beside tracking and hands the
        masks to :meth:`process`.
        """
        _check_frame(frame)
        h, w = frame.depth.shape
        return validate_masks(self.segmenter.segment(frame), h, w, frame.index, self.cfg.min_mask_area)

    def process(self, frame: Frame, c2w: np.ndarray | None = None, map_ids: np.ndarray | None = None,
                masks: torch.Tensor | None = None) -> FrameSemantics:
        """Masks, features and per-frame labels of one frame.

        Args:
            frame: an RGB-D frame.
            c2w: [4, 4] camera pose for pose-aware features (the SLAM's estimate); default
                frame.c2w.
            map_ids: [H, W] int instance ids the 3D map shows in this frame (0 = none), a
                prior of the association (InstanceTracker.label_frame's ``prior``).
            masks: the frame's masks from :meth:`segment`, when already made.
        Returns:
            FrameSemantics with ``updated`` False (per-frame labels). The window's S_updated
            comes later through :meth:`pop_updated` / :meth:`flush`.
        """
        with torch_threads(self.cfg.num_threads):
            return self._process(frame, c2w, map_ids, masks)

    def _process(self, frame: Frame, c2w: np.ndarray | None, map_ids: np.ndarray | None,
                 masks: torch.Tensor | None) -> FrameSemantics:
        t0 = time.perf_counter()
        if masks is None:
            masks = self.segment(frame)
        else:
            _check_frame(frame)
        t1 = time.perf_counter()
        if masks.shape[0] == 0:
            warnings.warn(f"frame {frame.index}: the segmenter found no mask", stacklevel=3)
        feats = self.encoder.encode(frame, masks, c2w).detach().cpu().float()
        if feats.ndim != 2 or feats.shape[0] != masks.shape[0]:
            raise ValueError(
                f"frame {frame.index}: encoder returned features of shape {tuple(feats.shape)} "
                f"for {masks.shape[0]} masks"
            )
        bad = ~torch.isfinite(feats).all(1) | (feats.norm(dim=1) < 1e-6)
        if bool(bad.any()):
            warnings.warn(
                f"frame {frame.index}: dropped {int(bad.sum())} mask(s) whose feature is NaN/inf or zero",
                stacklevel=2,
            )
            masks, feats = masks[~bad], feats[~bad]
        feats = feats / feats.norm(dim=1, keepdim=True).clamp(min=1e-12)
        probs = None
        if self.classifier is not None and self.frames_seen % self.cfg.naming.every == 0:
            probs = self.classifier.classify(frame, masks).detach().cpu().float()
        index = mask_index_map(masks)
        prior = mask_overlaps(index, masks.shape[0], map_ids) if map_ids is not None and masks.shape[0] else None
        t2 = time.perf_counter()
        labels = self.tracker.label_frame(feats, frame.index, prior)
        t3 = time.perf_counter()
        self.timings["segment"] += t1 - t0
        self.timings["encode"] += t2 - t1
        self.timings["track"] += t3 - t2
        self.frames_seen += 1
        sem = FrameSemantics(
            frame_index=frame.index,
            masks=masks,
            features=feats,
            labels=labels,
            instance_map=paint_from_index(index, labels),
            updated=False,
            scores=torch.full((labels.numel(),), torch.nan),
            class_probs=probs,
        )
        self._pending[frame.index] = sem
        self._index[frame.index] = index
        self._collect(self.tracker.pop_updates())
        return sem

    def pop_updated(self) -> list[FrameSemantics]:
        """S_updated of the frames whose window closed since the last call, in frame order."""
        out, self._ready = self._ready, []
        return out

    def flush(self) -> list[FrameSemantics]:
        """Close the last (partial) window; returns every S_updated not yet popped."""
        with torch_threads(self.cfg.num_threads):
            self._collect(self.tracker.flush())
        return self.pop_updated()

    def run(self, frames: Iterable[Frame]) -> tuple[list[FrameSemantics], list[FrameSemantics]]:
        """Whole sequence. Returns (per-frame results, updated results), both in frame order."""
        per_frame: list[FrameSemantics] = []
        updated: list[FrameSemantics] = []
        for frame in frames:
            per_frame.append(self.process(frame))
            updated.extend(self.pop_updated())
        updated.extend(self.flush())
        return per_frame, updated

    def pop_merges(self) -> dict[int, int]:
        """Instance ids the consistency graph merged into others (src -> dst) since the last call."""
        return self.tracker.pop_merges()

    def state_dict(self) -> dict:
        """The front end's state between frames (tensors, numbers and lists only): the tracker's
        memory bank, open window and id counter, the masks of the frames waiting for their
        window's update (as index maps), timings. Pop the ready results first."""
        if self._ready:
            raise RuntimeError("pop the front end's updated frames before saving its state")
        pending = []
        for i, sem in self._pending.items():
            pending.append({"frame_index": i, "index": torch.from_numpy(self._index[i].astype(np.int16 if sem.masks.shape[0] < 2**15 else np.int32)),
                            "num_masks": int(sem.masks.shape[0]), "features": sem.features, "labels": sem.labels})
        return {"tracker": self.tracker.state_dict(), "pending": pending, "timings": dict(self.timings),
                "frames_seen": self.frames_seen}

    def load_state_dict(self, state: dict) -> None:
        self.tracker.load_state_dict(state["tracker"])
        self._pending, self._index, self._ready = {}, {}, []
        for d in state["pending"]:
            i = int(d["frame_index"])
            index = d["index"].numpy().astype(np.int32)
            masks = torch.from_numpy(index[None] == np.arange(int(d["num_masks"]))[:, None, None])
            labels = d["labels"].long()
            self._index[i] = index
            self._pending[i] = FrameSemantics(frame_index=i, masks=masks, features=d["features"].float(), labels=labels,
                                              instance_map=paint_from_index(index, labels), updated=False,
                                              scores=torch.full((labels.numel(),), torch.nan))
        self.timings = {k: float(v) for k, v in state["timings"].items()}
        self.frames_seen = int(state["frames_seen"])

    def _collect(self, updates: list[WindowUpdate]) -> None:
        for upd in updates:
            sem = self._pending.pop(upd.frame_index)
            index = self._index.pop(upd.frame_index)
            self._ready.append(
                FrameSemantics(
                    frame_index=sem.frame_index,
                    masks=sem.masks,
                    features=sem.features,
                    labels=upd.labels,
                    instance_map=paint_from_index(index, upd.labels),
                    updated=True,
                    scores=upd.scores,
                )
            )


@contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run a block with ``n`` torch CPU threads (None: unchanged), restoring the setting after.

    The front end's tensors are small; on a busy CPU, torch's thread pool spinning for them was
    measured 20x slower than one thread (171 vs 8 ms per frame for the features).
    """
    if n is None or torch.get_num_threads() == n:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _check_frame(frame: Frame) -> None:
    if frame.rgb.ndim != 3 or frame.rgb.shape[2] != 3:
        raise ValueError(f"frame {frame.index}: rgb must be [H, W, 3], got {frame.rgb.shape}")
    if frame.depth.shape != frame.rgb.shape[:2]:
        raise ValueError(f"frame {frame.index}: depth {frame.depth.shape} does not match rgb {frame.rgb.shape[:2]}")
    intr = frame.intrinsics
    if (intr.height, intr.width) != frame.depth.shape:
        raise ValueError(
            f"frame {frame.index}: intrinsics are {intr.width}x{intr.height} but the images are "
            f"{frame.depth.shape[1]}x{frame.depth.shape[0]}"
        )
