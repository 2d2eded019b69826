"""The differentiable renderer: PyTorch and wp.Tape fronts of the Warp kernels in kernels/.

``render(gmap_or_params, w2c, intrinsics)`` returns colour, depth, silhouette, feature channels,
final transmittance and the depth second moment in one pass. Gradients flow to means, log radii,
opacity logits, colours, features and the world-to-camera pose, either through
``torch.autograd`` (``RasterizeFunction``) or through a ``wp.Tape`` (``rasterize_warp``); both
run the same explicit backward kernels.

The kernels exist in float32, the renderer's precision, and float64: float64 inputs render in
float64 throughout, so that ``torch.autograd.gradcheck`` can check the backward kernels
against finite differences. The backward is not itself differentiable: a second derivative
through a render raises (``retain_graph`` is supported, ``create_graph`` only to first order).
"""
from __future__ import annotations

import functools
import math
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from types import SimpleNamespace
from typing import TypeVar

import torch
import warp as wp

from stamics_warp.camera import Intrinsics, validate_pose
from stamics_warp.kernels.elementwise import make_accumulate_kernel, make_one_minus
from stamics_warp.kernels.binning import PAD_KEY, key_bits, make_binning_kernels, pad_tile_keys, tile_ranges_from_keys
from stamics_warp.kernels.precision import float_types
from stamics_warp.kernels.projection import POSE_GRAD_SLOTS, make_projection_kernels, pose_sum_vector
from stamics_warp.kernels.rasterize import (make_pose_backward_kernel, make_rasterize_kernels, pose_rows_per_tile,
                                            value_vector)



@dataclass(frozen=True)
class RenderSettings:
    """Constants of the compositing rule (the PyTorch reference uses the same ones).

    Attributes:
        near: Gaussians whose camera depth is below this (metres) are culled.
        min_alpha: a Gaussian contributes to a pixel only where its alpha reaches this.
        alpha_max: alpha is clamped here so that transmittance stays invertible in the backward.
        t_eps: compositing stops before the Gaussian that would bring transmittance below this.
        screen_dilation: added to each screen-space variance, px^2: sigma = sqrt((f r / z)^2 + it)
            (3D Gaussian splatting's low-pass filter, 0.3 there and in SplaTAM's rasterizer,
            ``eps2d`` in gsplat); 0 renders the Gaussians as they are.
        check_inputs: validate shapes, devices and finiteness (one host sync); the SLAM loop
            turns it off inside its optimisation loops after checking once.
        tile_size: tile edge in pixels; None picks 16 on CUDA (one thread block per tile) and 4
            on the CPU, where Warp runs a launch on one thread and shorter per-tile lists win (8 or
            16 where 4 would make 4,096 tiles or more, 600x340 and 1200x680: the sort keys' depth
            code keeps 19 bits, kernels/binning.py).
            On CUDA a tile must fill whole 32-thread warps (8, 16, 24 or 32).
        staged: composite with the shared-memory kernels (kernels/rasterize.py: the block loads
            each batch of the tile's Gaussians once for all its pixels); None picks them on CUDA
            and the per-pixel kernels on the CPU, where they need ``wp.config.enable_cpu_blocks``
            (Warp's experimental CPU thread blocks, which the tests use to check them).
        cuda_graphs: the tracking and mapping loops replay each iteration after their first as a
            CUDA graph (stamics_warp.graphs.StepGraph) on CUDA; False launches every operation
            from the host each iteration. No effect on the CPU or on a single render.
        feature_geometry_grad: a loss on the feature channels moves the Gaussians' geometry
            (centres, radii, opacities) too; False lets it reach the feature channels only. A
            render differentiated with respect to its pose alone (tracking, the map fixed) lets
            every channel move the pose either way.
        cpu_threads: threads compositing a CPU render (Warp runs a CPU launch on one thread, so
            the render splits its tiles among these, each thread's gradients summed apart);
            None: one per core this process may use. Results are deterministic for a given
            count and differ between counts in the last bits of the gradients' sums. No effect
            on CUDA.
        direct_lanes: in the backward to the Gaussians (mapping) on CUDA, a Gaussian that at most
            this many of a warp's 32 lanes (pixels) use is added by those lanes themselves rather
            than by the warp's reduce-scatter (kernels/rasterize.py). 0 to 32. On room0's
            first-frame map (H200) the raster backward took 1.353 ms at 0, 1.245 at 4, 1.150 at 8,
            1.540 at 16 and 2.361 at 32 (docs/benchmarks.md). No effect on the CPU.
    """

    near: float = 0.01
    min_alpha: float = 1.0 / 255.0
    alpha_max: float = 0.99
    t_eps: float = 1e-4
    screen_dilation: float = 0.0
    check_inputs: bool = True
    tile_size: int | None = None
    staged: bool | None = None
    cuda_graphs: bool = True
    feature_geometry_grad: bool = True
    cpu_threads: int | None = None
    direct_lanes: int = 8

    def __post_init__(self):
        if not (isinstance(self.direct_lanes, int) and 0 <= self.direct_lanes <= 32):
            raise ValueError(f"RenderSettings.direct_lanes must be an integer in [0, 32], got {self.direct_lanes!r}")
        if self.cpu_threads is not None and not (isinstance(self.cpu_threads, int) and self.cpu_threads >= 1):
            raise ValueError(f"RenderSettings.cpu_threads must be an integer >= 1 or None, got {self.cpu_threads!r}")
        if self.tile_size is not None and not 1 <= self.tile_size <= 32:
            raise ValueError(f"RenderSettings.tile_size must be in [1, 32] or None, got {self.tile_size}")
        if not self.screen_dilation >= 0.0:
            raise ValueError(f"RenderSettings.screen_dilation must be >= 0, got {self.screen_dilation}")

    def tile_for(self, device: str, width: int = 0, height: int = 0) -> int:
        """The tile edge a render of ``width`` x ``height`` pixels (0: not known) uses on ``device``."""
        if self.tile_size is not None:
            if device.startswith("cuda") and (self.tile_size * self.tile_size) % 32 != 0:
                # the backward's warp collectives need every 32-thread warp of a block full
                raise ValueError(f"RenderSettings.tile_size on CUDA must fill whole warps (tile_size^2 a multiple "
                                 f"of 32: 8, 16, 24 or 32), got {self.tile_size}")
            return self.tile_size
        if device.startswith("cuda"):
            return 16
        # the CPU's small tiles, grown where they would leave the sort keys' depth fewer than 19
        # bits (kernels/binning.py; 1200x680 in 4-pixel tiles is 51,000 tiles): the image is the same
        for tile in (4, 8):
            if -(-width // tile) * -(-height // tile) < 2**12:
                return tile
        return 16

    def staged_for(self, device: str) -> bool:
        on_cuda = device.startswith("cuda")
        if self.staged is None:
            return on_cuda
        if self.staged and not on_cuda and not getattr(wp.config, "enable_cpu_blocks", False):
            raise ValueError("RenderSettings.staged=True on the CPU needs wp.config.enable_cpu_blocks = True "
                             "(set before the kernels are first built), or staged=None/False")
        return self.staged

    def threads_for(self, device: str) -> int:
        if device.startswith("cuda"):
            return 1
        if self.cpu_threads is not None:
            return self.cpu_threads
        return usable_cores()


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


@dataclass
class RenderOutput:
    """Per-pixel results of one render.

    Attributes:
        color: [H, W, 3] composited colour (no background added).
        depth: [H, W] composited depth sum_i w_i d_i (not normalised by the silhouette).
        silhouette: [H, W] accumulated alpha, 1 - final transmittance.
        features: [H, W, C] composited feature channels.
        depth_sq: [H, W] sum_i w_i d_i^2 (forward only), for depth variance.
    """

    color: torch.Tensor
    depth: torch.Tensor
    silhouette: torch.Tensor
    features: torch.Tensor
    depth_sq: torch.Tensor

    @property
    def normalized_depth(self) -> torch.Tensor:
        """[H, W] depth divided by the silhouette (clamped at 1e-3): the mean depth along the ray,
        free of the (1 - silhouette) shortfall of the raw sum. Differentiable."""
        return self.depth / self.silhouette.clamp_min(1e-3)

    @property
    def transmittance(self) -> torch.Tensor:
        return 1.0 - self.silhouette

    @property
    def depth_variance(self) -> torch.Tensor:
        """[H, W] variance of depth along the ray, from the normalised first and second moments."""
        sil = self.silhouette.detach().clamp_min(1e-6)
        mean = self.depth.detach() / sil
        return (self.depth_sq / sil - mean * mean).clamp_min(0.0)


T = TypeVar("T")


def warp_device(device: torch.device) -> str:
    """Warp's name for a torch device."""
    if device.type == "cuda":
        return f"cuda:{device.index if device.index is not None else torch.cuda.current_device()}"
    if device.type == "cpu":
        return "cpu"
    raise ValueError(f"unsupported device {device}: the renderer runs on 'cpu' and 'cuda'")


# The renderer's precisions: torch dtype -> Warp scalar type.
TORCH_TO_WARP_SCALAR = {torch.float32: wp.float32, torch.float64: wp.float64}


def _build_precision_kernels(scalar) -> SimpleNamespace:
    """The projection, binning and element-wise kernels of precision ``scalar``. They are built
    together: the float64 ones share one Warp module, which a kernel added after its first
    launch would make compile again."""
    project, project_backward, sum_slots, from_sums = make_projection_kernels(scalar)
    emit, gather = make_binning_kernels(scalar)
    return SimpleNamespace(types=float_types(scalar), project_gaussians=project, project_gaussians_backward=project_backward,
                           sum_pose_slots=sum_slots, pose_from_sums=from_sums, pose_sums=pose_sum_vector(scalar),
                           emit_tile_keys=emit, gather_sorted_gaussians=gather, one_minus=make_one_minus(scalar))


_PRECISION_KERNELS = {wp.float32: _build_precision_kernels(wp.float32)}  # float64 on its first render


def precision_kernels(scalar) -> SimpleNamespace:
    """The non-compositing kernels and the Warp types of precision ``scalar`` (wp.float32 or
    wp.float64); float64's are built on first use."""
    kernels = _PRECISION_KERNELS.get(scalar)
    if kernels is None:
        kernels = _PRECISION_KERNELS[scalar] = _build_precision_kernels(scalar)
    return kernels


# --------------------------------------------------------------------------------------------
# the Warp-level core, shared by the torch and Tape fronts
# --------------------------------------------------------------------------------------------
class RasterState:
    """Forward results and the intermediates the backward needs, as Warp arrays."""

    def __init__(self, intrinsics: Intrinsics, settings: RenderSettings, num_channels: int, device: str, scalar=wp.float32):
        self.intrinsics = intrinsics
        self.scalar = scalar  # wp.float32 or wp.float64: the precision of every floating-point array
        self.kernels = precision_kernels(scalar)
        self.settings = settings
        self.num_channels = num_channels
        self.device = device
        self.tile = settings.tile_for(device, intrinsics.width, intrinsics.height)
        self.staged = settings.staged_for(device)
        self.threads = 1 if self.staged else settings.threads_for(device)  # the staged form: one launch, as on CUDA
        self.tiles_x = (intrinsics.width + self.tile - 1) // self.tile
        self.tiles_y = (intrinsics.height + self.tile - 1) // self.tile
        self.tile_bits, self.depth_bits = key_bits(self.tiles_x * self.tiles_y)  # of the int32 sort keys
        self.capacity = 0  # room for Gaussian-tile intersections (>= their number unless a budget overflowed)
        self.pool: dict[str, wp.array] | None = None  # the series' shared arrays (IntersectionBudget.buffers)


class IntersectionBudget:
    """Room for the Gaussian-tile intersections of a series of renders, chosen on the host so
    that a render needs no host sync.

    A render sizes its sort buffers by its number of intersections, which only the GPU knows;
    reading it back stalls the launch queue once per render, inside loops whose every iteration
    renders. Renders given a budget instead sort ``capacity`` slots (the unused ones padded to
    sort last) and record their true count on the device. The first render after ``begin()``
    counts exactly and raises ``capacity`` to ``headroom`` times its count; ``end()`` (one sync)
    says whether every render since ``begin()`` fitted. One that did not dropped intersections,
    so the caller redoes the series: ``end()`` has grown the capacity for it.

        >>> budget = IntersectionBudget()
        >>> while True:
        ...     budget.begin()
        ...     ...  # renders with budget=budget
        ...     if budget.end():
        ...         break

    With ``reuse_buffers`` the renders of the series also share their Warp arrays (outputs,
    intermediates, gradients): allocating some twenty-five of them per render is host time that
    the optimisation loops pay every iteration. A render's outputs and gradients then hold only
    until the next render of the series, so each render must be done with (its backward run,
    its outputs no longer read) before the next one starts: one render per iteration, as in the
    tracking and mapping loops.

    Args:
        headroom: capacity over the calibrating render's count (>= 1).
        reuse_buffers: let the renders of the series share their arrays (see above).
        refit: a calibrating render leaves a capacity that holds ``refit`` times its count (1 <=
            refit <= headroom; default headroom): a budget kept over many series (the loops' kept
            graphs, whose captured renders read its buffers) then re-sizes them only when the
            counts have grown past its margin, not whenever they grow.
    """

    def __init__(self, headroom: float = 1.25, reuse_buffers: bool = False, refit: float | None = None):
        if not headroom >= 1.0:
            raise ValueError(f"IntersectionBudget headroom must be >= 1, got {headroom}")
        refit = headroom if refit is None else refit
        if not 1.0 <= refit <= headroom:
            raise ValueError(f"IntersectionBudget refit must be in [1, headroom], got {refit}")
        self.headroom, self.refit = headroom, refit
        self.capacity = 0
        self.buffers: dict[str, wp.array] | None = {} if reuse_buffers else None
        self._peak: wp.array | None = None  # [1] int32, largest count since begin()
        self._calibrating = True
        self._companions: dict[str, IntersectionBudget] = {}

    def companion(self, name: str) -> "IntersectionBudget":
        """A budget of its own (capacity, buffers) for a second kind of render in the same series
        (another resolution), begun and checked with this one: ``end()`` fails when either
        overflowed, so the series reruns with both grown."""
        if name not in self._companions:
            self._companions[name] = IntersectionBudget(self.headroom, reuse_buffers=self.buffers is not None,
                                                        refit=self.refit)
        return self._companions[name]

    def begin(self, calibrate: bool = True) -> None:
        """Start a series; with ``calibrate=False`` its first render keeps the capacity as it is
        (no host count: the series' captured graphs read the buffers it sized), ``end()`` still
        checks."""
        self._calibrating = calibrate or self._peak is None
        if self._peak is not None:
            self._peak.zero_()
        for c in self._companions.values():
            c.begin(calibrate)

    def end(self) -> bool:
        """True when every render since ``begin()`` fitted; else grow ``capacity`` (one sync)."""
        fitted = all([c.end() for c in self._companions.values()])  # every one grows, not just the first
        if self._peak is None:
            return fitted
        peak = int(self._peak.numpy()[0])
        if peak <= self.capacity:
            return fitted
        self.capacity = math.ceil(self.headroom * peak)
        return False

    def _calibrate(self, count: int, device: str) -> None:
        if self.capacity < self.refit * count:
            self.capacity = math.ceil(self.headroom * count)
        if self._peak is None or str(self._peak.device) != device:
            self._peak = wp.zeros(1, dtype=wp.int32, device=device)
        self._calibrating = False


def run_with_budget(series: Callable[[IntersectionBudget | None], T], headroom: float = 1.25, attempts: int = 3) -> T:
    """Run ``series(budget)`` (a loop of renders given ``budget``) until every render fitted.

    Each overflow grows the budget and reruns the series; after ``attempts`` overflows the
    series runs once more with exactly sized renders (``series(None)``), which always fit. The
    series must start from the same state each time (the tracker and mapper rebuild theirs), and
    render once per iteration: its renders share their buffers (``reuse_buffers``).
    """
    budget = IntersectionBudget(headroom, reuse_buffers=True)
    for _ in range(attempts):
        budget.begin()
        result = series(budget)
        if budget.end():
            return result
    return series(None)


def _array(pool: dict[str, wp.array] | None, name: str, size: int, dtype, device: str, zero: bool) -> wp.array:
    """A [size] array: ``pool[name]`` when it fits (cleared if ``zero``), else a new one kept there.

    ``zero=False`` is for buffers a kernel overwrites entirely: clearing them would be one more
    launch per render."""
    if pool is not None:
        a = pool.get(name)
        if a is not None and a.shape == (size,) and a.dtype == dtype and str(a.device) == device:
            if zero:
                a.zero_()
            return a
    a = wp.zeros(size, dtype=dtype, device=device) if zero else wp.empty(size, dtype=dtype, device=device)
    if pool is not None:
        pool[name] = a
    return a


def raster_forward(
    means: wp.array,  # [N] vec3 (vec3d in float64)
    log_radii: wp.array,  # [N]
    opacity_logits: wp.array,  # [N]
    values: wp.array,  # [N] vecF (colour + features)
    w2c: wp.array,  # [1] mat44
    intrinsics: Intrinsics,
    settings: RenderSettings,
    outputs_require_grad: bool = False,
    budget: IntersectionBudget | None = None,
) -> RasterState:
    """Project, bin, sort and composite. Returns the state holding outputs and intermediates.

    The precision is that of ``means`` (float32 or float64; the other inputs must share it).
    Without ``budget`` the sort buffers are sized by the exact intersection count (one host
    sync); with one, by its capacity (see ``IntersectionBudget``)."""
    device = str(means.device)
    scalar = means.dtype._wp_scalar_type_
    st = RasterState(intrinsics, settings, values.dtype._length_, device, scalar)
    kern, types = st.kernels, st.kernels.types
    vecF, fwd, _ = make_rasterize_kernels(values.dtype._length_, st.tile, st.staged, scalar)
    st.means, st.log_radii, st.opacity_logits, st.values, st.w2c = means, log_radii, opacity_logits, values, w2c
    n = means.shape[0]
    K = intrinsics
    # shared with the other renders of the series where the budget says so (never for Tape
    # outputs, which carry their own gradients)
    pool = budget.buffers if budget is not None and not outputs_require_grad else None
    st.pool = pool
    st.xy = _array(pool, "xy", n, types.vec2, device, zero=False)
    st.inv_sigma = _array(pool, "inv_sigma", n, types.vec2, device, zero=False)
    st.depth = _array(pool, "depth", n, scalar, device, zero=False)
    st.opacity = _array(pool, "opacity", n, scalar, device, zero=False)
    st.tile_rect = _array(pool, "tile_rect", n, wp.vec4i, device, zero=False)
    st.tile_count = _array(pool, "tile_count", n, wp.int32, device, zero=False)
    num_tiles = st.tiles_x * st.tiles_y
    st.tile_start = _array(pool, "tile_start", num_tiles, wp.int32, device, zero=True)
    st.tile_end = _array(pool, "tile_end", num_tiles, wp.int32, device, zero=True)
    capacity = 0
    if n > 0:
        wp.launch(
            kern.project_gaussians, dim=n,
            inputs=[means, log_radii, opacity_logits, w2c, K.fx, K.fy, K.cx, K.cy, K.width, K.height,
                    st.tiles_x, st.tiles_y, st.tile, settings.near, settings.min_alpha, settings.screen_dilation],
            outputs=[st.xy, st.inv_sigma, st.depth, st.opacity, st.tile_rect, st.tile_count],
            device=device, record_tape=False,
        )
        inclusive = _array(pool, "inclusive", n, wp.int32, device, zero=False)
        wp.utils.array_scan(st.tile_count, inclusive, inclusive=True)
        if budget is None or budget._calibrating:
            capacity = int(inclusive[n - 1 : n].numpy()[0])  # the host sync a budget saves
            if capacity < 0:  # int32 overflow of the running count
                raise ValueError(f"{n:,} Gaussians overlap more than 2^31 screen tiles together: the map has "
                                 "diverged (huge radii) or the camera sits inside it")
            if budget is not None:
                budget._calibrate(capacity, device)
                # sized by the budget, not the count: a graph captured over the series' buffers
                # keeps reading them (re-sized here, they were freed under it: an illegal address)
                capacity = budget.capacity
        else:
            capacity = budget.capacity
    st.capacity = capacity
    st.sorted_ids = _array(pool, "sorted_ids", max(2 * capacity, 1), wp.int32, device, zero=False)
    if capacity > 0:
        keys = _array(pool, "keys", 2 * capacity, wp.int32, device, zero=False)
        wp.launch(kern.emit_tile_keys, dim=n, inputs=[st.depth, st.xy, st.inv_sigma, st.opacity, st.tile_rect, st.tile_count,
                                                 inclusive, st.tiles_x, st.tile, settings.min_alpha, capacity, st.depth_bits],
                  outputs=[keys, st.sorted_ids], device=device, record_tape=False)
        if budget is not None:
            wp.launch(pad_tile_keys, dim=capacity, inputs=[inclusive, n, PAD_KEY], outputs=[keys, budget._peak],
                      device=device, record_tape=False)
        wp.utils.radix_sort_pairs(keys, st.sorted_ids, capacity, 0, st.tile_bits + st.depth_bits)
        wp.launch(tile_ranges_from_keys, dim=capacity, inputs=[keys, inclusive, n, capacity, st.depth_bits],
                  outputs=[st.tile_start, st.tile_end], device=device, record_tape=False)
    st.sorted_geometry = _array(pool, "sorted_geometry", max(capacity, 1), types.vec4, device, zero=False)
    st.sorted_opacity = _array(pool, "sorted_opacity", max(capacity, 1), scalar, device, zero=False)
    if capacity > 0:
        wp.launch(kern.gather_sorted_gaussians, dim=capacity,
                  inputs=[st.sorted_ids, st.xy, st.inv_sigma, st.opacity, inclusive, n, capacity],
                  outputs=[st.sorted_geometry, st.sorted_opacity], device=device, record_tape=False)
    p = K.width * K.height
    # every pixel is written (the arrays are exactly H * W)
    if outputs_require_grad:  # Tape outputs carry their own gradient arrays: never pooled
        st.out_values = wp.empty(p, dtype=vecF, device=device, requires_grad=True)
        st.out_depth = wp.empty(p, dtype=scalar, device=device, requires_grad=True)
    else:
        st.out_values = _array(pool, f"out_values{st.num_channels}", p, vecF, device, zero=False)
        st.out_depth = _array(pool, "out_depth", p, scalar, device, zero=False)
    st.out_depth_sq = _array(pool, "out_depth_sq", p, scalar, device, zero=False)
    st.out_transmittance = _array(pool, "out_transmittance", p, scalar, device, zero=False)
    st.out_last = _array(pool, "out_last", p, wp.int32, device, zero=False)
    _launch_raster(
        st, fwd,
        inputs=[st.tile_start, st.tile_end, st.sorted_ids, st.sorted_geometry, st.sorted_opacity, st.depth, values,
                K.width, K.height, st.tiles_x, settings.min_alpha, settings.alpha_max, settings.t_eps],
        outputs=[st.out_values, st.out_depth, st.out_depth_sq, st.out_transmittance, st.out_last],
    )
    return st


# Runs of tiles per CPU thread: several, so that a thread given the busy part of the image
# does not hold up the others, few, so that launching them stays cheap.
CPU_RUNS_PER_THREAD = 4


def _launch_raster(st: RasterState, kernel, inputs: list, outputs: list,
                   thread_outputs: list[list] | None = None) -> None:
    """Launch a compositing kernel over every tile: one block per tile, one thread per pixel.

    On the CPU with ``st.threads`` > 1 the tiles are cut into runs, dealt round-robin to the
    threads (the same runs to the same thread every time: deterministic), each run one launch.
    ``thread_outputs[t - 1]`` are the outputs of thread t >= 1 where the kernel accumulates
    (the backward); without them every thread writes ``outputs`` (the forward: disjoint pixels).
    """
    num_tiles = st.tiles_x * st.tiles_y
    block = st.tile * st.tile
    if st.staged:
        wp.launch_tiled(kernel, dim=[num_tiles], inputs=[0, *inputs], outputs=outputs, device=st.device,
                        block_dim=block, record_tape=False)
        return
    threads = min(st.threads, num_tiles)
    if threads == 1:
        wp.launch(kernel, dim=num_tiles * block, inputs=[0, *inputs], outputs=outputs, device=st.device,
                  block_dim=block, record_tape=False)
        return
    # tile 0 alone first, on this thread: its launch loads the kernel's module before the
    # helpers launch it; the other tiles in runs dealt round-robin
    cuts = threads * CPU_RUNS_PER_THREAD
    bounds = [1 + (num_tiles - 1) * r // cuts for r in range(cuts + 1)]
    runs = [(lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:]) if hi > lo]

    def launch(first: int, count: int, thread: int) -> None:
        outs = outputs if thread == 0 or thread_outputs is None else thread_outputs[thread - 1]
        wp.launch(kernel, dim=count * block, inputs=[first, *inputs], outputs=outs, device=st.device,
                  block_dim=block, record_tape=False)

    def work(thread: int) -> None:
        for lo, hi in runs[thread::threads]:
            launch(lo, hi - lo, thread)

    launch(0, 1, 0)
    futures = [_cpu_pool(threads).submit(work, t) for t in range(1, threads)]
    work(0)
    for f in futures:
        f.result()


def _scalar_views(grads: list[wp.array], scalar) -> list[wp.array]:
    """The backward kernel's view of its gradient arrays: vector arrays as [N, length] scalars
    (the warp's lanes each add one component)."""
    return [a if a.dtype == scalar else a.view(scalar) for a in grads]


@functools.lru_cache(maxsize=None)
def _cpu_pool(threads: int) -> ThreadPoolExecutor:
    """The helper threads of CPU renders split ``threads`` ways (the caller is the first)."""
    return ThreadPoolExecutor(max_workers=threads - 1, thread_name_prefix="stamics-raster")


def raster_backward(
    st: RasterState,
    grad_values: wp.array,  # [P] vecF
    grad_depth: wp.array,  # [P]
    grad_alpha: wp.array,  # [P]
    want_pose: bool,
    want_appearance: bool = True,
    want_geometry: bool = True,
) -> dict[str, wp.array]:
    """Gradients of the loss with respect to the inputs, given output gradients.

    ``want_pose`` adds the world-to-camera gradient; ``want_appearance=False`` leaves the colour,
    feature and opacity gradients at zero and skips their work. With neither appearance nor
    geometry (centres, radii) wanted, only the pose's gradient is computed, by the pose-only
    backward (tracking: the map fixed), and the result holds "w2c" alone.
    """
    if not (want_geometry or want_appearance):
        return {"w2c": _pose_backward(st, grad_values, grad_depth, grad_alpha)} if want_pose else {}
    device = st.device
    kern, types = st.kernels, st.kernels.types
    one_scale = st.settings.screen_dilation == 0.0  # sx = fx r / z, sy = fy r / z: one scale's sum per pair
    vecF, _, bwd = make_rasterize_kernels(st.num_channels, st.tile, st.staged, st.scalar,
                                          feature_geometry=st.settings.feature_geometry_grad, one_scale=one_scale,
                                          direct_lanes=st.settings.direct_lanes)
    n = st.means.shape[0]
    K = st.intrinsics
    drawn = n > 0 and st.capacity > 0
    # the projection backward writes every Gaussian's means/radius/opacity gradient; the others
    # are accumulated with atomics (or stay zero when nothing is drawn)
    pool = st.pool
    out = {
        "values": _array(pool, f"grad_values{st.num_channels}", n, vecF, device, zero=True),
        "means": _array(pool, "grad_means", n, types.vec3, device, zero=not drawn),
        "log_radii": _array(pool, "grad_log_radii", n, st.scalar, device, zero=not drawn),
        "opacity_logits": _array(pool, "grad_opacity_logits", n, st.scalar, device, zero=not drawn),
        "w2c": _array(pool, "grad_w2c", 1, types.mat44, device, zero=True),
    }
    if not drawn:
        return out
    g_xy = _array(pool, "grad_xy", n, types.vec2, device, zero=True)
    g_sigma = _array(pool, "grad_sigma", n, types.vec2, device, zero=True)
    g_depth = _array(pool, "grad_depth", n, st.scalar, device, zero=True)
    g_opacity = _array(pool, "grad_opacity", n, st.scalar, device, zero=True)
    pose_partial = _array(pool, "pose_partial", int(POSE_GRAD_SLOTS) if want_pose else 1, types.mat44, device, zero=True)
    raster_grads = [g_xy, g_sigma, g_depth, g_opacity, out["values"]]
    # the CPU's helper threads accumulate into their own arrays, summed into these afterwards
    # (Warp's CPU atomics are plain additions)
    helpers = min(st.threads, st.tiles_x * st.tiles_y) - 1
    names = ("grad_xy", "grad_sigma", "grad_depth", "grad_opacity", f"grad_values{st.num_channels}")
    thread_grads = [[_array(pool, f"{name}.thread{t}", n, a.dtype, device, zero=True) for name, a in zip(names, raster_grads)]
                    for t in range(1, helpers + 1)]
    _launch_raster(
        st, bwd,
        inputs=[st.tile_start, st.sorted_ids, st.sorted_geometry, st.sorted_opacity, st.depth, st.values,
                K.width, K.height, st.tiles_x, st.settings.min_alpha, st.settings.alpha_max,
                int(want_appearance), st.out_transmittance, st.out_last,
                grad_values, grad_depth, grad_alpha],
        outputs=_scalar_views(raster_grads, st.scalar),
        thread_outputs=[_scalar_views(grads, st.scalar) for grads in thread_grads],
    )
    summed = len(raster_grads) if want_appearance else 3  # opacity and colour stay zero without appearance
    for grads in thread_grads:
        for src, dst in zip(grads[:summed], raster_grads[:summed]):
            wp.launch(make_accumulate_kernel(dst.dtype), dim=n, inputs=[src], outputs=[dst], device=device,
                      record_tape=False)
    wp.launch(
        kern.project_gaussians_backward, dim=n,
        inputs=[st.means, st.log_radii, st.opacity, st.tile_count, st.w2c, K.fx, K.fy,
                st.settings.screen_dilation, int(one_scale), g_xy, g_sigma, g_depth, g_opacity, int(want_pose)],
        outputs=[out["means"], out["log_radii"], out["opacity_logits"], pose_partial],
        device=device, record_tape=False,
    )
    if want_pose:
        lanes = 32 if device.startswith("cuda") else 1
        wp.launch(kern.sum_pose_slots, dim=16 * lanes, inputs=[pose_partial, lanes], outputs=[out["w2c"]], device=device,
                  record_tape=False)
    return out


def _pose_backward(st: RasterState, grad_values: wp.array, grad_depth: wp.array, grad_alpha: wp.array) -> wp.array:
    """[1] mat44 d loss / d world-to-camera of a render whose Gaussians are fixed: one pass over
    the pixels' pairs adding 12 sums per pixel (kernels/rasterize.py make_pose_backward_kernel),
    their total (one reduction) and a one-thread kernel that turns it into the gradient."""
    device = st.device
    kern, types = st.kernels, st.kernels.types
    pool = st.pool
    drawn = st.means.shape[0] > 0 and st.capacity > 0
    grad = _array(pool, "grad_w2c", 1, types.mat44, device, zero=not drawn)  # pose_from_sums writes it whole
    if not drawn:
        return grad
    K = st.intrinsics
    rows = _array(pool, "pose_rows", st.tiles_x * st.tiles_y * pose_rows_per_tile(st.tile), kern.pose_sums, device,
                  zero=True)
    sums = _array(pool, "pose_sums", 1, kern.pose_sums, device, zero=False)
    kernel = make_pose_backward_kernel(st.num_channels, st.tile, st.staged, st.scalar)
    # one thread or several on the CPU: the tiles' rows are disjoint, so no per-thread copies
    _launch_raster(
        st, kernel,
        inputs=[st.tile_start, st.sorted_ids, st.sorted_geometry, st.sorted_opacity, st.depth, st.values,
                K.width, K.height, st.tiles_x, st.settings.min_alpha, st.settings.alpha_max,
                K.cx, K.cy, st.settings.screen_dilation, st.out_transmittance, st.out_last,
                grad_values, grad_depth, grad_alpha],
        outputs=[rows],
    )
    wp.utils.array_sum(rows, out=sums)
    wp.launch(kern.pose_from_sums, dim=1, inputs=[sums, st.w2c, K.fx, K.fy], outputs=[grad], device=device,
              record_tape=False)
    return grad


# --------------------------------------------------------------------------------------------
# the wp.Tape front
# --------------------------------------------------------------------------------------------
def rasterize_warp(
    means: wp.array,
    log_radii: wp.array,
    opacity_logits: wp.array,
    values: wp.array,
    w2c: wp.array,
    intrinsics: Intrinsics,
    settings: RenderSettings = RenderSettings(),
    tape: wp.Tape | None = None,
    budget: IntersectionBudget | None = None,
) -> dict[str, wp.array]:
    """Render from Warp arrays; with ``tape``, register the explicit backward on it.

    Args:
        means: [N] wp.vec3; log_radii, opacity_logits: [N] float; values: [N] vector of 3 + C
        (colour then features); w2c: [1] wp.mat44. Or all in float64 (wp.vec3d, wp.float64,
        ``value_vector(3 + C, wp.float64)``, wp.mat44d). Inputs with ``requires_grad`` receive
        gradients in ``.grad`` when ``tape.backward()`` runs. budget: sizes the sort buffers
        without a host sync (``IntersectionBudget``).
    Returns:
        dict of [H * W] arrays: "values" (vector 3 + C), "depth", "alpha", "depth_sq".
        "values", "depth" and "alpha" carry gradients when a tape is given.
    """
    st = raster_forward(means, log_radii, opacity_logits, values, w2c, intrinsics, settings,
                        outputs_require_grad=tape is not None, budget=budget)
    p = intrinsics.width * intrinsics.height
    alpha = wp.empty(p, dtype=st.scalar, device=st.device, requires_grad=tape is not None)
    wp.launch(st.kernels.one_minus, dim=p, inputs=[st.out_transmittance], outputs=[alpha], device=st.device, record_tape=False)
    outputs = {"values": st.out_values, "depth": st.out_depth, "alpha": alpha, "depth_sq": st.out_depth_sq}
    if tape is None:
        return outputs
    def backward():
        grads = raster_backward(st, st.out_values.grad, st.out_depth.grad, alpha.grad,
                                want_pose=w2c.requires_grad,
                                want_appearance=opacity_logits.requires_grad or values.requires_grad,
                                want_geometry=means.requires_grad or log_radii.requires_grad)
        for name, arr in (("means", means), ("log_radii", log_radii), ("opacity_logits", opacity_logits),
                          ("values", values), ("w2c", w2c)):
            if arr.requires_grad:
                wp.launch(make_accumulate_kernel(arr.dtype), dim=arr.shape[0], inputs=[grads[name]],
                          outputs=[arr.grad], device=st.device, record_tape=False)

    tape.record_func(backward, arrays=[st.out_values, st.out_depth, alpha])
    return outputs


# --------------------------------------------------------------------------------------------
# the torch front
# --------------------------------------------------------------------------------------------
_DOUBLE_BACKWARD = (
    "render() has no second derivative: its backward is explicit Warp kernels (kernels/rasterize.py) that "
    "are not differentiable themselves, so double backward through a render (torch.autograd.gradgradcheck, "
    "Hessian-vector products, a loss on gradients taken with create_graph=True) is not supported; first "
    "derivatives, retain_graph=True and create_graph=True for other operations are")


def _graph_kept() -> bool:
    """Whether the backward running now keeps the graph (``retain_graph=True``, or
    ``create_graph=True``, which implies it), so that a render's state must outlive it.

    Torch tells a custom Function only through a private call (its own AOT autograd reads it the
    same way); where that is missing the state is kept, which is right but frees it later."""
    kept = getattr(torch._C._autograd, "_get_current_graph_task_keep_graph", None)
    return True if kept is None else bool(kept())


def _warp_view(t: torch.Tensor, dtype, device: str) -> wp.array:
    """``t`` (detached) as a Warp array of ``dtype``, sharing its memory where it is contiguous.

    An empty tensor becomes a new empty array: ``wp.from_torch`` rejects the layouts some empty
    tensors have, e.g. ``torch.from_numpy(np.zeros((0, 3)))`` with strides (0, 0), which
    ``contiguous()`` leaves as they are (an empty tensor counts as contiguous)."""
    if t.numel() == 0:
        return wp.empty(0, dtype=dtype, device=device)
    return wp.from_torch(t.detach().contiguous(), dtype=dtype)


class _FirstOrderOnly(torch.autograd.Function):
    """The render's input gradients under ``create_graph=True``, unchanged, tied to the inputs by
    a node whose backward raises: the gradients then say that they have no second derivative
    when one is asked for, instead of looking constant (``requires_grad=False``) and letting a
    loss on them miss the render's share silently."""

    @staticmethod
    def forward(ctx, num_grads: int, *tensors: torch.Tensor):
        # tensors: the gradients, then the render's inputs (which only tie this node to the graph)
        return tuple(t.clone() for t in tensors[:num_grads])

    @staticmethod
    def backward(ctx, *grads):
        raise RuntimeError(_DOUBLE_BACKWARD)


class RasterizeFunction(torch.autograd.Function):
    """torch.autograd wrapper of ``raster_forward`` / ``raster_backward``, in the inputs'
    precision (float32 or float64, every input the same).

    The state of the forward (Warp arrays) lives on ``ctx`` until a backward that does not keep
    the graph has run; with ``retain_graph=True`` every backward reuses it and gives the same
    gradients. The backward is not differentiable (``_FirstOrderOnly``)."""

    @staticmethod
    def forward(ctx, means, log_radii, opacity_logits, values, w2c, intrinsics, settings, budget):
        n, f = values.shape
        device = warp_device(means.device)
        scalar = TORCH_TO_WARP_SCALAR[means.dtype]
        types = precision_kernels(scalar).types
        with wp.ScopedDevice(device):
            st = raster_forward(
                _warp_view(means, types.vec3, device),
                _warp_view(log_radii, scalar, device),
                _warp_view(opacity_logits, scalar, device),
                _warp_view(values, value_vector(f, scalar), device),
                _warp_view(w2c.reshape(1, 4, 4), types.mat44, device),
                intrinsics, settings, budget=budget,
            )
        H, W = intrinsics.height, intrinsics.width
        img = wp.to_torch(st.out_values).reshape(H, W, f)
        depth = wp.to_torch(st.out_depth).reshape(H, W)
        alpha = 1.0 - wp.to_torch(st.out_transmittance).reshape(H, W)
        depth_sq = wp.to_torch(st.out_depth_sq).reshape(H, W)
        ctx.state = st
        ctx.inputs = (means, log_radii, opacity_logits, values, w2c)  # for _FirstOrderOnly only
        ctx.mark_non_differentiable(depth_sq)
        return img, depth, alpha, depth_sq

    @staticmethod
    def backward(ctx, g_img, g_depth, g_alpha, _g_depth_sq):
        st: RasterState | None = ctx.state
        if st is None:
            raise RuntimeError("Trying to backward through a render a second time, after the first backward freed its "
                               "state: pass retain_graph=True to the first backward")
        f = st.num_channels
        vecF = value_vector(f, st.scalar)
        p = st.intrinsics.width * st.intrinsics.height
        dev = g_img.device if g_img is not None else (g_depth.device if g_depth is not None else g_alpha.device)
        dtype = ctx.inputs[0].dtype

        def flat(g, shape):
            # autograd hands over expanded (stride 0) or otherwise strided gradients: contiguous copies
            # (detached: under create_graph=True they may carry a graph, which Warp would look into)
            if g is None:
                return torch.zeros(shape, device=dev, dtype=dtype)
            return g.detach().reshape(shape).to(dtype).contiguous()

        with wp.ScopedDevice(st.device):
            grads = raster_backward(
                st,
                wp.from_torch(flat(g_img, (p, f)), dtype=vecF),
                wp.from_torch(flat(g_depth, (p,))),
                wp.from_torch(flat(g_alpha, (p,))),
                want_pose=ctx.needs_input_grad[4],
                want_appearance=ctx.needs_input_grad[2] or ctx.needs_input_grad[3],
                want_geometry=ctx.needs_input_grad[0] or ctx.needs_input_grad[1],
            )
        n = st.means.shape[0]
        shapes = {"means": (n, 3), "log_radii": (n,), "opacity_logits": (n,), "values": (n, f), "w2c": (4, 4)}
        # None where an input needs no gradient and none was computed (the pose-only backward)
        result = [wp.to_torch(grads[name]).reshape(shape) if name in grads and (name != "w2c" or ctx.needs_input_grad[4])
                  else None for name, shape in shapes.items()]
        inputs = ctx.inputs
        if not _graph_kept():  # free the intermediates now, as autograd frees saved tensors
            ctx.state = None
            ctx.inputs = None
        elif st.pool is not None:
            # A pooled render (IntersectionBudget(reuse_buffers=True)) writes its gradients into the
            # series' shared arrays, and autograd may keep them as .grad: the next backward of this
            # kept graph would overwrite them there. Copies, in this case only (the loops never keep it).
            result = [None if g is None else g.clone() for g in result]
        if torch.is_grad_enabled():  # create_graph=True: gradients that refuse a second derivative
            slots = [i for i, g in enumerate(result) if g is not None and ctx.needs_input_grad[i]]
            anchors = [t for t in inputs if isinstance(t, torch.Tensor) and t.requires_grad]
            tied = _FirstOrderOnly.apply(len(slots), *[result[i] for i in slots], *anchors)
            for i, g in zip(slots, tied):
                result[i] = g
        return (*result, None, None, None)


def check_precision(*tensors: torch.Tensor) -> None:
    """Raise ValueError unless every tensor is float32, or every one float64 (``render``'s
    inputs, ``means`` first)."""
    names = ("means", "log_radii", "opacity_logits", "colors", "features", "w2c")
    dtype = tensors[0].dtype
    for name, t in zip(names, tensors):
        if t.dtype not in TORCH_TO_WARP_SCALAR:
            raise ValueError(f"{name} must be float32 (or float64, to check gradients), got {t.dtype}")
        if t.dtype != dtype:
            raise ValueError(f"{name} is {t.dtype} but means is {dtype}: pass every input in one precision "
                             "(float32, or float64 to check gradients)")


def check_render_inputs(means, log_radii, opacity_logits, colors, features, w2c, intrinsics) -> None:
    """Raise ValueError naming the first input that is malformed."""
    if not isinstance(intrinsics, Intrinsics):
        raise ValueError(f"intrinsics must be stamics_warp.camera.Intrinsics, got {type(intrinsics).__name__}")
    tensors = {"means": means, "log_radii": log_radii, "opacity_logits": opacity_logits, "colors": colors,
               "features": features, "w2c": w2c}
    for name, t in tensors.items():
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    check_precision(*tensors.values())
    for name, t in tensors.items():
        if t.device != means.device:
            raise ValueError(f"{name} is on {t.device} but means is on {means.device}; put all inputs on one device")
    n = means.shape[0] if means.ndim == 2 else -1
    expected = {"means": (n, 3), "log_radii": (n,), "opacity_logits": (n,), "colors": (n, 3), "w2c": (4, 4)}
    if means.ndim != 2 or means.shape[1] != 3:
        raise ValueError(f"means must have shape [N, 3], got {list(means.shape)}")
    for name, shape in expected.items():
        if tuple(tensors[name].shape) != shape:
            raise ValueError(f"{name} must have shape {list(shape)} (N={n}), got {list(tensors[name].shape)}")
    if features.ndim != 2 or features.shape[0] != n:
        raise ValueError(f"features must have shape [N, C] with N={n}, got {list(features.shape)}")
    warp_device(means.device)
    finite = torch.stack([torch.isfinite(t).all() for t in tensors.values()]).cpu()
    if not bool(finite.all()):
        bad = [name for name, ok in zip(tensors, finite.tolist()) if not ok]
        raise ValueError(f"non-finite values (NaN or inf) in {', '.join(bad)}")
    validate_pose(w2c, "w2c")


def render(
    means: torch.Tensor,
    log_radii: torch.Tensor,
    opacity_logits: torch.Tensor,
    colors: torch.Tensor,
    features: torch.Tensor | None,
    w2c: torch.Tensor,
    intrinsics: Intrinsics,
    settings: RenderSettings = RenderSettings(),
    budget: IntersectionBudget | None = None,
) -> RenderOutput:
    """Render N isotropic Gaussians into a pinhole camera.

    Args:
        means: [N, 3] world positions. N = 0 renders the background (zero colour, depth and
            silhouette), with zero gradients.
        log_radii: [N] log standard deviations (metres).
        opacity_logits: [N] opacity logits.
        colors: [N, 3] colours.
        features: [N, C] extra channels (semantics) or None for C = 0.
        w2c: [4, 4] world-to-camera (OpenCV axes); differentiable.
        intrinsics: the camera.
        settings: compositing constants.
        budget: sizes the sort buffers without a host sync (``IntersectionBudget``; the
            optimisation loops pass one), instead of reading the intersection count back.
    Every tensor is float32, or every one float64 (the kernels' float64 build, for
    ``torch.autograd.gradcheck``); any layout (non-contiguous ones are copied).
    Returns:
        RenderOutput with [H, W, ...] tensors on the inputs' device, in the inputs' precision.
    Raises:
        ValueError: a malformed input (shape, dtype, mixed precisions, device, non-finite values,
            a non-rigid pose), checked before any work; with ``settings.check_inputs=False``
            only the precision is checked.
    """
    if features is None:
        features = torch.zeros(means.shape[0] if means.ndim == 2 else 0, 0, device=means.device, dtype=means.dtype)
    if settings.check_inputs:
        check_render_inputs(means, log_radii, opacity_logits, colors, features, w2c, intrinsics)
    else:  # the precision is checked in any case: no host sync, and a mix would fail deep inside Warp
        check_precision(means, log_radii, opacity_logits, colors, features, w2c)
    values = torch.cat([colors, features], dim=1) if features.shape[1] else colors
    img, depth, alpha, depth_sq = RasterizeFunction.apply(means, log_radii, opacity_logits, values, w2c, intrinsics, settings,
                                                         budget)
    # without features the image is the colour: a slice of it would cost a zero fill and a copy in the backward
    color = img if values is colors else img[..., :3]
    return RenderOutput(color=color, depth=depth, silhouette=alpha, features=img[..., 3:], depth_sq=depth_sq)


def render_map(gmap, w2c: torch.Tensor, intrinsics: Intrinsics, settings: RenderSettings = RenderSettings(),
               budget: IntersectionBudget | None = None) -> RenderOutput:
    """``render`` for a ``GaussianMap``."""
    return render(gmap.means, gmap.log_radii, gmap.opacity_logits, gmap.colors, gmap.features, w2c, intrinsics, settings,
                  budget)
