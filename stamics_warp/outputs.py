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

from stamics_warp.camera import invert_poses
from stamics_warp.data import RGBDDataset
from stamics_warp.data.base import relative_poses
from stamics_warp.eval.image import MaskMode, depth_l1, ms_ssim, psnr, ssim
from stamics_warp.eval.trajectory import ate, write_tum
from stamics_warp.exposure import expose
from stamics_warp.gaussians import GaussianMap
from stamics_warp.render import RenderSettings, render_map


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
    exposures: list[torch.Tensor] | None = None,
) -> tuple[dict, list[tuple[int, np.ndarray]]]:
    """Render the final map at the estimated poses and compare with the frames.

    With ``exposures`` ([2] per frame, estimated by tracking) each render is first shown at its
    frame's exposure (stamics_warp.exposure.expose), as the pose is its frame's estimate too.

    Every ``every``-th frame: PSNR and depth L1 over pixels with valid observed depth, SSIM,
    MS-SSIM and LPIPS on the whole image. Every ``splatam_every``-th frame (0: none), the
    ``splatam_*`` figures as SplaTAM's evaluation computes them, to compare with its tables: both
    images zeroed where depth is missing, PSNR over all pixels, MS-SSIM and LPIPS of the zeroed
    images, depth L1 over valid pixels (SplaTAM evaluates every 5th frame on Replica, only the
    first on TUM and ScanNet). Returns (metrics, [(frame, picture)] for a few frames).
    """
    from stamics_warp.eval.lpips import lpips

    model = _lpips_model(device)
    rows = {"psnr_db": [], "ssim": [], "ms_ssim": [], "lpips": [], "depth_l1_cm": []}
    ref_rows = {"splatam_psnr_db": [], "splatam_ms_ssim": [], "splatam_lpips": [], "splatam_depth_l1_cm": []}
    pictures = []
    indices = list(range(0, len(w2c), max(1, every)))
    ref_indices = list(range(0, len(w2c), splatam_every)) if splatam_every > 0 else []
    picture_at = set(indices[:: max(1, len(indices) // 3)][:3]) if indices else set()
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
        if i in picture_at:
            pictures.append((i, comparison_picture(frame.rgb, frame.depth, img.cpu().numpy(), out.depth.cpu().numpy())))
    metrics = {k: (float(np.mean(v)) if v else None) for k, v in rows.items()}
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


def comparison_picture(rgb: np.ndarray, depth: np.ndarray, rgb_render: np.ndarray, depth_render: np.ndarray) -> np.ndarray:
    """2 x 2 BGR picture: observed / rendered colour on top, observed / rendered depth below."""
    vmax = float(np.percentile(depth[depth > 0], 99)) if (depth > 0).any() else 1.0
    top = np.concatenate([rgb, rgb_render], 1)[..., ::-1]
    top = (np.clip(top, 0, 1) * 255).astype(np.uint8)
    bottom = np.concatenate([_depth_colour(depth, vmax), _depth_colour(depth_render, vmax)], 1)
    pic = np.concatenate([top, bottom], 0)
    for text, (x, y) in (("observed", (5, 15)), ("rendered", (rgb.shape[1] + 5, 15))):
        cv2.putText(pic, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return pic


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
                 stats: list[dict], progress: bool = True, exposures: list[torch.Tensor] | None = None) -> dict:
    """Compute every metric of a run and write trajectories, pictures and metrics.json.

    ``exposures``: the frames' estimated exposures, used only when ``cfg.tracking.exposure``.
    """
    n = len(w2c)
    est_c2w = invert_poses(w2c)
    timestamps = ds.timestamps()[:n]
    write_tum(out / "traj_est.txt", timestamps, est_c2w)
    gt_all = ds.gt_c2w()
    metrics: dict = {"dataset": ds.name, "frames": n, "gaussians": len(gmap),
                     "resolution": f"{ds.intrinsics.width}x{ds.intrinsics.height}", "device": str(device)}
    gt = None
    if gt_all is not None:
        gt = relative_poses(gt_all[:n])  # in the run's world frame, the first camera
        if np.all(np.isfinite(gt)):
            write_tum(out / "traj_gt.txt", timestamps, gt)
            if n >= 2:
                res = ate(est_c2w, gt)
                metrics.update(ate_rmse_cm=100 * res.rmse_m, ate_mean_cm=100 * res.mean_m,
                               ate_median_cm=100 * res.median_m, ate_max_cm=100 * res.max_m)
    cv2.imwrite(str(out / "trajectory.png"), trajectory_picture(est_c2w, gt))
    render_metrics, pictures = evaluate_rendering(gmap, ds, w2c, device, cfg.output.eval_every, cfg.render.settings(),
                                                  progress=progress, splatam_every=cfg.output.splatam_eval_every,
                                                  exposures=exposures if cfg.tracking.exposure else None)
    metrics.update(render_metrics)
    (out / "renders").mkdir(exist_ok=True)
    for i, pic in pictures[: cfg.output.image_frames]:
        cv2.imwrite(str(out / "renders" / f"frame{i:06d}.png"), pic)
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
    bad = [k for k, v in metrics.items() if isinstance(v, float) and not math.isfinite(v)]
    if bad:
        raise RuntimeError(f"refusing to write non-finite metrics {bad} to {out / 'metrics.json'}")
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def write_outputs(out: Path, cfg, ds: RGBDDataset, state, device, progress: bool) -> dict:
    """Evaluate and export at the end of a run."""
    metrics = evaluate_run(out, cfg, ds, state.gmap, state.w2c, device, state.stats, progress, state.exposures)
    est_c2w = invert_poses(state.w2c)
    from stamics_warp.export import export_scene

    if cfg.output.export_usd:
        try:
            export_scene(state.gmap, out / "map.usdc", poses_c2w=est_c2w, intrinsics=ds.intrinsics)
        except ImportError as exc:
            warnings.warn(f"USD export skipped: {exc}", stacklevel=2)
    if cfg.output.export_ply:
        export_scene(state.gmap, out / "map.ply")
    return metrics
