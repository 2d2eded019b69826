"""Per-frame affine exposure: how a frame's camera saw the map's colours.

Auto-exposure cameras (TUM's Kinects) brighten and darken a surface from frame to frame as the
view turns to darker or brighter parts of the scene: on tum_fr1_rpy, pixels matched through the
ground-truth poses change by up to 15-20% between consecutive frames. Without a model for it the
colour term of tracking pulls the pose to explain a brightness change, and mapping averages
differently exposed frames into the map.

A frame's exposure is (log_gain a, bias b), and the frame sees the map's colour C (a render:
colour premultiplied by the silhouette S) as exp(a) C + b S: the bias scales with coverage, so
pixels the map does not cover stay black as in the render. Tracking estimates (a, b) with the
pose; the frame's colours are then brought to the map's exposure, (rgb - b) / exp(a), before
densification and mapping use them. The first frame defines the map's exposure: (0, 0).
"""
from __future__ import annotations

import torch

def identity_exposure(device: torch.device | str = "cpu") -> torch.Tensor:
    """[2] (log_gain, bias) of a frame exposed as the map: (0, 0)."""
    return torch.zeros(2, device=device)


def _check_exposure(exposure: torch.Tensor) -> None:
    if exposure.shape != (2,):
        raise ValueError(f"exposure must have shape [2] (log_gain, bias), got {list(exposure.shape)}")


def expose(color: torch.Tensor, silhouette: torch.Tensor, exposure: torch.Tensor) -> torch.Tensor:
    """A render as a frame of ``exposure`` sees it: exp(a) C + b S. Differentiable in all three.

    Args:
        color: [H, W, 3] rendered (premultiplied) colour; silhouette: [H, W].
        exposure: [2] (log_gain a, bias b).
    Returns:
        [H, W, 3].
    """
    _check_exposure(exposure)
    if color.shape[:-1] != silhouette.shape or color.shape[-1] != 3:
        raise ValueError(f"color [H, W, 3] and silhouette [H, W] must match, got {list(color.shape)} and "
                         f"{list(silhouette.shape)}")
    return torch.exp(exposure[0]) * color + exposure[1] * silhouette.unsqueeze(-1)


def to_map_exposure(rgb: torch.Tensor, exposure: torch.Tensor) -> torch.Tensor:
    """Observed colours brought to the map's exposure: (rgb - b) / exp(a). The inverse of
    ``expose`` on fully covered pixels.

    Args:
        rgb: [H, W, 3] observed; exposure: [2] (log_gain a, bias b) of the frame.
    Returns:
        [H, W, 3] (not clamped: a pixel brighter than the map's white stays above 1).
    """
    _check_exposure(exposure)
    exposure = exposure.to(rgb.device, rgb.dtype)
    return (rgb - exposure[1]) * torch.exp(-exposure[0])
