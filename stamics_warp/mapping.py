"""Map building: Gaussians from depth, densification, mapping iterations and pruning.

Mapping optimises every Gaussian parameter with the poses fixed, one frame per iteration drawn
from the current frame and its selected keyframes. Loss (SplaTAM's, see ``mapping_loss``): depth
L1 + w_c ((1 - s) L1 + s (1 - SSIM)) on colour, no silhouette mask, plus a coverage term that
keeps observed surfaces opaque; depth terms are means over valid-depth pixels. With semantics
(``SemanticLoss``), the paper's semantic terms join it: w_s L1(S, code(target)) on pixels with
a target and silhouette above 0.99, plus w_sc L1(S, code(S_updated)) (L_sc) on frames whose
target is S_updated (``semantic_l1``, run as ``fused_semantic_l1``).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from stamics_warp.camera import Intrinsics
from stamics_warp.config import DensifyConfig, InitConfig, MappingConfig
from stamics_warp.gaussians import PARAM_NAMES, GaussianMap, fill_slots
from stamics_warp.graphs import StepGraph, can_replay, clear_optimiser_state
from stamics_warp.keyframes import Keyframe, backproject
from stamics_warp.losses import fused_mapping_l1, fused_semantic_l1, fused_ssim
from stamics_warp.optim import adam
from stamics_warp.render import IntersectionBudget, RenderOutput, RenderSettings, render, render_map, run_with_budget
from stamics_warp.semantics.codes import InstanceCodes
from stamics_warp.semantics.map_semantics import block_pixels
from stamics_warp.spacing import evenly_spaced


def gaussians_from_pixels(
    rgb: torch.Tensor,  # [H, W, 3]
    depth: torch.Tensor,  # [H, W]
    w2c: torch.Tensor,  # [4, 4]
    intrinsics: Intrinsics,
    mask: torch.Tensor,  # [H, W] bool
    pixel_stride: int,
    opacity: float,
    radius_scale: float,
    num_features: int,
    features_image: torch.Tensor | None = None,  # [H, W, C]
) -> GaussianMap:
    """One Gaussian per selected valid-depth pixel (every ``pixel_stride``-th in x and y); its
    semantic channels are its pixel's in ``features_image`` (zeros without one)."""
    keep = mask & (depth > 0)
    if pixel_stride > 1:
        grid = torch.zeros_like(keep)
        grid[::pixel_stride, ::pixel_stride] = True
        keep = keep & grid
    yx = torch.nonzero(keep)
    pixels = yx.flip(1)
    pts_cam = backproject(depth, intrinsics, pixels)
    c2w = torch.linalg.inv(w2c)
    pts = pts_cam @ c2w[:3, :3].T + c2w[:3, 3]
    focal = 0.5 * (intrinsics.fx + intrinsics.fy)
    radii = radius_scale * pixel_stride * pts_cam[:, 2] / focal
    colors = rgb[yx[:, 0], yx[:, 1]]
    features = None
    if features_image is not None:
        if features_image.shape != (*depth.shape, num_features):
            raise ValueError(f"features_image must be [H, W, {num_features}], got {list(features_image.shape)}")
        features = features_image[yx[:, 0], yx[:, 1]]
    return GaussianMap.from_points(pts, colors, radii, opacity=opacity, num_features=num_features, features=features)


def initial_map(rgb, depth, w2c, intrinsics: Intrinsics, cfg: InitConfig, num_features: int = 0,
                features_image: torch.Tensor | None = None) -> GaussianMap:
    """The map made from the first frame (``features_image`` [H, W, C]: its pixels' semantic codes)."""
    return gaussians_from_pixels(rgb, depth, w2c, intrinsics, torch.ones_like(depth, dtype=torch.bool),
                                 cfg.pixel_stride, cfg.opacity, cfg.radius_scale, num_features, features_image)


def densify(
    gmap: GaussianMap, rgb, depth, w2c, intrinsics: Intrinsics, cfg: DensifyConfig, init: InitConfig,
    settings: RenderSettings, features_image: torch.Tensor | None = None, render_out: RenderOutput | None = None,
) -> tuple[GaussianMap, int]:
    """Add Gaussians where the map is thin (low silhouette) or observed depth is in front of it.

    Args:
        features_image: [H, W, C] the semantic codes new Gaussians start with (their pixel's).
        render_out: the map already rendered at ``w2c`` (saves a render).
    Returns:
        (new map, number of Gaussians added)
    """
    with torch.no_grad():
        out = render_out if render_out is not None else render_map(gmap, w2c, intrinsics, settings)
        err = (out.depth - depth).abs()
        valid = depth > 0
        median = err[valid].median() if bool(valid.any()) else torch.tensor(0.0, device=depth.device)
        behind = (out.depth > depth) & (err > cfg.depth_error_factor * median)
        mask = ((out.silhouette < cfg.silhouette_threshold) | behind) & valid
        if not bool(mask.any()):
            return gmap, 0
        new = gaussians_from_pixels(rgb, depth, w2c, intrinsics, mask, cfg.pixel_stride, init.opacity,
                                    init.radius_scale, gmap.num_features, features_image)
    return gmap.concat(new), len(new)


def learning_rates(cfg: MappingConfig) -> dict[str, float]:
    """Mapping's Adam learning rate for each of the map's parameters (PARAM_NAMES)."""
    return {"means": cfg.lr_means, "log_radii": cfg.lr_log_radii, "opacity_logits": cfg.lr_opacity,
            "colors": cfg.lr_colors, "features": cfg.lr_features}


def mapping_loss(out, rgb: torch.Tensor, depth: torch.Tensor, cfg: MappingConfig) -> torch.Tensor:
    """w_d mean_v |D / s - D_obs| + w_c ((1 - l) mean |C - C_obs| + l (1 - SSIM(C, C_obs)))
    + w_s mean_v (1 - S), with s = max(S, 1e-3), mean_v over pixels with observed depth, l the
    SSIM weight.

    The depth is silhouette-normalised, as in tracking: with the raw sum the cheapest fix for a
    not-yet-opaque surface is to push its Gaussians back, which biases the geometry. The last
    term keeps observed surfaces opaque. The L1 and coverage terms run as one fused kernel
    (stamics_warp.losses.fused_mapping_l1), the SSIM as another (fused_ssim).
    Args:
        out: the render (RenderOutput); rgb: [H, W, 3] and depth: [H, W] observed (0 = none).
    """
    loss = fused_mapping_l1(out.color, out.depth, out.silhouette, rgb, depth, cfg.depth_weight,
                            cfg.color_weight * (1.0 - cfg.ssim_weight), cfg.silhouette_weight)
    if cfg.ssim_weight > 0:
        loss = loss + cfg.color_weight * cfg.ssim_weight * (1.0 - fused_ssim(out.color, rgb, clamp=True))
    return loss


@dataclass
class SemanticLoss:
    """The semantic terms of mapping (see the module docstring).

    Attributes:
        codes: the instances' codes (targets are encoded with them).
        map_weight: weight of the semantic L1 (the paper's 1.5).
        consistency_weight: added on frames whose target is S_updated (L_sc, the paper's 2).
        silhouette_threshold: pixels covered less carry no semantic loss.
        every: the semantic term enters every this-many-th iteration (the others skip the channels).
        stride: 1: the semantic term joins the iteration's colour and depth loss at the frame's
            resolution. s > 1: it is a pass of its own after that iteration's, at every s-th pixel
            of the frame (the front end's resolution, where the labels are made), stepping the
            channels alone (SemanticsConfig.resolution).
    """

    codes: InstanceCodes
    map_weight: float = 1.5
    consistency_weight: float = 2.0
    silhouette_threshold: float = 0.99
    every: int = 1
    stride: int = 1

    def frame_weight(self, kf: Keyframe) -> float:
        if kf.target is None:
            return 0.0
        return self.map_weight + (self.consistency_weight if kf.target.updated else 0.0)


@dataclass
class LateTarget:
    """The current frame's semantic target, made on the host while the GPU runs the frame's first
    mapping iterations (the SLAM loop's overlapped pipeline, SemanticsConfig.pipeline).

    Until ``at_iteration`` the current frame maps without a target; then ``resolve()`` labels it
    (once: a rerun of the iterations after a budget overflow reuses its answer), ``apply`` edits
    the Gaussians' channels in the light of it (merged ids recoded, unlabelled Gaussians given
    their pixel's code) and the target joins the remaining iterations.

    Attributes:
        at_iteration: the iteration before which the target is made (capped at the iterations).
        resolve: () -> the target (SemanticTarget) or None (the frame skipped for semantics).
        apply: (features [N, C], means [N, 3], target or None) -> [N, C] the channels to continue with.
    """

    at_iteration: int
    resolve: Callable[[], object]
    apply: Callable[[torch.Tensor, torch.Tensor, object], torch.Tensor]
    _resolved: bool = field(default=False, init=False)
    _target: object = field(default=None, init=False)

    def target(self):
        if not self._resolved:
            self._target, self._resolved = self.resolve(), True
        return self._target


class _CodeTables:
    """The codes' lookup tables (InstanceCodes.lookup) in buffers with spare room, refilled in
    place when instances are added, so that a captured iteration (StepGraph) keeps reading them."""

    def __init__(self, codes: InstanceCodes, device: torch.device) -> None:
        self.codes, self.device = codes, device
        self.lut = torch.zeros(0, dtype=torch.int64, device=device)  # [capacity]
        self.table = torch.zeros(0, codes.channels, device=device)  # [capacity, C]
        self.refresh()

    def refresh(self) -> bool:
        """Refill from the codes; True when the buffers had to be reallocated (graphs must be recaptured)."""
        lut, table = self.codes.lookup(self.device)
        grown = lut.numel() > self.lut.numel() or table.shape[0] > self.table.shape[0]
        if grown:
            self.lut = torch.zeros(max(256, 2 * lut.numel()), dtype=torch.int64, device=self.device)
            self.table = torch.zeros(max(256, 2 * table.shape[0]), table.shape[1], device=self.device)
        else:
            self.lut.zero_()
            self.table.zero_()
        self.lut[: lut.numel()].copy_(lut)
        self.table[: table.shape[0]].copy_(table)
        return grown


@dataclass
class MappingResult:
    loss: float
    iterations: int


def map_frames(
    gmap: GaussianMap,
    frames: list[Keyframe],
    intrinsics: Intrinsics,
    cfg: MappingConfig,
    settings: RenderSettings,
    generator: torch.Generator,
    iters: int | None = None,
    semantics: SemanticLoss | None = None,
    in_order: bool = False,
    features_only: bool = False,
    late: LateTarget | None = None,
    graphs: MappingGraphs | None = None,
) -> MappingResult:
    """Optimise the map in place over ``frames`` (the current frame last), poses fixed, for
    ``iters`` iterations (default ``cfg.iters``).

    Args:
        semantics: the semantic terms (frames' targets are their ``Keyframe.target``), or None.
        in_order: visit the frames in turn, every iteration with the semantic terms (the
            consistency iterations over a closed window), instead of drawing one at random.
        features_only: step the semantic channels only, the geometry and colours stay (the
            consistency iterations when the semantic terms may not move the geometry: extra
            iterations over a window's frames alone cost TUM 1.1 dB PSNR, measured).
        late: the current frame's (``frames[-1]``) target, made during the iterations
            (LateTarget; needs ``semantics``); it is set on ``frames[-1].target``.
        graphs: the loop's iterations, kept from the previous call (MappingGraphs): the SLAM
            loop's mapping of each frame, where the map changes between calls but not the
            kind of iteration. Not for ``in_order`` or ``features_only`` iterations.
    """
    if late is not None and semantics is None:
        raise ValueError("a late target needs the semantic terms")
    if graphs is not None and (in_order or features_only):
        raise ValueError("MappingGraphs keep the frame-drawing iterations of every parameter only "
                         "(not in_order or features_only ones)")
    iters = cfg.iters if iters is None else iters
    if graphs is not None:
        loss = graphs.run(gmap, frames, intrinsics, cfg, settings, generator, iters, semantics, late)
    else:
        loss = _map_afresh(gmap, frames, intrinsics, cfg, settings, generator, iters, semantics, in_order, features_only,
                           late)
    return MappingResult(loss=float(loss.detach()), iterations=iters)  # read once: a read per iteration syncs


def _map_afresh(gmap, frames, intrinsics, cfg, settings, generator, iters, semantics, in_order, features_only,
                late) -> torch.Tensor:
    """map_frames' iterations in a loop made for this call; returns the last loss (0-dim)."""
    rng_state = generator.get_state()

    def series(budget):
        generator.set_state(rng_state)  # a rerun after an overflow draws the same keyframes
        mapper = _MapOptimiser(gmap, frames, intrinsics, cfg, settings, budget, semantics, in_order, features_only)
        try:
            mapper.load(gmap, frames)
            return mapper, mapper.run(frames, iters, generator, late)
        finally:
            mapper.close_graphs()

    mapper, loss = run_with_budget(series, headroom=1.5)  # keyframes seen from elsewhere meet more tiles
    mapper.store(gmap, clone=False)
    return loss


class _MapOptimiser:
    """The mapping loop: the parameters (in ``slots`` rows, the map's Gaussians first), Adam, the
    iteration's frame buffers and its StepGraphs. One serves a map_frames call, or, kept by
    MappingGraphs, every call whose map fits its slots: ``load`` refills the parameters and clears
    Adam's state in place, so the captured iterations replay on the next frame's map."""

    def __init__(self, gmap: GaussianMap, frames: list[Keyframe], intrinsics: Intrinsics, cfg: MappingConfig,
                 settings: RenderSettings, budget, semantics: SemanticLoss | None = None, in_order: bool = False,
                 features_only: bool = False, slots: int | None = None):
        if features_only and semantics is None:
            raise ValueError("features_only mapping needs the semantic terms")
        self.slots = len(gmap) if slots is None else slots
        self.semantics, self.in_order = semantics, in_order
        self.params = {}
        for name in PARAM_NAMES:
            src = getattr(gmap, name)
            self.params[name] = torch.empty((self.slots, *src.shape[1:]), dtype=src.dtype,
                                            device=src.device).requires_grad_(True)
        params = self.params
        lrs = learning_rates(cfg)
        device = gmap.means.device
        trained = ["features"] if features_only else PARAM_NAMES
        # the semantic term on a pass of its own at every s-th pixel (SemanticLoss.stride): its own
        # optimiser over the channels, its own render buffers
        strided = semantics is not None and semantics.stride > 1 and not in_order and not features_only
        if strided:
            trained = [n for n in trained if n != "features"]
        opt = adam([{"params": [params[n]], "lr": lrs[n]} for n in trained if params[n].numel()], 1e-15, device)
        feature_opt = (adam([{"params": [params["features"]], "lr": lrs["features"]}], 1e-15, device)
                       if strided and params["features"].numel() else None)
        self.optimisers = [o for o in (opt, feature_opt) if o is not None]
        # The iteration's frame: buffers refilled in place when the drawn keyframe changes, so that
        # the iteration replays as one CUDA graph on CUDA (StepGraph) whichever frame it maps.
        self.frame_rgb = torch.empty_like(frames[-1].rgb)  # [H, W, 3]
        self.frame_depth = torch.empty_like(frames[-1].depth)  # [H, W]
        self.frame_w2c = torch.empty_like(frames[-1].w2c)  # [4, 4]
        self.last_loss = torch.full((), float("nan"), device=device)
        unchecked = dataclasses.replace(settings, check_inputs=False)
        frame_rgb, frame_depth, frame_w2c, last_loss = self.frame_rgb, self.frame_depth, self.frame_w2c, self.last_loss
        if semantics is not None:
            self.tables = tables = _CodeTables(semantics.codes, device)
            self.frame_ids = frame_ids = torch.zeros_like(frames[-1].depth, dtype=torch.int64)  # [H, W]
            self.frame_weight = frame_weight = torch.zeros((), device=device)  # 0-dim
            if strided:
                stride = semantics.stride
                H, W = frame_ids.shape
                strided_K = Intrinsics(intrinsics.fx / stride, intrinsics.fy / stride, intrinsics.cx / stride,
                                       intrinsics.cy / stride, W // stride, H // stride)  # pixel (v, u) is (s v, s u)
                pick = block_pixels(strided_K.height, strided_K.width, stride)
                strided_budget = budget.companion("semantic") if budget is not None else None

        def semantic_pass(first: bool):
            # the channels alone: the geometry and colours enter detached
            out = render(params["means"].detach(), params["log_radii"].detach(), params["opacity_logits"].detach(),
                         params["colors"].detach(), params["features"], frame_w2c, strided_K,
                         settings if first else unchecked, strided_budget)
            total, count = fused_semantic_l1(out.features, out.silhouette, frame_ids[pick], tables.lut, tables.table,
                                             semantics.silhouette_threshold)
            feature_opt.zero_grad(set_to_none=True)
            (frame_weight * total / count.clamp_min(1.0)).backward()
            feature_opt.step()

        def step(first: bool, semantic: bool):
            # inputs checked (a host sync) in the first, eager iteration only
            out = render(params["means"], params["log_radii"], params["opacity_logits"], params["colors"],
                         params["features"] if semantic else None, frame_w2c, intrinsics,
                         settings if first else unchecked, budget)
            loss = mapping_loss(out, frame_rgb, frame_depth, cfg)
            if semantic:
                total, count = fused_semantic_l1(out.features, out.silhouette, frame_ids, tables.lut, tables.table,
                                                 semantics.silhouette_threshold)
                loss = loss + frame_weight * total / count.clamp_min(1.0)
            last_loss.copy_(loss.detach())
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        def semantic_step(first: bool):
            if not strided:
                step(first, True)
                return
            step(first, False)
            if feature_opt is not None:
                semantic_pass(first)

        replay = can_replay(settings, budget)
        self._new_plain = lambda: StepGraph(lambda first: step(first, False), device, enabled=replay)
        self._new_semantic = lambda: StepGraph(semantic_step, device, enabled=replay) if semantics is not None else None
        self.plain, self.with_semantics = self._new_plain(), self._new_semantic()

    def load(self, gmap: GaussianMap, frames: list[Keyframe]) -> None:
        """Put ``gmap`` into the slots (the rest emptied) and ``frames[-1]`` into the frame
        buffers, and clear Adam's state: the start of a fresh optimisation, in the same memory."""
        fill_slots(self.params, gmap)  # Adam leaves the empty ones as they are: zero gradients
        for opt in self.optimisers:
            clear_optimiser_state(opt)  # Adam's first step again
        self.count = len(gmap)

    def _load_frame(self, kf: Keyframe) -> None:
        self.frame_rgb.copy_(kf.rgb)
        self.frame_depth.copy_(kf.depth)
        self.frame_w2c.copy_(kf.w2c)
        if self.semantics is not None:
            self.frame_ids.copy_(_target_ids(kf))
            self.frame_weight.fill_(self.semantics.frame_weight(kf))

    def run(self, frames: list[Keyframe], iters: int, generator: torch.Generator,
            late: LateTarget | None = None) -> torch.Tensor:
        """``iters`` iterations over ``frames`` (loaded first); returns the last loss (0-dim, on the device)."""
        semantics, params, n = self.semantics, self.params, self.count
        if late is not None:
            frames[-1].target = None  # until late.at_iteration, in every run of the series
        if semantics is not None and self.tables.refresh() and self.with_semantics is not None:
            self.with_semantics.close()  # the tables were reallocated: capture again
            self.with_semantics = self._new_semantic()
        self._load_frame(frames[-1])
        loaded = len(frames) - 1

        def take_late() -> None:
            target = late.target()
            frames[-1].target = target
            with torch.no_grad():
                params["features"][:n].copy_(late.apply(params["features"][:n], params["means"][:n], target))
            if self.tables.refresh():
                self.with_semantics.close()
                self.with_semantics = self._new_semantic()
            if loaded == len(frames) - 1:
                self._load_frame(frames[-1])

        late_at = min(late.at_iteration, iters) if late is not None else -1
        for it in range(iters):
            if it == late_at:
                take_late()
            index = it % len(frames) if self.in_order else int(torch.randint(0, len(frames), (1,), generator=generator))
            if index != loaded:
                self._load_frame(frames[index])
                loaded = index
            if self.with_semantics is not None and (self.in_order or it % semantics.every == 0):
                self.with_semantics()
            else:
                self.plain()
        if late_at == iters:
            take_late()
        return self.last_loss

    def store(self, gmap: GaussianMap, clone: bool) -> None:
        """The optimised parameters into ``gmap`` (copies when the slots live on: ``clone``)."""
        for name in PARAM_NAMES:
            value = self.params[name][: self.count].detach()
            setattr(gmap, name, value.clone() if clone else value)

    def close_graphs(self) -> None:
        """Destroy the graphs now (see StepGraph.close); the next calls run eagerly, then capture again."""
        for graph in (self.plain, self.with_semantics):
            if graph is not None:
                graph.close()


def _target_ids(kf: Keyframe) -> torch.Tensor:
    return kf.target.ids if kf.target is not None else torch.zeros_like(kf.depth, dtype=torch.int64)


class MappingGraphs:
    """The mapping iterations' CUDA graphs, kept from one ``map_frames`` call to the next.

    Each call of the SLAM loop maps a new frame over a map that densification and pruning have
    changed, and a graph replays fixed launches on fixed memory: so each call used to run its first
    iteration eagerly and capture its second, once for the iterations without the semantic term
    and once for those with it (some 20 ms of host time a frame on an H100, the GPU waiting). Here
    the parameters live in slots with room to spare (``spare`` x the map's Gaussians when they are
    made; the rest hold Gaussians that reach no pixel), Adam's state is cleared in place, the
    renders' intersection budget and buffers stay, and the graphs replay from the first iteration
    of the next call, until the map outgrows the slots, an intersection count the budget's
    capacity, or the call asks for another kind of iteration (intrinsics, configs, semantic terms):
    then they are made again.

    Args:
        spare: slots per Gaussian of the map they are made for (>= 1).
        headroom: the budget's capacity over the intersections of the render that sizes it (>= 1):
            later frames' renders must fit it too, or their iterations run again.
    """

    def __init__(self, spare: float = 1.25, headroom: float = 2.0):
        if not (spare >= 1.0 and headroom >= 1.0):
            raise ValueError(f"MappingGraphs spare and headroom must be >= 1, got {spare} and {headroom}")
        self.spare, self.headroom = spare, headroom
        self.builds = 0  # times the slots and graphs were made (the tests and benchmarks read it)
        self.reruns = 0  # calls whose iterations ran again after an overflow of the budget
        self._mapper: _MapOptimiser | None = None
        self._budget: IntersectionBudget | None = None
        self._key = None
        self._fresh = True  # no graph of the mapper alive: its next series may size the budget

    def run(self, gmap: GaussianMap, frames: list[Keyframe], intrinsics: Intrinsics, cfg: MappingConfig,
            settings: RenderSettings, generator: torch.Generator, iters: int, semantics: SemanticLoss | None,
            late: LateTarget | None) -> torch.Tensor:
        """map_frames' iterations (the map updated in place); returns the last loss (0-dim)."""
        key = (intrinsics, cfg, settings, tuple(frames[-1].rgb.shape), gmap.means.device, gmap.features.shape[1:],
               None if semantics is None else (id(semantics.codes), semantics.map_weight, semantics.consistency_weight,
                                               semantics.silhouette_threshold, semantics.every, semantics.stride))
        if self._mapper is not None and (key != self._key or len(gmap) > self._mapper.slots):
            self.close()
        rng_state = generator.get_state()
        for attempt in range(3):
            if self._mapper is None:
                self._budget = IntersectionBudget(self.headroom, reuse_buffers=True)
                self._mapper = _MapOptimiser(gmap, frames, intrinsics, cfg, settings, self._budget, semantics,
                                             slots=max(1, math.ceil(self.spare * len(gmap))))
                self._key = key
                self._fresh = True
                self.builds += 1
            # Only a series with no live graph sizes the budget: one that re-sized the buffers under
            # a kept graph (a graph made anew mid-call, its first render eager) would leave that
            # graph reading freed memory. The others keep the capacity, and end() checks it.
            self._budget.begin(calibrate=self._fresh)
            generator.set_state(rng_state)  # a rerun draws the same keyframes
            self._mapper.load(gmap, frames)
            loss = self._mapper.run(frames, iters, generator, late)
            self._fresh = False
            if self._budget.end():
                self._mapper.store(gmap, clone=True)
                return loss
            self.reruns += 1
            self._mapper.close_graphs()  # the grown capacity re-sizes the render buffers: capture again
            self._fresh = True
        self.close()  # overflowing still: the iterations of a call without kept graphs
        generator.set_state(rng_state)
        return _map_afresh(gmap, frames, intrinsics, cfg, settings, generator, iters, semantics, False, False, late)

    def close(self) -> None:
        """Destroy the graphs and free the slots (the end of a run); a later call makes them again."""
        if self._mapper is not None:
            self._mapper.close_graphs()
        self._mapper, self._budget, self._key = None, None, None


def prune(gmap: GaussianMap, cfg: MappingConfig, scene_radius: float) -> tuple[GaussianMap, int]:
    """Remove near-transparent and oversized Gaussians. Returns (map, number removed)."""
    keep = (gmap.opacities >= cfg.prune_opacity) & (gmap.radii <= cfg.prune_radius_factor * scene_radius)
    removed = int((~keep).sum())
    return (gmap.select(keep) if removed else gmap), removed


def contributions(gmap: GaussianMap, views: list[torch.Tensor], intrinsics: Intrinsics,
                  settings: RenderSettings) -> torch.Tensor:
    """Each Gaussian's largest contribution to one of the views, in pixels.

    A Gaussian's contribution to a view is sum_p w_i(p), its compositing weights
    w_i(p) = alpha_i(p) prod_j<i (1 - alpha_j(p)) summed over the view's pixels (0 off screen,
    behind opaque surfaces and beyond the kernels' transmittance cut-off; the contributions of a
    view sum to its silhouette's sum). Since C(p) = sum_i c_i w_i(p) with w free of c, it is
    exactly the gradient of the view's summed first colour channel with respect to c_i: one
    forward and backward of the rasterizer per view, and no kernel of its own.

    The views' renders share an ``IntersectionBudget`` (run_with_budget: an overflowing view
    reruns the series with a grown budget), and only the first checks the inputs: the budget's
    scoring of up to ``budget_max_views`` views ran two host syncs a view otherwise (the count,
    the finiteness check). A budget's render is the exactly sized one, bit for bit.

    Args:
        gmap: the map (N Gaussians).
        views: [4, 4] world-to-camera poses.
    Returns:
        [N] float32 on the map's device, the largest contribution over the views.
    """
    if len(gmap) == 0:
        return torch.zeros(0, device=gmap.device)
    means, log_radii, opacity_logits = gmap.means.detach(), gmap.log_radii.detach(), gmap.opacity_logits.detach()
    unchecked = dataclasses.replace(settings, check_inputs=False)  # the same map each view: checked once

    def series(budget: IntersectionBudget | None) -> torch.Tensor:
        best = torch.zeros(len(gmap), device=gmap.device)  # [N]
        for k, w2c in enumerate(views):
            colors = torch.zeros_like(gmap.colors, requires_grad=True)  # [N, 3]: only their gradient is read
            with torch.enable_grad():
                out = render(means, log_radii, opacity_logits, colors, None, w2c.detach(), intrinsics,
                             settings if k == 0 else unchecked, budget)
                (weights,) = torch.autograd.grad(out.color[..., 0].sum(), colors)
            best = torch.maximum(best, weights[:, 0])
        return best

    return run_with_budget(series, headroom=1.5)  # the first view calibrates it; the others differ a little


def budget_views(poses: list[torch.Tensor], frame: int, keyframe_every: int, max_views: int = 0) -> list[torch.Tensor]:
    """The views the budget scores a map against at ``frame``: the poses of the keyframes so far
    (every ``keyframe_every``-th frame, those that max_keyframes evicted included: a score needs
    the pose alone) and the frame's own.

    Args:
        poses: [4, 4] world-to-camera of frames 0..frame (at least).
        frame: the current frame.
        keyframe_every: the keyframe interval (mapping.keyframe_every).
        max_views: at most this many keyframe poses (0: all), spread evenly from the first to the
            latest, so the cost of an enforcement stops growing with the sequence.
    Returns:
        the [4, 4] poses, in frame order, the current frame's last.
    """
    if not 0 <= frame < len(poses):
        raise ValueError(f"frame {frame} has no pose ({len(poses)} poses)")
    keyframes = list(range(0, frame, keyframe_every))
    if max_views > 0:
        keyframes = evenly_spaced(keyframes, max_views)
    return [poses[j] for j in keyframes] + [poses[frame]]


def map_budget(gmap: GaussianMap, cfg: MappingConfig, views: list[torch.Tensor], intrinsics: Intrinsics,
               settings: RenderSettings) -> tuple[GaussianMap, int]:
    """The map within ``cfg.max_gaussians``: over it, the budget_fill x max_gaussians Gaussians of
    the largest ``contributions`` to ``views`` (ties: the older Gaussian) are kept.

    What it removes first: Gaussians no view sees (occluded, off every view, transparent), then
    those that cover the least of any one view. Densification fills what a view then misses.

    Returns:
        (map, number removed)
    """
    if cfg.max_gaussians == 0 or len(gmap) <= cfg.max_gaussians:
        return gmap, 0
    kept = max(1, int(cfg.budget_fill * cfg.max_gaussians))
    score = contributions(gmap, views, intrinsics, settings)  # [N]
    order = torch.argsort(score, descending=True, stable=True)
    keep = torch.zeros(len(gmap), dtype=torch.bool, device=gmap.device)
    keep[order[:kept]] = True
    return gmap.select(keep), len(gmap) - kept


def map_is_finite(gmap: GaussianMap) -> bool:
    return all(bool(torch.isfinite(getattr(gmap, n)).all()) for n in PARAM_NAMES)
