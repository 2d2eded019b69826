"""Per-pixel kernels of the L1 losses, with D, C, S the rendered depth, colour and silhouette,
s_p = max(S_p, s_min) and sums over pixels p. The backward kernels write the gradient of sum_p e_p
times an upstream scalar read on the device.

Tracking (stamics_warp.tracking.tracking_loss is the definition), a_p and b_p the pixel's
weights of the depth and the colour term (0 outside the tracking mask):
    e_p = a_p |D_p / s_p - D_obs_p| + b_p sum_c |C_pc / s_p - C_obs_pc|
Mapping, the L1 and coverage terms of stamics_warp.mapping.mapping_loss, v the valid-depth
pixels, n_v their number (read on the device), P the pixel count:
    e_p = v_p (w_d |D_p / s_p - D_obs_p| + w_s (1 - S_p)) / n_v + w_c sum_c |C_pc - C_obs_pc| / (3 P)
Semantics (stamics_warp.losses.semantic_l1 is the definition), F the C rendered feature channels,
T_p the code of the pixel's target instance (looked up here, not gathered into an image first):
    e_p = [pixel has a target and S_p > threshold] mean_c |F_pc - T_pc|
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
    weights: wp.array2d(dtype=float),  # [P, 2] of the depth term, of the colour term
    s_min: float,
    loss: wp.array(dtype=float),  # [P]
):
    p = wp.tid()
    a = weights[p, 0]
    b = weights[p, 1]
    if a == 0.0 and b == 0.0:
        loss[p] = 0.0
        return
    inv = 1.0 / wp.max(silhouette[p], s_min)
    e = a * wp.abs(depth[p] * inv - depth_obs[p])
    for c in range(3):
        e += b * wp.abs(color[p, c] * inv - rgb[p, c])
    loss[p] = e


@wp.kernel
def tracking_l1_backward(
    color: wp.array2d(dtype=float),
    depth: wp.array(dtype=float),
    silhouette: wp.array(dtype=float),
    rgb: wp.array2d(dtype=float),
    depth_obs: wp.array(dtype=float),
    weights: wp.array2d(dtype=float),
    s_min: float,
    grad_out: wp.array(dtype=float),  # [1] d total / d sum_p e_p
    grad_color: wp.array2d(dtype=float),  # [P, 3]
    grad_depth: wp.array(dtype=float),  # [P]
    grad_silhouette: wp.array(dtype=float),  # [P]
):
    p = wp.tid()
    g = grad_out[0]
    s = silhouette[p]
    inv = 1.0 / wp.max(s, s_min)
    kd = g * weights[p, 0] * sign_of(depth[p] * inv - depth_obs[p])
    grad_depth[p] = kd * inv
    d_inv = kd * depth[p]  # d e / d inv, summed below over depth and colour
    for c in range(3):
        kc = g * weights[p, 1] * sign_of(color[p, c] * inv - rgb[p, c])
        grad_color[p, c] = kc * inv
        d_inv += kc * color[p, c]
    # inv = 1 / max(s, s_min): d inv / d s = -inv^2 above the floor, 0 below it
    grad_silhouette[p] = 0.0
    if s >= s_min:
        grad_silhouette[p] = -d_inv * inv * inv


@wp.kernel
def mapping_l1_forward(
    color: wp.array2d(dtype=float),  # [P, 3]
    depth: wp.array(dtype=float),  # [P]
    silhouette: wp.array(dtype=float),  # [P]
    rgb: wp.array2d(dtype=float),  # [P, 3]
    depth_obs: wp.array(dtype=float),  # [P] 0 = no depth
    num_valid: wp.array(dtype=float),  # [1] pixels with depth (at least 1)
    w_depth: float,
    w_color: float,  # already divided by 3 P
    w_silhouette: float,
    s_min: float,
    loss: wp.array(dtype=float),  # [P]
):
    p = wp.tid()
    e = float(0.0)
    for c in range(3):
        e += w_color * wp.abs(color[p, c] - rgb[p, c])
    d_obs = depth_obs[p]
    if d_obs > 0.0:
        s = silhouette[p]
        e += (w_depth * wp.abs(depth[p] / wp.max(s, s_min) - d_obs) + w_silhouette * (1.0 - s)) / num_valid[0]
    loss[p] = e


@wp.kernel
def mapping_l1_backward(
    color: wp.array2d(dtype=float),
    depth: wp.array(dtype=float),
    silhouette: wp.array(dtype=float),
    rgb: wp.array2d(dtype=float),
    depth_obs: wp.array(dtype=float),
    num_valid: wp.array(dtype=float),
    w_depth: float,
    w_color: float,
    w_silhouette: float,
    s_min: float,
    grad_out: wp.array(dtype=float),  # [1] d total / d sum_p e_p
    grad_color: wp.array2d(dtype=float),  # [P, 3]
    grad_depth: wp.array(dtype=float),  # [P]
    grad_silhouette: wp.array(dtype=float),  # [P]
):
    p = wp.tid()
    g = grad_out[0]
    for c in range(3):
        grad_color[p, c] = g * w_color * sign_of(color[p, c] - rgb[p, c])
    grad_depth[p] = 0.0
    grad_silhouette[p] = 0.0
    d_obs = depth_obs[p]
    if d_obs > 0.0:
        gv = g / num_valid[0]
        s = silhouette[p]
        inv = 1.0 / wp.max(s, s_min)
        kd = gv * w_depth * sign_of(depth[p] * inv - d_obs)
        grad_depth[p] = kd * inv
        gs = -gv * w_silhouette
        if s >= s_min:  # d (D / max(s, s_min)) / d s = -D / s^2 above the floor, 0 below
            gs -= kd * depth[p] * inv * inv
        grad_silhouette[p] = gs


@wp.kernel
def semantic_l1_forward(
    features: wp.array2d(dtype=float),  # [P, C] rendered S
    silhouette: wp.array(dtype=float),  # [P]
    ids: wp.array(dtype=wp.int64),  # [P] target instance (0 = none)
    lut: wp.array(dtype=wp.int64),  # [capacity] instance id -> row of table
    table: wp.array2d(dtype=float),  # [rows, C] the instances' codes
    threshold: float,
    loss: wp.array(dtype=float),  # [P] mean_c |S_pc - T_pc| on counted pixels, else 0
    counted: wp.array(dtype=float),  # [P] 1 where the pixel has a target and silhouette > threshold
):
    p = wp.tid()
    loss[p] = 0.0
    counted[p] = 0.0
    i = ids[p]
    if i <= wp.int64(0) or i >= wp.int64(lut.shape[0]) or not (silhouette[p] > threshold):
        return
    row = int(lut[int(i)])
    channels = features.shape[1]
    e = float(0.0)
    for c in range(channels):
        e += wp.abs(features[p, c] - table[row, c])
    loss[p] = e / float(channels)
    counted[p] = 1.0


@wp.kernel
def semantic_l1_backward(
    features: wp.array2d(dtype=float),
    ids: wp.array(dtype=wp.int64),
    lut: wp.array(dtype=wp.int64),
    table: wp.array2d(dtype=float),
    counted: wp.array(dtype=float),
    grad_out: wp.array(dtype=float),  # [1] d total / d sum_p loss_p
    grad_features: wp.array2d(dtype=float),  # [P, C]
):
    p, c = wp.tid()
    grad_features[p, c] = 0.0
    if counted[p] == 0.0:
        return
    row = int(lut[int(ids[p])])
    grad_features[p, c] = grad_out[0] * sign_of(features[p, c] - table[row, c]) / float(features.shape[1])
