"""Hand-made consistency graphs: the paper's worked example and the hard cases of issue #6."""
from __future__ import annotations

import math
import time

import pytest
import torch

from stamics_warp.semantics.config import EdgeMode, SemanticsConfig
from stamics_warp.semantics.consistency import (
    build_adjacency,
    connected_components,
    consistency_scores,
    update_labels,
)
from stamics_warp.semantics.tracker import InstanceTracker


def _unit(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True)


def _objects(n: int, dim: int = 64, seed: int = 0) -> torch.Tensor:
    """n nearly orthogonal unit prototypes."""
    g = torch.Generator().manual_seed(seed)
    return _unit(torch.randn(n, dim, generator=g))


def _view(proto: torch.Tensor, noise: float, g: torch.Generator) -> torch.Tensor:
    """A noisy view of an object: cos to the prototype about 1 / sqrt(1 + noise^2)."""
    return _unit(proto + noise * _unit(torch.randn(proto.shape, generator=g)))


def test_paper_worked_example_cabinet_three_quarters():
    # a cabinet seen in 5 frames; in frame 3 per-frame matching gave it a wrong id (7)
    g = torch.Generator().manual_seed(1)
    cab = _objects(1)[0]
    feats = torch.stack([_view(cab, 0.2, g) for _ in range(5)])
    frames = torch.arange(5)
    labels = torch.tensor([1, 1, 1, 7, 1])
    adj, _ = build_adjacency(feats, frames, 0.8)
    scores = consistency_scores(adj, labels)
    assert adj.sum(1).tolist() == [4, 4, 4, 4, 4]
    assert scores[0].item() == pytest.approx(3 / 4)  # the paper's cabinet node: 3 of 4 agree
    assert scores[3].item() == 0.0
    # without the label merge, the paper's mechanism alone: node 3 is inconsistent and joins
    # the cluster of its consistent neighbours
    res = update_labels(feats, frames, labels, tau=0.8, score_threshold=2 / 3, merge_labels=False)
    assert res.consistent.tolist() == [True, True, True, False, True]
    assert res.labels.tolist() == [1, 1, 1, 1, 1]
    assert res.clusters[0] == res.clusters[4] and res.clusters[3] == -1
    # with it, the lone id 7 is merged into 1 first: the same outcome
    res = update_labels(feats, frames, labels, tau=0.8, score_threshold=2 / 3)
    assert res.merges == {7: 1} and res.labels.tolist() == [1, 1, 1, 1, 1]


def test_scores_isolated_node_is_nan_and_keeps_label():
    feats = _objects(3)
    res = update_labels(feats, torch.tensor([0, 1, 2]), torch.tensor([4, 5, 6]))
    assert torch.isnan(res.scores).all()
    assert res.labels.tolist() == [4, 5, 6]


def test_two_similar_objects_stay_apart():
    # two look-alike objects (cos ~0.9 between them, above tau) visible together in 6 frames
    g = torch.Generator().manual_seed(2)
    base = _objects(1)[0]
    a = _view(base, 0.35, g)
    b = _view(base, 0.35, g)
    assert float(a @ b) > 0.8
    feats, frames, labels = [], [], []
    for f in range(6):
        for obj, lab in ((a, 1), (b, 2)):
            feats.append(_view(obj, 0.08, g))
            frames.append(f)
            labels.append(lab)
    feats, frames, labels = torch.stack(feats), torch.tensor(frames), torch.tensor(labels)
    res = update_labels(feats, frames, labels, edge_mode=EdgeMode.MUTUAL_BEST)
    assert res.labels.tolist() == labels.tolist()
    assert res.consistent.all()
    # with the literal threshold rule every node also links to the other object: S = 1/2
    res_t = update_labels(feats, frames, labels, edge_mode=EdgeMode.THRESHOLD)
    assert not res_t.consistent.any()
    assert res_t.labels.tolist() == labels.tolist()  # still apart: never two equal ids in a frame


def test_duplicate_id_is_merged_but_cooccurring_ids_are_not():
    g = torch.Generator().manual_seed(3)
    o = _objects(2, seed=4)
    feats = torch.stack([_view(o[0], 0.2, g) for _ in range(8)] + [_view(o[1], 0.2, g) for _ in range(8)])
    frames = torch.cat([torch.arange(8), torch.arange(8)])
    # object 0 got id 3 in frames 0-3 and a duplicate new id 9 in frames 4-7; object 1 is id 5
    labels = torch.tensor([3, 3, 3, 3, 9, 9, 9, 9] + [5] * 8)
    res = update_labels(feats, frames, labels)
    assert res.merges == {9: 3}
    assert res.labels.tolist() == [3] * 8 + [5] * 8


def test_connected_components_chain():
    n = 7
    adj = torch.zeros(n, n, dtype=torch.bool)
    for i, j in [(0, 1), (1, 2), (2, 3), (5, 6)]:
        adj[i, j] = adj[j, i] = True
    assert connected_components(adj).tolist() == [0, 0, 0, 0, 4, 5, 5]


def _drive(tracker: InstanceTracker, frames: list[torch.Tensor]) -> dict[int, list[int]]:
    out: dict[int, list[int]] = {}
    for i, f in enumerate(frames):
        tracker.label_frame(f, i)
        for u in tracker.pop_updates():
            out[u.frame_index] = u.labels.tolist()
    for u in tracker.flush():
        out[u.frame_index] = u.labels.tolist()
    return out


def test_tracker_object_disappears_and_comes_back_and_new_object_late():
    g = torch.Generator().manual_seed(5)
    o = _objects(3, seed=6)
    frames = []
    for f in range(30):
        present = [0]
        if f < 6 or f >= 20:
            present.append(1)  # object 1 leaves at frame 6, back at frame 20
        if f >= 24:
            present.append(2)  # object 2 enters late
        frames.append(torch.stack([_view(o[k], 0.25, g) for k in present]))
    cfg = SemanticsConfig(window_size=5, anchor_frames=2)
    out = _drive(InstanceTracker(cfg), frames)
    assert sorted(out) == list(range(30))
    ids0 = {out[f][0] for f in range(30)}
    ids1 = {out[f][1] for f in list(range(6)) + list(range(20, 30))}
    ids2 = {out[f][2] for f in range(24, 30)}
    assert len(ids0) == 1 and len(ids1) == 1 and len(ids2) == 1
    assert len(ids0 | ids1 | ids2) == 3  # three objects, three ids, for the whole sequence


def test_tracker_graph_fixes_per_frame_mistakes():
    # object A: frames 0-2 seen head-on, frame 3 from an odd angle (cos < tau to frames 0-2, so
    # per-frame matching opens a new id), frames 4-7 in between; a second object B throughout.
    q, _ = torch.linalg.qr(torch.randn(64, 3, generator=torch.Generator().manual_seed(7)))
    a, b, w = q.T  # orthonormal: cos(a, unit(a + 0.85 w)) = 0.76 < tau
    offsets = [0.0, 0.0, 0.0, 0.85, 0.4, 0.45, 0.4, 0.35]
    frames = [torch.stack([_unit(a + d * w), b]) for d in offsets]
    cfg = SemanticsConfig(window_size=8, anchor_frames=0)
    tracker = InstanceTracker(cfg)
    per_frame = [tracker.label_frame(f, i)[0].item() for i, f in enumerate(frames)]
    updated = [u.labels[0].item() for u in tracker.flush()]
    assert len(set(per_frame)) > 1  # the per-frame labels split object A
    assert len(set(updated)) == 1 and updated[0] == per_frame[0]


def test_bad_features_name_the_frame():
    tracker = InstanceTracker(SemanticsConfig())
    bad = torch.full((2, 8), math.nan)
    with pytest.raises(ValueError, match="frame 12"):
        tracker.label_frame(bad, 12)
    with pytest.raises(ValueError, match=r"frame\(s\) \[1\]"):
        update_labels(torch.cat([_objects(1, 8), bad[:1]]), torch.tensor([0, 1]), torch.tensor([1, 2]))


def test_window_10_frames_50_masks_is_milliseconds():
    g = torch.Generator().manual_seed(8)
    protos = _objects(60, dim=512, seed=9)
    feats, frames, labels = [], [], []
    for f in range(10):
        idx = torch.randperm(60, generator=g)[:50]
        for k in idx.tolist():
            feats.append(_view(protos[k], 0.3, g))
            frames.append(f)
            # 10 % per-frame mistakes so the relabel path runs
            labels.append(k + 1 if torch.rand(1, generator=g).item() > 0.1 else 100 + len(labels))
    feats, frames, labels = torch.stack(feats), torch.tensor(frames), torch.tensor(labels)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small matrices: one thread, and no spinning against a busy machine
    try:
        update_labels(feats, frames, labels)  # warm-up
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            res = update_labels(feats, frames, labels)
            times.append((time.perf_counter() - t0) * 1e3)
    finally:
        torch.set_num_threads(threads)
    ms = min(times)
    print(f"window 10x50 update: {ms:.1f} ms")
    assert ms < 250  # seconds would fail; measured 13-20 ms on one core here
    wrong = (res.labels > 99).float().mean().item()
    assert wrong < 0.05


def test_memory_bank_fifo_and_novelty():
    from stamics_warp.semantics.tracker import InstanceMemory

    mem = InstanceMemory(memory_size=3, novelty=0.98)
    o = _objects(8, dim=16, seed=11)
    mem.add(o[:5], torch.tensor([1, 1, 1, 1, 2]))
    assert mem.owners.tolist().count(1) == 3 and mem.owners.tolist().count(2) == 1
    # the three newest views of instance 1 survive
    kept = mem.features[mem.owners == 1]
    assert torch.allclose(kept, o[1:4])
    mem.add(o[4:5], torch.tensor([2]))  # a duplicate view: not stored twice
    assert mem.owners.tolist().count(2) == 1
    ids, sim = mem.similarity(o[[2, 4]])
    assert ids.tolist() == [1, 2] and sim[0, 0] > 0.999 and sim[1, 1] > 0.999
    mem.rename(2, 1)
    assert mem.ids == [1] and mem.owners.numel() == 3


def test_map_prior_keeps_an_id_where_the_feature_missed():
    """A mask whose feature missed the memory (cos < tau) but which lies mostly on what the map
    shows as instance k takes k; without the prior it opens a new id; a strong feature match to
    another instance still beats the prior."""
    q, _ = torch.linalg.qr(torch.randn(64, 3, generator=torch.Generator().manual_seed(8)))
    a, b, w = q.T
    cfg = SemanticsConfig(window_size=1, anchor_frames=0, map_overlap=0.5)

    def fresh() -> tuple[InstanceTracker, int, int]:
        tracker = InstanceTracker(cfg)
        ids = tracker.label_frame(torch.stack([a, b]), 0)  # a window of one frame: committed at once
        return tracker, *ids.tolist()

    moved = _unit(a + 0.85 * w)  # cos 0.76 < tau to its memory
    tracker, id_a, id_b = fresh()
    assert tracker.label_frame(moved[None], 1).item() not in (id_a, id_b)  # no prior: a new id
    tracker, id_a, id_b = fresh()
    weak = (torch.tensor([id_a]), torch.tensor([[0.3]]))  # under map_overlap: no say
    assert tracker.label_frame(moved[None], 1, prior=weak).item() not in (id_a, id_b)
    tracker, id_a, id_b = fresh()
    prior = (torch.tensor([id_a]), torch.tensor([[0.9]]))
    assert tracker.label_frame(moved[None], 1, prior=prior).item() == id_a
    # b's own view, on pixels the map shows as a: the feature match (cos 1 > lifted 0.84) wins
    assert tracker.label_frame(b[None], 2, prior=prior).item() == id_b


def test_without_consistency_the_per_frame_labels_stand():
    """semantics.consistency=false (the ablation): closing a window changes no label, and the
    memory learns the per-frame labels."""
    q, _ = torch.linalg.qr(torch.randn(64, 3, generator=torch.Generator().manual_seed(7)))
    a, b, w = q.T
    offsets = [0.0, 0.0, 0.0, 0.85, 0.4, 0.45, 0.4, 0.35]  # as in the test above: frame 3 splits off
    frames = [torch.stack([_unit(a + d * w), b]) for d in offsets]
    tracker = InstanceTracker(SemanticsConfig(window_size=8, anchor_frames=0, consistency=False))
    per_frame = [tracker.label_frame(f, i)[0].item() for i, f in enumerate(frames)]
    updated = [u.labels[0].item() for u in tracker.flush()]
    assert updated == per_frame and len(set(updated)) > 1
    assert set(per_frame) <= set(tracker.memory.ids)
