"""Front-to-back alpha compositing over tiles, forward and explicit backward.

One thread per pixel; a block of threads is one tile (16x16 on the GPU), so the threads of a
block read the same Gaussians. Colour and the C feature channels travel together as one vector
of 3 + C floats: C and the tile size are fixed when the kernels are built
(``make_rasterize_kernels(3 + C, tile)``).

Forward, per pixel, over the tile's Gaussians sorted by depth:
    alpha_i = min(alpha_max, o_i exp(-((x-u_i)^2/sx_i^2 + (y-v_i)^2/sy_i^2) / 2)); skip if < min_alpha
    (the projection hands over 1/sx, 1/sy: the per-pixel loops multiply instead of dividing)
    stop before the Gaussian that would bring T below t_eps
    C = sum_i alpha_i T_i c_i, D = sum_i alpha_i T_i d_i, A = 1 - T_final.
Backward walks the same Gaussians in reverse from the last one used and recovers
T_i = T_{i+1} / (1 - alpha_i) from the final transmittance, so nothing per Gaussian-pixel pair
is stored. The lanes of a CUDA warp walk the list together and sum each Gaussian's gradients
before one lane adds them to global memory (kernels/lanes.py; identity on the CPU).
"""
import functools

import warp as wp

from stamics_warp.kernels.lanes import lane_any, lane_leader, lane_max, lane_sum


@wp.func
def tile_pixel(tid: int, tile: int, tiles_x: int, tile_size: int):
    """Pixel (x, y) of thread ``tid``: threads run tile by tile, row-major inside a tile."""
    local = tid - tile * tile_size * tile_size
    ty = tile // tiles_x
    tx = tile - ty * tiles_x
    return wp.vec2i(tx * tile_size + local % tile_size, ty * tile_size + local // tile_size)


@functools.lru_cache(maxsize=None)
def make_rasterize_kernels(num_channels: int, tile_size: int = 16):
    """Build (vector type, forward kernel, backward kernel) for 3 + C = ``num_channels``."""
    vecF = wp.types.vector(length=num_channels, dtype=wp.float32)
    TILE_SIZE = wp.constant(tile_size)
    NUM_CHANNELS = wp.constant(num_channels)

    @wp.kernel(module="unique")
    def rasterize_forward(
        tile_start: wp.array(dtype=wp.int32),  # [tiles]
        tile_end: wp.array(dtype=wp.int32),  # [tiles]
        sorted_ids: wp.array(dtype=wp.int32),  # [M]
        # [M] in sorted order (binning.gather_sorted_gaussians): (u, v, 1/sx, 1/sy), the inverse
        # screen-space std so that the per-pixel loops multiply instead of dividing
        sorted_geometry: wp.array(dtype=wp.vec4),
        sorted_opacity: wp.array(dtype=float),  # [M]
        depth: wp.array(dtype=float),  # [N]
        values: wp.array(dtype=vecF),  # [N] colour + features
        width: int,
        height: int,
        tiles_x: int,
        min_alpha: float,
        alpha_max: float,
        t_eps: float,
        # outputs, [H * W]
        out_values: wp.array(dtype=vecF),
        out_depth: wp.array(dtype=float),
        out_depth_sq: wp.array(dtype=float),
        out_transmittance: wp.array(dtype=float),
        out_last: wp.array(dtype=wp.int32),
    ):
        tid = wp.tid()
        tile = tid // (TILE_SIZE * TILE_SIZE)
        p = tile_pixel(tid, tile, tiles_x, TILE_SIZE)
        if p[0] >= width or p[1] >= height:
            return
        pix = p[1] * width + p[0]
        fpx = float(p[0])
        fpy = float(p[1])
        T = float(1.0)
        acc = vecF()
        acc_d = float(0.0)
        acc_d2 = float(0.0)
        start = tile_start[tile]
        end = tile_end[tile]
        last = start
        for k in range(start, end):
            q = sorted_geometry[k]
            dx = (fpx - q[0]) * q[2]
            dy = (fpy - q[1]) * q[3]
            a = wp.min(alpha_max, sorted_opacity[k] * wp.exp(-0.5 * (dx * dx + dy * dy)))
            if a < min_alpha:
                continue
            T_next = T * (1.0 - a)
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
        out_values[pix] = acc
        out_depth[pix] = acc_d
        out_depth_sq[pix] = acc_d2
        out_transmittance[pix] = T
        out_last[pix] = last

    @wp.kernel(module="unique", enable_backward=False)
    def rasterize_backward(
        tile_start: wp.array(dtype=wp.int32),
        sorted_ids: wp.array(dtype=wp.int32),
        sorted_geometry: wp.array(dtype=wp.vec4),
        sorted_opacity: wp.array(dtype=float),
        depth: wp.array(dtype=float),
        values: wp.array(dtype=vecF),
        width: int,
        height: int,
        tiles_x: int,
        min_alpha: float,
        alpha_max: float,
        want_appearance: int,  # 0: skip colour/feature/opacity gradients (tracking needs none)
        out_transmittance: wp.array(dtype=float),  # [H * W] final T
        out_last: wp.array(dtype=wp.int32),  # [H * W] one past the last Gaussian used
        grad_values: wp.array(dtype=vecF),  # [H * W] d loss / d (colour, features)
        grad_depth_img: wp.array(dtype=float),  # [H * W]
        grad_alpha_img: wp.array(dtype=float),  # [H * W] d loss / d silhouette
        # outputs, [N], accumulated with atomics
        grad_xy: wp.array(dtype=wp.vec2),
        grad_sigma: wp.array(dtype=wp.vec2),
        grad_depth: wp.array(dtype=float),
        grad_opacity: wp.array(dtype=float),
        grad_vals: wp.array(dtype=vecF),
    ):
        # The lanes of a CUDA warp walk the same Gaussians in lockstep (no early exit: pixels
        # outside the image or past their last Gaussian contribute zeros), sum their gradients
        # with lane_sum and let one lane write them (kernels/lanes.py).
        tid = wp.tid()
        tile = tid // (TILE_SIZE * TILE_SIZE)
        p = tile_pixel(tid, tile, tiles_x, TILE_SIZE)
        inside = p[0] < width and p[1] < height
        start = tile_start[tile]
        pix = wp.min(p[1], height - 1) * width + wp.min(p[0], width - 1)
        fpx = float(p[0])
        fpy = float(p[1])
        T_final = float(1.0)
        gC = vecF()
        gD = float(0.0)
        gA = float(0.0)
        last = start
        if inside:
            T_final = out_transmittance[pix]
            gC = grad_values[pix]
            gD = grad_depth_img[pix]
            gA = grad_alpha_img[pix]
            last = out_last[pix]
        T = T_final
        behind = vecF()  # sum over later Gaussians of w_j c_j
        behind_d = float(0.0)
        k = lane_max(last) - 1
        while k >= start:
            q = sorted_geometry[k]
            s = wp.vec2(q[2], q[3])
            dx = (fpx - q[0]) * s[0]
            dy = (fpy - q[1]) * s[1]
            gauss = wp.exp(-0.5 * (dx * dx + dy * dy))
            a_raw = sorted_opacity[k] * gauss
            a = wp.min(alpha_max, a_raw)
            used = k < last and a >= min_alpha
            g_val = vecF()
            g_d = float(0.0)
            g_o = float(0.0)
            g_xy = wp.vec2()
            g_s = wp.vec2()
            g = sorted_ids[k]
            if used:
                inv_om = 1.0 / (1.0 - a)  # the one division per used Gaussian-pixel pair
                T = T * inv_om  # transmittance in front of this Gaussian
                w = a * T
                val = values[g]
                d = depth[g]
                g_val = w * gC
                g_d = w * gD
                # d C / d alpha_i = T_i c_i - behind_i / (1 - alpha_i); A = 1 - T_final
                g_a = wp.dot(T * val - behind * inv_om, gC) + (T * d - behind_d * inv_om) * gD
                g_a += gA * T_final * inv_om
                behind = behind + w * val
                behind_d += w * d
                if a_raw <= alpha_max:  # clamped: alpha does not depend on the Gaussian there
                    g_o = g_a * gauss
                    g_q = g_a * a  # d alpha / d gauss = o; d gauss / d (dx, dy) = -gauss (dx, dy)
                    g_xy = wp.vec2(g_q * dx * s[0], g_q * dy * s[1])
                    g_s = wp.vec2(g_q * dx * dx * s[0], g_q * dy * dy * s[1])  # d loss / d sigma
            k -= 1
            if lane_any(int(used)) == 0:
                continue
            g_d = lane_sum(g_d)
            g_xy = wp.vec2(lane_sum(g_xy[0]), lane_sum(g_xy[1]))
            g_s = wp.vec2(lane_sum(g_s[0]), lane_sum(g_s[1]))
            if want_appearance != 0:
                g_o = lane_sum(g_o)
                for ch in range(NUM_CHANNELS):
                    g_val[ch] = lane_sum(g_val[ch])
            if lane_leader() != 0:
                wp.atomic_add(grad_depth, g, g_d)
                wp.atomic_add(grad_xy, g, g_xy)
                wp.atomic_add(grad_sigma, g, g_s)
                if want_appearance != 0:
                    wp.atomic_add(grad_opacity, g, g_o)
                    wp.atomic_add(grad_vals, g, g_val)

    return vecF, rasterize_forward, rasterize_backward
