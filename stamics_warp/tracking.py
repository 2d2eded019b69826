"""Camera tracking: optimise the pose of a new frame with the map fixed.

Loss (SplaTAM, the paper's geometric part): sum over pixels with valid depth and silhouette above
a threshold of w_d |D - D_obs| + w_c |C - C_obs|, depth outliers (error above k x the median)
excluded; the pixel set is fixed at the initial pose, and D and C are divided by the silhouette.
With ``depth_noise_exponent`` > 0 a pixel's depth term is weighted by (median depth / D_obs)^that,
the inverse of a depth noise that grows with distance (a structured-light sensor's).
The pose is a unit quaternion (w, x, y, z) and a translation of world-to-camera; the lowest-loss
pose over the iterations is kept, and iterations stop once the loss stops improving.
With ``coarse_iters`` > 0 a stage on the frame downsampled by ``coarse_factor`` runs first and
hands its best pose to the full-resolution stage (coarse to fine, for fast motion). With
``exposure`` the frame's affine exposure (stamics_warp.exposure) is optimised with the pose: the
colour term compares exp(a) C / s + b with the observation.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from stamics_warp.camera import Intrinsics, pose_matrix, rotmat_to_quat
from stamics_warp.config import TrackingConfig
from stamics_warp.exposure import expose, identity_exposure
from stamics_warp.gaussians import PARAM_NAMES, GaussianMap, fill_slots
from stamics_warp.graphs import StepGraph, can_replay, clear_optimiser_state
from stamics_warp.losses import fused_tracking_loss, semantic_l1
from stamics_warp.optim import adam
from stamics_warp.render import IntersectionBudget, RenderSettings, render_map, run_with_budget


@dataclass
class TrackingResult:
    """Outcome of tracking one frame.

    Attributes:
        w2c: [4, 4] best world-to-camera found.
        loss: its loss; iterations: how many ran; initial_loss: loss at the initial pose.
        exposure: [2] (log_gain, bias) found with it (the initial one when not optimised).
    """

    w2c: torch.Tensor
    loss: float
    initial_loss: float
    iterations: int
    exposure: torch.Tensor


def tracking_mask(out, depth: torch.Tensor, cfg: TrackingConfig) -> torch.Tensor:
    """[H, W] pixels that enter the tracking loss: valid depth, well covered by the map, and not
    depth outliers (error above ``outlier_factor`` x the median)."""
    mask = (depth > 0) & (out.silhouette.detach() > cfg.silhouette_threshold)
    if cfg.outlier_factor > 0 and bool(mask.any()):
        err = (out.normalized_depth.detach() - depth).abs()
        mask = mask & (err < cfg.outlier_factor * err[mask].median().clamp_min(1e-6))
    return mask


def tracking_weights(mask: torch.Tensor, depth: torch.Tensor, cfg: TrackingConfig) -> torch.Tensor:
    """[H, W, 2] per-pixel weights of the depth and the colour term: ``depth_weight`` x
    (median masked depth / D_obs)^``depth_noise_exponent`` and ``color_weight`` inside ``mask``
    ([H, W], bool or 0/1), 0 outside.

    The exponent weights depth residuals by the inverse of the sensor's noise (a structured-light
    camera's grows as the square of the distance: exponent 2); 0 weights every pixel alike.
    """
    inside = mask.bool()
    m = inside.float()
    depth_term = m * cfg.depth_weight
    if cfg.depth_noise_exponent > 0 and bool(inside.any()):
        ref = depth[inside].median()
        # the power only inside: outside, a depth of 0 would give inf, and inf x 0 = NaN
        scale = torch.where(inside, ref / depth.clamp_min(1e-6), torch.ones((), device=depth.device))
        depth_term = depth_term * scale**cfg.depth_noise_exponent
    return torch.stack([depth_term, m * cfg.color_weight], dim=-1)


def tracking_loss(out, rgb: torch.Tensor, depth: torch.Tensor, cfg: TrackingConfig,
                  weights: torch.Tensor | None = None, exposure: torch.Tensor | None = None) -> torch.Tensor:
    """Weighted L1 of depth and colour summed over the pixels:
    sum_p a_p |D_p / s_p - D_obs_p| + b_p sum_c |C_pc / s_p - C_obs_pc|, s = max(silhouette, 1e-3),
    with (a_p, b_p) the ``weights`` [H, W, 2] (default: ``tracking_weights`` of ``tracking_mask``).

    rgb [H, W, 3], depth [H, W]. Depth and colour are divided by the silhouette first: the raw
    sums are short by (1 - silhouette), a bias that pulls the pose wherever coverage is partial.
    With ``exposure`` [2] (log_gain a, bias b), C is exp(a) C + b S (stamics_warp.exposure.expose),
    so the colour term compares exp(a) C / s + b with C_obs. Computed by fused Warp kernels
    (stamics_warp.losses): fewer launches per tracking iteration.
    """
    if weights is None:
        weights = tracking_weights(tracking_mask(out, depth, cfg), depth, cfg)
    color = out.color if exposure is None else expose(out.color, out.silhouette, exposure)
    return fused_tracking_loss(color, out.depth, out.silhouette, rgb, depth, weights)


def gain_from_ratio(out, rgb: torch.Tensor, mask: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """0-dim log gain that matches the summed brightness of ``rgb`` - ``bias`` over ``mask`` with
    that of the render (colour over silhouette), clamped to gains of 1/4 to 4; on the device.

    The start of the exposure's optimisation: a ratio of sums is unbiased by the noise and the
    misalignment of the initial pose, and Adam's steps of ``lr_exposure`` refine it from there
    (alone they would need 100 iterations at 0.001 for a 10% change).
    """
    seen = (out.color.detach() / out.silhouette.detach().clamp_min(1e-3).unsqueeze(-1) * mask.unsqueeze(-1)).sum()
    observed = ((rgb - bias) * mask.unsqueeze(-1)).sum()
    return torch.log((observed / seen.clamp_min(1e-6)).clamp(0.25, 4.0))


def quat_trans_from_w2c(w2c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(quaternion w, x, y, z [4], translation [3]) of a [4, 4] pose."""
    q = torch.tensor(rotmat_to_quat(w2c[:3, :3].detach().cpu().double().numpy()), dtype=torch.float32)
    return q.to(w2c.device), w2c[:3, 3].detach().clone().float()


def downsample_frame(rgb: torch.Tensor, depth: torch.Tensor, intrinsics: Intrinsics, factor: int
                     ) -> tuple[torch.Tensor, torch.Tensor, Intrinsics]:
    """The frame at 1/``factor`` resolution, for the coarse tracking stage.

    Colour is the mean of each factor x factor block; depth is the mean of a block only where
    every pixel of it has depth (0 elsewhere: a block across an edge or a hole would average
    surfaces that do not exist). The last rows and columns that fill no whole block are dropped.
    Args:
        rgb: [H, W, 3]; depth: [H, W] (0 = none); intrinsics: of the full-resolution frame.
    Returns:
        rgb [H // factor, W // factor, 3], depth [H // factor, W // factor], their intrinsics.
    """
    if factor < 1:
        raise ValueError(f"downsample factor must be >= 1, got {factor}")
    h, w = depth.shape[0] // factor, depth.shape[1] // factor
    if h < 1 or w < 1:
        raise ValueError(f"a {depth.shape[1]}x{depth.shape[0]} frame is too small to downsample by {factor}")
    blocks = rgb[: h * factor, : w * factor].reshape(h, factor, w, factor, 3)
    small_rgb = blocks.mean(dim=(1, 3))  # [h, w, 3]
    dblocks = depth[: h * factor, : w * factor].reshape(h, factor, w, factor)
    complete = (dblocks > 0).all(dim=3).all(dim=1)  # [h, w]
    small_depth = torch.where(complete, dblocks.mean(dim=(1, 3)), torch.zeros((), device=depth.device))
    K = intrinsics
    small_K = Intrinsics(K.fx / factor, K.fy / factor, (K.cx + 0.5) / factor - 0.5, (K.cy + 0.5) / factor - 0.5, w, h)
    return small_rgb.contiguous(), small_depth.contiguous(), small_K


def constant_velocity(prev: torch.Tensor, prev2: torch.Tensor) -> torch.Tensor:
    """Predicted w2c from the two previous ones: same relative motion again."""
    delta = prev @ torch.linalg.inv(prev2)
    return delta @ prev


def early_stop(losses: list[float], cfg: TrackingConfig) -> tuple[int, int] | None:
    """Where iterations stop, given the losses of iterations 1, 2, ... so far.

    The rule: stop at a non-finite loss, or once the loss has not improved by ``early_stop_rel``
    for ``early_stop_patience`` iterations, or after ``iters``.
    Returns:
        (iterations run, 1-based iteration of the lowest loss) once stopped, else None. The
        lowest loss is 0 when the first loss is already non-finite.
    """
    best, best_it, since_best = float("inf"), 0, 0
    for it, value in enumerate(losses, start=1):
        if not math.isfinite(value):
            return it, best_it  # the best pose so far stands; slam.py checks it
        since_best = 0 if value < best * (1.0 - cfg.early_stop_rel) else since_best + 1
        if value < best:
            best, best_it = value, it
        if (cfg.early_stop_patience and since_best >= cfg.early_stop_patience) or it == cfg.iters:
            return it, best_it
    return None


def track_frame(
    gmap: GaussianMap,
    rgb: torch.Tensor,
    depth: torch.Tensor,
    intrinsics: Intrinsics,
    init_w2c: torch.Tensor,
    cfg: TrackingConfig,
    settings: RenderSettings,
    init_exposure: torch.Tensor | None = None,
    graphs: TrackingGraphs | None = None,
) -> TrackingResult:
    """Optimise the world-to-camera pose of one frame against the fixed map.

    Args:
        gmap: the map (not modified).
        rgb: [H, W, 3] observed colour; depth: [H, W] observed depth (0 = none).
        intrinsics: the camera; init_w2c: [4, 4] initial pose.
        init_exposure: [2] (log_gain, bias) to start from when ``cfg.exposure`` (default: the
            map's own, zeros); ignored otherwise.
        graphs: the stages' loops, kept from the previous call (TrackingGraphs: the SLAM loop's frames).
    Returns:
        TrackingResult with the best pose (``iterations`` counts both stages; ``initial_loss`` is
        the first stage's).
    """
    frozen = frozen_geometry(gmap)
    exposure = init_exposure  # _optimise_pose starts from the map's own when None
    coarse = None
    if cfg.coarse_iters > 0:
        small_rgb, small_depth, small_K = downsample_frame(rgb, depth, intrinsics, cfg.coarse_factor)
        coarse_cfg = dataclasses.replace(cfg, iters=cfg.coarse_iters)
        coarse_settings = dataclasses.replace(settings, screen_dilation=settings.screen_dilation + cfg.coarse_dilation)
        coarse = _stage(frozen, small_rgb, small_depth, small_K, init_w2c, coarse_cfg, coarse_settings, exposure, graphs)
        if math.isfinite(coarse.loss):
            init_w2c, exposure = coarse.w2c, coarse.exposure
    fine = _stage(frozen, rgb, depth, intrinsics, init_w2c, cfg, settings, exposure, graphs)
    if coarse is None:
        return fine
    return TrackingResult(w2c=fine.w2c, loss=fine.loss, initial_loss=coarse.initial_loss,
                          iterations=coarse.iterations + fine.iterations, exposure=fine.exposure)


def _stage(frozen, rgb, depth, intrinsics, init_w2c, cfg, settings, exposure, graphs) -> TrackingResult:
    """One stage of track_frame: through the kept loop of ``graphs`` where given, else a loop of its own."""
    if graphs is not None:
        return graphs.run(frozen, rgb, depth, intrinsics, init_w2c, cfg, settings, exposure)
    return run_with_budget(lambda budget: _optimise_pose(frozen, rgb, depth, intrinsics, init_w2c, cfg, settings, budget,
                                                         exposure))


def frozen_geometry(gmap: GaussianMap, with_features: bool = False) -> GaussianMap:
    """The map as tracking sees it: detached, and without its semantic channels unless asked
    (rendering them would cost time for nothing)."""
    features = gmap.features.detach() if with_features else gmap.features.detach()[:, :0]
    return GaussianMap(**{k: getattr(gmap, k).detach() for k in ("means", "log_radii", "opacity_logits", "colors")},
                       features=features, instance_ids=gmap.instance_ids, class_ids=gmap.class_ids,
                       class_names=gmap.class_names)


@dataclass
class SemanticTrackingTarget:
    """The semantic term of tracking: weight x sum over tracked pixels with a target of
    mean_c |S_pc / s_p - T_pc| (S the rendered channels, s the silhouette).

    Attributes:
        codes: [H, W, C] target codes; has_target: [H, W] bool; weight: the term's weight.
    """

    codes: torch.Tensor
    has_target: torch.Tensor
    weight: float


def refine_with_semantics(gmap: GaussianMap, rgb, depth, intrinsics: Intrinsics, w2c: torch.Tensor, cfg: TrackingConfig,
                          settings: RenderSettings, target: SemanticTrackingTarget,
                          exposure: torch.Tensor | None = None) -> TrackingResult:
    """A second tracking stage from ``w2c`` with the semantic term added (full resolution, no
    coarse stage): the frame's labels need a pose first (the front end's features use it)."""
    frozen = frozen_geometry(gmap, with_features=True)
    return run_with_budget(lambda budget: _optimise_pose(frozen, rgb, depth, intrinsics, w2c, cfg, settings, budget,
                                                         exposure, target))


def _optimise_pose(frozen, rgb, depth, intrinsics, init_w2c, cfg: TrackingConfig, settings, budget,
                   init_exposure: torch.Tensor | None = None,
                   semantic: SemanticTrackingTarget | None = None) -> TrackingResult:
    """One tracking stage from ``init_w2c``, its loop made for this call alone (see _PoseOptimiser)."""
    stage = _PoseOptimiser(frozen, rgb, depth, intrinsics, cfg, settings, budget, semantic is not None)
    try:
        stage.load(frozen, rgb, depth, init_w2c, init_exposure, semantic)
        return stage.run(init_w2c)
    finally:
        stage.graph.close()


class _PoseOptimiser:
    """One tracking stage's loop: the map (in ``slots`` rows, the map's Gaussians first, the rest
    culled), the frame, the pose (and exposure) under Adam, the per-iteration records and the
    iteration's StepGraph. One serves a call, or, kept by TrackingGraphs, every call whose map fits
    its slots: ``load`` refills all of it in place, so the captured iteration replays on the next
    frame."""

    def __init__(self, frozen: GaussianMap, rgb: torch.Tensor, depth: torch.Tensor, intrinsics: Intrinsics,
                 cfg: TrackingConfig, settings: RenderSettings, budget, semantic: bool = False, slots: int | None = None):
        device = depth.device
        self.slots = len(frozen) if slots is None else slots
        self.intrinsics, self.cfg, self.settings, self.budget = intrinsics, cfg, settings, budget

        def slot(t: torch.Tensor) -> torch.Tensor:
            return torch.empty((self.slots, *t.shape[1:]), dtype=t.dtype, device=t.device)

        no_ids = torch.full((self.slots,), -1, dtype=torch.int64, device=device)
        self.map = GaussianMap(means=slot(frozen.means), log_radii=slot(frozen.log_radii),
                               opacity_logits=slot(frozen.opacity_logits), colors=slot(frozen.colors),
                               features=slot(frozen.features), instance_ids=no_ids, class_ids=no_ids.clone())
        self.rgb, self.depth = torch.empty_like(rgb), torch.empty_like(depth)  # [H, W, 3], [H, W]
        self.q = torch.zeros(4, device=device, requires_grad=True)
        self.t = torch.zeros(3, device=device, requires_grad=True)
        self.e = torch.zeros(2, device=device, requires_grad=cfg.exposure)
        q, t, e = self.q, self.t, self.e
        groups = [{"params": [q], "lr": cfg.lr_rotation}, {"params": [t], "lr": cfg.lr_translation}]
        if cfg.exposure:
            groups.append({"params": [e], "lr": cfg.lr_exposure})
        self.opt = opt = adam(groups, 1e-15, q.device)  # capturable on CUDA: its step counts on the device
        # The losses and poses stay on the device and are read every ``check_every`` iterations:
        # a read per iteration waited for the GPU each time. Each iteration after the first is the
        # replay of a CUDA graph on CUDA (StepGraph): it records its loss and pose at the position
        # ``done`` holds on the device.
        self.losses = losses = torch.empty(cfg.iters, device=device)  # [iters]
        self.poses = poses = torch.empty(cfg.iters, 4, 4, device=device)  # [iters, 4, 4]
        self.exposures = exposures = torch.empty(cfg.iters, 2, device=device)  # [iters, 2]
        self.done = done = torch.zeros(1, dtype=torch.long, device=device)  # [1] iterations recorded
        self.weights = weights = torch.zeros(*depth.shape, 2, device=device)  # [H, W, 2] chosen in load
        self.codes = self.has_target = None
        if semantic:
            self.codes = torch.empty(*depth.shape, frozen.features.shape[1], device=device)  # [H, W, C]
            self.has_target = torch.zeros(depth.shape, dtype=torch.bool, device=device)  # [H, W]
            self.semantic_weight = torch.zeros((), device=device)
        unchecked = dataclasses.replace(settings, check_inputs=False)  # load's render checked the inputs
        gmap, frame_rgb, frame_depth = self.map, self.rgb, self.depth

        def step(first: bool):
            w2c = pose_matrix(q, t)  # normalises q itself
            out = render_map(gmap, w2c, intrinsics, unchecked, budget)
            loss = tracking_loss(out, frame_rgb, frame_depth, cfg, weights, e if cfg.exposure else None)
            if semantic:
                # the normalised S against the codes on the pixels tracking weighs (chosen at the
                # initial pose, so no silhouette threshold of its own: -inf)
                total, _ = semantic_l1(out.features / out.silhouette.clamp_min(1e-3).unsqueeze(-1), out.silhouette,
                                       self.codes, self.has_target & (weights.sum(-1) > 0), float("-inf"))
                loss = loss + self.semantic_weight * total
            losses.index_copy_(0, done, loss.detach().reshape(1))
            poses.index_copy_(0, done, w2c.detach().unsqueeze(0))
            exposures.index_copy_(0, done, e.detach().unsqueeze(0))
            done.add_(1)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        self.graph = StepGraph(step, device, enabled=can_replay(settings, budget))

    def load(self, frozen: GaussianMap, rgb: torch.Tensor, depth: torch.Tensor, init_w2c: torch.Tensor,
             init_exposure: torch.Tensor | None, semantic: SemanticTrackingTarget | None = None) -> None:
        """Refill the map, frame, pose, exposure and records, clear Adam's state, and choose the
        pixel set at the initial pose (a render; it checks the inputs and sizes a calibrating budget)."""
        cfg, device = self.cfg, self.depth.device
        fill_slots({name: getattr(self.map, name) for name in PARAM_NAMES}, frozen)
        clear_optimiser_state(self.opt)  # Adam's first step again
        with torch.no_grad():
            self.rgb.copy_(rgb)
            self.depth.copy_(depth)
            q0, t0 = quat_trans_from_w2c(init_w2c)
            self.q.copy_(q0)
            self.t.copy_(t0)
            self.e0 = identity_exposure(device) if init_exposure is None else init_exposure.detach().to(device)
            self.e.copy_(self.e0)
            self.done.zero_()
            if semantic is not None:
                self.codes.copy_(semantic.codes)
                self.has_target.copy_(semantic.has_target)
                self.semantic_weight.fill_(semantic.weight)
            # Chosen once, at the initial pose: a mask re-chosen every iteration lets the
            # optimiser lower the summed loss by sliding pixels out of it (measured: it drifted
            # off a perfect map of the frame itself until no pixel was left).
            out = render_map(self.map, pose_matrix(self.q, self.t), self.intrinsics, self.settings, self.budget)
            mask = tracking_mask(out, self.depth, cfg)
            self.weights.copy_(tracking_weights(mask, self.depth, cfg))  # once, not by every loss call
            if cfg.exposure:
                self.e[0] = gain_from_ratio(out, self.rgb, mask.float(), self.e[1])

    def run(self, init_w2c: torch.Tensor) -> TrackingResult:
        """The iterations, stopped early (``early_stop``); the best pose found."""
        cfg = self.cfg
        stop = None
        for it in range(1, cfg.iters + 1):
            self.graph()
            if it % cfg.check_every == 0 or it == cfg.iters:
                history = self.losses[:it].tolist()
                stop = early_stop(history, cfg)
                if stop is not None:
                    break
        iterations, best_it = stop
        if best_it == 0:
            return TrackingResult(w2c=init_w2c.detach().clone(), loss=float("inf"), initial_loss=history[0],
                                  iterations=iterations, exposure=self.e0)
        return TrackingResult(w2c=self.poses[best_it - 1].clone(), loss=history[best_it - 1], initial_loss=history[0],
                              iterations=iterations,
                              exposure=self.exposures[best_it - 1].clone() if cfg.exposure else self.e0)


class TrackingGraphs:
    """The tracking iterations' CUDA graphs, kept from one ``track_frame`` call to the next (one
    per stage: coarse, fine), as MappingGraphs keeps mapping's: the map in slots with room to
    spare, the pose, frame and records refilled in place, the intersection budget kept. Each call
    still renders once at its initial pose (the pixel set), which also counts the intersections:
    a budget that would not hold ``refit`` times that many grows to ``headroom`` times, and its
    graph is captured again (growing whenever the count grew re-captured 18 of room0's 20 frames);
    a render that overflows it all the same runs the stage again.

    Args:
        spare: slots per Gaussian of the map they are made for (>= 1).
        headroom: the budget's capacity over the initial render's intersections when it is sized.
        refit: the margin below which it is sized again (1 <= refit <= headroom).
    """

    def __init__(self, spare: float = 1.25, headroom: float = 1.5, refit: float = 1.1):
        if not (spare >= 1.0 and headroom >= refit >= 1.0):
            raise ValueError(f"TrackingGraphs needs spare >= 1 and headroom >= refit >= 1, got {spare}, {headroom}, {refit}")
        self.spare, self.headroom, self.refit = spare, headroom, refit
        self.builds = 0  # stages' slots and graphs made (the tests and benchmarks read it)
        self.recaptures = 0  # graphs captured again for a grown budget
        self.reruns = 0  # stages run again after an overflow
        self._stages: list[tuple[tuple, _PoseOptimiser]] = []  # (key, stage)

    def run(self, frozen: GaussianMap, rgb, depth, intrinsics: Intrinsics, init_w2c, cfg: TrackingConfig,
            settings: RenderSettings, init_exposure: torch.Tensor | None) -> TrackingResult:
        """_optimise_pose's stage through the kept loop."""
        key = (intrinsics, cfg, settings, tuple(depth.shape), depth.device, frozen.features.shape[1])
        at = next((i for i, (k, _) in enumerate(self._stages) if k == key), None)  # configs compare, not hash
        stage = None if at is None else self._stages.pop(at)[1]
        if stage is not None and len(frozen) > stage.slots:
            stage.graph.close()
            stage = None
        if stage is None:
            budget = IntersectionBudget(self.headroom, reuse_buffers=True, refit=self.refit)
            stage = _PoseOptimiser(frozen, rgb, depth, intrinsics, cfg, settings, budget,
                                   slots=max(1, math.ceil(self.spare * len(frozen))))
            self.builds += 1
        self._stages.append((key, stage))
        for _ in range(3):
            stage.budget.begin()
            capacity = stage.budget.capacity
            stage.load(frozen, rgb, depth, init_w2c, init_exposure)
            if stage.budget.capacity != capacity and capacity > 0:
                stage.graph.close()  # the render buffers were re-sized for the grown budget
                self.recaptures += 1
            result = stage.run(init_w2c)
            if stage.budget.end():
                return result
            self.reruns += 1
            stage.graph.close()
        self.close()
        return _optimise_pose(frozen, rgb, depth, intrinsics, init_w2c, cfg, settings, None, init_exposure)

    def close(self) -> None:
        """Destroy the graphs and free the slots; a later call makes them again."""
        for _, stage in self._stages:
            stage.graph.close()
        self._stages = []
