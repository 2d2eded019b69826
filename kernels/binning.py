"""Tile binning: one (tile id, depth) key per Gaussian-tile overlap, sorted once."""
import warp as wp

# Depth enters the sort key quantised to 2^-20 m (about 1 micrometre) over [0, 4096) m.
DEPTH_KEY_SCALE = wp.constant(1048576.0)
DEPTH_KEY_MAX = wp.constant(4294967295.0)


@wp.kernel
def emit_tile_keys(
    depth: wp.array(dtype=float),  # [N]
    tile_rect: wp.array(dtype=wp.vec4i),  # [N]
    tile_count: wp.array(dtype=wp.int32),  # [N]
    offsets: wp.array(dtype=wp.int32),  # [N] exclusive scan of tile_count
    tiles_x: int,
    keys: wp.array(dtype=wp.int64),  # [2 M] (radix sort scratch doubles it)
    values: wp.array(dtype=wp.int32),  # [2 M]
):
    i = wp.tid()
    n = tile_count[i]
    if n == 0:
        return
    rect = tile_rect[i]
    dq = wp.int64(wp.clamp(depth[i] * DEPTH_KEY_SCALE, 0.0, DEPTH_KEY_MAX))
    k = offsets[i]
    for ty in range(rect[1], rect[3]):
        for tx in range(rect[0], rect[2]):
            tile = wp.int64(ty * tiles_x + tx)
            keys[k] = (tile << wp.int64(32)) | dq
            values[k] = i
            k += 1


@wp.kernel
def tile_ranges_from_keys(
    keys: wp.array(dtype=wp.int64),  # [>= M] sorted
    num_keys: int,
    tile_start: wp.array(dtype=wp.int32),  # [tiles] first sorted key of the tile, zeroed
    tile_end: wp.array(dtype=wp.int32),  # [tiles] one past the last, zeroed
):
    # Separate start/end arrays: two threads may write the same tile's start and end at once.
    k = wp.tid()
    tile = int(keys[k] >> wp.int64(32))
    if k == 0:
        tile_start[tile] = k
    elif int(keys[k - 1] >> wp.int64(32)) != tile:
        tile_start[tile] = k
    if k == num_keys - 1:
        tile_end[tile] = k + 1
    elif int(keys[k + 1] >> wp.int64(32)) != tile:
        tile_end[tile] = k + 1
