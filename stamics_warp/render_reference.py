"""A plain PyTorch renderer (dense, no tiles) with the same rules as the Warp kernels.

It is the ground truth of the tests: every pixel against every Gaussian, O(pixels x N) memory,
so keep it to small images. Autograd through it gives reference gradients.
"""
from __future__ import annotations

import math

import torch

from stamics_warp.camera import Intrinsics
from stamics_warp.render import RenderOutput, RenderSettings


def render_reference(
    means: torch.Tensor,  # [N, 3]
    log_radii: torch.Tensor,  # [N]
    opacity_logits: torch.Tensor,  # [N]
    colors: torch.Tensor,  # [N, 3]
    features: torch.Tensor | None,  # [N, C]
    w2c: torch.Tensor,  # [4, 4]
    intrinsics: Intrinsics,
    settings: RenderSettings = RenderSettings(),
) -> RenderOutput:
    """Dense reference of ``stamics_warp.render.render`` (same arguments and outputs)."""
    K = intrinsics
    n = means.shape[0]
    if features is None:
        features = means.new_zeros(n, 0)
    dtype = means.dtype
    p = means @ w2c[:3, :3].T + w2c[:3, 3]  # [N, 3]
    z = p[:, 2]
    opacity = torch.sigmoid(opacity_logits)
    r = torch.exp(log_radii)
    visible = (z >= settings.near) & (opacity > settings.min_alpha)
    z_safe = torch.where(visible, z, torch.ones_like(z))
    u = K.fx * p[:, 0] / z_safe + K.cx
    v = K.fy * p[:, 1] / z_safe + K.cy
    sx = torch.sqrt((K.fx * r / z_safe) ** 2 + settings.screen_dilation)
    sy = torch.sqrt((K.fy * r / z_safe) ** 2 + settings.screen_dilation)
    # Sort by depth, as the kernels do within each tile (ties are measure-zero in the tests).
    order = torch.argsort(torch.where(visible, z, torch.full_like(z, math.inf)))
    ys, xs = torch.meshgrid(torch.arange(K.height, dtype=dtype, device=means.device),
                            torch.arange(K.width, dtype=dtype, device=means.device), indexing="ij")
    px = xs.reshape(-1, 1)  # [P, 1]
    py = ys.reshape(-1, 1)
    dx = (px - u[order]) / sx[order]  # [P, N]
    dy = (py - v[order]) / sy[order]
    alpha = torch.clamp(opacity[order] * torch.exp(-0.5 * (dx * dx + dy * dy)), max=settings.alpha_max)
    alpha = torch.where((alpha >= settings.min_alpha) & visible[order], alpha, torch.zeros_like(alpha))
    one_minus = 1.0 - alpha
    T_after = torch.cumprod(one_minus, dim=1)  # [P, N] transmittance behind each Gaussian
    # Stop before the first Gaussian that would bring T below t_eps (T only decreases, so this
    # is a prefix of the sorted list).
    keep = T_after >= settings.t_eps
    alpha = alpha * keep
    T_after = torch.cumprod(1.0 - alpha, dim=1)
    T_before = torch.cat([torch.ones_like(T_after[:, :1]), T_after[:, :-1]], dim=1)
    w = alpha * T_before  # [P, N]
    values = torch.cat([colors, features], dim=1)[order]  # [N, 3 + C]
    img = w @ values  # [P, 3 + C]
    d = z[order]
    depth = w @ d
    depth_sq = w @ (d * d)
    T_final = T_after[:, -1] if n > 0 else torch.ones(K.height * K.width, dtype=dtype, device=means.device)
    H, W = K.height, K.width
    img = img.reshape(H, W, -1)
    return RenderOutput(color=img[..., :3], depth=depth.reshape(H, W), silhouette=(1.0 - T_final).reshape(H, W),
                        features=img[..., 3:], depth_sq=depth_sq.reshape(H, W))
