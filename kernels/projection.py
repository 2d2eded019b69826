"""Projection of isotropic 3D Gaussians to screen space, and its backward pass.

Paper: mu2D = K (E mu) / d, r2D = f r / d with d = (E mu)_z. With fx != fy the screen-space
Gaussian is axis aligned with standard deviations (fx r / d, fy r / d), each widened to
sqrt(s^2 + dilation) when RenderSettings.screen_dilation is set (3DGS's screen-space low-pass).
"""
import functools

import warp as wp

from stamics_warp.kernels.lanes import LANE_SUM
from stamics_warp.kernels.precision import float_types, kernel_module

POSE_GRAD_SLOTS = wp.constant(1024)
# The sums behind the pose gradient that the pose-only backward (rasterize.make_pose_backward_kernel)
# adds up per pixel; ``pose_from_sums`` turns their total into d loss / d world-to-camera.
POSE_SUMS = wp.constant(12)


@functools.lru_cache(maxsize=None)
def pose_sum_vector(scalar=wp.float32):
    """The Warp vector of the POSE_SUMS sums in precision ``scalar``."""
    float_types(scalar)
    return wp.types.vector(length=POSE_SUMS, dtype=scalar)


@functools.lru_cache(maxsize=None)
def make_footprint_funcs(scalar=wp.float32):
    """(tile_touched, alpha_extent_sq, rect_touched) in precision ``scalar``: the footprint tests
    that the projection (which counts a Gaussian's tiles), the binning (which emits them) and the
    raster kernels (which skip the Gaussians a warp's pixels do not reach) share."""
    module = kernel_module(scalar)

    @wp.func(module=module)
    def rect_touched(u: scalar, v: scalar, inv_sx: scalar, inv_sy: scalar, ext2: scalar, x_lo: int, y_lo: int,
                     x_hi: int, y_hi: int):
        """``tile_touched`` for the pixel rectangle [x_lo, x_hi] x [y_lo, y_hi] (inclusive); the
        raster kernels ask it for the 8 x 4 pixels of a CUDA warp."""
        # the falloff is separable: the nearest pixel centre is the nearest integer on each axis
        dx = (wp.clamp(wp.round(u), scalar(x_lo), scalar(x_hi)) - u) * inv_sx
        dy = (wp.clamp(wp.round(v), scalar(y_lo), scalar(y_hi)) - v) * inv_sy
        return dx * dx + dy * dy <= ext2 * scalar(1.0001) + scalar(1e-4)

    @wp.func(module=module)
    def tile_touched(u: scalar, v: scalar, inv_sx: scalar, inv_sy: scalar, ext2: scalar, tx: int, ty: int,
                     tile_size: int):
        """Whether the Gaussian centred at (u, v) with 1/std (inv_sx, inv_sy) reaches min_alpha at
        some pixel centre of tile (tx, ty): at its pixel nearest the centre, (d / sigma)^2 <= ext2.

        The bounding rectangle of the footprint also takes tiles that only its corner crosses, where
        every pixel computes alpha below min_alpha and skips it (11-12% of the pairs on room0's
        first-frame map). The margin keeps a pixel on the boundary that the raster kernels, rounding
        otherwise, would still draw."""
        x_lo = tx * tile_size
        y_lo = ty * tile_size
        return rect_touched(u, v, inv_sx, inv_sy, ext2, x_lo, y_lo, x_lo + tile_size - 1, y_lo + tile_size - 1)

    @wp.func(module=module)
    def alpha_extent_sq(o: scalar, min_alpha: scalar):
        """(d / sigma)^2 beyond which o exp(-(d / sigma)^2 / 2) is below min_alpha."""
        return scalar(2.0) * wp.log(o / min_alpha)

    return tile_touched, alpha_extent_sq, rect_touched


@functools.lru_cache(maxsize=None)
def make_projection_kernels(scalar=wp.float32):
    """(project_gaussians, project_gaussians_backward, sum_pose_slots, pose_from_sums) in
    precision ``scalar`` (kernels/precision.py)."""
    types = float_types(scalar)
    vec2, vec3, mat33, mat44 = types.vec2, types.vec3, types.mat33, types.mat44
    module = kernel_module(scalar)
    tile_touched, alpha_extent_sq, _ = make_footprint_funcs(scalar)
    lane_sum = LANE_SUM[scalar]

    @wp.kernel(module=module)
    def project_gaussians(
        means: wp.array(dtype=vec3),  # [N]
        log_radii: wp.array(dtype=scalar),  # [N]
        opacity_logits: wp.array(dtype=scalar),  # [N]
        w2c: wp.array(dtype=mat44),  # [1]
        fx: scalar,
        fy: scalar,
        cx: scalar,
        cy: scalar,
        width: int,
        height: int,
        tiles_x: int,
        tiles_y: int,
        tile_size: int,
        near: scalar,
        min_alpha: scalar,
        dilation: scalar,  # px^2 added to the screen-space variances
        # outputs
        xy: wp.array(dtype=vec2),  # [N] screen-space centre (pixel units, pixel centres at integers)
        inv_sigma: wp.array(dtype=vec2),  # [N] 1 / screen-space std (x, y)
        depth: wp.array(dtype=scalar),  # [N] camera z
        opacity: wp.array(dtype=scalar),  # [N] sigmoid(logit)
        tile_rect: wp.array(dtype=wp.vec4i),  # [N] tiles [x0, y0, x1, y1)
        tile_count: wp.array(dtype=wp.int32),  # [N]
    ):
        i = wp.tid()
        E = w2c[0]
        p = wp.transform_point(E, means[i])
        z = p[2]
        o = scalar(1.0) / (scalar(1.0) + wp.exp(-opacity_logits[i]))
        opacity[i] = o
        depth[i] = z
        # every output is written for every Gaussian (culled ones get zeros): the buffers need no clearing
        tile_count[i] = 0
        tile_rect[i] = wp.vec4i(0, 0, 0, 0)
        xy[i] = vec2(scalar(0.0), scalar(0.0))
        inv_sigma[i] = vec2(scalar(0.0), scalar(0.0))
        if not (z >= near) or not (o > min_alpha):  # written so that NaN is culled too
            return
        r = wp.exp(log_radii[i])
        inv_z = scalar(1.0) / z
        u = fx * p[0] * inv_z + cx
        v = fy * p[1] * inv_z + cy
        sx = wp.sqrt((fx * r * inv_z) * (fx * r * inv_z) + dilation)
        sy = wp.sqrt((fy * r * inv_z) * (fy * r * inv_z) + dilation)
        if not (wp.isfinite(u) and wp.isfinite(v) and wp.isfinite(sx) and wp.isfinite(sy) and sx > scalar(0.0)
                and sy > scalar(0.0)):
            return  # a non-finite pose or Gaussian (a diverging optimisation): culled, never binned
        xy[i] = vec2(u, v)
        inv_sx = scalar(1.0) / sx
        inv_sy = scalar(1.0) / sy
        inv_sigma[i] = vec2(inv_sx, inv_sy)
        # Beyond this many std the Gaussian's alpha is below min_alpha everywhere.
        ext2 = alpha_extent_sq(o, min_alpha)
        ext = wp.sqrt(ext2)
        ts = scalar(tile_size)
        # Clamp in float before int conversion: near-plane Gaussians project to huge coordinates.
        fx0 = wp.clamp(wp.floor((u - sx * ext) / ts), scalar(0.0), scalar(tiles_x))
        fx1 = wp.clamp(wp.floor((u + sx * ext) / ts) + scalar(1.0), scalar(0.0), scalar(tiles_x))
        fy0 = wp.clamp(wp.floor((v - sy * ext) / ts), scalar(0.0), scalar(tiles_y))
        fy1 = wp.clamp(wp.floor((v + sy * ext) / ts) + scalar(1.0), scalar(0.0), scalar(tiles_y))
        x0 = int(fx0)
        x1 = int(fx1)
        y0 = int(fy0)
        y1 = int(fy1)
        if x1 <= x0 or y1 <= y0:
            return
        tile_rect[i] = wp.vec4i(x0, y0, x1, y1)
        count = int(0)  # the rectangle's tiles that the footprint reaches (binning.emit_tile_keys emits the same)
        for ty in range(y0, y1):
            for tx in range(x0, x1):
                if tile_touched(u, v, inv_sx, inv_sy, ext2, tx, ty, tile_size):
                    count += 1
        tile_count[i] = count

    @wp.kernel(module=module)
    def project_gaussians_backward(
        means: wp.array(dtype=vec3),  # [N]
        log_radii: wp.array(dtype=scalar),  # [N]
        opacity: wp.array(dtype=scalar),  # [N] sigmoid(logit) from the forward pass
        tile_count: wp.array(dtype=wp.int32),  # [N]
        w2c: wp.array(dtype=mat44),  # [1]
        fx: scalar,
        fy: scalar,
        dilation: scalar,
        one_scale: int,  # grad_sigma holds the rasterizer's one-scale sum in x (no dilation; rasterize.py)
        grad_xy: wp.array(dtype=vec2),  # [N]
        grad_sigma: wp.array(dtype=vec2),  # [N]
        grad_depth: wp.array(dtype=scalar),  # [N]
        grad_opacity: wp.array(dtype=scalar),  # [N] d loss / d opacity
        want_pose: int,
        # outputs, written for every Gaussian
        grad_means: wp.array(dtype=vec3),  # [N]
        grad_log_radii: wp.array(dtype=scalar),  # [N]
        grad_opacity_logits: wp.array(dtype=scalar),  # [N]
        grad_w2c_partial: wp.array(dtype=mat44),  # [POSE_GRAD_SLOTS] partial sums, zeroed
    ):
        i = wp.tid()
        if tile_count[i] == 0:  # culled: it reached no pixel, so every gradient is zero
            grad_means[i] = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
            grad_log_radii[i] = scalar(0.0)
            grad_opacity_logits[i] = scalar(0.0)
            return
        E = w2c[0]
        mu = means[i]
        p = wp.transform_point(E, mu)
        z = p[2]
        inv_z = scalar(1.0) / z
        r = wp.exp(log_radii[i])
        g_uv = grad_xy[i]
        g_s = grad_sigma[i]
        # g_a = d loss / d (r / z) = fx dL/dsx + fy dL/dsy, with sx = fx r / z, sy = fy r / z
        g_a = scalar(0.0)
        if one_scale != 0:
            g_a = g_s[0] * z / r  # the rasterizer summed g_a r / z
        else:
            if dilation != scalar(0.0):
                # sigma = sqrt(a^2 + dilation) with a = f r / z: d sigma / d a = a / sigma
                ax = fx * r * inv_z
                ay = fy * r * inv_z
                g_s = vec2(g_s[0] * ax / wp.sqrt(ax * ax + dilation), g_s[1] * ay / wp.sqrt(ay * ay + dilation))
            g_a = g_s[0] * fx + g_s[1] * fy
        # u = fx x / z + cx, v = fy y / z + cy, depth = z
        gpx = g_uv[0] * fx * inv_z
        gpy = g_uv[1] * fy * inv_z
        gpz = grad_depth[i] - inv_z * inv_z * (g_uv[0] * fx * p[0] + g_uv[1] * fy * p[1] + g_a * r)
        gp = vec3(gpx, gpy, gpz)
        R = mat33(E[0, 0], E[0, 1], E[0, 2], E[1, 0], E[1, 1], E[1, 2], E[2, 0], E[2, 1], E[2, 2])
        grad_means[i] = wp.transpose(R) * gp
        grad_log_radii[i] = g_a * inv_z * r
        o = opacity[i]
        grad_opacity_logits[i] = grad_opacity[i] * o * (scalar(1.0) - o)
        if want_pose != 0:
            zero = scalar(0.0)
            g = mat44(
                gpx * mu[0], gpx * mu[1], gpx * mu[2], gpx,
                gpy * mu[0], gpy * mu[1], gpy * mu[2], gpy,
                gpz * mu[0], gpz * mu[1], gpz * mu[2], gpz,
                zero, zero, zero, zero,
            )
            # Spread over slots: one address hit by a million atomics serialises them (measured:
            # 23 ms of a 28 ms tracking iteration on an H100); ``sum_pose_slots`` adds them up.
            wp.atomic_add(grad_w2c_partial, i % POSE_GRAD_SLOTS, g)

    @wp.kernel(module=module)
    def sum_pose_slots(partial: wp.array(dtype=mat44), lanes: int, out: wp.array(dtype=mat44)):
        # ``lanes`` threads per matrix entry (launch dim 16 x lanes): on CUDA the 32 lanes of a warp
        # split the slots and add their sums with lane_sum; on the CPU (lanes = 1) one thread adds
        # all. One thread per entry on CUDA took 0.23 ms of a 7 ms tracking iteration (H100).
        tid = wp.tid()
        e = tid // lanes
        lane = tid - e * lanes
        r = e // 4
        c = e - r * 4
        acc = scalar(0.0)
        k = lane
        while k < POSE_GRAD_SLOTS:
            acc += partial[k][r, c]
            k += lanes
        acc = lane_sum(acc)
        if lane == 0:
            out[0][r, c] = acc

    vecS = pose_sum_vector(scalar)

    @wp.kernel(module=module)
    def pose_from_sums(
        sums: wp.array(dtype=vecS),  # [1] the pose backward's rows summed
        w2c: wp.array(dtype=mat44),  # [1]
        fx: scalar,
        fy: scalar,
        grad_w2c: wp.array(dtype=mat44),  # [1] output
    ):
        # The sums (rasterize.pair_pose_terms), in pixel units: with gp the gradient with respect to
        # a Gaussian's camera-space centre p = R mu + t, S = sum gp p^T and s = sum gp; then
        # d loss / d R = sum gp mu^T = (S - s t^T) R (mu = R^T (p - t)) and d loss / d t = s.
        a = sums[0]
        E = w2c[0]
        S = mat33(a[0], a[1] * fx / fy, a[2] * fx,
                  a[3] * fy / fx, a[4], a[5] * fy,
                  a[6] / fx, a[7] / fy, a[8])
        s = vec3(a[9] * fx, a[10] * fy, a[11])
        t = vec3(E[0, 3], E[1, 3], E[2, 3])
        R = mat33(E[0, 0], E[0, 1], E[0, 2], E[1, 0], E[1, 1], E[1, 2], E[2, 0], E[2, 1], E[2, 2])
        G = (S - wp.outer(s, t)) * R
        zero = scalar(0.0)
        grad_w2c[0] = mat44(G[0, 0], G[0, 1], G[0, 2], s[0],
                            G[1, 0], G[1, 1], G[1, 2], s[1],
                            G[2, 0], G[2, 1], G[2, 2], s[2],
                            zero, zero, zero, zero)

    return project_gaussians, project_gaussians_backward, sum_pose_slots, pose_from_sums


# The float32 build, the renderer's, made at import so that it joins this module's Warp module
# before anything is launched from it.
tile_touched, alpha_extent_sq, rect_touched = make_footprint_funcs(wp.float32)
project_gaussians, project_gaussians_backward, sum_pose_slots, pose_from_sums = make_projection_kernels(wp.float32)
