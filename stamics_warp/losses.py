"""Training losses with fused Warp kernels: SSIM for the mapping loss.

``fused_ssim(img, ref)`` equals ``stamics_warp.eval.image.ssim`` (same window, constants and
valid-window definition; the metric stays the plain PyTorch reference the tests compare with)
but runs as four Warp kernels with an explicit backward (kernels/ssim.py) instead of ten
convolutions and some thirty element-wise operations, each with its autograd node: inside the
mapping loop, which evaluates it once per iteration on full-resolution frames.
"""
from __future__ import annotations

import functools

import torch
import warp as wp

from stamics_warp.eval.image import SSIM_K1, SSIM_K2, gaussian_window
from stamics_warp.kernels.ssim import ssim_backward_columns, ssim_backward_rows, ssim_map_and_partials, ssim_rows
from stamics_warp.render import warp_device


@functools.lru_cache(maxsize=None)
def _window(window: int, sigma: float, device: str) -> torch.Tensor:
    return gaussian_window(window, sigma, torch.float32, device).contiguous()


class _FusedSSIM(torch.autograd.Function):
    @staticmethod
    def forward(ctx, img, ref, window: int, sigma: float, max_val: float):
        h, w, c = img.shape
        ho, wo = h - window + 1, w - window + 1
        device = warp_device(img.device)
        g = _window(window, sigma, str(img.device))
        x, y = img.detach().contiguous(), ref.detach().contiguous()
        rows = torch.empty(5, h, wo, c, device=img.device)
        ssim_map = torch.empty(ho, wo, c, device=img.device)
        partials = torch.empty(3, ho, wo, c, device=img.device)
        with wp.ScopedDevice(device):
            wg = wp.from_torch(g)
            wp.launch(ssim_rows, dim=(h, wo, c), inputs=[wp.from_torch(x), wp.from_torch(y), wg],
                      outputs=[wp.from_torch(rows)])
            wp.launch(ssim_map_and_partials, dim=(ho, wo, c),
                      inputs=[wp.from_torch(rows), wg, (SSIM_K1 * max_val) ** 2, (SSIM_K2 * max_val) ** 2],
                      outputs=[wp.from_torch(ssim_map), wp.from_torch(partials)])
        ctx.save_for_backward(x, y, g, partials)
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
            wp.launch(ssim_backward_columns, dim=(h, wo, c), inputs=[wp.from_torch(partials), wg],
                      outputs=[wp.from_torch(cols)])
            # d SSIM / d s = 1 / (number of outputs); grad_out stays on the device (no host read)
            wp.launch(ssim_backward_rows, dim=(h, w, c),
                      inputs=[wp.from_torch(cols), wp.from_torch(x), wp.from_torch(y), wg, 1.0 / (ho * wo * c)],
                      outputs=[wp.from_torch(grad)])
        return grad * grad_out, None, None, None, None


def fused_ssim(img: torch.Tensor, ref: torch.Tensor, window: int = 11, sigma: float = 1.5,
               max_val: float = 1.0) -> torch.Tensor:
    """Mean SSIM of two images, differentiable with respect to ``img`` (``ref`` is a constant).

    Args:
        img: [H, W, C] float32 (CPU or CUDA), for example a rendered colour image.
        ref: [H, W, C] float32 on the same device.
        window: Gaussian window size (odd); H and W must be at least this large.
        sigma: Gaussian standard deviation in pixels.
        max_val: dynamic range of the pixel values.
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
    return _FusedSSIM.apply(img, ref, window, float(sigma), float(max_val))
