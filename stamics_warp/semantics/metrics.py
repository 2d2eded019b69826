"""Instance-segmentation metrics over a sequence: Hungarian mIoU and temporal consistency."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment


@dataclass
class SegmentationMetrics:
    """Scores of predicted instance maps against ground truth.

    Attributes:
        miou: sequence mIoU: predicted ids matched one to one to ground-truth ids over the whole
            sequence (Hungarian on the IoU accumulated over all frames), averaged over every
            ground-truth instance (an unmatched one counts 0). An object that changes id
            between frames loses here.
        frame_miou: mean over frames of the same, matched per frame (segmentation quality alone,
            identity across frames ignored).
        consistency: temporal consistency rate: over every ground-truth object and every pair of
            its successive appearances (a gap where it is out of view included), the fraction of
            pairs where its predicted id (majority over its pixels) is the same and not 0.
        num_gt_instances: ground-truth instances seen.
        num_pred_instances: predicted ids seen.
        num_pairs: appearance pairs behind ``consistency``.
        per_instance_iou: gt id -> sequence IoU of its match.
    """

    miou: float
    frame_miou: float
    consistency: float
    num_gt_instances: int
    num_pred_instances: int
    num_pairs: int
    per_instance_iou: dict[int, float]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["per_instance_iou"] = {str(k): v for k, v in self.per_instance_iou.items()}
        return d


def _check(pred: np.ndarray, gt: np.ndarray, i: int) -> None:
    if pred.shape != gt.shape:
        raise ValueError(f"frame {i}: predicted map {pred.shape} and ground truth {gt.shape} differ in size")


def _confusion(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint pixel counts. Returns predicted ids [P], gt ids [G], counts [P, G] (0 rows/cols incl.)."""
    p_ids, p_inv = np.unique(pred.ravel(), return_inverse=True)
    g_ids, g_inv = np.unique(gt.ravel(), return_inverse=True)
    counts = np.bincount(p_inv * g_ids.size + g_inv, minlength=p_ids.size * g_ids.size)
    return p_ids, g_ids, counts.reshape(p_ids.size, g_ids.size)


def _hungarian_iou(p_ids: np.ndarray, g_ids: np.ndarray, inter: np.ndarray) -> dict[int, float]:
    """IoU of each non-zero gt id under the one-to-one matching maximising total IoU."""
    p_area = inter.sum(1)
    g_area = inter.sum(0)
    pm, gm = p_ids != 0, g_ids != 0
    inter = inter[np.ix_(pm, gm)].astype(np.float64)
    union = p_area[pm][:, None] + g_area[gm][None, :] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    out = {int(g): 0.0 for g in g_ids[gm]}
    if iou.size:
        r, c = linear_sum_assignment(-iou)
        for ri, ci in zip(r, c):
            out[int(g_ids[gm][ci])] = float(iou[ri, ci])
    return out


def evaluate_sequence(pred_maps: Sequence[np.ndarray], gt_maps: Sequence[np.ndarray], min_pixels: int = 1) -> SegmentationMetrics:
    """mIoU and temporal consistency of predicted instance maps.

    Args:
        pred_maps: per frame [H, W] int predicted ids (0 = none).
        gt_maps: per frame [H, W] int ground-truth ids (0 = background, ignored as an instance;
            predicted pixels on it still count against the predicted id's area).
        min_pixels: a gt object is evaluated in a frame only where it covers at least this many
            pixels; smaller appearances (a one-pixel sliver at the border) are void there: their
            pixels count for neither side. 1 = evaluate everything.
    Returns:
        SegmentationMetrics.
    """
    if len(pred_maps) != len(gt_maps):
        raise ValueError(f"{len(pred_maps)} predicted maps but {len(gt_maps)} ground-truth maps")
    if not pred_maps:
        raise ValueError("no frames to evaluate")
    totals: dict[tuple[int, int], int] = {}
    frame_scores = []
    last_id: dict[int, int] = {}
    pairs = agree = 0
    pred_seen: set[int] = set()
    for i, (pred, gt) in enumerate(zip(pred_maps, gt_maps)):
        pred = np.asarray(pred).astype(np.int64)
        gt = np.asarray(gt).astype(np.int64)
        _check(pred, gt, i)
        if min_pixels > 1:
            g_u, g_c = np.unique(gt, return_counts=True)
            tiny = g_u[(g_c < min_pixels) & (g_u != 0)]
            if tiny.size:
                keep = ~np.isin(gt, tiny)
                pred, gt = pred[keep], gt[keep]
        p_ids, g_ids, inter = _confusion(pred, gt)
        pred_seen.update(int(p) for p in p_ids if p != 0)
        for pi, p in enumerate(p_ids):
            for gi in np.nonzero(inter[pi])[0]:
                key = (int(p), int(g_ids[gi]))
                totals[key] = totals.get(key, 0) + int(inter[pi, gi])
        per = _hungarian_iou(p_ids, g_ids, inter)
        if per:
            frame_scores.append(float(np.mean(list(per.values()))))
        # majority predicted id of every visible gt object
        for gi, g in enumerate(g_ids):
            if g == 0:
                continue
            major = int(p_ids[int(np.argmax(inter[:, gi]))])
            if int(g) in last_id:
                pairs += 1
                agree += int(major != 0 and major == last_id[int(g)])
            last_id[int(g)] = major
    all_p = np.array(sorted({k[0] for k in totals}))
    all_g = np.array(sorted({k[1] for k in totals}))
    mat = np.zeros((all_p.size, all_g.size), dtype=np.int64)
    pi = {int(p): i for i, p in enumerate(all_p)}
    gi = {int(g): i for i, g in enumerate(all_g)}
    for (p, g), v in totals.items():
        mat[pi[p], gi[g]] = v
    per_inst = _hungarian_iou(all_p, all_g, mat)
    return SegmentationMetrics(
        miou=float(np.mean(list(per_inst.values()))) if per_inst else 0.0,
        frame_miou=float(np.mean(frame_scores)) if frame_scores else 0.0,
        consistency=agree / pairs if pairs else 1.0,
        num_gt_instances=len(per_inst),
        num_pred_instances=len(pred_seen),
        num_pairs=pairs,
        per_instance_iou=per_inst,
    )
