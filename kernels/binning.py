"""Tile binning: one (tile id, depth) key per Gaussian-tile overlap, sorted once. A Gaussian
overlaps the tiles of its bounding rectangle where its alpha reaches min_alpha at some pixel
centre (projection.tile_touched; project_gaussians counts them, emit_tile_keys emits them).

The number of overlaps M is known only on the device (the last entry of the inclusive scan of
the per-Gaussian tile counts). The sort buffers hold a host-chosen ``capacity``: the exact M when
the caller read it back, or a budget (render.IntersectionBudget) that saves that host sync.
Slots past M are padded with a key that sorts last; overlaps past the capacity are dropped and
the render is then incomplete, which the budget detects and its caller redoes.

After the sort, ``gather_sorted_gaussians`` copies what the per-pixel loops test for every
Gaussian of a tile (centre, 1/sigma, opacity) into arrays in sorted order: the loops then read
consecutive entries (cached lines) instead of chasing ``sorted_ids[k]`` into random ones.
"""
import functools

import warp as wp

from stamics_warp.kernels.precision import float_types, kernel_module
from stamics_warp.kernels.projection import make_footprint_funcs

# Depth enters the low 32 bits of the sort key quantised to 2^-20 m (about 1 micrometre) over
# [0, 4096) m; the tile id takes the bits above. Depths from 4096 m on all get the largest code,
# 2^32 - 1, and keep the order of their Gaussians' indices among themselves. The clamp is on the
# integer: the float nearest 2^32 - 1 is 2^32 in float32, a code that would carry into the tile
# bits and bin the Gaussian into another tile (drawn twice there, missing from its own).
DEPTH_KEY_SCALE = wp.constant(1048576.0)
DEPTH_CODE_LIMIT = wp.constant(4294967296.0)  # 2^32, exact in float32: the float clamp before the int conversion
DEPTH_CODE_MAX = wp.constant(wp.int64(4294967295))  # 2^32 - 1, the largest code that stays out of the tile bits


@wp.func
def num_overlaps(inclusive: wp.array(dtype=wp.int32), n: int):
    """M, the total number of Gaussian-tile overlaps (last entry of the inclusive scan)."""
    return inclusive[n - 1]


@wp.kernel
def pad_tile_keys(
    inclusive: wp.array(dtype=wp.int32),  # [N]
    n: int,
    pad_key: wp.int64,  # sorts after every real key
    keys: wp.array(dtype=wp.int64),  # [2 capacity]
    peak: wp.array(dtype=wp.int32),  # [1] largest M seen by the budget
):
    k = wp.tid()
    total = num_overlaps(inclusive, n)
    if k == 0:
        wp.atomic_max(peak, 0, total)
    if k >= total:
        keys[k] = pad_key


@wp.kernel
def tile_ranges_from_keys(
    keys: wp.array(dtype=wp.int64),  # [>= capacity] sorted
    inclusive: wp.array(dtype=wp.int32),  # [N]
    n: int,
    capacity: int,
    tile_start: wp.array(dtype=wp.int32),  # [tiles] first sorted key of the tile, zeroed
    tile_end: wp.array(dtype=wp.int32),  # [tiles] one past the last, zeroed
):
    # Separate start/end arrays: two threads may write the same tile's start and end at once.
    k = wp.tid()
    num_keys = wp.min(num_overlaps(inclusive, n), capacity)
    if k >= num_keys:
        return
    tile = int(keys[k] >> wp.int64(32))
    if k == 0:
        tile_start[tile] = k
    elif int(keys[k - 1] >> wp.int64(32)) != tile:
        tile_start[tile] = k
    if k == num_keys - 1:
        tile_end[tile] = k + 1
    elif int(keys[k + 1] >> wp.int64(32)) != tile:
        tile_end[tile] = k + 1


@wp.func
def depth_code(depth: float):
    """The sort key's depth bits: depth quantised to 2^-20 m, clamped to [0, 2^32 - 1]."""
    return wp.min(wp.int64(wp.clamp(depth * DEPTH_KEY_SCALE, 0.0, DEPTH_CODE_LIMIT)), DEPTH_CODE_MAX)


@functools.lru_cache(maxsize=None)
def make_binning_kernels(scalar=wp.float32):
    """(emit_tile_keys, gather_sorted_gaussians) in precision ``scalar`` (kernels/precision.py).

    The keys are the same in both precisions (float64 depths are rounded to float32 first); the
    other binning kernels hold no floating-point data and serve both."""
    types = float_types(scalar)
    vec2, vec4 = types.vec2, types.vec4
    module = kernel_module(scalar)
    tile_touched, alpha_extent_sq, _ = make_footprint_funcs(scalar)

    @wp.kernel(module=module)
    def emit_tile_keys(
        depth: wp.array(dtype=scalar),  # [N]
        xy: wp.array(dtype=vec2),  # [N] screen-space centre
        inv_sigma: wp.array(dtype=vec2),  # [N]
        opacity: wp.array(dtype=scalar),  # [N]
        tile_rect: wp.array(dtype=wp.vec4i),  # [N]
        tile_count: wp.array(dtype=wp.int32),  # [N] tiles of the rectangle the footprint reaches
        inclusive: wp.array(dtype=wp.int32),  # [N] inclusive scan of tile_count
        tiles_x: int,
        tile_size: int,
        min_alpha: scalar,
        capacity: int,
        keys: wp.array(dtype=wp.int64),  # [2 capacity] (radix sort scratch doubles it)
        values: wp.array(dtype=wp.int32),  # [2 capacity]
    ):
        i = wp.tid()
        n = tile_count[i]
        if n == 0:
            return
        rect = tile_rect[i]
        c = xy[i]
        s = inv_sigma[i]
        ext2 = alpha_extent_sq(opacity[i], min_alpha)  # as project_gaussians computed it
        dq = depth_code(wp.float32(depth[i]))
        k = inclusive[i] - n
        for ty in range(rect[1], rect[3]):
            for tx in range(rect[0], rect[2]):
                if tile_touched(c[0], c[1], s[0], s[1], ext2, tx, ty, tile_size):
                    if k >= 0 and k < capacity:
                        tile = wp.int64(ty * tiles_x + tx)
                        keys[k] = (tile << wp.int64(32)) | dq
                        values[k] = i
                    k += 1

    @wp.kernel(module=module)
    def gather_sorted_gaussians(
        sorted_ids: wp.array(dtype=wp.int32),  # [>= capacity] Gaussian of each sorted overlap
        xy: wp.array(dtype=vec2),  # [N]
        inv_sigma: wp.array(dtype=vec2),  # [N]
        opacity: wp.array(dtype=scalar),  # [N]
        inclusive: wp.array(dtype=wp.int32),  # [N]
        n: int,
        capacity: int,
        sorted_geometry: wp.array(dtype=vec4),  # [capacity] (u, v, 1/sx, 1/sy) per sorted overlap
        sorted_opacity: wp.array(dtype=scalar),  # [capacity]
    ):
        k = wp.tid()
        if k >= wp.min(num_overlaps(inclusive, n), capacity):
            return  # padding: no tile range reaches it
        g = sorted_ids[k]
        c = xy[g]
        s = inv_sigma[g]
        sorted_geometry[k] = vec4(c[0], c[1], s[0], s[1])
        sorted_opacity[k] = opacity[g]

    return emit_tile_keys, gather_sorted_gaussians


# The float32 build, the renderer's, made at import (it joins this module's Warp module).
emit_tile_keys, gather_sorted_gaussians = make_binning_kernels(wp.float32)
