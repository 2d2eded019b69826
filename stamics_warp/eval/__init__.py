"""Evaluation metrics: trajectory error (ATE), image quality (PSNR, SSIM, MS-SSIM, LPIPS), depth L1.

Units are in the names: ATE results are in metres (``*_m``), PSNR in dB, depth L1 in the unit of
the depth maps (metres). Convert to cm at the reporting layer (``ate_rmse_cm = 100 * rmse_m``).
See docs/evaluation.md for the exact definitions and the SplaTAM protocol.
"""
from .image import MS_SSIM_WEIGHTS, MaskMode, depth_l1, ms_ssim, psnr, ssim
from .lpips import LpipsAlex, LpipsUnavailable, find_alexnet_weights, get_lpips_alex, lpips
from .trajectory import Alignment, AteResult, align_trajectories, ate, read_tum, write_tum

__all__ = [
    "Alignment",
    "AteResult",
    "LpipsAlex",
    "LpipsUnavailable",
    "MS_SSIM_WEIGHTS",
    "MaskMode",
    "align_trajectories",
    "ate",
    "depth_l1",
    "find_alexnet_weights",
    "get_lpips_alex",
    "lpips",
    "ms_ssim",
    "psnr",
    "read_tum",
    "ssim",
    "write_tum",
]
