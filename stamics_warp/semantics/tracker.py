"""Instance ids that persist across a whole sequence: memory bank + windowed consistency graph.

The tracker works on features only (no pixels), so it can be driven by any segmenter/encoder
and tested on hand-made features.

Per frame, each mask is matched one-to-one (Hungarian) to the known instances, an instance's
similarity being the best cosine over its memory bank (the last ``memory_size`` distinct views,
like SAM2's memory of past frames) and, with ``window_matching``, over the masks of the open
window's earlier frames; a mask below ``match_tau`` to every instance opens a new instance
(open-vocabulary expansion). These are the per-frame labels. Without ``window_matching`` the
per-frame labels only know the instances committed before the window, and the within-window
association is left entirely to the graph (the paper's split of the work). When the window is full,
the consistency graph updates the window's labels (consistency.update_labels) and the memory
bank is rewritten from the updated labels.

A mask may also come with a *prior* from the 3D map: the share of its pixels where the map,
rendered at the frame's pose, shows instance k (``label_frame(..., prior=(ids, overlap))``).
Where that share reaches ``map_overlap`` the mask may take id k even when its feature missed
the memory: the map remembers where an object is after its features have moved on (a sliver
at the border, a view from an unseen side).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from stamics_warp.semantics.config import SemanticsConfig
from stamics_warp.semantics.consistency import ConsistencyResult, update_labels


@dataclass
class WindowUpdate:
    """Updated labels of one frame of a closed window.

    Attributes:
        frame_index: the frame.
        labels: [M] int64 updated instance id of each of its masks (same order as given).
        per_frame_labels: [M] int64 the labels it had before the update.
        scores: [M] float32 consistency scores (NaN: the mask had no neighbour).
    """

    frame_index: int
    labels: torch.Tensor
    per_frame_labels: torch.Tensor
    scores: torch.Tensor


class InstanceMemory:
    """Per-instance FIFO bank of unit features.

    Attributes:
        features: [B, D] stored features; owners: [B] int64 instance id of each row;
        stamps: [B] int64 insertion counter (FIFO order).
    """

    def state_dict(self) -> dict:
        return {"features": self.features, "owners": self.owners, "stamps": self.stamps, "clock": self._clock}

    def load_state_dict(self, state: dict) -> None:
        self.features = state["features"]
        self.owners = state["owners"].long()
        self.stamps = state["stamps"].long()
        self._clock = int(state["clock"])

    def __init__(self, memory_size: int, novelty: float = 0.98) -> None:
        self.memory_size = memory_size
        self.novelty = novelty
        self.features: torch.Tensor | None = None
        self.owners = torch.zeros(0, dtype=torch.int64)
        self.stamps = torch.zeros(0, dtype=torch.int64)
        self._clock = 0

    @property
    def ids(self) -> list[int]:
        return sorted(set(self.owners.tolist()))

    def similarity(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Best cosine of each feature to each instance.

        Args:
            feats: [M, D].
        Returns:
            ids [K] int64 and sim [M, K] float (max over each instance's memory).
        """
        if self.features is None or self.owners.numel() == 0:
            return torch.zeros(0, dtype=torch.int64), torch.zeros((feats.shape[0], 0))
        ids, inv = torch.unique(self.owners, return_inverse=True)
        s = feats @ self.features.to(feats).T  # [M, B]
        out = torch.full((feats.shape[0], ids.numel()), -2.0, dtype=s.dtype)
        out = out.scatter_reduce(1, inv[None, :].expand_as(s), s, reduce="amax")
        return ids, out

    def add(self, feats: torch.Tensor, ids: torch.Tensor) -> None:
        """Store features under instance ids, skipping near-duplicates of stored views.

        Args:
            feats: [N, D] unit features; ids: [N] instance ids.
        """
        if feats.shape[0] == 0:
            return
        feats = feats.detach().cpu().float()
        ids = ids.detach().cpu().long()
        if self.features is None:
            self.features = torch.zeros((0, feats.shape[1]))
        # novelty against the stored views of the same instance, all at once
        if self.owners.numel():
            sim = feats @ self.features.T
            same = ids[:, None] == self.owners[None, :]
            stored_best = torch.where(same, sim, torch.full_like(sim, -2.0)).max(1).values
        else:
            stored_best = torch.full((feats.shape[0],), -2.0)
        keep = stored_best < self.novelty
        # ... and against the earlier features of the same batch (small: one instance at a time)
        within = feats @ feats.T
        for i in torch.unique(ids[keep]).tolist():
            rows = torch.nonzero((ids == i) & keep)[:, 0].tolist()
            kept: list[int] = []
            for r in rows:
                if kept and float(within[r, kept].max()) >= self.novelty:
                    keep[r] = False
                else:
                    kept.append(r)
        n_new = int(keep.sum())
        if n_new == 0:
            return
        self.features = torch.cat([self.features, feats[keep]])
        self.owners = torch.cat([self.owners, ids[keep]])
        self.stamps = torch.cat([self.stamps, torch.arange(self._clock, self._clock + n_new)])
        self._clock += n_new
        self._trim()

    def _trim(self) -> None:
        """Keep the newest ``memory_size`` views of every instance (FIFO)."""
        order = torch.argsort(self.stamps, descending=True)
        owners = self.owners[order]
        # rank of each row among its instance's rows, newest first
        sort_own, idx = torch.sort(owners, stable=True)
        start = torch.searchsorted(sort_own, sort_own, right=False)
        rank_sorted = torch.arange(sort_own.numel()) - start
        rank = torch.empty_like(rank_sorted)
        rank[idx] = rank_sorted
        keep = torch.zeros_like(self.owners, dtype=torch.bool)
        keep[order[rank < self.memory_size]] = True
        if not bool(keep.all()):
            self._keep(keep)

    def rename(self, src: int, dst: int) -> None:
        """Move instance src's memory into dst (a merge), trimming dst to memory_size."""
        if src == dst:
            return
        self.owners[self.owners == src] = dst
        if self.owners.numel():
            self._trim()

    def _keep(self, keep: torch.Tensor) -> None:
        self.features = self.features[keep]
        self.owners = self.owners[keep]
        self.stamps = self.stamps[keep]


@dataclass
class _Pending:
    frame_index: int
    features: torch.Tensor
    labels: torch.Tensor


class InstanceTracker:
    """Assigns persistent instance ids to per-frame mask features.

    Usage: ``labels = tracker.label_frame(feats, i)`` for every frame (per-frame labels); when it
    returns, ``tracker.pop_updates()`` holds WindowUpdate objects for every frame of a window
    that just closed; ``tracker.flush()`` closes the last, partial window.
    """

    def __init__(self, cfg: SemanticsConfig) -> None:
        self.cfg = cfg
        self.memory = InstanceMemory(cfg.memory_size)
        self.next_id = 1
        self._window: list[_Pending] = []
        self._anchors: list[_Pending] = []
        self._updates: list[WindowUpdate] = []
        self._merges: dict[int, int] = {}
        self.last_result: ConsistencyResult | None = None

    def _provisional(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Features/labels already labelled in the open window (not yet in the memory)."""
        if not self._window:
            return torch.zeros((0, 0)), torch.zeros(0, dtype=torch.int64)
        return torch.cat([p.features for p in self._window]), torch.cat([p.labels for p in self._window])

    def label_frame(self, features: torch.Tensor, frame_index: int,
                    prior: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """Per-frame labels of one frame's masks; closes the window when it is full.

        Args:
            features: [M, D] unit features (M may be 0).
            frame_index: the frame's index (used in messages and results).
            prior: (ids [K] int64, overlap [M, K]) the share of each mask's pixels where the map
                shows instance ids[k]; a share of at least ``cfg.map_overlap`` makes that id
                eligible for the mask (similarity raised to ``match_tau`` plus a tie-breaker in
                the share), a better feature match elsewhere still wins.
        Returns:
            [M] int64 instance ids (per-frame labels, before the window update).
        """
        feats = features.detach().cpu().float()
        if feats.ndim != 2:
            raise ValueError(f"frame {frame_index}: features must be [M, D], got {tuple(feats.shape)}")
        if feats.shape[0] and not torch.isfinite(feats).all():
            raise ValueError(f"frame {frame_index}: features contain NaN/inf")
        m = feats.shape[0]
        labels = torch.zeros(m, dtype=torch.int64)
        if m:
            ids, sim = self.memory.similarity(feats)
            pf, pl = self._provisional() if self.cfg.window_matching else (None, torch.zeros(0))
            if pl.numel():
                pids, pinv = torch.unique(pl, return_inverse=True)
                ps = feats @ pf.T
                psim = torch.full((m, pids.numel()), -2.0).scatter_reduce(1, pinv[None].expand_as(ps), ps, reduce="amax")
                all_ids = torch.unique(torch.cat([ids, pids]))
                full = torch.full((m, all_ids.numel()), -2.0)
                if ids.numel():
                    full[:, torch.searchsorted(all_ids, ids)] = sim
                cols = torch.searchsorted(all_ids, pids)
                full[:, cols] = torch.maximum(full[:, cols], psim)
                ids, sim = all_ids, full
            if prior is not None and prior[0].numel():
                ids, sim = _with_prior(ids, sim, prior, self.cfg.map_overlap, self.cfg.match_tau)
            if ids.numel():
                s = sim.numpy()
                r, c = linear_sum_assignment(-s)
                for ri, ci in zip(r, c):
                    if s[ri, ci] >= self.cfg.match_tau:
                        labels[ri] = int(ids[ci])
            for i in torch.nonzero(labels == 0)[:, 0].tolist():
                labels[i] = self.next_id  # an unseen object: a new instance
                self.next_id += 1
        self._window.append(_Pending(int(frame_index), feats, labels))
        if len(self._window) >= self.cfg.window_size:
            self._close_window()
        return labels.clone()

    def pop_merges(self) -> dict[int, int]:
        """Ids merged into others (src -> dst, chains resolved) since the last call."""
        out, self._merges = self._merges, {}
        return out

    def pop_updates(self) -> list[WindowUpdate]:
        """WindowUpdates produced since the last call (frames of closed windows, in order)."""
        out, self._updates = self._updates, []
        return out

    def flush(self) -> list[WindowUpdate]:
        """Close the open (partial) window and return all pending updates."""
        if self._window:
            self._close_window()
        return self.pop_updates()

    def _close_window(self) -> None:
        window, self._window = self._window, []
        nodes = self._anchors + window
        n_anchor = sum(p.labels.numel() for p in self._anchors)
        sizes = [p.labels.numel() for p in window]
        if sum(sizes) == 0:
            for p in window:
                self._updates.append(WindowUpdate(p.frame_index, p.labels, p.labels, torch.zeros(0)))
            self._anchors = self._keep_anchors(window)
            return
        feats = torch.cat([p.features for p in nodes]).to(self.cfg.device)
        labels = torch.cat([p.labels for p in nodes])
        frames = torch.cat([torch.full((p.labels.numel(),), k, dtype=torch.int64) for k, p in enumerate(nodes)])
        fixed = torch.zeros(labels.numel(), dtype=torch.bool)
        fixed[:n_anchor] = True
        if not self.cfg.consistency:  # the ablation without the graph: per-frame labels stand
            for p in window:
                self._updates.append(WindowUpdate(p.frame_index, p.labels, p.labels,
                                                  torch.full((p.labels.numel(),), torch.nan)))
                self.memory.add(p.features, p.labels)
            self._anchors = self._keep_anchors(window)
            return
        res = update_labels(
            feats,
            frames,
            labels,
            tau=self.cfg.tau,
            score_threshold=self.cfg.score_threshold,
            edge_mode=self.cfg.edge_mode,
            fixed=fixed,
            merge_labels=self.cfg.merge_labels,
            next_label=self.next_id,
        )
        self.last_result = res
        new_labels = res.labels.cpu()
        self.next_id = max(self.next_id, int(new_labels.max()) + 1)
        for src, dst in res.merges.items():
            self.memory.rename(src, dst)
            for k, v in list(self._merges.items()):  # an earlier merge into src now ends at dst
                if v == src:
                    self._merges[k] = dst
            self._merges[src] = dst
        scores = res.scores.cpu()
        offset = n_anchor
        for p, sz in zip(window, sizes):
            upd = new_labels[offset:offset + sz]
            self._updates.append(WindowUpdate(p.frame_index, upd, p.labels, scores[offset:offset + sz]))
            p.labels = upd
            offset += sz
        # the memory learns from the updated labels only, so per-frame mistakes do not stick
        for p in window:
            self.memory.add(p.features, p.labels)
        self._anchors = self._keep_anchors(window)

    def _keep_anchors(self, window: list[_Pending]) -> list[_Pending]:
        k = self.cfg.anchor_frames
        return [p for p in window[-k:]] if k > 0 else []

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        """Everything needed to continue (tensors, numbers and lists only)."""
        if self._updates:
            raise RuntimeError("pop the tracker's updates before saving its state")

        def pending(items: list[_Pending]) -> list[dict]:
            return [{"frame_index": p.frame_index, "features": p.features, "labels": p.labels} for p in items]

        return {"memory": self.memory.state_dict(), "next_id": self.next_id, "window": pending(self._window),
                "anchors": pending(self._anchors),
                "merges": {"src": torch.tensor(list(self._merges), dtype=torch.int64),
                           "dst": torch.tensor(list(self._merges.values()), dtype=torch.int64)}}

    def load_state_dict(self, state: dict) -> None:
        def pending(items: list[dict]) -> list[_Pending]:
            return [_Pending(int(d["frame_index"]), d["features"].float(), d["labels"].long()) for d in items]

        self.memory.load_state_dict(state["memory"])
        self.next_id = int(state["next_id"])
        self._window = pending(state["window"])
        self._anchors = pending(state["anchors"])
        self._merges = dict(zip(state["merges"]["src"].tolist(), state["merges"]["dst"].tolist()))
        self._updates = []


def _with_prior(ids: torch.Tensor, sim: torch.Tensor, prior: tuple[torch.Tensor, torch.Tensor], min_overlap: float,
                match_tau: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Join the map's prior into the similarity table.

    Args:
        ids: [K] known ids; sim: [M, K] their similarities.
        prior: (ids [K2], overlap [M, K2]).
    Returns:
        (ids [K3] the union, sorted; sim [M, K3]) where a share >= ``min_overlap`` lifts the
        similarity to at least match_tau + 0.1 (share - min_overlap).
    """
    pids, overlap = prior
    all_ids = torch.unique(torch.cat([ids, pids.long()]))
    m = sim.shape[0]
    full = torch.full((m, all_ids.numel()), -2.0)
    if ids.numel():
        full[:, torch.searchsorted(all_ids, ids)] = sim
    cols = torch.searchsorted(all_ids, pids.long())
    lifted = torch.where(overlap >= min_overlap, match_tau + 0.1 * (overlap - min_overlap), torch.full_like(overlap, -2.0))
    full[:, cols] = torch.maximum(full[:, cols], lifted.float())
    return all_ids, full


def warn_frame(frame_index: int, message: str) -> None:
    """Warn about one frame (a single place so tests and users see the same wording)."""
    warnings.warn(f"frame {frame_index}: {message}", stacklevel=3)


def labels_to_numpy(labels: torch.Tensor) -> np.ndarray:
    return labels.detach().cpu().numpy().astype(np.int32)
