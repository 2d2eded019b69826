"""What a finished run writes: trajectories, metrics.json, pictures and the exported map."""
from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from stamics_warp.atomic import write_image, write_text
from stamics_warp.camera import invert_poses
from stamics_warp.data import RGBDDataset
from stamics_warp.data.base import relative_poses
from stamics_warp.eval.image import MaskMode, depth_l1, ms_ssim, psnr, ssim
from stamics_warp.eval.trajectory import ate, write_tum
from stamics_warp.exposure import expose
from stamics_warp.gaussians import GaussianMap
from stamics_warp.gravity import export_up
from stamics_warp.memory import run_peaks
from stamics_warp.render import RenderSettings, render_map
from stamics_warp.run_folder import (
    MAP_PLY_NAME, MAP_USD_NAME, METRICS_NAME, RENDER_GLOB, RENDERS_DIR, SEMANTICS_STRIP, TRAJ_EST_NAME, TRAJ_GT_NAME,
    TRAJECTORY_PICTURE, render_name,
)
from stamics_warp.semantics.codes import InstanceCodes
from stamics_warp.semantics.map_semantics import compact_ids, decode_render, read_targets
from stamics_warp.semantics.metrics import evaluate_sequence
from stamics_warp.semantics.visualize import colourise, make_strip, save_strip
from stamics_warp.spacing import evenly_spaced

#: Columns of the semantic strip picture.
STRIP_FRAMES = 6


def _lpips_model(device):
    from stamics_warp.eval.lpips import LpipsUnavailable, get_lpips_alex

    try:
        return get_lpips_alex(device)
    except LpipsUnavailable as exc:
        warnings.warn(f"LPIPS unavailable ({exc}); reported as null", stacklevel=2)
        return None


def evaluate_rendering(
    gmap: GaussianMap, ds: RGBDDataset, w2c: list[torch.Tensor], device: torch.device, every: int = 1,
    settings: RenderSettings = RenderSettings(check_inputs=False), progress: bool = True, splatam_every: int = 0,
    exposures: list[torch.Tensor] | None = None, codes: InstanceCodes | None = None,
    targets: dict[int, np.ndarray] | None = None, min_pixels: int = 64,
) -> tuple[dict, list[tuple[int, np.ndarray]]]:
    """Render the final map at the estimated poses and compare with the frames.

    With ``exposures`` ([2] per frame, estimated by tracking) each render is first shown at its
    frame's exposure (stamics_warp.exposure.expose), as the pose is its frame's estimate too.

    With ``codes`` (a run with semantics) the rendered channels are decoded into instance ids
    on every evaluated frame (``semantic_metrics``: against the data's ground-truth instances
    where it has them, and against the frames' final targets S_updated, ``targets``), and the
    pictures gain the semantic render and its reference.

    Every ``every``-th frame: PSNR and depth L1 over pixels with valid observed depth, SSIM,
    MS-SSIM and LPIPS on the whole image. Every ``splatam_every``-th frame (0: none), the
    ``splatam_*`` figures as SplaTAM's evaluation computes them, to compare with its tables: both
    images zeroed where depth is missing, PSNR over all pixels, MS-SSIM and LPIPS of the zeroed
    images, depth L1 over valid pixels (SplaTAM evaluates every 5th frame on Replica, only the
    first on TUM and ScanNet). Returns (metrics, [(frame, picture)] for a few frames).
    """
    from stamics_warp.eval.lpips import MIN_SIDE, lpips

    model = _lpips_model(device)
    if model is not None and min(ds.intrinsics.width, ds.intrinsics.height) < MIN_SIDE:
        warnings.warn(f"LPIPS needs images of at least {MIN_SIDE}x{MIN_SIDE}, these are "
                      f"{ds.intrinsics.width}x{ds.intrinsics.height}: reported as null", stacklevel=2)
        model = None
    rows = {"psnr_db": [], "ssim": [], "ms_ssim": [], "lpips": [], "depth_l1_cm": []}
    ref_rows = {"splatam_psnr_db": [], "splatam_ms_ssim": [], "splatam_lpips": [], "splatam_depth_l1_cm": []}
    pictures = []
    indices = list(range(0, len(w2c), max(1, every)))
    ref_indices = list(range(0, len(w2c), splatam_every)) if splatam_every > 0 else []
    picture_at = set(indices[:: max(1, len(indices) // 3)][:3]) if indices else set()
    semantic = None
    if codes is not None:
        labels = getattr(ds, "labels", None)
        gt_class = dict(labels.instance_class_ids) if labels is not None and labels.instance_class_ids else None
        inst, cls = gmap.instance_ids.detach().cpu(), gmap.class_ids.detach().cpu()
        keep = (inst > 0) & (cls >= 0)
        instance_class = dict(zip(inst[keep].tolist(), cls[keep].tolist()))
        semantic = SemanticAccumulator(codes, targets or {}, instance_class, gt_class, frames=indices)
    for i in tqdm(sorted(set(indices) | set(ref_indices)), desc="evaluate", unit="frame", disable=not progress,
                  leave=False):
        frame = ds[i]
        rgb = torch.from_numpy(frame.rgb).to(device)
        depth = torch.from_numpy(frame.depth).to(device)
        with torch.no_grad():
            out = render_map(gmap, w2c[i].to(device), ds.intrinsics, settings)
        color = out.color if exposures is None else expose(out.color, out.silhouette, exposures[i].to(device))
        img = color.clamp(0, 1)
        valid = depth > 0
        depth_l1_cm = 100.0 * float(depth_l1(out.depth, depth, mask=valid))
        if i in indices:
            rows["psnr_db"].append(float(psnr(img, rgb, mask=valid)))
            rows["ssim"].append(float(ssim(img, rgb)))
            if min(img.shape[:2]) > 160:
                rows["ms_ssim"].append(float(ms_ssim(img, rgb)))
            if model is not None:
                rows["lpips"].append(float(lpips(img, rgb, model=model)))
            rows["depth_l1_cm"].append(depth_l1_cm)
        if i in ref_indices:
            m = valid.unsqueeze(-1).to(img.dtype)
            ref_rows["splatam_psnr_db"].append(float(psnr(img, rgb, mask=valid, mask_mode=MaskMode.ZERO_FILL)))
            if min(img.shape[:2]) > 160:
                ref_rows["splatam_ms_ssim"].append(float(ms_ssim(img * m, rgb * m)))
            if model is not None:
                ref_rows["splatam_lpips"].append(float(lpips(img * m, rgb * m, model=model)))
            ref_rows["splatam_depth_l1_cm"].append(depth_l1_cm)
        rendered_ids = None
        if semantic is not None and i in indices:
            rendered_ids = semantic.add(i, out, frame.instance_ids, frame.rgb)
        if i in picture_at:
            semantic_pair = None
            if rendered_ids is not None:
                reference = frame.instance_ids if frame.instance_ids is not None else semantic.targets.get(i)
                semantic_pair = (rendered_ids, reference, "ground truth" if frame.instance_ids is not None else "S_updated")
            pictures.append((i, comparison_picture(frame.rgb, frame.depth, img.cpu().numpy(), out.depth.cpu().numpy(),
                                                   semantic_pair)))
    metrics = {k: (float(np.mean(v)) if v else None) for k, v in rows.items()}
    if semantic is not None:
        metrics.update(semantic.metrics(min_pixels))
        pictures.append((-1, semantic.strip()))
    metrics["evaluated_frames"] = len(indices)
    if ref_indices:
        metrics.update({k: (float(np.mean(v)) if v else None) for k, v in ref_rows.items()})
        metrics["splatam_evaluated_frames"] = ref_indices
    return metrics, pictures


def _depth_colour(depth: np.ndarray, vmax: float) -> np.ndarray:
    d = np.clip(depth / max(vmax, 1e-6), 0, 1)
    img = cv2.applyColorMap((d * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[depth <= 0] = 0
    return img


def comparison_picture(rgb: np.ndarray, depth: np.ndarray, rgb_render: np.ndarray, depth_render: np.ndarray,
                       semantic: tuple[np.ndarray, np.ndarray | None, str] | None = None) -> np.ndarray:
    """BGR picture: observed / rendered colour on top, observed / rendered depth below; with
    ``semantic`` = (rendered ids [H, W], reference ids [H, W] or None, its title) a third column
    shows the map's instance render over the rendered colour (top) and the reference (below),
    ids in the strip's stable colours."""
    vmax = float(np.percentile(depth[depth > 0], 99)) if (depth > 0).any() else 1.0
    top = np.concatenate([rgb, rgb_render], 1)[..., ::-1]
    top = (np.clip(top, 0, 1) * 255).astype(np.uint8)
    bottom = np.concatenate([_depth_colour(depth, vmax), _depth_colour(depth_render, vmax)], 1)
    titles = [("observed", 0), ("rendered", 1)]
    if semantic is not None:
        ids, reference, ref_title = semantic
        top = np.concatenate([top, colourise(ids, np.clip(rgb_render, 0, 1), alpha=0.7)[..., ::-1]], 1)
        ref = colourise(reference, rgb, alpha=0.7)[..., ::-1] if reference is not None else np.zeros_like(top[:, :rgb.shape[1]])
        bottom = np.concatenate([bottom, ref], 1)
        titles += [("map instances", 2)]
    pic = np.ascontiguousarray(np.concatenate([top, bottom], 0))
    for text, col in titles:
        cv2.putText(pic, text, (col * rgb.shape[1] + 5, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    if semantic is not None:
        cv2.putText(pic, semantic[2], (2 * rgb.shape[1] + 5, rgb.shape[0] + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return pic


def strip_columns(order: list[int]) -> list[int]:
    """The frames the semantic strip shows: STRIP_FRAMES spread evenly over ``order`` (sorted)."""
    return evenly_spaced(order, STRIP_FRAMES)


class SemanticAccumulator:
    """The semantic figures of a run's evaluation, gathered frame by frame (definitions in
    docs/evaluation.md).

    Args:
        codes: the run's instance codes.
        targets: frame -> [H, W] final target ids (S_updated), as the run wrote them.
        instance_class: the run's instance -> class id (its Gaussians' decoded classes), and
        gt_class: the data's instance -> class id (labels.json); with both, the class-level mIoU
            that semantic SLAM papers report (``semantic_class_miou``) is computed too.
        frames: the frames that will be added (None: keep every frame's image); only the strip's
            columns keep their colour image, so a long run's evaluation holds id images alone
            (compact_ids), not 2.4 MB of colour per frame at 600x340.
    """

    def __init__(self, codes: InstanceCodes, targets: dict[int, np.ndarray], instance_class: dict[int, int] | None = None,
                 gt_class: dict[int, int] | None = None, frames: list[int] | None = None) -> None:
        self.codes = codes
        self.strip_frames = None if frames is None else set(strip_columns(sorted(frames)))
        self.targets = targets
        self.instance_class = instance_class
        self.gt_class = gt_class
        self.class_inter: dict[int, int] = {}
        self.class_union: dict[int, int] = {}
        self.rendered: dict[int, np.ndarray] = {}
        self.gt: dict[int, np.ndarray] = {}
        self.images: dict[int, np.ndarray] = {}
        self.agree = 0
        self.with_target = 0
        self.seg_l1: list[float] = []

    def add(self, i: int, out, gt: np.ndarray | None, rgb: np.ndarray) -> np.ndarray:
        """Decode frame ``i``'s render (RenderOutput); returns its [H, W] instance ids."""
        ids = decode_render(self.codes, out.features, out.silhouette).cpu().numpy().astype(np.int64)
        self.rendered[i] = compact_ids(ids)
        if gt is not None:
            self.gt[i] = compact_ids(gt)
            if self.instance_class is not None and self.gt_class is not None and gt.shape == ids.shape:
                self._add_classes(ids, gt)
        if self.strip_frames is None or i in self.strip_frames:
            self.images[i] = rgb
        target = self.targets.get(i)
        if target is not None and target.shape == ids.shape:
            has = target > 0
            self.with_target += int(has.sum())
            self.agree += int((ids[has] == target[has]).sum())
            if bool(has.any()):
                t = torch.from_numpy(target.astype(np.int64)).to(out.features.device)
                codes = self.codes.encode(t)
                err = (out.features - codes).abs().mean(-1)
                self.seg_l1.append(float(err[t > 0].mean()))
        return ids

    def _add_classes(self, ids: np.ndarray, gt: np.ndarray) -> None:
        """Accumulate per-class intersections and unions over the pixels the data labels."""
        def lut(table: dict[int, int], values: np.ndarray) -> np.ndarray:
            size = int(max(max(table, default=0), int(values.max(initial=0)))) + 1
            dense = np.zeros(size, np.int64)  # 0: no class
            for k, c in table.items():
                if k >= 0:
                    dense[k] = c
            return dense[np.clip(values, 0, None)]

        valid = gt > 0
        pred = np.where(ids > 0, lut(self.instance_class, ids), 0)[valid]
        true = lut(self.gt_class, gt)[valid]
        for c in np.unique(true[true > 0]).tolist():
            p, t = pred == c, true == c
            self.class_inter[c] = self.class_inter.get(c, 0) + int((p & t).sum())
            self.class_union[c] = self.class_union.get(c, 0) + int((p | t).sum())

    def metrics(self, min_pixels: int) -> dict:
        order = sorted(self.rendered)
        m: dict = {"semantic_instances_rendered": len({int(v) for i in order for v in np.unique(self.rendered[i]) if v})}
        if order and len(self.gt) == len(order):
            gts, preds = [self.gt[i] for i in order], [self.rendered[i] for i in order]
            seq = evaluate_sequence(preds, gts, min_pixels=min_pixels)
            every = evaluate_sequence(preds, gts, min_pixels=1)
            m.update(semantic_miou=seq.miou, semantic_frame_miou=seq.frame_miou, semantic_consistency=seq.consistency,
                     semantic_miou_all_pixels=every.miou, semantic_consistency_all_pixels=every.consistency,
                     semantic_gt_instances=seq.num_gt_instances, semantic_min_pixels=min_pixels)
            if self.class_union:
                ious = [self.class_inter[c] / self.class_union[c] for c in sorted(self.class_union)]
                m.update(semantic_class_miou=float(np.mean(ious)), semantic_gt_classes=len(ious))
        with_targets = [i for i in order if i in self.targets]
        if with_targets:
            seq = evaluate_sequence([self.rendered[i] for i in with_targets], [self.targets[i] for i in with_targets],
                                    min_pixels=min_pixels)
            m.update(semantic_agreement=self.agree / max(self.with_target, 1), semantic_target_miou=seq.miou,
                     semantic_target_consistency=seq.consistency,
                     seg_l1=float(np.mean(self.seg_l1)) if self.seg_l1 else None,
                     semantic_target_frames=len(with_targets))
            if all(i in self.gt for i in with_targets):  # the masks' own figures, for comparison with the map's
                own = evaluate_sequence([self.targets[i] for i in with_targets], [self.gt[i] for i in with_targets],
                                        min_pixels=min_pixels)
                m.update(frontend_miou=own.miou, frontend_consistency=own.consistency)
        return m

    def strip(self) -> np.ndarray:
        """RGB strip: frames across, their image, the map's instance render, S_updated and the
        ground truth (where there is one) below: do labels stay put over time?"""
        cols = strip_columns(sorted(self.rendered))
        rows = [("map instance render (decoded channels)", [self.rendered[i] for i in cols])]
        if all(i in self.targets for i in cols):
            rows.append(("targets (S_updated)", [self.targets[i] for i in cols]))
        if all(i in self.gt for i in cols):
            rows.append(("ground truth", [self.gt[i] for i in cols]))
        return make_strip([self.images[i] for i in cols], rows, cols)


def trajectory_picture(est_c2w: np.ndarray, gt_c2w: np.ndarray | None, size: int = 600) -> np.ndarray:
    """Top view (x right, z up the picture) of the camera centres: estimate red, truth green."""
    est = est_c2w[:, :3, 3]
    pts = est if gt_c2w is None else np.concatenate([est, gt_c2w[:, :3, 3]])
    lo, hi = pts[:, [0, 2]].min(0), pts[:, [0, 2]].max(0)
    span = float(max(hi - lo)) or 1e-3
    margin = 40
    img = np.full((size, size, 3), 255, np.uint8)

    def to_px(p):
        xy = (p[:, [0, 2]] - lo) / span * (size - 2 * margin) + margin
        return np.stack([xy[:, 0], size - xy[:, 1]], 1).astype(np.int32)

    if gt_c2w is not None:
        cv2.polylines(img, [to_px(gt_c2w[:, :3, 3])], False, (60, 170, 60), 2, cv2.LINE_AA)
    cv2.polylines(img, [to_px(est)], False, (40, 40, 220), 1, cv2.LINE_AA)
    cv2.putText(img, "estimate", (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (40, 40, 220), 1, cv2.LINE_AA)
    if gt_c2w is not None:
        cv2.putText(img, "ground truth", (10, 40), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (60, 170, 60), 1, cv2.LINE_AA)
    cv2.putText(img, f"top view (x, z), {span * 100:.1f} cm across", (10, size - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                (0, 0, 0), 1, cv2.LINE_AA)
    return img


def evaluate_run(out: Path, cfg, ds: RGBDDataset, gmap: GaussianMap, w2c: list[torch.Tensor], device: torch.device,
                 stats: list[dict], progress: bool = True, exposures: list[torch.Tensor] | None = None,
                 codes: InstanceCodes | None = None) -> dict:
    """Compute every metric of a run and write trajectories, pictures and metrics.json.

    ``exposures``: the frames' estimated exposures, used only when ``cfg.tracking.exposure``.
    ``codes``: the run's instance codes (a run with semantics): adds the semantic figures, the
    semantic column of the pictures and ``semantics_strip.png``.
    """
    n = len(w2c)
    est_c2w = invert_poses(w2c)
    timestamps = ds.timestamps()[:n]
    write_tum(out / TRAJ_EST_NAME, timestamps, est_c2w)
    gt_all = ds.gt_c2w()
    metrics: dict = {"dataset": ds.name, "frames": n, "gaussians": len(gmap),
                     "resolution": f"{ds.intrinsics.width}x{ds.intrinsics.height}", "device": str(device)}
    gt = None
    if gt_all is not None:
        gt = relative_poses(gt_all[:n])  # in the run's world frame, the first camera
        if np.all(np.isfinite(gt)):
            write_tum(out / TRAJ_GT_NAME, timestamps, gt)
            if n >= 2:
                res = ate(est_c2w, gt)
                metrics.update(ate_rmse_cm=100 * res.rmse_m, ate_mean_cm=100 * res.mean_m,
                               ate_median_cm=100 * res.median_m, ate_max_cm=100 * res.max_m)
    write_image(out / TRAJECTORY_PICTURE, trajectory_picture(est_c2w, gt))
    targets = read_targets(out, list(range(n))) if codes is not None else None
    render_metrics, pictures = evaluate_rendering(gmap, ds, w2c, device, cfg.output.eval_every, cfg.render.settings(),
                                                  progress=progress, splatam_every=cfg.output.splatam_eval_every,
                                                  exposures=exposures if cfg.tracking.exposure else None,
                                                  codes=codes, targets=targets, min_pixels=cfg.semantics.min_mask_area)
    metrics.update(render_metrics)
    if codes is not None:
        metrics["semantic_map_instances"] = int(gmap.instance_ids[gmap.instance_ids >= 0].unique().numel())
        metrics["semantic_labelled_gaussians"] = float((gmap.instance_ids >= 0).float().mean()) if len(gmap) else 0.0
    renders = out / RENDERS_DIR
    renders.mkdir(exist_ok=True)
    chosen = [(i, pic) for i, pic in pictures if i >= 0][: cfg.output.image_frames]
    keep = {render_name(i) for i, _ in chosen}
    for old in renders.glob(RENDER_GLOB):  # an earlier evaluation's pictures of other frames are stale
        if old.name not in keep:
            old.unlink()
    for i, pic in chosen:
        write_image(renders / render_name(i), pic)
    strip = [pic for i, pic in pictures if i < 0]
    if strip:
        save_strip(out / SEMANTICS_STRIP, strip[0])
    else:
        (out / SEMANTICS_STRIP).unlink(missing_ok=True)
    if stats:
        frame_s = [s["frame_s"] for s in stats]
        # frame 0 maps for first_frame_iters: reported apart; the start-up before it as well
        if "startup_s" in stats[0]:
            metrics["startup_seconds"] = float(stats[0]["startup_s"])
        metrics.update(seconds_per_frame=float(np.mean(frame_s)),
                       first_frame_seconds=float(frame_s[0]),
                       seconds_per_frame_after_first=float(np.mean(frame_s[1:])) if len(frame_s) > 1 else float(frame_s[0]),
                       tracking_seconds_per_frame=float(np.mean([s["tracking_s"] for s in stats])),
                       tracking_iters_mean=float(np.mean([s["tracking_iters"] for s in stats[1:]])) if len(stats) > 1 else 0.0)
    if stats and all("mapping_s" in s for s in stats):  # checkpoints of older versions lack it
        metrics.update(mapping_seconds_per_frame=float(np.mean([s["mapping_s"] for s in stats])),
                       first_frame_mapping_seconds=float(stats[0]["mapping_s"]))
    if stats and all("semantics_s" in s for s in stats):
        metrics["semantics_seconds_per_frame"] = float(np.mean([s["semantics_s"] for s in stats]))
    metrics.update(run_peaks(stats or [], device))
    bad = [k for k, v in metrics.items() if isinstance(v, float) and not math.isfinite(v)]
    if bad:
        raise RuntimeError(f"refusing to write non-finite metrics {bad} to {out / METRICS_NAME}")
    write_text(out / METRICS_NAME, json.dumps(metrics, indent=2))
    return metrics


def write_outputs(out: Path, cfg, ds: RGBDDataset, state, device, progress: bool) -> dict:
    """Evaluate and export at the end of a run (the exports levelled: stamics_warp.gravity)."""
    metrics = evaluate_run(out, cfg, ds, state.gmap, state.w2c, device, state.stats, progress, state.exposures,
                           codes=state.instance_codes())
    est_c2w = invert_poses(state.w2c)
    from stamics_warp.export import export_scene

    up = None
    if cfg.output.export_usd or cfg.output.export_ply:
        up = export_up(state.up, state.gmap.means.detach().cpu().numpy(), est_c2w)
    if cfg.output.export_usd:
        try:
            export_scene(state.gmap, out / MAP_USD_NAME, poses_c2w=est_c2w, intrinsics=ds.intrinsics, up=up)
        except ImportError as exc:
            warnings.warn(f"USD export skipped: {exc}", stacklevel=2)
    if cfg.output.export_ply:
        export_scene(state.gmap, out / MAP_PLY_NAME, poses_c2w=est_c2w, up=up)
    return metrics
