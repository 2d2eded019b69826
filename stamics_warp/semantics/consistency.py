"""The temporal semantic consistency graph (STAMICS' core step), vectorised in torch.

Every mask of a window of frames is a node with a unit feature F_i, the index of its frame and a
label L_i (its current instance id). An edge joins nodes of *different* frames whose cosine
similarity is at least ``tau``. The consistency score of a node is

    S_i = |{j in N_i : L_j == L_i}| / |N_i|

and a node with S_i > ``score_threshold`` (2/3) is consistent. The update, in order:

1. Label merge (optional): two labels whose nodes never share a frame are merged when they are
   mutually consistent: the share of their cross pairs that are edges, or the mean score their
   nodes would have as one label, exceeds the threshold. They are one object that got two ids
   (a "new" id for a view that missed the memory bank, or a fresh id in every frame of the
   window when the per-frame labels know only the instances committed before it). Labels that
   share a frame are never merged: one mask per object per frame.
2. Scores S_i on the merged labels; consistent nodes (and fixed anchors from the previous window)
   keep their label. Consistent nodes joined by agreeing edges form the clusters of the pruned
   graph (edges touching inconsistent nodes are removed).
3. Each inconsistent node joins the cluster (label) it has the most similarity-weighted edges
   to among consistent neighbours. Why: the consistent neighbours are the evidence the paper
   trusts; an inconsistent neighbour's label is exactly what is in doubt. A node with no
   consistent neighbour keeps its label: nothing contradicts it (an isolated node is a new or
   rarely seen object, not an error). Within one frame two masks never end with the same label;
   that is solved per frame as an assignment (Hungarian), a fresh label being the fallback.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from stamics_warp.semantics.config import EdgeMode


@dataclass
class ConsistencyResult:
    """Outcome of one window update.

    Attributes:
        labels: [N] int64 updated labels (S_updated per node).
        scores: [N] float32 consistency scores after the label merge (NaN: no neighbours).
        consistent: [N] bool, S_i > threshold (or fixed anchor).
        initial_scores: [N] float32 scores of the input labels, before any update.
        adjacency: [N, N] bool graph edges.
        clusters: [N] int64 cluster index of the pruned graph (consistent nodes joined by
            agreeing edges); -1 for inconsistent nodes.
        merges: label -> label it was merged into.
        new_labels: labels created by the per-frame conflict fallback.
    """

    labels: torch.Tensor
    scores: torch.Tensor
    consistent: torch.Tensor
    initial_scores: torch.Tensor
    adjacency: torch.Tensor
    clusters: torch.Tensor
    merges: dict[int, int] = field(default_factory=dict)
    new_labels: list[int] = field(default_factory=list)


def _frame_index(frame_ids: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Dense 0..T-1 frame index of every node. Returns ([N] int64, T)."""
    uniq, inv = torch.unique(frame_ids, return_inverse=True)
    return inv, int(uniq.numel())


def build_adjacency(
    features: torch.Tensor,
    frame_ids: torch.Tensor,
    tau: float,
    edge_mode: EdgeMode = EdgeMode.MUTUAL_BEST,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Edges of the consistency graph.

    Args:
        features: [N, D] unit features.
        frame_ids: [N] int frame of each node.
        tau: cosine threshold.
        edge_mode: THRESHOLD joins every cross-frame pair with cos >= tau; MUTUAL_BEST also
            requires that j is i's best match in j's frame and vice versa (a mask corresponds to
            at most one mask of another frame, which keeps two look-alike objects apart).
    Returns:
        adjacency [N, N] bool (symmetric, no self loops) and similarity [N, N] float.
    """
    if features.ndim != 2 or frame_ids.ndim != 1 or features.shape[0] != frame_ids.shape[0]:
        raise ValueError(
            f"features must be [N, D] and frame_ids [N]; got {tuple(features.shape)} and {tuple(frame_ids.shape)}"
        )
    n = features.shape[0]
    sim = features @ features.T
    if n == 0:
        return torch.zeros((0, 0), dtype=torch.bool, device=features.device), sim
    cross = frame_ids[:, None] != frame_ids[None, :]
    adj = (sim >= tau) & cross
    if EdgeMode(edge_mode) == EdgeMode.MUTUAL_BEST:
        fidx, t = _frame_index(frame_ids)
        masked = torch.where(cross, sim, torch.full_like(sim, -torch.inf))
        best = torch.full((n, t), -torch.inf, dtype=sim.dtype, device=sim.device)
        best = best.scatter_reduce(1, fidx[None, :].expand(n, n), masked, reduce="amax")
        is_best = masked >= best.gather(1, fidx[None, :].expand(n, n))
        adj = adj & is_best & is_best.T
    return adj, sim


def consistency_scores(adjacency: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """S_i = neighbours with the same label / degree.

    Args:
        adjacency: [N, N] bool.
        labels: [N] int.
    Returns:
        [N] float32, NaN where a node has no neighbour.
    """
    same = labels[:, None] == labels[None, :]
    deg = adjacency.sum(1)
    agree = (adjacency & same).sum(1)
    scores = agree.float() / deg.clamp(min=1).float()
    return torch.where(deg > 0, scores, torch.full_like(scores, torch.nan))


def connected_components(adjacency: torch.Tensor) -> torch.Tensor:
    """Connected components by min-label propagation with pointer jumping.

    Args:
        adjacency: [N, N] bool, symmetric.
    Returns:
        [N] int64 component id = smallest node index of the component.
    """
    n = adjacency.shape[0]
    comp = torch.arange(n, device=adjacency.device)
    if n == 0:
        return comp
    sentinel = torch.full((n, n), n, dtype=comp.dtype, device=comp.device)
    while True:
        nb = torch.where(adjacency, comp[None, :].expand(n, n), sentinel).min(1).values
        new = torch.minimum(comp, nb)
        new = new[new]  # pointer jumping: halves the number of rounds on long chains
        if torch.equal(new, comp):
            return comp
        comp = new


def _dense_labels(labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    uniq, inv = torch.unique(labels, return_inverse=True)
    return uniq, inv


def merge_duplicate_labels(
    adjacency: torch.Tensor,
    labels: torch.Tensor,
    frame_ids: torch.Tensor,
    score_threshold: float,
) -> tuple[torch.Tensor, dict[int, int]]:
    """Merge labels that are one object seen under two ids (step 1 of the update).

    Labels a and b merge when no frame holds both, an edge joins them, and they are mutually
    consistent in one of two ways:

    - density: the share of their cross pairs of nodes that are edges exceeds the threshold
      (the labels of a new object that got a fresh id in every frame merge one by one);
    - score: at least one of them is inconsistent on its own (mean score <= threshold) and the
      mean score of their nodes, computed as if they were one label, exceeds the threshold (a
      long-lived object whose id split in two, where distant views are not all linked).

    Pairs are taken best first, each label in at most one merge per round, rounds repeat until
    nothing merges; the newer (larger) id goes into the older.

    Args:
        adjacency: [N, N] bool.
        labels: [N] int64.
        frame_ids: [N] int64.
        score_threshold: the consistency threshold.
    Returns:
        merged labels [N] and a mapping {merged label: surviving label}.
    """
    merges: dict[int, int] = {}
    labels = labels.clone()
    deg = adjacency.sum(1)
    active = deg > 0
    if int(active.sum()) < 2:
        return labels, merges
    adj_f = adjacency.float()
    inv_deg = 1.0 / deg.clamp(min=1).float()
    fidx, t = _frame_index(frame_ids)
    while True:
        uniq, lab = _dense_labels(labels)
        k = uniq.numel()
        if k < 2:
            break
        onehot = torch.nn.functional.one_hot(lab, k).float()  # [N, K]
        frac = (adj_f @ onehot) * inv_deg[:, None]  # [N, K] share of i's neighbours labelled k
        act = onehot * active[:, None].float()
        q = act.T @ frac  # [K, K]: sum over the nodes of label a of their share towards label b
        n_act = act.sum(0)  # [K] linked nodes per label
        present = torch.zeros((k, t), device=labels.device)
        present[lab, fidx] = 1.0
        cooccur = (present @ present.T) > 0
        diag = q.diagonal()
        merged = (diag[:, None] + diag[None, :] + q + q.T) / (n_act[:, None] + n_act[None, :]).clamp(min=1)
        own = diag / n_act.clamp(min=1)
        n_all = onehot.sum(0)
        edges = onehot.T @ adj_f @ onehot  # [K, K] edge counts between labels
        density = edges / (n_all[:, None] * n_all[None, :]).clamp(min=1)
        by_score = (merged > score_threshold) & ((own[:, None] <= score_threshold) | (own[None, :] <= score_threshold))
        by_density = density > score_threshold
        ok = (by_score | by_density) & ~cooccur & (edges > 0)
        ok = torch.triu(ok, diagonal=1)
        merged = torch.maximum(merged, density)
        if not bool(ok.any()):
            break
        pairs = torch.nonzero(ok)
        order = torch.argsort(merged[pairs[:, 0], pairs[:, 1]], descending=True)
        used: set[int] = set()
        remap = torch.arange(k, device=labels.device)
        for a, b in pairs[order].tolist():
            if a in used or b in used:
                continue
            used.update((a, b))
            keep, drop = (a, b) if uniq[a] < uniq[b] else (b, a)  # uniq is sorted: keep the older id
            remap[drop] = keep
            keep_id, drop_id = int(uniq[keep]), int(uniq[drop])
            for src, dst in list(merges.items()):
                if dst == drop_id:
                    merges[src] = keep_id
            merges[drop_id] = keep_id
        labels = uniq[remap[lab]]
    return labels, merges


def update_labels(
    features: torch.Tensor,
    frame_ids: torch.Tensor,
    labels: torch.Tensor,
    *,
    tau: float = 0.8,
    score_threshold: float = 2.0 / 3.0,
    edge_mode: EdgeMode = EdgeMode.MUTUAL_BEST,
    fixed: torch.Tensor | None = None,
    merge_labels: bool = True,
    next_label: int | None = None,
) -> ConsistencyResult:
    """Run the consistency update over one window.

    Args:
        features: [N, D] unit features of all masks of the window.
        frame_ids: [N] int frame index of each mask.
        labels: [N] int current (per-frame) instance ids, > 0.
        tau: edge cosine threshold.
        score_threshold: S_i above it = consistent.
        edge_mode: see build_adjacency.
        fixed: [N] bool nodes whose label may not change (anchors from the previous window);
            they count as consistent.
        merge_labels: run the duplicate-label merge first.
        next_label: first id to use when a fresh label is needed; default max(labels) + 1.
    Returns:
        ConsistencyResult.
    """
    n = features.shape[0]
    device = features.device
    labels = labels.to(device=device, dtype=torch.int64)
    frame_ids = frame_ids.to(device=device, dtype=torch.int64)
    if labels.shape != (n,):
        raise ValueError(f"labels must be [N={n}], got {tuple(labels.shape)}")
    if n and not torch.isfinite(features).all():
        bad = torch.unique(frame_ids[~torch.isfinite(features).all(1)]).tolist()
        raise ValueError(f"consistency graph: features of frame(s) {bad} contain NaN/inf")
    fixed = torch.zeros(n, dtype=torch.bool, device=device) if fixed is None else fixed.to(device).bool()
    adj, sim = build_adjacency(features, frame_ids, tau, edge_mode)
    initial_scores = consistency_scores(adj, labels)
    if n == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=device)
        return ConsistencyResult(labels, initial_scores, empty.bool(), initial_scores, adj, empty)

    merges: dict[int, int] = {}
    work = labels
    if merge_labels:
        work, merges = merge_duplicate_labels(adj, labels, frame_ids, score_threshold)
        # an anchor keeps the id it was published with; a merge may only rename non-fixed nodes
        work = torch.where(fixed, labels, work)

    scores = consistency_scores(adj, work)
    consistent = (scores > score_threshold) | fixed  # NaN > x is False
    out = work.clone()
    new_labels: list[int] = []
    nxt = int(labels.max()) + 1 if next_label is None else int(next_label)
    nxt = max(nxt, int(work.max()) + 1)

    todo = ~consistent
    if bool(todo.any()):
        uniq, lab = _dense_labels(work)
        k = uniq.numel()
        onehot = torch.nn.functional.one_hot(lab, k).float()
        w = torch.where(adj & consistent[None, :], sim, torch.zeros_like(sim)).clamp(min=0)
        votes = w @ onehot  # [N, K] similarity-weighted consistent support per label
        total = votes.sum(1, keepdim=True)
        share = torch.where(total > 0, votes / total.clamp(min=1e-12), torch.zeros_like(votes))
        # prior for keeping one's own label: below any real support, above nothing
        own_bonus = torch.where(total[:, 0] > 0, torch.zeros_like(total[:, 0]), torch.ones_like(total[:, 0]))
        share_np = share.cpu().numpy()
        own_np = own_bonus.cpu().numpy()
        lab_np = lab.cpu().numpy()
        uniq_np = uniq.cpu().numpy()
        fr_np = frame_ids.cpu().numpy()
        todo_np = todo.cpu().numpy()
        out_np = out.cpu().numpy().copy()
        for f in np.unique(fr_np[todo_np]):
            in_frame = fr_np == f
            rows = np.nonzero(in_frame & todo_np)[0]
            taken = set(out_np[in_frame & ~todo_np].tolist())
            cand = [c for c in range(k) if int(uniq_np[c]) not in taken]
            # score matrix: rows x (candidate labels + one fresh label per row)
            m = np.full((rows.size, len(cand) + rows.size), -1.0)
            for ci, c in enumerate(cand):
                m[:, ci] = share_np[rows, c] + own_np[rows] * (lab_np[rows] == c) + 1e-3 * (lab_np[rows] == c)
            m[:, len(cand):] = np.where(np.eye(rows.size) > 0, 0.0, -1.0)
            r_idx, c_idx = linear_sum_assignment(-m)
            for r, c in zip(r_idx, c_idx):
                node = rows[r]
                if c < len(cand) and m[r, c] > 0:
                    out_np[node] = int(uniq_np[cand[c]])
                else:
                    out_np[node] = nxt
                    new_labels.append(nxt)
                    nxt += 1
        out = torch.as_tensor(out_np, device=device)

    agree = adj & (out[:, None] == out[None, :]) & consistent[:, None] & consistent[None, :]
    comp = connected_components(agree)
    clusters = torch.where(consistent, comp, torch.full_like(comp, -1))
    return ConsistencyResult(
        labels=out,
        scores=scores,
        consistent=consistent,
        initial_scores=initial_scores,
        adjacency=adj,
        clusters=clusters,
        merges=merges,
        new_labels=new_labels,
    )
