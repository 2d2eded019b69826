"""Training losses with fused Warp kernels: SSIM and the L1 terms of the mapping loss, the
tracking L1.

``fused_ssim(img, ref)`` equals ``stamics_warp.eval.image.ssim`` (same window, constants and
valid-window definition; the metric stays the plain PyTorch reference the tests compare with)
but runs as four Warp kernels with an explicit backward (kernels/ssim.py) instead of ten
convolutions and some thirty element-wise operations, each with its autograd node: inside the
mapping loop, which evaluates it once per iteration on full-resolution frames (with
``clamp=True`` the render's clamp to [0, 1] happens inside the kernels too).
``fused_tracking_loss`` is the tracking L1 (defined in ``stamics_warp.tracking.tracking_loss``)
in two launches instead of some thirty: the tracking loop spent about 1.5 ms of its 7.5 ms
iteration on host time between launches (room0, H100; the gain itself is not measured yet).
``fused_mapping_l1`` does the same for the depth, colour and coverage terms of the mapping loss
(``stamics_warp.mapping.mapping_loss``), whose iterations on TUM are bound by host time too.
``fused_semantic_l1`` is ``semantic_l1`` with the targets' codes looked up per pixel inside the
kernel: the mapping loop had gathered a [H, W, C] target image every semantic iteration (0.5 ms of
its 8 ms on an H200 at 1200x680 and C = 16) and built the L1 from five element-wise operations.
"""
from __future__ import annotations

import functools

import torch
import warp as wp

from stamics_warp.eval.image import SSIM_K1, SSIM_K2, gaussian_window
from stamics_warp.kernels.losses import (mapping_l1_backward, mapping_l1_forward, semantic_l1_backward, semantic_l1_forward,
                                         tracking_l1_backward, tracking_l1_forward)
from stamics_warp.kernels.ssim import make_ssim_kernels
from stamics_warp.render import warp_device


@functools.lru_cache(maxsize=None)
def _window(window: int, sigma: float, device: str) -> torch.Tensor:
    return gaussian_window(window, sigma, torch.float32, device).contiguous()


class _FusedSSIM(torch.autograd.Function):
    @staticmethod
    def forward(ctx, img, ref, window: int, sigma: float, max_val: float, clamp: bool):
        h, w, c = img.shape
        ho, wo = h - window + 1, w - window + 1
        device = warp_device(img.device)
        g = _window(window, sigma, str(img.device))
        x, y = img.detach().contiguous(), ref.detach().contiguous()
        rows = torch.empty(5, h, wo, c, device=img.device)
        ssim_map = torch.empty(ho, wo, c, device=img.device)
        partials = torch.empty(3, ho, wo, c, device=img.device)
        kernels = make_ssim_kernels(window)
        with wp.ScopedDevice(device):
            wg = wp.from_torch(g)
            wp.launch(kernels.rows, dim=(h, wo, c), inputs=[wp.from_torch(x), wp.from_torch(y), wg, int(clamp), max_val],
                      outputs=[wp.from_torch(rows)])
            wp.launch(kernels.map_and_partials, dim=(ho, wo, c),
                      inputs=[wp.from_torch(rows), wg, (SSIM_K1 * max_val) ** 2, (SSIM_K2 * max_val) ** 2],
                      outputs=[wp.from_torch(ssim_map), wp.from_torch(partials)])
        ctx.save_for_backward(x, y, g, partials)
        ctx.clamp, ctx.max_val, ctx.kernels = clamp, max_val, kernels
        return ssim_map.mean()

    @staticmethod
    def backward(ctx, grad_out):
        x, y, g, partials = ctx.saved_tensors
        h, w, c = x.shape
        _, ho, wo, _ = partials.shape
        device = warp_device(x.device)
        cols = torch.empty(3, h, wo, c, device=x.device)
        grad = torch.empty_like(x)
        with wp.ScopedDevice(device):
            wg = wp.from_torch(g)
            wp.launch(ctx.kernels.backward_columns, dim=(h, wo, c), inputs=[wp.from_torch(partials), wg],
                      outputs=[wp.from_torch(cols)])
            # d SSIM / d s = 1 / (number of outputs); grad_out stays on the device (no host read)
            go = grad_out.detach().reshape(1).to(torch.float32).contiguous()
            wp.launch(ctx.kernels.backward_rows, dim=(h, w, c),
                      inputs=[wp.from_torch(cols), wp.from_torch(x), wp.from_torch(y), wg, 1.0 / (ho * wo * c),
                              wp.from_torch(go), int(ctx.clamp), ctx.max_val],
                      outputs=[wp.from_torch(grad)])
        return grad, None, None, None, None, None


def fused_ssim(img: torch.Tensor, ref: torch.Tensor, window: int = 11, sigma: float = 1.5,
               max_val: float = 1.0, clamp: bool = False) -> torch.Tensor:
    """Mean SSIM of two images, differentiable with respect to ``img`` (``ref`` is a constant).

    Args:
        img: [H, W, C] float32 (CPU or CUDA), for example a rendered colour image.
        ref: [H, W, C] float32 on the same device.
        window: Gaussian window size (odd); H and W must be at least this large.
        sigma: Gaussian standard deviation in pixels.
        max_val: dynamic range of the pixel values.
        clamp: score ``img.clamp(0, max_val)`` instead (the same value and gradient, bit for bit),
            the clamp done inside the kernels.
    Returns:
        0-dim tensor, 1 for identical images.
    Raises:
        ValueError: on mismatched shapes, dtypes or devices, too-small images or bad parameters.
    """
    if not isinstance(img, torch.Tensor) or not isinstance(ref, torch.Tensor):
        raise ValueError("img and ref must be torch tensors")
    if img.ndim != 3 or img.shape != ref.shape:
        raise ValueError(f"img and ref must both be [H, W, C] of one shape, got {list(img.shape)} and {list(ref.shape)}")
    if img.dtype != torch.float32 or ref.dtype != torch.float32:
        raise ValueError(f"img and ref must be float32, got {img.dtype} and {ref.dtype}")
    if img.device != ref.device:
        raise ValueError(f"img is on {img.device} but ref is on {ref.device}")
    if not isinstance(window, int) or window < 1 or window % 2 != 1:
        raise ValueError(f"window must be a positive odd integer, got {window!r}")
    if min(img.shape[0], img.shape[1]) < window:
        raise ValueError(f"img must be at least {window}x{window} for window={window}, got {img.shape[0]}x{img.shape[1]}")
    if not (sigma > 0 and max_val > 0):
        raise ValueError(f"sigma and max_val must be positive, got {sigma} and {max_val}")
    return _FusedSSIM.apply(img, ref, window, float(sigma), float(max_val), bool(clamp))


class _PixelL1(torch.autograd.Function):
    """A per-pixel L1 loss of kernels/losses.py: (forward, backward) kernels taking colour, depth,
    silhouette, observed colour and depth, one extra array and scalar weights."""

    @staticmethod
    def forward(ctx, color, depth, silhouette, rgb, depth_obs, extra, kernels, weights: tuple):
        p = depth.numel()
        tensors = [t.detach().reshape(shape).contiguous() for t, shape in
                   ((color, (p, 3)), (depth, (p,)), (silhouette, (p,)), (rgb, (p, 3)), (depth_obs, (p,)))]
        tensors.append(extra.contiguous())
        per_pixel = torch.empty(p, device=depth.device)
        with wp.ScopedDevice(warp_device(depth.device)):
            wp.launch(kernels[0], dim=p, inputs=[*(wp.from_torch(t) for t in tensors), *weights],
                      outputs=[wp.from_torch(per_pixel)])
        ctx.save_for_backward(*tensors)
        ctx.kernels, ctx.weights, ctx.shapes = kernels, weights, (color.shape, depth.shape)
        return per_pixel.sum()

    @staticmethod
    def backward(ctx, grad_out):
        tensors = ctx.saved_tensors
        p = tensors[1].numel()
        dev = tensors[1].device
        g_color, g_depth, g_sil = torch.empty(p, 3, device=dev), torch.empty(p, device=dev), torch.empty(p, device=dev)
        with wp.ScopedDevice(warp_device(dev)):
            # grad_out stays on the device (no host read)
            wp.launch(ctx.kernels[1], dim=p,
                      inputs=[*(wp.from_torch(t) for t in tensors), *ctx.weights,
                              wp.from_torch(grad_out.reshape(1).float().contiguous())],
                      outputs=[wp.from_torch(g_color), wp.from_torch(g_depth), wp.from_torch(g_sil)])
        color_shape, depth_shape = ctx.shapes
        return (g_color.reshape(color_shape), g_depth.reshape(depth_shape), g_sil.reshape(depth_shape),
                None, None, None, None, None)


def _check_pixel_inputs(depth: torch.Tensor, **tensors: torch.Tensor) -> None:
    """ValueError unless ``depth`` is [H, W] and each of ``tensors`` ("color" and "rgb" [H, W, 3],
    "weights" [H, W, 2], the others [H, W]) matches it in shape and device; renders must be float32."""
    h, w = depth.shape[-2:] if depth.ndim == 2 else (-1, -1)
    channels = {"color": 3, "rgb": 3, "weights": 2}
    for name, t in (("depth", depth), *tensors.items()):
        shape = (h, w, channels[name]) if name in channels else (h, w)
        if tuple(t.shape) != shape:
            raise ValueError(f"{name} must have shape {list(shape)} (depth is [H, W]), got {list(t.shape)}")
        if t.device != depth.device:
            raise ValueError(f"{name} is on {t.device} but depth is on {depth.device}")
    for name, t in (("color", tensors["color"]), ("depth", depth), ("silhouette", tensors["silhouette"])):
        if t.dtype != torch.float32:
            raise ValueError(f"{name} must be float32 (a render's output), got {t.dtype}")


def fused_tracking_loss(color: torch.Tensor, depth: torch.Tensor, silhouette: torch.Tensor, rgb: torch.Tensor,
                        depth_obs: torch.Tensor, weights: torch.Tensor, silhouette_floor: float = 1e-3) -> torch.Tensor:
    """sum over pixels of a |D / s - D_obs| + b sum_c |C / s - C_obs|, with (a, b) the pixel's
    ``weights`` and s = max(silhouette, silhouette_floor); differentiable in colour, depth and
    silhouette.

    Args:
        color: [H, W, 3] rendered; depth, silhouette: [H, W] rendered (depth the raw sum).
        rgb: [H, W, 3] observed; depth_obs: [H, W] observed.
        weights: [H, W, 2] weights of the depth and the colour term (0 leaves a pixel out).
    Returns:
        0-dim tensor.
    Raises:
        ValueError: on mismatched shapes, devices or non-float32 renders.
    """
    _check_pixel_inputs(depth, color=color, silhouette=silhouette, rgb=rgb, depth_obs=depth_obs, weights=weights)
    return _PixelL1.apply(color, depth, silhouette, rgb.float(), depth_obs.float(), weights.float().reshape(-1, 2),
                          (tracking_l1_forward, tracking_l1_backward), (float(silhouette_floor),))


def fused_mapping_l1(color: torch.Tensor, depth: torch.Tensor, silhouette: torch.Tensor, rgb: torch.Tensor,
                     depth_obs: torch.Tensor, depth_weight: float, color_weight: float, silhouette_weight: float,
                     silhouette_floor: float = 1e-3) -> torch.Tensor:
    """depth_weight mean_v |D / s - D_obs| + color_weight mean |C - C_obs| + silhouette_weight mean_v (1 - S),
    with s = max(S, silhouette_floor), mean_v over pixels with observed depth (0 when there are
    none) and the colour mean over every pixel and channel; differentiable in colour, depth and
    silhouette.

    Args:
        color: [H, W, 3] rendered; depth, silhouette: [H, W] rendered (depth the raw sum).
        rgb: [H, W, 3] observed; depth_obs: [H, W] observed (0 = none).
    Returns:
        0-dim tensor.
    Raises:
        ValueError: on mismatched shapes, devices or non-float32 renders.
    """
    _check_pixel_inputs(depth, color=color, silhouette=silhouette, rgb=rgb, depth_obs=depth_obs)
    num_valid = (depth_obs > 0).sum().clamp_min(1).float().reshape(1)  # [1], on the device: no sync
    weights = (float(depth_weight), float(color_weight) / (3.0 * depth.numel()), float(silhouette_weight),
               float(silhouette_floor))
    return _PixelL1.apply(color, depth, silhouette, rgb.float(), depth_obs.float(), num_valid,
                          (mapping_l1_forward, mapping_l1_backward), weights)


def semantic_l1(features: torch.Tensor, silhouette: torch.Tensor, target: torch.Tensor, has_target: torch.Tensor,
                silhouette_threshold: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The semantic L1 of a render: sum over pixels p with a target and silhouette above the
    threshold of mean_c |S_pc - T_pc|, and the number of those pixels.

    Args:
        features: [H, W, C] rendered S; silhouette: [H, W] (its mask is taken detached).
        target: [H, W, C] target codes; has_target: [H, W] bool.
    Returns:
        (0-dim sum, 0-dim count), both on the device (no host sync).
    """
    mask = (has_target & (silhouette.detach() > silhouette_threshold)).float()
    per_pixel = (features - target).abs().mean(-1)
    return (per_pixel * mask).sum(), mask.sum()


class _SemanticL1(torch.autograd.Function):
    @staticmethod
    def forward(ctx, features, silhouette, ids, lut, table, threshold: float):
        h, w, c = features.shape
        p = h * w
        f = features.detach().reshape(p, c).contiguous()
        per_pixel = torch.empty(p, device=features.device)
        counted = torch.empty(p, device=features.device)
        ids_flat, lut, table = ids.reshape(p).contiguous(), lut.contiguous(), table.detach().float().contiguous()
        with wp.ScopedDevice(warp_device(features.device)):
            wp.launch(semantic_l1_forward, dim=p,
                      inputs=[wp.from_torch(f), wp.from_torch(silhouette.detach().reshape(p).float().contiguous()),
                              wp.from_torch(ids_flat), wp.from_torch(lut), wp.from_torch(table), float(threshold)],
                      outputs=[wp.from_torch(per_pixel), wp.from_torch(counted)])
        ctx.save_for_backward(f, ids_flat, lut, table, counted)
        ctx.shape = features.shape
        count = counted.sum()
        ctx.mark_non_differentiable(count)
        return per_pixel.sum(), count

    @staticmethod
    def backward(ctx, grad_total, grad_count):
        f, ids_flat, lut, table, counted = ctx.saved_tensors
        grad = torch.empty_like(f)
        with wp.ScopedDevice(warp_device(f.device)):
            # grad_total stays on the device (no host read)
            wp.launch(semantic_l1_backward, dim=f.shape,
                      inputs=[wp.from_torch(f), wp.from_torch(ids_flat), wp.from_torch(lut), wp.from_torch(table),
                              wp.from_torch(counted), wp.from_torch(grad_total.reshape(1).float().contiguous())],
                      outputs=[wp.from_torch(grad)])
        return grad.reshape(ctx.shape), None, None, None, None, None


def fused_semantic_l1(features: torch.Tensor, silhouette: torch.Tensor, ids: torch.Tensor, lut: torch.Tensor,
                      table: torch.Tensor, silhouette_threshold: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``semantic_l1`` with target = ``table[lut[ids]]`` and has_target = ``ids > 0``, the codes
    looked up per pixel in one kernel; differentiable in ``features``.

    Args:
        features: [H, W, C] float32 rendered S; silhouette: [H, W] (its mask is taken detached).
        ids: [H, W] int64 target instance per pixel (0 = none).
        lut: [L] int64 row of ``table`` for each instance id; ids at or above L count as none.
        table: [R, C] the instances' codes.
    Returns:
        (0-dim sum over counted pixels of mean_c |S_pc - T_pc|, 0-dim number of them), both on
        the device (no host sync).
    Raises:
        ValueError: on mismatched shapes, dtypes or devices.
    """
    if features.ndim != 3 or features.dtype != torch.float32:
        raise ValueError(f"features must be a float32 [H, W, C] render, got {features.dtype} {list(features.shape)}")
    h, w, c = features.shape
    for name, t, shape, dtype in (("silhouette", silhouette, (h, w), None), ("ids", ids, (h, w), torch.int64),
                                  ("lut", lut, None, torch.int64), ("table", table, None, None)):
        if shape is not None and tuple(t.shape) != shape:
            raise ValueError(f"{name} must have shape {list(shape)} (features are [H, W, C]), got {list(t.shape)}")
        if dtype is not None and t.dtype != dtype:
            raise ValueError(f"{name} must be {dtype}, got {t.dtype}")
        if t.device != features.device:
            raise ValueError(f"{name} is on {t.device} but features are on {features.device}")
    if lut.ndim != 1 or lut.numel() == 0:
        raise ValueError(f"lut must be a non-empty [L] table of rows, got {list(lut.shape)}")
    if table.ndim != 2 or table.shape[0] == 0 or table.shape[1] != c:
        raise ValueError(f"table must be [R >= 1, C = {c}] codes, got {list(table.shape)}")
    return _SemanticL1.apply(features, silhouette, ids, lut, table, float(silhouette_threshold))
