"""The evaluation's semantic accumulator: exact figures from compact id images, and only the
strip's colour images held (a long run's evaluation keeps 2000 frames of ids)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from stamics_warp.outputs import STRIP_FRAMES, SemanticAccumulator, strip_columns
from stamics_warp.semantics.codes import InstanceCodes
from stamics_warp.semantics.map_semantics import compact_ids


@pytest.mark.parametrize("lo, hi, dtype", [(0, 65535, np.uint16), (-1, 5, np.int32), (0, 70000, np.int32),
                                           (0, 2**40, np.int64)])
def test_compact_ids_keep_every_value_in_the_smallest_type(lo, hi, dtype):
    ids = np.array([[lo, hi], [0, 1]], dtype=np.int64)
    small = compact_ids(ids)
    assert small.dtype == dtype
    assert np.array_equal(small.astype(np.int64), ids)
    assert compact_ids(np.zeros((0, 3), np.int64)).shape == (0, 3)


def _frames(n: int, h: int = 12, w: int = 16):
    """n frames of two instances whose boundary moves; the render shows the truth, except frame 3."""
    frames = []
    for i in range(n):
        gt = np.zeros((h, w), np.int64)
        gt[:, : 4 + i % 8] = 7
        gt[:, 4 + i % 8:] = 300
        pred = gt.copy()
        if i == 3:
            pred[:, :] = 7
        frames.append((gt, pred, np.full((h, w, 3), i / n, np.float32)))
    return frames


def test_accumulator_holds_the_strips_images_only_and_its_figures_are_those_of_full_storage():
    codes = InstanceCodes(8)
    codes.add([7, 300])
    n = 20
    frames = _frames(n)
    targets = {i: compact_ids(gt) for i, (gt, _, _) in enumerate(frames)}
    full = SemanticAccumulator(codes, targets)
    lean = SemanticAccumulator(codes, targets, frames=list(range(n)))
    for i, (gt, pred, rgb) in enumerate(frames):
        out = SimpleNamespace(features=codes.encode(torch.from_numpy(pred)), silhouette=torch.ones(pred.shape))
        for acc in (full, lean):
            ids = acc.add(i, out, gt, rgb)
            assert np.array_equal(ids, pred)  # the decoded render, as int64 to the caller
    assert len(full.images) == n
    assert sorted(lean.images) == strip_columns(list(range(n))) and len(lean.images) == STRIP_FRAMES
    assert all(lean.rendered[i].dtype == np.uint16 and lean.gt[i].dtype == np.uint16 for i in range(n))
    m_full, m_lean = full.metrics(min_pixels=1), lean.metrics(min_pixels=1)
    assert m_lean == m_full
    assert m_lean["semantic_miou"] < 1.0 and m_lean["semantic_target_frames"] == n  # frame 3 is wrong
    assert np.array_equal(lean.strip(), full.strip())
