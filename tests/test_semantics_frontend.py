"""The weight-free segmenter and features, and the front end end to end, on a raycast toy scene."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from test_semantics_toyscene import look_at, orbit, render

from stamics_warp.camera import Intrinsics
from stamics_warp.semantics.config import (
    RGBDSegmenterConfig,
    SegmenterKind,
    SemanticsConfig,
)
from stamics_warp.semantics.features import HandcraftedEncoder
from stamics_warp.semantics.frontend import SemanticFrontEnd
from stamics_warp.semantics.masks import (
    masks_from_instance_map,
    paint_instance_map,
    validate_masks,
)
from stamics_warp.semantics.metrics import evaluate_sequence
from stamics_warp.semantics.segment_rgbd import RGBDSegmenter

INTR = Intrinsics(150, 150, 79.5, 59.5, 160, 120)


@pytest.fixture(scope="module")
def frames():
    return orbit(12, INTR)


def _best_iou(masks: torch.Tensor, target: np.ndarray) -> float:
    t = torch.from_numpy(target)
    inter = (masks & t).flatten(1).sum(1).float()
    union = (masks | t).flatten(1).sum(1).float()
    return float((inter / union).max()) if masks.shape[0] else 0.0


def test_rgbd_segmenter_finds_objects_not_superpixels(frames):
    seg = RGBDSegmenter(RGBDSegmenterConfig())
    f = frames[6]
    masks = seg.segment(f)
    assert masks.dtype == torch.bool and masks.shape[1:] == (120, 160)
    assert not bool((masks.sum(0) > 1).any())  # disjoint
    gt_ids = [i for i in np.unique(f.instance_ids) if i and (f.instance_ids == i).sum() >= 50]
    ious = {int(i): _best_iou(masks, f.instance_ids == i) for i in gt_ids}
    # every object, wall and floor is one mask (boxes are not cut at their convex edges)
    assert min(ious.values()) > 0.6, ious
    assert np.mean(list(ious.values())) > 0.8, ious
    assert masks.shape[0] <= 2 * len(gt_ids)


def test_rgbd_segmenter_cuts_concave_not_convex():
    # a single box on the floor seen from above a corner: three visible faces, one object
    f = render(look_at((0.3, -1.2, 1.4), (1.45, -0.35, 0.2)), INTR, hide=(5, 6, 7, 8))
    seg = RGBDSegmenter()
    a = seg.analyse(f)
    box = f.instance_ids == 4
    assert _best_iou(seg.segment(f), box) > 0.85
    # concave cuts exist where the box meets the floor, none inside the box's faces
    inner = box & np.roll(box, 4, 0) & np.roll(box, -4, 0) & np.roll(box, 4, 1) & np.roll(box, -4, 1)
    inner_small = inner[:: seg.factor(160), :: seg.factor(160)]
    assert inner_small.sum() > 100 and a.concave_cut[inner_small].mean() < 0.05
    assert a.concave_cut.any()


def test_handcrafted_features_same_object_similar_others_not(frames):
    enc = HandcraftedEncoder()
    feats, ids = [], []
    for f in frames:
        m, i = masks_from_instance_map(f.instance_ids, 30)
        feats.append(enc.encode(f, m))
        ids.append(i)
    F, I = torch.cat(feats), np.concatenate(ids)
    assert torch.allclose(F.norm(dim=1), torch.ones(F.shape[0]), atol=1e-5)
    S = (F @ F.T).numpy()
    for a in np.unique(I):
        same = S[np.ix_(I == a, I == a)]
        # walls are seen in part, and the cabinet enters the view: its visible part changes
        assert np.median(same) > (0.85 if a >= 4 else 0.75), (a, np.median(same))
        for b in np.unique(I):
            if b > a:
                assert S[np.ix_(I == a, I == b)].max() < 0.8, (a, b)
    # the two look-alike balls (same colour and size) are told apart by where they are
    assert S[np.ix_(I == 6, I == 7)].max() < 0.6


def test_handcrafted_without_pose_warns_once_and_still_works(frames):
    f = frames[0]
    f2 = type(f)(**{**f.__dict__, "c2w": None})
    enc = HandcraftedEncoder()
    m, _ = masks_from_instance_map(f.instance_ids, 30)
    with pytest.warns(UserWarning, match="frame 0: no camera pose"):
        x = enc.encode(f2, m)
    assert torch.isfinite(x).all() and torch.allclose(x.norm(dim=1), torch.ones(len(x)), atol=1e-5)


@pytest.mark.parametrize("kind, miou, cons", [(SegmenterKind.GT, 0.95, 0.95), (SegmenterKind.RGBD, 0.7, 0.85)])
def test_front_end_sequence(frames, kind, miou, cons):
    cfg = SemanticsConfig(segmenter=kind, window_size=4, min_mask_area=20)
    fe = SemanticFrontEnd(cfg)
    per_frame, updated = fe.run(frames)
    assert [u.frame_index for u in updated] == list(range(12)) and all(u.updated for u in updated)
    gts = [f.instance_ids for f in frames]
    m = evaluate_sequence([u.instance_map for u in updated], gts, min_pixels=20)
    assert m.miou > miou and m.consistency > cons, m
    for u in updated:
        assert u.instance_map.dtype == np.int32 and u.masks.shape[0] == u.labels.numel() == u.features.shape[0]


def test_object_leaves_and_comes_back_and_late_object(frames):
    # ball 6 hidden in frames 3-7 then back; box 8 only from frame 8 on
    hide = lambda i: ((6,) if 3 <= i <= 7 else ()) + ((8,) if i < 8 else ())  # noqa: E731
    seq = orbit(12, INTR, hide_schedule=hide)
    fe = SemanticFrontEnd(SemanticsConfig(segmenter=SegmenterKind.GT, window_size=4, min_mask_area=20))
    _, updated = fe.run(seq)

    def ids_of(gid: int) -> set[int]:
        out = set()
        for f, u in zip(seq, updated):
            mask = f.instance_ids == gid
            if mask.sum() >= 20:
                vals, counts = np.unique(u.instance_map[mask], return_counts=True)
                out.add(int(vals[np.argmax(counts)]))
        return out

    ball, late = ids_of(6), ids_of(8)
    assert len(ball) == 1 and len(late) == 1 and ball != late
    others = set().union(*(ids_of(g) for g in (1, 2, 3, 4, 5, 7)))
    assert not (late & others)  # the late box got a new id of its own


class _FixedSegmenter:
    def __init__(self, masks):
        self.masks = masks

    def segment(self, frame):
        return self.masks


class _NaNEncoder:
    def encode(self, frame, masks, c2w=None):
        x = torch.ones((masks.shape[0], 4)) / 2.0
        x[0] = torch.nan
        return x


def test_bad_input_is_named(frames):
    f = frames[0]
    fe = SemanticFrontEnd(SemanticsConfig(), segmenter=_FixedSegmenter(torch.zeros((2, 10, 10), dtype=torch.bool)))
    with pytest.raises(ValueError, match="frame 0: masks are 10x10 but the frame is 160x120"):
        fe.process(f)
    with pytest.raises(ValueError, match="frame 3: masks must be"):
        validate_masks(torch.zeros((120, 160)), 120, 160, 3)
    empty = torch.zeros((3, 120, 160), dtype=torch.bool)
    empty[1, :50, :50] = True
    fe = SemanticFrontEnd(SemanticsConfig(min_mask_area=20), segmenter=_FixedSegmenter(empty))
    with pytest.warns(UserWarning, match="frame 0: dropped 2 empty"):
        sem = fe.process(f)
    assert sem.masks.shape[0] == 1
    fe = SemanticFrontEnd(SemanticsConfig(), segmenter=_FixedSegmenter(torch.zeros((0, 120, 160), dtype=torch.bool)))
    with pytest.warns(UserWarning, match="frame 0: the segmenter found no mask"):
        sem = fe.process(f)
    assert sem.labels.numel() == 0 and not sem.instance_map.any()
    assert fe.flush()[0].instance_map.shape == (120, 160)
    two = torch.zeros((2, 120, 160), dtype=torch.bool)
    two[0, :40], two[1, 60:] = True, True
    fe = SemanticFrontEnd(SemanticsConfig(), segmenter=_FixedSegmenter(two), encoder=_NaNEncoder())
    with pytest.warns(UserWarning, match="frame 0: dropped 1 mask.*NaN"):
        sem = fe.process(f)
    assert sem.masks.shape[0] == 1
    no_gt = type(f)(**{**f.__dict__, "instance_ids": None})
    with pytest.raises(ValueError, match="frame 0: segmenter 'gt' needs instance ids"):
        SemanticFrontEnd(SemanticsConfig(segmenter="gt")).process(no_gt)
    bad = type(f)(**{**f.__dict__, "depth": f.depth[:60]})
    with pytest.raises(ValueError, match="frame 0: depth"):
        SemanticFrontEnd(SemanticsConfig()).process(bad)


def test_paint_instance_map_small_mask_wins():
    m = torch.zeros((2, 4, 4), dtype=torch.bool)
    m[0] = True
    m[1, 1:3, 1:3] = True
    out = paint_instance_map(m, torch.tensor([5, 9]))
    assert (out[1:3, 1:3] == 9).all() and out[0, 0] == 5
