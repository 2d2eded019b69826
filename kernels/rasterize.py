"""Front-to-back alpha compositing over tiles, forward and explicit backward.

One thread per pixel; a block of threads is one tile (16x16 on the GPU), so the threads of a
block read the same Gaussians. Colour and the C feature channels travel together as one vector
of 3 + C floats: C, the tile size and the precision (float32, or float64 for gradcheck; see
kernels/precision.py) are fixed when the kernels are built
(``make_rasterize_kernels(3 + C, tile, staged, scalar)``).

Forward, per pixel, over the tile's Gaussians sorted by depth:
    alpha_i = min(alpha_max, o_i exp(-((x-u_i)^2/sx_i^2 + (y-v_i)^2/sy_i^2) / 2)); skip if < min_alpha
    (the projection hands over 1/sx, 1/sy: the per-pixel loops multiply instead of dividing)
    stop before the Gaussian that would bring T below t_eps
    C = sum_i alpha_i T_i c_i, D = sum_i alpha_i T_i d_i, A = 1 - T_final.
Backward walks the same Gaussians in reverse from the last one used and recovers
T_i = T_{i+1} / (1 - alpha_i) from the final transmittance, so nothing per Gaussian-pixel pair
is stored. The lanes of a CUDA warp walk the list together and sum each Gaussian's gradients
before adding them to global memory (kernels/lanes.py; identity on the CPU): in mapping one
reduce-scatter leaves lane l with value l, and the lanes add side by side. Without screen dilation
the two screen-space sigmas are one scale r / z times the focal lengths, so the backward sums one
value for them instead of two (``one_scale``: eight values per Gaussian with colour alone, one
width-8 reduce-scatter). When the features' loss may not move the geometry
(``feature_geometry=False``) the backward carries only the colour in its sums behind each
Gaussian: fewer registers, more blocks per SM.

Two forms of the same two kernels, sharing the per-pair arithmetic (``pair_alpha``,
``pair_backward``):
- per pixel (``staged=False``, the CPU's): each thread reads the tile's Gaussians itself; Warp
  runs a CPU launch on one thread, so a CPU render launches runs of tiles from several threads
  (``first_tile``, every kernel's first argument; stamics_warp/render.py);
- staged (``staged=True``, CUDA's): launched with ``wp.launch_tiled``, the block loads the tile's
  Gaussians BATCH at a time into shared memory (one element per thread, as gsplat does: centre,
  1/sigma, opacity, id, and colour + features and depth gathered through the ids) and every
  pixel reads them from there; the forward stops when every pixel of the tile is done.
  On the CPU it needs ``wp.config.enable_cpu_blocks`` (the tests run it that way).
"""
import functools
from typing import Any

import warp as wp

from stamics_warp.kernels.fastmath import fast_exp, fast_reciprocal
from stamics_warp.kernels.lanes import (LANE_SUM, SCATTER_WIDTHS, bit_count, clear_bit, highest_bit, lane_any,
                                        lane_ballot, lane_count, lane_index, lane_max, lane_scatter_sum, lowest_bit)
from stamics_warp.kernels.precision import float_types, kernel_module
from stamics_warp.kernels.projection import POSE_SUMS, make_footprint_funcs, pose_sum_vector


# Resident blocks (one 16x16 tile, 256 threads) per SM the CUDA compiler is held to in the
# colour-only staged kernels (``launch_bounds``; 0: the compiler's choice). The raster kernels are
# latency-bound at low occupancy (Nsight Compute, docs/benchmarks.md), so more resident warps pay
# even at a few bytes of spills: the backward at four blocks (64 registers, 44 bytes of spill
# stores) took 1.03 ms a mapping call where three (80 registers) took 1.20 (H200); unbounded, the
# compiler took 89 (two blocks).
FORWARD_BLOCKS_PER_SM = 0
BACKWARD_BLOCKS_PER_SM = 4
POSE_BACKWARD_BLOCKS_PER_SM = 0


@wp.func
def tile_pixel(tid: int, tile: int, tiles_x: int, tile_size: int):
    """Pixel (x, y) of thread ``tid``: threads run tile by tile. Inside a tile whose edge is a
    multiple of 8, each 32 consecutive threads (a CUDA warp) take a block of 8 x 4 pixels, the
    blocks row-major; other tiles (the CPU's 4 x 4) are row-major pixel by pixel.

    Why blocks: a warp walks every Gaussian of its tile, and only the lanes whose pixel the
    Gaussian reaches do the pair's work while the others wait. SLAM maps are mostly Gaussians a
    few pixels wide, which cover more of a compact 8 x 4 block than of a 16 x 2 row pair."""
    local = tid - tile * tile_size * tile_size
    ty = tile // tiles_x
    tx = tile - ty * tiles_x
    lx = local % tile_size
    ly = local // tile_size
    if tile_size % 8 == 0:
        warp = local // 32
        lane = local - warp * 32
        blocks_x = tile_size // 8
        by = warp // blocks_x
        lx = (warp - by * blocks_x) * 8 + lane % 8
        ly = by * 4 + lane // 8
    return wp.vec2i(tx * tile_size + lx, ty * tile_size + ly)


def pose_rows_per_tile(tile_size: int) -> int:
    """Rows of the pose backward's output per tile: one per 32 of its pixels (a CUDA warp)."""
    return (tile_size * tile_size + 31) // 32


def value_vector(num_channels: int, scalar=wp.float32):
    """The Warp vector type of colour + features (3 + C values of ``scalar``), one per channel
    count and precision."""
    return _value_vector(num_channels, scalar)


@functools.lru_cache(maxsize=None)
def _value_vector(num_channels: int, scalar):
    float_types(scalar)
    return wp.types.vector(length=num_channels, dtype=scalar)


def make_pose_backward_kernel(num_channels: int, tile_size: int = 16, staged: bool = False, scalar=wp.float32):
    """The backward of a render differentiated with respect to the camera pose alone (tracking).

    It walks the same pairs as the full backward but adds each pair's share of the pose
    gradient into 12 sums of its pixel (``pair_pose_terms``), summed over a warp's lanes and
    added to one row per 32 pixels of a tile, [tiles * pose_rows_per_tile(tile)] vectors of 12:
    no per-Gaussian sums over the lanes, no per-Gaussian atomics and no projection backward.
    ``projection.pose_from_sums`` turns their sum into the gradient. Every channel moves the pose
    (``feature_geometry`` concerns the Gaussians). Launched like the full backward; its own Warp
    module, built on first use."""
    return _pose_backward_kernel(num_channels, tile_size, staged, scalar)


@functools.lru_cache(maxsize=None)
def _pose_backward_kernel(num_channels: int, tile_size: int, staged: bool, scalar):
    return _build_rasterize_kernels(num_channels, tile_size, staged, scalar, True, False, 0)[3]()


def make_rasterize_kernels(num_channels: int, tile_size: int = 16, staged: bool = False, scalar=wp.float32,
                           feature_geometry: bool = True, one_scale: bool = False, direct_lanes: int = 8):
    """Build (vector type, forward kernel, backward kernel) for 3 + C = ``num_channels``.

    ``feature_geometry=False`` builds a backward in which the feature channels' gradients reach
    only the channels, not the geometry (RenderSettings.feature_geometry_grad): it carries the
    colour alone in its sums behind each Gaussian, 32 fewer registers at 16 channels, which
    is what keeps two 256-thread blocks on an SM. The forward is the same either way.

    ``staged`` builds the shared-memory form, launched with ``wp.launch_tiled(kernel,
    dim=[tiles], block_dim=tile_size ** 2)``; the per-pixel form is launched over
    ``tiles * tile_size ** 2`` threads in blocks of ``tile_size ** 2``. ``scalar``: wp.float32
    (the renderer's) or wp.float64 (kernels/precision.py). Built once per set of arguments.

    ``one_scale`` builds a backward for renders without screen dilation, where both screen-space
    sigmas are one scale a = r / z times the focal lengths (sx = fx a, sy = fy a): the loss's
    gradient with respect to them only matters as fx dL/dsx + fy dL/dsy = S / a, so each pair adds
    one value, S = g (dx^2 + dy^2), to ``grad_sigma[:, 0]`` instead of two (column 1 stays zero;
    ``project_gaussians_backward(one_scale=1)`` reads it so). Colour alone then packs eight values
    per Gaussian and warp, one reduce-scatter of width 8 with no separate sum for the opacity.

    ``direct_lanes``: on CUDA a Gaussian that at most this many of a warp's 32 lanes use is added
    by those lanes themselves, each its own values, instead of by the reduce-scatter, whose cost
    is the same for 1 lane or 32 (RenderSettings.direct_lanes; 0: always the reduce-scatter)."""
    return _build_rasterize_kernels(num_channels, tile_size, staged, scalar, feature_geometry or num_channels <= 3,
                                    one_scale, direct_lanes)[:3]


@functools.lru_cache(maxsize=None)
def _build_rasterize_kernels(num_channels: int, tile_size: int, staged: bool, scalar, feature_geometry: bool,
                             one_scale: bool, direct_lanes: int):
    vecF = value_vector(num_channels, scalar)
    # the values the geometry gradients see: all, or the colour alone
    vecG = value_vector(num_channels if feature_geometry else 3, scalar)
    types = float_types(scalar)
    vec2, vec4 = types.vec2, types.vec4
    lane_sum = LANE_SUM[scalar]
    # float32: each kernel its own Warp module, the functions in this file's (as always);
    # float64: the forward and backward of one build share a module, one compilation
    func_module = kernel_module(scalar, f"stamics_warp.kernels.rasterize_float64_{num_channels}_{tile_size}"
                                        f"_{'staged' if staged else 'per_pixel'}"
                                        f"{'' if feature_geometry else '_colour_geometry'}"
                                        f"{'_one_scale' if one_scale else ''}_direct{direct_lanes}")
    module = "unique" if func_module is None else func_module
    TILE_SIZE = wp.constant(tile_size)
    NUM_CHANNELS = wp.constant(num_channels)
    BLOCK = wp.constant(tile_size * tile_size)
    BATCH = wp.constant(tile_size * tile_size)  # Gaussians per shared-memory batch: one per thread
    # the backward's per-Gaussian sums: 3 + C values, depth, centre (2), sigma (2, or 1 with
    # one_scale) and opacity in one reduce-scatter while they fit a warp's lanes (kernels/lanes.py)
    SIGMAS = wp.constant(1 if one_scale else 2)
    DIRECT_LANES = wp.constant(direct_lanes)
    OPACITY_LANE = wp.constant(num_channels + 3 + SIGMAS)
    packed_count = num_channels + 4 + SIGMAS
    wide = packed_count > 32
    # colour alone with two sigmas packs 9: a width-8 scatter and one butterfly sum for the
    # opacity take 14 shuffles, 14 selects and 14 adds per Gaussian and warp where a width-16 one
    # takes 16, 30, 16 (one_scale: 8 values, the width-8 scatter alone, 9 shuffles)
    opacity_apart = packed_count == 9
    scatter_width = 8 if opacity_apart else min(w for w in SCATTER_WIDTHS if w >= min(packed_count, 32))
    vecP = wp.types.vector(length=scatter_width, dtype=scalar)
    scatter_all = lane_scatter_sum(scatter_width, scalar)
    # The staged kernels' warps skip the Gaussians that reach none of their pixels (``warp_rect``)
    # for colour alone: tracking's renders and most of mapping's. With the feature channels the
    # loop that skips costs the forward 50 registers (70 -> 121 at 3 + 16, three blocks per SM
    # to two) and the colour-geometry backward one block per SM, so they keep walking every one.
    # (The pose-only backward always skips: tracking's semantic stage, its only feature build,
    # stays at one block per SM either way, 141 registers walking every one, 145 skipping.)
    warp_skip = num_channels <= 3
    # the pose backward: 12 sums per thread, one row per 32 threads of a tile (a CUDA warp)
    vecS = pose_sum_vector(scalar)
    POSE_ROWS = wp.constant(pose_rows_per_tile(tile_size))

    @wp.func(module=func_module)
    def exact_reciprocal(x: scalar):
        return scalar(1.0) / x

    _, alpha_extent_sq, rect_touched = make_footprint_funcs(scalar)
    # float32: CUDA's approximate exp and reciprocal (kernels/fastmath.py; exact on the CPU)
    exp = fast_exp if scalar is wp.float32 else wp.exp
    reciprocal = fast_reciprocal if scalar is wp.float32 else exact_reciprocal

    @wp.func(module=func_module)
    def warp_rect(p: wp.vec2i):
        """The pixels whose lanes walk a batch together, [x0, y0, x1, y1] inclusive: a CUDA warp's
        8 x 4 block (``tile_pixel``), the CPU thread's own pixel."""
        if lane_count() == 1:
            return wp.vec4i(p[0], p[1], p[0], p[1])
        lane = lane_index()
        x0 = p[0] - lane % 8
        y0 = p[1] - lane // 8
        return wp.vec4i(x0, y0, x0 + 7, y0 + 3)

    @wp.func(module=func_module)
    def batch_hits(geometry: Any, opacity: Any, k0: int, count: int, rect: wp.vec4i, min_alpha: scalar):
        """Bit b set when the batch's Gaussian k0 + b (of ``count``; the staged kernels' shared
        tiles) may reach min_alpha at a pixel of ``rect``: the warp's lanes test 32 at once with
        the binning's test and its margin (never false where a pixel would draw it). A
        collective: every lane calls it together."""
        lane = lane_index()
        hit = 0
        if k0 + lane < count:
            q = geometry[k0 + lane]
            if rect_touched(q[0], q[1], q[2], q[3], alpha_extent_sq(opacity[k0 + lane], min_alpha), rect[0], rect[1],
                            rect[2], rect[3]):
                hit = 1
        return lane_ballot(hit)

    @wp.func(module=func_module)
    def pair_alpha(q: vec4, opacity: scalar, fpx: scalar, fpy: scalar, alpha_max: scalar):
        """Scaled offsets (dx, dy), the Gaussian's falloff, the raw and the clamped alpha at a pixel.

        ``q`` is (u, v, 1/sx, 1/sy)."""
        dx = (fpx - q[0]) * q[2]
        dy = (fpy - q[1]) * q[3]
        gauss = exp(-scalar(0.5) * (dx * dx + dy * dy))
        a_raw = opacity * gauss
        return dx, dy, gauss, a_raw, wp.min(alpha_max, a_raw)

    @wp.func(module=func_module)
    def pair_backward(
        q: vec4, dx: scalar, dy: scalar, gauss: scalar, a_raw: scalar, a: scalar, alpha_max: scalar,
        val: vecG, d: scalar, T: scalar, behind: vecG, behind_d: scalar,
        gC: vecF, gG: vecG, gD: scalar, gA: scalar, T_final: scalar,
    ):
        """One used Gaussian-pixel pair of the backward, walking back to front.

        Returns T, behind, behind_d updated past this Gaussian and its gradients (colour and
        features, depth, opacity, centre, sigma). ``val``, ``behind`` and ``gG`` are the values,
        the sums behind and ``gC`` as the geometry sees them (``geometry_part``)."""
        inv_om = reciprocal(scalar(1.0) - a)  # the one division per used Gaussian-pixel pair
        T_in = T * inv_om  # transmittance in front of this Gaussian
        w = a * T_in
        g_val = w * gC
        g_d = w * gD
        # d C / d alpha_i = T_i c_i - behind_i / (1 - alpha_i); A = 1 - T_final
        g_a = wp.dot(T_in * val - behind * inv_om, gG) + (T_in * d - behind_d * inv_om) * gD
        g_a += gA * T_final * inv_om
        g_o = scalar(0.0)
        g_xy = vec2()
        g_s = vec2()
        if a_raw <= alpha_max:  # clamped: alpha does not depend on the Gaussian there
            g_o = g_a * gauss
            g_q = g_a * a  # d alpha / d gauss = o; d gauss / d (dx, dy) = -gauss (dx, dy)
            g_xy = vec2(g_q * dx * q[2], g_q * dy * q[3])
            if wp.static(one_scale):  # fx dL/dsx + fy dL/dsy times a = r / z (see make_rasterize_kernels)
                g_s = vec2(g_q * (dx * dx + dy * dy), scalar(0.0))
            else:
                g_s = vec2(g_q * dx * dx * q[2], g_q * dy * dy * q[3])  # d loss / d sigma
        return T_in, behind + w * val, behind_d + w * d, g_val, g_d, g_o, g_xy, g_s

    @wp.func(module=func_module)
    def add_values(
        g: int, want_appearance: int, g_val: vecF, g_d: scalar, g_o: scalar, g_xy: vec2, g_s: vec2,
        grad_xy: wp.array2d(dtype=scalar), grad_sigma: wp.array2d(dtype=scalar), grad_depth: wp.array(dtype=scalar),
        grad_opacity: wp.array(dtype=scalar), grad_vals: wp.array2d(dtype=scalar),
    ):
        """One thread's atomic adds of Gaussian ``g``'s gradients."""
        wp.atomic_add(grad_depth, g, g_d)
        for c in range(2):
            wp.atomic_add(grad_xy, g, c, g_xy[c])
        for c in range(SIGMAS):
            wp.atomic_add(grad_sigma, g, c, g_s[c])
        if want_appearance != 0:
            wp.atomic_add(grad_opacity, g, g_o)
            for ch in range(NUM_CHANNELS):
                wp.atomic_add(grad_vals, g, ch, g_val[ch])

    @wp.func(module=func_module)
    def add_each_sum(
        lane: int, g: int, want_appearance: int,
        g_val: vecF, g_d: scalar, g_o: scalar, g_xy: vec2, g_s: vec2,
        grad_xy: wp.array2d(dtype=scalar), grad_sigma: wp.array2d(dtype=scalar), grad_depth: wp.array(dtype=scalar),
        grad_opacity: wp.array(dtype=scalar), grad_vals: wp.array2d(dtype=scalar),
    ):
        """One butterfly sum per value, lane 0 adding them (on the CPU the sums are identities
        and the one thread is lane 0)."""
        g_d = lane_sum(g_d)
        for c in range(2):
            g_xy[c] = lane_sum(g_xy[c])
        for c in range(SIGMAS):
            g_s[c] = lane_sum(g_s[c])
        if want_appearance != 0:
            g_o = lane_sum(g_o)
            for ch in range(NUM_CHANNELS):
                g_val[ch] = lane_sum(g_val[ch])
        if lane == 0:
            add_values(g, want_appearance, g_val, g_d, g_o, g_xy, g_s, grad_xy, grad_sigma, grad_depth, grad_opacity,
                       grad_vals)

    @wp.func(module=func_module)
    def write_pair_gradients(
        used: int, g: int, want_appearance: int,
        g_val: vecF, g_d: scalar, g_o: scalar, g_xy: vec2, g_s: vec2,
        grad_xy: wp.array2d(dtype=scalar), grad_sigma: wp.array2d(dtype=scalar), grad_depth: wp.array(dtype=scalar),
        grad_opacity: wp.array(dtype=scalar), grad_vals: wp.array2d(dtype=scalar),
    ):
        """Sum a Gaussian's gradients over the warp's lanes and add them to global memory.

        The gradient arrays are scalar views ([N, 2] centre and sigma, [N, 3 + C] colour and
        features). On CUDA one reduce-scatter sums every value at once (kernels/lanes.py), lane l
        ending with value l, and the lanes add their values together: coalesced scalar atomics
        instead of one lane adding 3 + C + 6. A Gaussian that at most DIRECT_LANES lanes use is
        added by those lanes directly, each its own values. Every lane of the warp calls it
        together."""
        if lane_any(used) == 0:
            return
        lane = lane_index()
        if wp.static(wide):  # more values than lanes
            add_each_sum(lane, g, want_appearance, g_val, g_d, g_o, g_xy, g_s,
                         grad_xy, grad_sigma, grad_depth, grad_opacity, grad_vals)
        elif lane_count() == 1 or want_appearance == 0:
            # the CPU, and tracking's five values (a reduce-scatter took that kernel from 80
            # registers to 96, three 256-thread blocks per SM to two)
            add_each_sum(lane, g, want_appearance, g_val, g_d, g_o, g_xy, g_s,
                         grad_xy, grad_sigma, grad_depth, grad_opacity, grad_vals)
        else:
            if bit_count(lane_ballot(used)) <= DIRECT_LANES:
                # few lanes used: each adds its own values (at most DIRECT_LANES adds to an address)
                # instead of the reduce-scatter's fixed cost
                if used != 0:
                    add_values(g, want_appearance, g_val, g_d, g_o, g_xy, g_s, grad_xy, grad_sigma, grad_depth,
                               grad_opacity, grad_vals)
                return
            # lanes 0..K-1: colour + features, then depth, centre x/y, sigma x/y (or the one
            # scale), opacity
            packed = vecP()
            for ch in range(wp.static(num_channels)):  # unrolled: constant indices keep it in registers
                packed[ch] = g_val[ch]
            packed[NUM_CHANNELS] = g_d
            packed[NUM_CHANNELS + 1] = g_xy[0]
            packed[NUM_CHANNELS + 2] = g_xy[1]
            packed[NUM_CHANNELS + 3] = g_s[0]
            if wp.static(not one_scale):
                packed[NUM_CHANNELS + 4] = g_s[1]
            if wp.static(opacity_apart):  # lanes 0..7 by the scatter, lane 8 the opacity's own sum
                s = scatter_all(packed)
                o = lane_sum(g_o)
                if lane == OPACITY_LANE:
                    s = o
            else:
                packed[OPACITY_LANE] = g_o
                s = scatter_all(packed)
            if lane < NUM_CHANNELS:
                wp.atomic_add(grad_vals, g, lane, s)
            elif lane == NUM_CHANNELS:
                wp.atomic_add(grad_depth, g, s)
            elif lane < NUM_CHANNELS + 3:
                wp.atomic_add(grad_xy, g, lane - NUM_CHANNELS - 1, s)
            elif lane < OPACITY_LANE:
                wp.atomic_add(grad_sigma, g, lane - NUM_CHANNELS - 3, s)
            elif lane == OPACITY_LANE:
                wp.atomic_add(grad_opacity, g, s)

    @wp.func(module=func_module)
    def backward_pair(
        q: vec4, opacity: scalar, val: vecF, d: scalar, g: int, before_last: bool, fpx: scalar, fpy: scalar,
        min_alpha: scalar, alpha_max: scalar, want_appearance: int,
        T: scalar, behind: vecG, behind_d: scalar, gC: vecF, gG: vecG, gD: scalar, gA: scalar, T_final: scalar,
        grad_xy: wp.array2d(dtype=scalar), grad_sigma: wp.array2d(dtype=scalar), grad_depth: wp.array(dtype=scalar),
        grad_opacity: wp.array(dtype=scalar), grad_vals: wp.array2d(dtype=scalar),
    ):
        """The full backward's step over Gaussian ``g`` at one pixel, walking back to front: its
        gradients summed over the warp and added (every lane calls it together: a collective),
        and the pixel's T and sums behind returned. ``before_last``: the Gaussian comes before
        the pixel's last one used."""
        dx, dy, gauss, a_raw, a = pair_alpha(q, opacity, fpx, fpy, alpha_max)
        used = before_last and a >= min_alpha
        g_val = vecF()
        g_d = scalar(0.0)
        g_o = scalar(0.0)
        g_xy = vec2()
        g_s = vec2()
        if used:
            T, behind, behind_d, g_val, g_d, g_o, g_xy, g_s = pair_backward(
                q, dx, dy, gauss, a_raw, a, alpha_max, geometry_part(val), d, T, behind, behind_d, gC, gG, gD, gA,
                T_final)
        write_pair_gradients(int(used), g, want_appearance, g_val, g_d, g_o, g_xy, g_s,
                             grad_xy, grad_sigma, grad_depth, grad_opacity, grad_vals)
        return T, behind, behind_d

    @wp.func(module=func_module)
    def store_pixel(
        pix: int, acc: vecF, acc_d: scalar, acc_d2: scalar, T: scalar, last: int,
        out_values: wp.array(dtype=vecF), out_depth: wp.array(dtype=scalar), out_depth_sq: wp.array(dtype=scalar),
        out_transmittance: wp.array(dtype=scalar), out_last: wp.array(dtype=wp.int32),
    ):
        """The forward's results of one pixel."""
        out_values[pix] = acc
        out_depth[pix] = acc_d
        out_depth_sq[pix] = acc_d2
        out_transmittance[pix] = T
        out_last[pix] = last

    @wp.func(module=func_module)
    def geometry_part(v: vecF):
        """The part of a colour + features vector that the geometry gradients see: all of it, or
        the colour alone when the features' loss must not move the Gaussians."""
        if wp.static(feature_geometry):
            return v
        else:
            return vecG(v[0], v[1], v[2])

    @wp.func(module=func_module)
    def load_pixel_gradients(
        inside: bool, pix: int, start: int, out_transmittance: wp.array(dtype=scalar), out_last: wp.array(dtype=wp.int32),
        grad_values: wp.array(dtype=vecF), grad_depth_img: wp.array(dtype=scalar), grad_alpha_img: wp.array(dtype=scalar),
    ):
        """What the backward starts a pixel from: final T, one past its last Gaussian, and the
        loss gradients of its colour + features, depth and silhouette (nothing outside the image)."""
        T_final = scalar(1.0)
        last = start
        gC = vecF()
        gD = scalar(0.0)
        gA = scalar(0.0)
        if inside:
            T_final = out_transmittance[pix]
            last = out_last[pix]
            gC = grad_values[pix]
            gD = grad_depth_img[pix]
            gA = grad_alpha_img[pix]
        return T_final, last, gC, gD, gA

    def rasterize_forward(
        first_tile: int,  # this launch's first tile (a CPU render is split among threads)
        tile_start: wp.array(dtype=wp.int32),  # [tiles]
        tile_end: wp.array(dtype=wp.int32),  # [tiles]
        sorted_ids: wp.array(dtype=wp.int32),  # [M]
        # [M] in sorted order (binning.gather_sorted_gaussians): (u, v, 1/sx, 1/sy), the inverse
        # screen-space std so that the per-pixel loops multiply instead of dividing
        sorted_geometry: wp.array(dtype=vec4),
        sorted_opacity: wp.array(dtype=scalar),  # [M]
        depth: wp.array(dtype=scalar),  # [N]
        values: wp.array(dtype=vecF),  # [N] colour + features
        width: int,
        height: int,
        tiles_x: int,
        min_alpha: scalar,
        alpha_max: scalar,
        t_eps: scalar,
        # outputs, [H * W]
        out_values: wp.array(dtype=vecF),
        out_depth: wp.array(dtype=scalar),
        out_depth_sq: wp.array(dtype=scalar),
        out_transmittance: wp.array(dtype=scalar),
        out_last: wp.array(dtype=wp.int32),
    ):
        tid = wp.tid() + first_tile * TILE_SIZE * TILE_SIZE
        tile = tid // (TILE_SIZE * TILE_SIZE)
        p = tile_pixel(tid, tile, tiles_x, TILE_SIZE)
        if p[0] >= width or p[1] >= height:
            return
        pix = p[1] * width + p[0]
        fpx = scalar(p[0])
        fpy = scalar(p[1])
        T = scalar(1.0)
        acc = vecF()
        acc_d = scalar(0.0)
        acc_d2 = scalar(0.0)
        start = tile_start[tile]
        end = tile_end[tile]
        last = start
        for k in range(start, end):
            dx, dy, gauss, a_raw, a = pair_alpha(sorted_geometry[k], sorted_opacity[k], fpx, fpy, alpha_max)
            if a < min_alpha:
                continue
            T_next = T * (scalar(1.0) - a)
            if T_next < t_eps:
                break
            g = sorted_ids[k]
            w = a * T
            acc = acc + w * values[g]
            d = depth[g]
            acc_d += w * d
            acc_d2 += w * d * d
            T = T_next
            last = k + 1
        store_pixel(pix, acc, acc_d, acc_d2, T, last, out_values, out_depth, out_depth_sq, out_transmittance, out_last)

    def rasterize_backward(
        first_tile: int,  # this launch's first tile (a CPU render is split among threads)
        tile_start: wp.array(dtype=wp.int32),
        sorted_ids: wp.array(dtype=wp.int32),
        sorted_geometry: wp.array(dtype=vec4),
        sorted_opacity: wp.array(dtype=scalar),
        depth: wp.array(dtype=scalar),
        values: wp.array(dtype=vecF),
        width: int,
        height: int,
        tiles_x: int,
        min_alpha: scalar,
        alpha_max: scalar,
        want_appearance: int,  # 0: skip colour/feature/opacity gradients (tracking needs none)
        out_transmittance: wp.array(dtype=scalar),  # [H * W] final T
        out_last: wp.array(dtype=wp.int32),  # [H * W] one past the last Gaussian used
        grad_values: wp.array(dtype=vecF),  # [H * W] d loss / d (colour, features)
        grad_depth_img: wp.array(dtype=scalar),  # [H * W]
        grad_alpha_img: wp.array(dtype=scalar),  # [H * W] d loss / d silhouette
        # outputs, accumulated with atomics: scalar views of the [N] gradient arrays
        grad_xy: wp.array2d(dtype=scalar),  # [N, 2]
        grad_sigma: wp.array2d(dtype=scalar),  # [N, 2]
        grad_depth: wp.array(dtype=scalar),  # [N]
        grad_opacity: wp.array(dtype=scalar),  # [N]
        grad_vals: wp.array2d(dtype=scalar),  # [N, 3 + C]
    ):
        # The lanes of a CUDA warp walk the same Gaussians in lockstep (no early exit: pixels
        # outside the image or past their last Gaussian contribute zeros).
        tid = wp.tid() + first_tile * TILE_SIZE * TILE_SIZE
        tile = tid // (TILE_SIZE * TILE_SIZE)
        p = tile_pixel(tid, tile, tiles_x, TILE_SIZE)
        inside = p[0] < width and p[1] < height
        start = tile_start[tile]
        pix = wp.min(p[1], height - 1) * width + wp.min(p[0], width - 1)
        fpx = scalar(p[0])
        fpy = scalar(p[1])
        T_final, last, gC, gD, gA = load_pixel_gradients(inside, pix, start, out_transmittance, out_last, grad_values,
                                                         grad_depth_img, grad_alpha_img)
        gG = geometry_part(gC)
        T = T_final
        behind = vecG()  # sum over later Gaussians of w_j c_j (as the geometry sees them)
        behind_d = scalar(0.0)
        k = lane_max(last) - 1
        while k >= start:
            g = sorted_ids[k]
            T, behind, behind_d = backward_pair(
                sorted_geometry[k], sorted_opacity[k], values[g], depth[g], g, k < last, fpx, fpy, min_alpha, alpha_max,
                want_appearance, T, behind, behind_d, gC, gG, gD, gA, T_final,
                grad_xy, grad_sigma, grad_depth, grad_opacity, grad_vals)
            k -= 1

    def rasterize_forward_staged(
        first_tile: int,  # this launch's first tile (a CPU render is split among threads)
        tile_start: wp.array(dtype=wp.int32),
        tile_end: wp.array(dtype=wp.int32),
        sorted_ids: wp.array(dtype=wp.int32),
        sorted_geometry: wp.array(dtype=vec4),
        sorted_opacity: wp.array(dtype=scalar),
        depth: wp.array(dtype=scalar),
        values: wp.array(dtype=vecF),
        width: int,
        height: int,
        tiles_x: int,
        min_alpha: scalar,
        alpha_max: scalar,
        t_eps: scalar,
        out_values: wp.array(dtype=vecF),
        out_depth: wp.array(dtype=scalar),
        out_depth_sq: wp.array(dtype=scalar),
        out_transmittance: wp.array(dtype=scalar),
        out_last: wp.array(dtype=wp.int32),
    ):
        # Every thread of the block reaches every tile operation (a collective): pixels outside
        # the image or already done keep loading batches with the others and skip their work.
        block, j = wp.tid()
        tile = block + first_tile
        p = tile_pixel(tile * BLOCK + j, tile, tiles_x, TILE_SIZE)
        inside = p[0] < width and p[1] < height
        fpx = scalar(p[0])
        fpy = scalar(p[1])
        T = scalar(1.0)
        acc = vecF()
        acc_d = scalar(0.0)
        acc_d2 = scalar(0.0)
        start = tile_start[tile]
        end = tile_end[tile]
        last = start
        done = int(0)
        if not inside:
            done = 1
        base = start
        lanes = lane_count()
        rect = warp_rect(p)
        while base < end:
            if wp.tile_sum(wp.tile(done))[0] == BLOCK:
                break  # every pixel of the tile is done: the rest of its list is not read
            geometry = wp.tile_load(sorted_geometry, shape=BATCH, offset=base, storage="shared")
            opacity = wp.tile_load(sorted_opacity, shape=BATCH, offset=base, storage="shared")
            ids = wp.tile_load(sorted_ids, shape=BATCH, offset=base, storage="shared")
            # colour + features and depth gathered through the ids, once per block
            batch_values = wp.tile_load_indexed(values, indices=ids, shape=(BATCH,), offset=(0,), axis=0, storage="shared")
            batch_depth = wp.tile_load_indexed(depth, indices=ids, shape=(BATCH,), offset=(0,), axis=0, storage="shared")
            count = wp.min(BATCH, end - base)
            if wp.static(warp_skip):
                if lane_any(1 - done) == 0:
                    count = 0  # every pixel of this warp is done
                # The warp walks only the Gaussians that reach its pixels: its lanes test 32 of the
                # batch at once, and the ballot's bits, lowest first, keep the depth order.
                for k0 in range(0, count, lanes):
                    m = batch_hits(geometry, opacity, k0, count, rect, min_alpha)
                    while m != 0:
                        b = lowest_bit(m)
                        m = clear_bit(m, b)
                        i = k0 + b
                        dx, dy, gauss, a_raw, a = pair_alpha(geometry[i], opacity[i], fpx, fpy, alpha_max)
                        if done == 0 and a >= min_alpha:
                            T_next = T * (scalar(1.0) - a)
                            if T_next < t_eps:
                                done = 1
                            else:
                                w = a * T
                                acc = acc + w * batch_values[i]
                                d = batch_depth[i]
                                acc_d += w * d
                                acc_d2 += w * d * d
                                T = T_next
                                last = base + i + 1
            else:  # the feature builds walk every Gaussian (registers: see warp_skip)
                if done == 0:
                    for i in range(count):
                        dx, dy, gauss, a_raw, a = pair_alpha(geometry[i], opacity[i], fpx, fpy, alpha_max)
                        if a < min_alpha:
                            continue
                        T_next = T * (scalar(1.0) - a)
                        if T_next < t_eps:
                            done = 1
                            break
                        w = a * T
                        acc = acc + w * batch_values[i]
                        d = batch_depth[i]
                        acc_d += w * d
                        acc_d2 += w * d * d
                        T = T_next
                        last = base + i + 1
            base += BATCH
        if inside:
            store_pixel(p[1] * width + p[0], acc, acc_d, acc_d2, T, last, out_values, out_depth, out_depth_sq,
                        out_transmittance, out_last)

    def rasterize_backward_staged(
        first_tile: int,  # this launch's first tile (a CPU render is split among threads)
        tile_start: wp.array(dtype=wp.int32),
        sorted_ids: wp.array(dtype=wp.int32),
        sorted_geometry: wp.array(dtype=vec4),
        sorted_opacity: wp.array(dtype=scalar),
        depth: wp.array(dtype=scalar),
        values: wp.array(dtype=vecF),
        width: int,
        height: int,
        tiles_x: int,
        min_alpha: scalar,
        alpha_max: scalar,
        want_appearance: int,
        out_transmittance: wp.array(dtype=scalar),
        out_last: wp.array(dtype=wp.int32),
        grad_values: wp.array(dtype=vecF),
        grad_depth_img: wp.array(dtype=scalar),
        grad_alpha_img: wp.array(dtype=scalar),
        grad_xy: wp.array2d(dtype=scalar),
        grad_sigma: wp.array2d(dtype=scalar),
        grad_depth: wp.array(dtype=scalar),
        grad_opacity: wp.array(dtype=scalar),
        grad_vals: wp.array2d(dtype=scalar),
    ):
        # The block walks back from the last Gaussian any of its pixels used, BATCH at a time
        # through shared memory; every thread takes every step (collectives: tile loads, lanes).
        block, j = wp.tid()
        tile = block + first_tile
        p = tile_pixel(tile * BLOCK + j, tile, tiles_x, TILE_SIZE)
        inside = p[0] < width and p[1] < height
        start = tile_start[tile]
        pix = wp.min(p[1], height - 1) * width + wp.min(p[0], width - 1)
        fpx = scalar(p[0])
        fpy = scalar(p[1])
        T_final, last, gC, gD, gA = load_pixel_gradients(inside, pix, start, out_transmittance, out_last, grad_values,
                                                         grad_depth_img, grad_alpha_img)
        gG = geometry_part(gC)
        T = T_final
        behind = vecG()
        behind_d = scalar(0.0)
        hi = wp.tile_max(wp.tile(last))[0]
        lanes = lane_count()
        rect = warp_rect(p)
        warp_last = lane_max(last)
        while hi > start:
            lo = wp.max(start, hi - BATCH)
            geometry = wp.tile_load(sorted_geometry, shape=BATCH, offset=lo, storage="shared")
            opacity = wp.tile_load(sorted_opacity, shape=BATCH, offset=lo, storage="shared")
            ids = wp.tile_load(sorted_ids, shape=BATCH, offset=lo, storage="shared")
            # colour + features and depth gathered through the ids, once per block
            batch_values = wp.tile_load_indexed(values, indices=ids, shape=(BATCH,), offset=(0,), axis=0, storage="shared")
            batch_depth = wp.tile_load_indexed(depth, indices=ids, shape=(BATCH,), offset=(0,), axis=0, storage="shared")
            # as the forward, the warp walks only the Gaussians that reach its pixels (and come
            # before the last one any of them used), highest bit first: back to front
            count = wp.max(0, wp.min(hi, warp_last) - lo)
            if wp.static(warp_skip):
                k0 = ((count - 1) // lanes) * lanes if count > 0 else -1
                while k0 >= 0:
                    m = batch_hits(geometry, opacity, k0, count, rect, min_alpha)
                    while m != 0:
                        b = highest_bit(m)
                        m = clear_bit(m, b)
                        i = k0 + b
                        T, behind, behind_d = backward_pair(
                            geometry[i], opacity[i], batch_values[i], batch_depth[i], ids[i], lo + i < last, fpx, fpy,
                            min_alpha, alpha_max, want_appearance, T, behind, behind_d, gC, gG, gD, gA, T_final,
                            grad_xy, grad_sigma, grad_depth, grad_opacity, grad_vals)
                    k0 -= lanes
            else:  # the feature builds walk every Gaussian (registers: see warp_skip)
                for i in range(count - 1, -1, -1):
                    T, behind, behind_d = backward_pair(
                        geometry[i], opacity[i], batch_values[i], batch_depth[i], ids[i], lo + i < last, fpx, fpy,
                        min_alpha, alpha_max, want_appearance, T, behind, behind_d, gC, gG, gD, gA, T_final,
                        grad_xy, grad_sigma, grad_depth, grad_opacity, grad_vals)
            hi = lo

    @wp.func(module=func_module)
    def pair_pose_terms(q: vec4, fpx: scalar, fpy: scalar, g_xy: vec2, g_s: vec2, g_d: scalar, z: scalar,
                        cx: scalar, cy: scalar, dilation: scalar):
        """One pair's share of the 12 sums behind the pose gradient (``POSE_SUMS``).

        With u = fx x / z + cx, v = fy y / z + cy, s = sqrt((f r / z)^2 + dilation) and depth z, the
        gradient with respect to the camera-space centre p = (x, y, z) is
        (g_u fx / z, g_v fy / z, h / z), h = g_d z - g_u (px - cx) - g_v (py - cy)
        + dilation (g_sx / sx + g_sy / sy) (sigma's share written through the pair's offsets, so
        no division but 1 / z). The sums are taken in pixel units; ``pose_from_sums`` scales them
        by the focal lengths and turns them into d loss / d world-to-camera."""
        uc = q[0] - cx
        vc = q[1] - cy
        g_u = g_xy[0]
        g_v = g_xy[1]
        h = g_d * z - g_u * (fpx - cx) - g_v * (fpy - cy) + dilation * (q[2] * g_s[0] + q[3] * g_s[1])
        inv_z = reciprocal(z)
        return vecS(g_u * uc, g_u * vc, g_u, g_v * uc, g_v * vc, g_v, h * uc, h * vc, h,
                    g_u * inv_z, g_v * inv_z, h * inv_z)

    @wp.func(module=func_module)
    def add_pose_sums(acc: vecS, row: int, pose_rows: wp.array(dtype=vecS)):
        """A thread's sums added to its warp's row: on CUDA summed over the lanes first and added
        by lane 0, the one add that row gets (deterministic); on the CPU each thread, one after
        another, adds its own."""
        for e in range(wp.static(POSE_SUMS)):
            acc[e] = lane_sum(acc[e])
        if lane_index() == 0:
            wp.atomic_add(pose_rows, row, acc)

    def rasterize_pose_backward(
        first_tile: int,
        tile_start: wp.array(dtype=wp.int32),
        sorted_ids: wp.array(dtype=wp.int32),
        sorted_geometry: wp.array(dtype=vec4),
        sorted_opacity: wp.array(dtype=scalar),
        depth: wp.array(dtype=scalar),
        values: wp.array(dtype=vecF),
        width: int,
        height: int,
        tiles_x: int,
        min_alpha: scalar,
        alpha_max: scalar,
        cx: scalar,
        cy: scalar,
        dilation: scalar,
        out_transmittance: wp.array(dtype=scalar),
        out_last: wp.array(dtype=wp.int32),
        grad_values: wp.array(dtype=vecF),
        grad_depth_img: wp.array(dtype=scalar),
        grad_alpha_img: wp.array(dtype=scalar),
        pose_rows: wp.array(dtype=vecS),  # [tiles * POSE_ROWS] of POSE_SUMS sums, zeroed
    ):
        tid = wp.tid() + first_tile * TILE_SIZE * TILE_SIZE
        tile = tid // (TILE_SIZE * TILE_SIZE)
        p = tile_pixel(tid, tile, tiles_x, TILE_SIZE)
        inside = p[0] < width and p[1] < height
        start = tile_start[tile]
        pix = wp.min(p[1], height - 1) * width + wp.min(p[0], width - 1)
        fpx = scalar(p[0])
        fpy = scalar(p[1])
        T_final, last, gC, gD, gA = load_pixel_gradients(inside, pix, start, out_transmittance, out_last, grad_values,
                                                         grad_depth_img, grad_alpha_img)
        T = T_final
        behind = vecF()
        behind_d = scalar(0.0)
        acc = vecS()
        for k in range(last - 1, start - 1, -1):
            q = sorted_geometry[k]
            dx, dy, gauss, a_raw, a = pair_alpha(q, sorted_opacity[k], fpx, fpy, alpha_max)
            if a >= min_alpha:
                g = sorted_ids[k]
                d = depth[g]
                T, behind, behind_d, g_val, g_d, g_o, g_xy, g_s = pair_backward(
                    q, dx, dy, gauss, a_raw, a, alpha_max, values[g], d, T, behind, behind_d, gC, gC, gD, gA, T_final)
                acc += pair_pose_terms(q, fpx, fpy, g_xy, g_s, g_d, d, cx, cy, dilation)
        add_pose_sums(acc, tile * POSE_ROWS + (tid - tile * BLOCK) // 32, pose_rows)

    def rasterize_pose_backward_staged(
        first_tile: int,
        tile_start: wp.array(dtype=wp.int32),
        sorted_ids: wp.array(dtype=wp.int32),
        sorted_geometry: wp.array(dtype=vec4),
        sorted_opacity: wp.array(dtype=scalar),
        depth: wp.array(dtype=scalar),
        values: wp.array(dtype=vecF),
        width: int,
        height: int,
        tiles_x: int,
        min_alpha: scalar,
        alpha_max: scalar,
        cx: scalar,
        cy: scalar,
        dilation: scalar,
        out_transmittance: wp.array(dtype=scalar),
        out_last: wp.array(dtype=wp.int32),
        grad_values: wp.array(dtype=vecF),
        grad_depth_img: wp.array(dtype=scalar),
        grad_alpha_img: wp.array(dtype=scalar),
        pose_rows: wp.array(dtype=vecS),
    ):
        # The batches come through shared memory as in the full backward (tile loads are the only
        # collectives); a pixel's pairs add into its own 12 sums, with no per-Gaussian reduction.
        block, j = wp.tid()
        tile = block + first_tile
        p = tile_pixel(tile * BLOCK + j, tile, tiles_x, TILE_SIZE)
        inside = p[0] < width and p[1] < height
        start = tile_start[tile]
        pix = wp.min(p[1], height - 1) * width + wp.min(p[0], width - 1)
        fpx = scalar(p[0])
        fpy = scalar(p[1])
        T_final, last, gC, gD, gA = load_pixel_gradients(inside, pix, start, out_transmittance, out_last, grad_values,
                                                         grad_depth_img, grad_alpha_img)
        T = T_final
        behind = vecF()
        behind_d = scalar(0.0)
        acc = vecS()
        hi = wp.tile_max(wp.tile(last))[0]
        lanes = lane_count()
        rect = warp_rect(p)
        warp_last = lane_max(last)
        while hi > start:
            lo = wp.max(start, hi - BATCH)
            geometry = wp.tile_load(sorted_geometry, shape=BATCH, offset=lo, storage="shared")
            opacity = wp.tile_load(sorted_opacity, shape=BATCH, offset=lo, storage="shared")
            ids = wp.tile_load(sorted_ids, shape=BATCH, offset=lo, storage="shared")
            batch_values = wp.tile_load_indexed(values, indices=ids, shape=(BATCH,), offset=(0,), axis=0, storage="shared")
            batch_depth = wp.tile_load_indexed(depth, indices=ids, shape=(BATCH,), offset=(0,), axis=0, storage="shared")
            count = wp.max(0, wp.min(hi, warp_last) - lo)
            k0 = ((count - 1) // lanes) * lanes if count > 0 else -1
            while k0 >= 0:
                m = batch_hits(geometry, opacity, k0, count, rect, min_alpha)
                while m != 0:
                    b = highest_bit(m)
                    m = clear_bit(m, b)
                    i = k0 + b
                    q = geometry[i]
                    dx, dy, gauss, a_raw, a = pair_alpha(q, opacity[i], fpx, fpy, alpha_max)
                    if lo + i < last and a >= min_alpha:
                        d = batch_depth[i]
                        T, behind, behind_d, g_val, g_d, g_o, g_xy, g_s = pair_backward(
                            q, dx, dy, gauss, a_raw, a, alpha_max, batch_values[i], d, T, behind, behind_d, gC, gC, gD,
                            gA, T_final)
                        acc += pair_pose_terms(q, fpx, fpy, g_xy, g_s, g_d, d, cx, cy, dilation)
                k0 -= lanes
            hi = lo
        add_pose_sums(acc, tile * POSE_ROWS + j // 32, pose_rows)

    # Only the chosen form becomes kernels: the other would join the float64 build's module and
    # double its compilation (float32's kernels each have their own module, built on launch).
    forward, backward = (rasterize_forward_staged, rasterize_backward_staged) if staged else (rasterize_forward,
                                                                                           rasterize_backward)
    pose_backward = rasterize_pose_backward_staged if staged else rasterize_pose_backward

    def bounds(blocks: int) -> dict:  # FORWARD_BLOCKS_PER_SM and its two siblings
        colour_only_cuda = staged and num_channels <= 3 and blocks > 0
        return {"launch_bounds": (tile_size * tile_size, blocks)} if colour_only_cuda else {}

    # the pose backward in a module of its own in either precision: built on first use only (tracking)
    return (vecF, wp.kernel(forward, module=module, **bounds(FORWARD_BLOCKS_PER_SM)),
            wp.kernel(backward, module=module, enable_backward=False, **bounds(BACKWARD_BLOCKS_PER_SM)),
            functools.partial(wp.kernel, pose_backward, module="unique", enable_backward=False,
                              **bounds(POSE_BACKWARD_BLOCKS_PER_SM)))
