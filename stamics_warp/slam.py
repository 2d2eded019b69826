"""The SLAM loop: track each frame, densify, map over keyframes, checkpoint, evaluate, export.

    >>> from stamics_warp.config import load_config
    >>> from stamics_warp.slam import run_slam
    >>> result = run_slam(load_config("default"), out_dir="outputs/default")
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import yaml
from tqdm import tqdm

from stamics_warp.atomic import atomic_path, write_text
from stamics_warp.camera import Intrinsics, invert_poses
from stamics_warp.config import SLAMConfig, config_to_dict
from stamics_warp.data import DatasetKind, LoadOptions, RGBDDataset, open_dataset
from stamics_warp.exposure import identity_exposure, to_map_exposure
from stamics_warp.gaussians import GaussianMap
from stamics_warp.gravity import UpDirection, dataset_up
from stamics_warp.keyframes import Keyframe, keyframe_overlaps, keyframe_points, keyframe_to_evict, select_keyframes
from stamics_warp.mapping import LateTarget, MappingGraphs, SemanticLoss, budget_views, densify, initial_map, map_budget, map_frames, map_is_finite, prune
from stamics_warp.memory import memory_peaks, release_cached, reset_peaks
from stamics_warp.render import RenderSettings, check_render_inputs, render_map
from stamics_warp.resume import DATA_KEY, check_frames, check_same_data, config_changes, data_identity, legacy_identity
from stamics_warp.run_folder import CHECKPOINT_NAME, CONFIG_NAME, WRITE_PROBE, check_run_folder
from stamics_warp.semantics.codes import InstanceCodes
from stamics_warp.semantics.config import SemanticResolution
from stamics_warp.semantics.map_semantics import MapSemantics, SemanticTarget
from stamics_warp.tracking import SemanticTrackingTarget, TrackingGraphs, constant_velocity, refine_with_semantics, track_frame

#: 2: semantics (the front end's state, the frames' targets, the instance codes); loads with
#: torch.load(weights_only=True): tensors, numbers, strings, lists and dicts only. Optional keys
#: added since (absent in older format-2 files): "data" (resume.data_identity), "up" (gravity).
CHECKPOINT_FORMAT = 2


class SLAMDiverged(RuntimeError):
    """Tracking or mapping produced a non-finite or implausible state."""


def choose_device(name: str) -> torch.device:
    """'auto' -> CUDA when torch and Warp both see a GPU, else CPU."""
    import warp as wp

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() and wp.is_cuda_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not (torch.cuda.is_available() and wp.is_cuda_available()):
        raise ValueError(f"device '{name}' requested but no CUDA device is visible to torch and Warp")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device '{name}': use cpu, cuda or auto")
    return dev


def open_sequence(cfg: SLAMConfig, data_root: str | Path | None = None, progress: bool = True) -> RGBDDataset:
    """The dataset a config names (generating the default scene when it is missing)."""
    d = cfg.data
    root = Path(data_root) if data_root is not None else Path(d.root)
    options = LoadOptions(start=d.start, end=d.end, stride=d.stride,
                          resize=tuple(d.resize) if d.resize else None, crop_edge=d.crop_edge,
                          depth_min=d.depth_min, depth_max=d.depth_max)
    # the camera, for every layout; what is given takes precedence over the layout's files
    kwargs: dict = dict(intrinsics=d.intrinsics, depth_scale=d.depth_scale, distortion=d.distortion,
                        undistort=d.undistort)
    if d.kind is DatasetKind.GENERATED:
        from stamics_warp.data.generated import NoiseSpec, SceneSpec

        noise = NoiseSpec(enabled=d.scene_noise)
        kwargs.update(spec=SceneSpec(seed=d.scene_seed, num_frames=d.scene_frames, width=d.scene_width,
                                     height=d.scene_height, noise=noise), progress=progress)
    elif d.kind is DatasetKind.TUM:
        kwargs.update(camera=d.tum_camera, max_dt=d.tum_max_dt)
    ds = open_dataset(d.kind, root, options, **kwargs)
    if len(ds) == 0:
        raise ValueError(f"{root}: the sequence has no frames after slicing (start={d.start}, end={d.end}, stride={d.stride})")
    return ds


def with_assumed_camera(cfg: SLAMConfig, ds: RGBDDataset) -> SLAMConfig:
    """``cfg`` with the camera the dataset resolved written out (data.intrinsics, depth_scale,
    distortion), so that the run's config.yaml says which camera it assumed and reopens the
    sequence with that same camera."""
    i = ds.native_intrinsics
    distortion = None if ds.distortion is None else [float(v) for v in ds.distortion]
    data = replace(cfg.data, intrinsics=[float(i.fx), float(i.fy), float(i.cx), float(i.cy)],
                   depth_scale=float(ds.depth_scale), distortion=distortion)
    return replace(cfg, data=data)


def run_settings(cfg: SLAMConfig) -> RenderSettings:
    """The render settings of a run: the config's, the semantic loss moving the geometry or not."""
    return replace(cfg.render.settings(), feature_geometry_grad=cfg.semantics.geometry_grad)


def warm_up(cfg: SLAMConfig, device: torch.device, semantic_stride: int = 1) -> float:
    """Pay the run's one-off start-up costs before its first frame. Returns their seconds.

    A few tracking and mapping iterations on a tiny synthetic wall load (compiling them on a
    first run) the Warp modules the loop launches, import what ``torch.optim.Adam`` imports on
    first use (torch._dynamo: 2.5 s on the 2-core CPU VM) and start the CUDA libraries, so that
    frame 0's time is its own work, as a later frame's is. Every kind of iteration the run has
    runs here: mapping with and without the semantic term (each its own backward kernel), the
    semantic pass at the run's ``semantic_stride`` (SemanticLoss.stride), the consistency
    iterations; a kind left out had its kernels compiled during frame 0 (0.5-0.9 s on an H100).
    Touches no state of the run.
    """
    t0 = time.perf_counter()
    size = 16 * max(1, semantic_stride)  # the strided semantic pass renders size / stride pixels across
    K = Intrinsics(fx=size, fy=size, cx=size / 2, cy=size / 2, width=size, height=size)
    rgb = torch.full((size, size, 3), 0.5, device=device)  # [H, W, 3]
    depth = torch.ones(size, size, device=device)  # [H, W]
    w2c = torch.eye(4, device=device)
    settings = run_settings(cfg)  # the run's kernels, not the config's defaults
    sc = cfg.semantics
    channels = sc.channels if sc.enabled else 0
    gmap = initial_map(rgb, depth, w2c, K, cfg.init, channels)
    track_frame(gmap, rgb, depth, K, w2c, replace(cfg.tracking, iters=3, coarse_iters=min(cfg.tracking.coarse_iters, 1)),
                settings)
    densify(gmap, rgb, depth, w2c, K, cfg.densify, cfg.init, settings)
    semantics = None
    target = None
    if channels:
        codes = InstanceCodes(channels)
        codes.add([1])
        # every 2nd iteration semantic: iterations 0 and 2 with the term, 1 and 3 without (eager, then captured)
        semantics = SemanticLoss(codes, sc.map_weight, sc.consistency_weight, sc.silhouette_threshold, 2,
                                 max(1, semantic_stride))
        target = SemanticTarget(torch.ones(size, size, dtype=torch.int64, device=device), updated=True)
        if sc.tracking_weight > 0:
            refine_with_semantics(gmap, rgb, depth, K, w2c, replace(cfg.tracking, iters=1), settings,
                                  SemanticTrackingTarget(codes.encode(target.ids), target.ids > 0, sc.tracking_weight))
    frame = Keyframe(0, w2c, rgb, depth, target)
    generator = torch.Generator().manual_seed(0)
    map_frames(gmap, [frame], K, replace(cfg.mapping, iters=4), settings, generator, semantics=semantics)
    if semantics is not None and sc.consistency and sc.consistency_iters > 0:
        map_frames(gmap, [frame], K, replace(cfg.mapping, iters=2), settings, generator, semantics=semantics,
                   in_order=True, features_only=not sc.geometry_grad)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - t0


@dataclass
class SLAMState:
    """Everything needed to continue a run (what checkpoint.pt holds)."""

    gmap: GaussianMap
    w2c: list[torch.Tensor]  # estimated world-to-camera per processed frame
    keyframe_ids: list[int]
    next_frame: int
    scene_radius: float
    rng_state: torch.Tensor
    stats: list[dict] = field(default_factory=list)
    exposures: list[torch.Tensor] = field(default_factory=list)  # [2] (log_gain, bias) per processed frame
    semantics: dict | None = None  # MapSemantics.state_dict() (None: a run without semantics)
    data: dict = field(default_factory=dict)  # resume.data_identity of the frames (a legacy subset: older files)
    up: UpDirection | None = None  # the dataset's up direction in the run's world (gravity.dataset_up)

    def instance_codes(self) -> InstanceCodes | None:
        """The run's instance codes (decoding the map's channels), or None without semantics."""
        return InstanceCodes.from_state_dict(self.semantics["codes"]) if self.semantics is not None else None


def save_checkpoint(path: Path, state: SLAMState, cfg: SLAMConfig, ds: RGBDDataset) -> None:
    payload = {
        "format": CHECKPOINT_FORMAT,
        "map": state.gmap.state_dict(),
        "w2c": [w.detach().cpu() for w in state.w2c],
        "exposures": [e.detach().cpu() for e in state.exposures],
        "poses_c2w": torch.from_numpy(invert_poses(state.w2c)),
        "intrinsics": ds.intrinsics.as_dict(),
        "keyframe_ids": list(state.keyframe_ids),
        "frame_index": state.next_frame,
        "scene_radius": state.scene_radius,
        "rng_state": state.rng_state,
        "stats": state.stats,
        "config": config_to_dict(cfg),
        "semantics": state.semantics,
        DATA_KEY: state.data,
        "up": state.up.to_dict() if state.up is not None else None,
    }
    with atomic_path(path) as tmp:  # an interruption or a full disk never leaves a half-written checkpoint
        torch.save(payload, str(tmp))


def load_checkpoint(path: Path, device: torch.device) -> tuple[SLAMState, dict]:
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint to resume from: {path}")
    try:
        # data, never code: a checkpoint holds tensors, numbers, strings, lists and dicts only
        payload = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{path}: cannot read checkpoint ({type(exc).__name__}: {exc}); a checkpoint written "
                         f"before format {CHECKPOINT_FORMAT} or by another program is not read") from None
    if not isinstance(payload, dict) or "format" not in payload:
        raise ValueError(f"{path}: not a stamics-warp SLAM checkpoint (format {CHECKPOINT_FORMAT})")
    if payload["format"] != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: checkpoint format {payload['format']}, this version reads format {CHECKPOINT_FORMAT} "
                         "(written by an older stamics-warp: rerun the sequence without --resume)")
    state = SLAMState(
        gmap=GaussianMap.from_state_dict(payload["map"], device=device, source=str(path)),
        w2c=[w.to(device) for w in payload["w2c"]],
        keyframe_ids=list(payload["keyframe_ids"]),
        next_frame=int(payload["frame_index"]),
        scene_radius=float(payload["scene_radius"]),
        rng_state=payload["rng_state"],
        stats=list(payload.get("stats", [])),
        # checkpoints written before exposure was estimated: every frame as the map
        exposures=[e.to(device) for e in payload.get("exposures", [])] or [identity_exposure(device) for _ in payload["w2c"]],
        semantics=payload.get("semantics"),
        data=payload.get(DATA_KEY) or legacy_identity(payload),
        up=UpDirection.from_dict(payload.get("up"), source=str(path)),
    )
    return state, payload.get("config", {})


def map_colours(rgb: torch.Tensor, exposure: torch.Tensor, cfg: SLAMConfig) -> torch.Tensor:
    """[H, W, 3] a frame's colours at the map's exposure (unchanged unless tracking estimates exposure)."""
    return to_map_exposure(rgb, exposure) if cfg.tracking.exposure else rgb


def frame_tensors(frame, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    rgb = torch.from_numpy(np.ascontiguousarray(frame.rgb, dtype=np.float32)).to(device)
    depth = torch.from_numpy(np.ascontiguousarray(frame.depth, dtype=np.float32)).to(device)
    if not (torch.isfinite(rgb).all() and torch.isfinite(depth).all()):
        raise ValueError(f"frame {frame.index}: colour or depth contains NaN/inf")
    return rgb, depth


@dataclass
class SLAMResult:
    out_dir: Path
    gmap: GaussianMap
    est_c2w: np.ndarray  # [T, 4, 4]
    metrics: dict


def run_slam(
    cfg: SLAMConfig,
    out_dir: str | Path,
    data_root: str | Path | None = None,
    max_frames: int | None = None,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
    overwrite: bool = False,
) -> SLAMResult:
    """Run the whole pipeline and write the output folder.

    Everything a user can get wrong is checked before the run changes anything in ``out_dir``
    (stamics_warp.run_folder's rule, the checkpoint's data and frame count).

    Args:
        cfg: the configuration.
        out_dir: output folder (created); a folder that is not empty needs ``resume`` or ``overwrite``.
        data_root: overrides cfg.data.root (and is recorded in config.yaml as such).
        max_frames: process at most this many frames.
        resume: continue from out_dir/checkpoint.pt (its data must be this run's).
        progress: show a progress bar.
        stop_after: stop (after checkpointing) once this many frames are processed, without the
            final evaluation; used to test resuming.
        overwrite: replace the run in out_dir (only a run's own files are removed).
    Raises:
        ValueError (RunFolderError, ConfigError...): a user error, before any work.
        FileNotFoundError: no checkpoint to resume, or missing data.
        SLAMDiverged: tracking or mapping failed (the last good checkpoint is kept).
    """
    if max_frames is not None and max_frames < 1:
        raise ValueError(f"--frames must be >= 1, got {max_frames}")
    out = Path(out_dir)
    plan = check_run_folder(out, resume=resume, overwrite=overwrite)
    device = choose_device(cfg.device)
    if data_root is not None:  # config.yaml then names the data the run read (evaluate.py reads it back)
        cfg = replace(cfg, data=replace(cfg.data, root=str(data_root)))
    ckpt_path = out / CHECKPOINT_NAME
    state = None
    if resume:
        state, saved_cfg = load_checkpoint(ckpt_path, device)
        check_same_data(ckpt_path, state.data, data_identity(cfg))  # before opening: that may generate a scene
        if cfg.semantics.enabled and state.semantics is None:
            raise ValueError(f"{ckpt_path}: written without semantics, but semantics.enabled is true: resume with "
                             "--set semantics.enabled=false or rerun")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / WRITE_PROBE
        probe.touch()
        probe.unlink()
    except OSError as exc:
        raise ValueError(f"output folder {out} is not writable ({exc.strerror})") from None
    ds = open_sequence(cfg, None, progress)
    cfg = with_assumed_camera(cfg, ds)  # config.yaml and the checkpoint say which camera the run assumed
    K = ds.intrinsics
    n_frames = len(ds) if max_frames is None else min(len(ds), max_frames)
    identity = data_identity(cfg, ds)
    if state is not None:
        check_same_data(ckpt_path, state.data, identity)
        check_frames(ckpt_path, state.next_frame, n_frames, len(ds), max_frames)
        changes = config_changes(saved_cfg, cfg) if saved_cfg else []
        if changes:
            warnings.warn(f"resuming {ckpt_path} with a config that differs from the one it was written with: "
                          + "; ".join(changes[:8]) + (f"; ... ({len(changes)} keys)" if len(changes) > 8 else ""),
                          stacklevel=2)
        state.data = identity
    plan.apply()  # every check passed: now the previous run's files may go
    up = state.up if state is not None and state.up is not None else dataset_up(ds)
    settings = run_settings(cfg)
    gen = torch.Generator().manual_seed(cfg.seed)
    if state is not None:
        gen.set_state(state.rng_state)
    write_text(out / CONFIG_NAME, yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
    semantics = None
    if cfg.semantics.enabled:
        # on a GPU the frames are segmented beside tracking (a worker thread): the host waits there
        semantics = MapSemantics(cfg.semantics.backends_on(device), device, out, labels=getattr(ds, "labels", None),
                                 background=device.type == "cuda")
        if state is not None:
            semantics.load_state_dict(state.semantics, source=str(ckpt_path))
    # overlapped: the front end's host work runs while the GPU runs the frame's first mapping iterations
    overlapped = (semantics is not None and cfg.semantics.overlapped_on(device) and cfg.semantics.tracking_weight == 0)

    sc = cfg.semantics
    semantic_stride = sc.frontend_factor(K.width) if sc.resolution is SemanticResolution.FRONTEND else 1

    def semantic_loss() -> SemanticLoss | None:
        if semantics is None:
            return None
        return SemanticLoss(semantics.codes, sc.map_weight, sc.consistency_weight if sc.consistency else 0.0,
                            sc.silhouette_threshold, sc.mapping_every, semantic_stride)

    def held_frame(i: int) -> Keyframe:
        """A processed frame rebuilt from the dataset (resuming)."""
        rgb, depth = frame_tensors(ds[i], device)
        target = semantics.target(i) if semantics is not None else None
        return Keyframe(i, state.w2c[i], map_colours(rgb, state.exposures[i], cfg), depth, target)

    keyframes: list[Keyframe] = []
    judged_points: dict[int, torch.Tensor] = {}  # per keyframe, the points eviction judges its view by (max_keyframes)
    window: dict[int, Keyframe] = {}  # frames of the open semantic window: the consistency iterations map them
    if state is not None:
        keyframes = [held_frame(i) for i in state.keyframe_ids]
        by_index = {kf.index: kf for kf in keyframes}
        if semantics is not None:
            window = {i: by_index.get(i) or held_frame(i) for i in semantics.open_window}

    def consistency_pass() -> None:
        """Map the frames of every window the graph closed whose labels it changed, with L_sc."""
        closed_ids, changed_ids = semantics.pop_closed()
        closed = [window.pop(j) for j in closed_ids if j in window]
        changed_set = set(changed_ids)
        changed = [kf for kf in closed if kf.index in changed_set]
        if changed and cfg.semantics.consistency and cfg.semantics.consistency_iters > 0:
            map_frames(state.gmap, changed, K, cfg.mapping, settings, gen,
                       iters=cfg.semantics.consistency_iters * len(changed), semantics=semantic_loss(), in_order=True,
                       features_only=not cfg.semantics.geometry_grad)
        keyframe_set = set(state.keyframe_ids)
        for kf in closed:
            if kf.index not in keyframe_set:
                semantics.release(kf.index)

    startup_s = warm_up(cfg, device, semantic_stride)
    reset_peaks(device)
    bar = tqdm(total=n_frames, initial=state.next_frame if state else 0, desc="SLAM", unit="frame", disable=not progress,
               dynamic_ncols=True)
    t_start = time.perf_counter()
    start_frame = state.next_frame if state else 0
    # the frames' tracking and mapping iterations replayed from one frame to the next (CUDA graphs only)
    kept = device.type == "cuda" and settings.cuda_graphs
    tracking_graphs, mapping_graphs = (TrackingGraphs(), MappingGraphs()) if kept else (None, None)
    # ground truth is re-expressed relative to the first camera, the run's world frame
    gt_origin = ds[0].c2w if cfg.tracking.use_gt_pose else None
    for i in range(start_frame, n_frames):
        frame = ds[i]
        rgb, depth = frame_tensors(frame, device)
        t0 = time.perf_counter()
        if semantics is not None:
            semantics.prefetch(frame)
        if not bool((depth > 0).any()):
            raise ValueError(f"frame {i} ({ds.name}): no valid depth pixel; cannot track or map it")
        observed = None  # the map rendered at the tracked pose (semantic prior, densification)
        if i == 0:
            # World frame = the first camera (as SplaTAM): with a far-away origin the quaternion
            # and translation of world-to-camera couple (a small rotation moves the camera
            # centre by |t| x angle) and tracking drifts (measured: 1.6 cm on a 0.2 cm step).
            w2c = torch.eye(4, device=device)
            track_stats = {"iters": 0, "loss": 0.0}
        else:
            prev = state.w2c[i - 1]
            init = constant_velocity(prev, state.w2c[i - 2]) if (cfg.tracking.constant_velocity and i >= 2) else prev
            exposure = state.exposures[i - 1]  # exposure changes smoothly: the previous frame's to start
            if gt_origin is not None and frame.c2w is not None:
                w2c = torch.from_numpy(np.linalg.inv(frame.c2w) @ gt_origin).float().to(device)
                track_stats = {"iters": 0, "loss": 0.0}
            else:
                res = track_frame(state.gmap, rgb, depth, K, init, cfg.tracking, settings, init_exposure=exposure,
                                  graphs=tracking_graphs)
                w2c, exposure = res.w2c, res.exposure
                track_stats = {"iters": res.iterations, "loss": res.loss}
            check_step(w2c, prev, i, cfg, ckpt_path)
            rgb = map_colours(rgb, exposure, cfg)  # densification and mapping see the map's exposure
            with torch.no_grad():
                observed = render_map(state.gmap, w2c, K, settings)
        t_track = time.perf_counter() - t0

        # the front end labels the frame with its tracked pose; the map's ids are its prior
        target = None
        t_sem = time.perf_counter()
        late = None  # the overlapped pipeline: the frame is labelled during its mapping iterations
        if semantics is not None:
            pending = semantics.begin(frame, w2c, observed, depth)
            if overlapped and i > 0 and i % cfg.mapping.every == 0:
                late = overlapped_labels(semantics, pending, w2c, K, depth, cfg.semantics.overlap_iters)
            else:
                target = semantics.finish(pending)
                merges = semantics.pop_merges()
                if merges and state is not None:
                    state.gmap.features = semantics.recode_merged(state.gmap.features, merges)
                if target is not None and state is not None:
                    state.gmap.features = semantics.label_unlabelled(state.gmap.features, state.gmap.means, w2c, K,
                                                                     target, depth)
            if i > 0 and target is not None and cfg.semantics.tracking_weight > 0 and gt_origin is None:
                codes = semantics.codes.encode(target.ids)
                refined = refine_with_semantics(state.gmap, rgb, depth, K, w2c, cfg.tracking, settings,
                                                SemanticTrackingTarget(codes, target.ids > 0, cfg.semantics.tracking_weight),
                                                exposure if cfg.tracking.exposure else None)
                if np.isfinite(refined.loss):
                    check_step(refined.w2c, state.w2c[i - 1], i, cfg, ckpt_path)
                    w2c = refined.w2c
                    track_stats["iters"] += refined.iterations
                    with torch.no_grad():
                        observed = render_map(state.gmap, w2c, K, settings)
        t_sem = time.perf_counter() - t_sem
        # overlapped: new Gaussians start with zero channels and take their pixel's code once the
        # frame is labelled (label_unlabelled in the mapping iterations)
        features_image = semantics.initial_features(target, depth.shape) if semantics is not None else None

        if i == 0:
            gmap = initial_map(rgb, depth, w2c, K, cfg.init, features_image.shape[-1] if features_image is not None else 0,
                               features_image)
            check_render_inputs(gmap.means, gmap.log_radii, gmap.opacity_logits, gmap.colors, gmap.features, w2c, K)
            scene_radius = float(depth.max()) / cfg.mapping.scene_radius_divisor
            state = SLAMState(gmap=gmap, w2c=[w2c], keyframe_ids=[], next_frame=0, scene_radius=scene_radius,
                              rng_state=gen.get_state(), exposures=[identity_exposure(device)], data=identity, up=up)
        else:
            state.w2c.append(w2c)
            state.exposures.append(exposure)

        # densify, then map over the current frame and its best-overlapping keyframes
        added = 0
        if i > 0:
            state.gmap, added = densify(state.gmap, rgb, depth, w2c, K, cfg.densify, cfg.init, settings, features_image,
                                        render_out=observed)
        current = Keyframe(i, w2c, rgb, depth, target)
        map_stats = {"loss": float("nan")}
        t_map = time.perf_counter()
        if i % cfg.mapping.every == 0:
            overlaps = keyframe_overlaps(depth, w2c, keyframes, K, cfg.mapping.overlap_samples, gen)
            chosen = [keyframes[j] for j in select_keyframes(overlaps, cfg.mapping.window)]
            mres = map_frames(state.gmap, chosen + [current], K, cfg.mapping, settings, gen,
                              iters=cfg.mapping.first_frame_iters if i == 0 else None, semantics=semantic_loss(),
                              late=late, graphs=mapping_graphs)
            map_stats = {"loss": mres.loss}
            if late is not None:
                target = current.target
                t_sem += late.host_seconds
        if target is not None:
            window[i] = current
        is_keyframe = i % cfg.mapping.keyframe_every == 0 or i == n_frames - 1
        if is_keyframe:
            keyframes.append(current)
            state.keyframe_ids.append(i)
            if 0 < cfg.mapping.max_keyframes < len(keyframes):
                for kf in keyframes:
                    if kf.index not in judged_points:
                        judged_points[kf.index] = keyframe_points(kf, K, cfg.mapping.overlap_samples)
                evicted = keyframes.pop(keyframe_to_evict([judged_points[kf.index] for kf in keyframes],
                                                          torch.stack([kf.w2c for kf in keyframes]), K))
                del judged_points[evicted.index]
                state.keyframe_ids.remove(evicted.index)
                if semantics is not None and evicted.index not in window:
                    semantics.release(evicted.index)  # a frame of the open window is released when it closes
        if semantics is not None:
            if i == n_frames - 1:
                semantics.flush()  # the last, partial window
            consistency_pass()
        over_budget = 0
        if i % cfg.mapping.every == 0:
            state.gmap, _ = prune(state.gmap, cfg.mapping, state.scene_radius)
            # scored on every keyframe's pose, so the views of keyframes max_keyframes evicted keep
            # their surfaces (office0 500 frames, 30 held: depth L1 1.96 -> 1.56 cm; docs/benchmarks.md)
            views = budget_views(state.w2c, i, cfg.mapping.keyframe_every, cfg.mapping.budget_max_views)
            state.gmap, over_budget = map_budget(state.gmap, cfg.mapping, views, K, settings)
            if not map_is_finite(state.gmap):
                raise SLAMDiverged(f"frame {i}: mapping produced non-finite Gaussians; last good checkpoint: {ckpt_path}")
        t_end = time.perf_counter()
        dt = t_end - t0
        # mapping_s covers keyframe selection, map_frames (and the consistency iterations), pruning
        # and the Gaussian budget (map_frames ends with a host read of its loss, so the time includes the GPU's work)
        state.stats.append({"frame": i, "tracking_iters": track_stats["iters"], "tracking_loss": track_stats["loss"],
                            "tracking_s": t_track, "semantics_s": t_sem, "mapping_s": t_end - t_map, "frame_s": dt,
                            "gaussians": len(state.gmap), "added": added, "over_budget_removed": over_budget,
                            "keyframe": is_keyframe,
                            "mapping_loss": map_stats["loss"], **memory_peaks(device)})
        # the frame's figures are read first: they show what the device held before the release
        state.stats[-1]["cache_released"] = release_cached(device)
        if i == 0:
            state.stats[0]["startup_s"] = startup_s  # slam.warm_up, before frame 0
        state.next_frame = i + 1
        state.rng_state = gen.get_state()
        bar.update(1)
        bar.set_postfix(track_it=track_stats["iters"], track_loss=f"{track_stats['loss']:.3g}",
                        gaussians=f"{len(state.gmap):,}", fps=f"{(i + 1 - start_frame) / (time.perf_counter() - t_start):.2f}")
        done = state.next_frame
        if done % cfg.output.checkpoint_every == 0 or done == n_frames or (stop_after is not None and done >= stop_after):
            if semantics is not None:
                decode_map(state.gmap, semantics)
                state.semantics = semantics.state_dict()
            save_checkpoint(ckpt_path, state, cfg, ds)
        if stop_after is not None and done >= stop_after and done < n_frames:
            bar.close()
            if kept:
                tracking_graphs.close()
                mapping_graphs.close()
            return SLAMResult(out, state.gmap, invert_poses(state.w2c), {})
    bar.close()
    if kept:  # the graphs' memory back before the outputs' renders
        tracking_graphs.close()
        mapping_graphs.close()

    from stamics_warp.outputs import write_outputs

    metrics = write_outputs(out, cfg, ds, state, device, progress)
    return SLAMResult(out, state.gmap, invert_poses(state.w2c), metrics)


def check_step(w2c: torch.Tensor, prev: torch.Tensor, i: int, cfg: SLAMConfig, ckpt_path: Path) -> None:
    """SLAMDiverged when a tracked pose is not finite or jumps further than tracking.max_step_m."""
    # on the host: one copy of 32 numbers (the device's matrix inverses took 3.7 ms a frame, H200)
    pose, last = torch.stack([w2c.detach(), prev.detach()]).double().cpu().numpy()
    if not np.isfinite(pose).all():
        raise SLAMDiverged(f"frame {i}: tracking produced a non-finite pose; last good checkpoint: {ckpt_path}")
    step = float(np.linalg.norm(np.linalg.inv(pose)[:3, 3] - np.linalg.inv(last)[:3, 3]))
    if step > cfg.tracking.max_step_m:
        raise SLAMDiverged(f"frame {i}: tracked camera jumped {step:.2f} m in one frame; last good checkpoint: {ckpt_path}")


@dataclass
class OverlappedLabels(LateTarget):
    """LateTarget of the overlapped pipeline; ``host_seconds``: the host time it took."""

    host_seconds: float = 0.0


def overlapped_labels(semantics: MapSemantics, pending, w2c: torch.Tensor, K: Intrinsics, depth: torch.Tensor,
                      at_iteration: int) -> OverlappedLabels:
    """The frame's labels made at mapping iteration ``at_iteration`` (SemanticsConfig.pipeline):
    the front end labels the frame, then the Gaussians' channels are recoded for the graph's merges
    and those still without an instance take their pixel's code, as in the serial pipeline."""
    late: OverlappedLabels

    def resolve():
        t0 = time.perf_counter()
        target = semantics.finish(pending)
        late.host_seconds += time.perf_counter() - t0
        return target

    merges: dict[int, int] = {}

    def apply(features: torch.Tensor, means: torch.Tensor, target) -> torch.Tensor:
        t0 = time.perf_counter()
        merges.update(semantics.pop_merges())  # popped once; a rerun of the iterations reapplies them
        features = semantics.recode_merged(features, merges)
        if target is not None:
            features = semantics.label_unlabelled(features, means, w2c, K, target, depth)
        late.host_seconds += time.perf_counter() - t0
        return features

    late = OverlappedLabels(at_iteration, resolve, apply)
    return late


def decode_map(gmap: GaussianMap, semantics: MapSemantics) -> None:
    """Give every Gaussian the instance and class ids its channels decode to, and the class names;
    write the run's instance table (semantics/instances.json)."""
    gmap.instance_ids, gmap.class_ids, gmap.class_names, gmap.instance_names = semantics.decode_gaussians(gmap.features)
    semantics.write_instance_table(gmap.instance_ids)
