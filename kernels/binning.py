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

# The sort key is an int32: the tile id in the bits above ``depth_bits``, a depth code below,
# 31 bits in all (the sort orders int32 keys as signed: the sign bit stays clear). Half the bytes
# of a 64-bit key and 4 radix passes instead of 6 at 1200x680 (3,225 tiles: 12 tile bits, 19 depth
# bits). The depth code is piecewise linear in depth: DEPTH_EXP_BITS bits of the power of two
# below it (2^-8 m to 2^24 m, the near plane being 0.01 m) and the rest an equal split of that
# octave, a relative step of 2^-(depth_bits - 5): 0.18 mm at 3 m with 19 bits. Depths nearer than
# 2^-8 m share code 0, from 2^24 m on the largest; equal codes keep their Gaussians' index order.
MAX_KEY_BITS = 31
DEPTH_EXP_BITS = wp.constant(5)
DEPTH_EXP_MIN = wp.constant(-8)
DEPTH_NEAREST = wp.constant(0.00390625)  # 2^-8 m
DEPTH_FARTHEST = wp.constant(16777216.0)  # 2^24 m
MIN_DEPTH_BITS = 16  # a relative step of 2^-11: 1.5 mm at 3 m
PAD_KEY = 2**MAX_KEY_BITS - 1  # the padding tile 2^tile_bits - 1 and the largest depth code: after every real key


def key_bits(num_tiles: int) -> tuple[int, int]:
    """(tile bits, depth bits) of the sort keys of a render over ``num_tiles`` tiles: the tile ids
    stop below 2^tile_bits - 1 (the padding key's tile), the depth takes the rest of 31 bits."""
    tile_bits = max(1, num_tiles.bit_length())  # ceil(log2(num_tiles + 1))
    depth_bits = MAX_KEY_BITS - tile_bits
    if depth_bits < MIN_DEPTH_BITS:
        raise ValueError(f"an image of {num_tiles:,} tiles is too large for the rasterizer's sort keys "
                         f"(at most {2 ** (MAX_KEY_BITS - MIN_DEPTH_BITS) - 1:,} tiles): use a larger "
                         "RenderSettings.tile_size or a smaller image")
    return tile_bits, depth_bits


@wp.func
def num_overlaps(inclusive: wp.array(dtype=wp.int32), n: int):
    """M, the total number of Gaussian-tile overlaps (last entry of the inclusive scan)."""
    return inclusive[n - 1]


@wp.kernel
def pad_tile_keys(
    inclusive: wp.array(dtype=wp.int32),  # [N]
    n: int,
    pad_key: wp.int32,  # sorts after every real key
    keys: wp.array(dtype=wp.int32),  # [2 capacity]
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
    keys: wp.array(dtype=wp.int32),  # [>= capacity] sorted
    inclusive: wp.array(dtype=wp.int32),  # [N]
    n: int,
    capacity: int,
    depth_bits: int,
    tile_start: wp.array(dtype=wp.int32),  # [tiles] first sorted key of the tile, zeroed
    tile_end: wp.array(dtype=wp.int32),  # [tiles] one past the last, zeroed
):
    # Separate start/end arrays: two threads may write the same tile's start and end at once.
    k = wp.tid()
    num_keys = wp.min(num_overlaps(inclusive, n), capacity)
    if k >= num_keys:
        return
    tile = keys[k] >> depth_bits
    if k == 0:
        tile_start[tile] = k
    elif keys[k - 1] >> depth_bits != tile:
        tile_start[tile] = k
    if k == num_keys - 1:
        tile_end[tile] = k + 1
    elif keys[k + 1] >> depth_bits != tile:
        tile_end[tile] = k + 1


@wp.func
def depth_code(depth: wp.float32, bits: int):
    """The sort key's ``bits`` depth bits (see DEPTH_EXP_BITS above): non-decreasing in depth."""
    if not (depth >= DEPTH_NEAREST):  # NaN too
        return 0
    if depth >= DEPTH_FARTHEST:
        return (1 << bits) - 1
    # the octave [2^e, 2^(e + 1)) holding depth: log2 may round across a power of two, so the
    # estimate is checked against the powers themselves (the same float for every Gaussian)
    e = wp.clamp(int(wp.floor(wp.log2(depth))), DEPTH_EXP_MIN, DEPTH_EXP_MIN + (1 << DEPTH_EXP_BITS) - 1)
    if depth < wp.pow(2.0, float(e)):
        e -= 1
    elif depth >= wp.pow(2.0, float(e + 1)):
        e += 1
    e = wp.clamp(e, DEPTH_EXP_MIN, DEPTH_EXP_MIN + (1 << DEPTH_EXP_BITS) - 1)
    mantissa_bits = bits - DEPTH_EXP_BITS
    # a product with a positive constant keeps the order of the depths (a quotient might not)
    fraction = depth * wp.pow(2.0, float(-e)) - 1.0
    mantissa = wp.clamp(int(fraction * float(1 << mantissa_bits)), 0, (1 << mantissa_bits) - 1)
    return ((e - DEPTH_EXP_MIN) << mantissa_bits) | mantissa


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
        depth_bits: int,
        keys: wp.array(dtype=wp.int32),  # [2 capacity] (radix sort scratch doubles it)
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
        dq = depth_code(wp.float32(depth[i]), depth_bits)
        k = inclusive[i] - n
        for ty in range(rect[1], rect[3]):
            for tx in range(rect[0], rect[2]):
                if tile_touched(c[0], c[1], s[0], s[1], ext2, tx, ty, tile_size):
                    if k >= 0 and k < capacity:
                        keys[k] = ((ty * tiles_x + tx) << depth_bits) | dq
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
