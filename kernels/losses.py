"""Per-pixel kernels of the tracking loss (stamics_warp.tracking.tracking_loss is the definition):
    e_p = m_p (w_d |D_p / s_p - D_obs_p| + w_c sum_c |C_pc / s_p - C_obs_pc|),  s_p = max(S_p, s_min)
with D, C, S the rendered depth, colour and silhouette and m the pixel mask. The backward writes
the gradient of sum_p e_p times an upstream scalar read on the device.
"""
import warp as wp


@wp.func
def sign_of(x: float):
    """-1, 0 or 1 (the subgradient of |x| torch uses)."""
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


@wp.kernel
def tracking_l1_forward(
    color: wp.array2d(dtype=float),  # [P, 3]
    depth: wp.array(dtype=float),  # [P]
    silhouette: wp.array(dtype=float),  # [P]
    rgb: wp.array2d(dtype=float),  # [P, 3]
    depth_obs: wp.array(dtype=float),  # [P]
    mask: wp.array(dtype=float),  # [P] 0 or 1
    w_depth: float,
    w_color: float,
    s_min: float,
    loss: wp.array(dtype=float),  # [P]
):
    p = wp.tid()
    m = mask[p]
    if m == 0.0:
        loss[p] = 0.0
        return
    inv = 1.0 / wp.max(silhouette[p], s_min)
    e = w_depth * wp.abs(depth[p] * inv - depth_obs[p])
    for c in range(3):
        e += w_color * wp.abs(color[p, c] * inv - rgb[p, c])
    loss[p] = m * e


@wp.kernel
def tracking_l1_backward(
    color: wp.array2d(dtype=float),
    depth: wp.array(dtype=float),
    silhouette: wp.array(dtype=float),
    rgb: wp.array2d(dtype=float),
    depth_obs: wp.array(dtype=float),
    mask: wp.array(dtype=float),
    w_depth: float,
    w_color: float,
    s_min: float,
    grad_out: wp.array(dtype=float),  # [1] d total / d sum_p e_p
    grad_color: wp.array2d(dtype=float),  # [P, 3]
    grad_depth: wp.array(dtype=float),  # [P]
    grad_silhouette: wp.array(dtype=float),  # [P]
):
    p = wp.tid()
    g = grad_out[0] * mask[p]
    s = silhouette[p]
    inv = 1.0 / wp.max(s, s_min)
    kd = g * w_depth * sign_of(depth[p] * inv - depth_obs[p])
    grad_depth[p] = kd * inv
    d_inv = kd * depth[p]  # d e / d inv, summed below over depth and colour
    for c in range(3):
        kc = g * w_color * sign_of(color[p, c] * inv - rgb[p, c])
        grad_color[p, c] = kc * inv
        d_inv += kc * color[p, c]
    # inv = 1 / max(s, s_min): d inv / d s = -inv^2 above the floor, 0 below it
    grad_silhouette[p] = 0.0
    if s >= s_min:
        grad_silhouette[p] = -d_inv * inv * inv
