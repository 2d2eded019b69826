"""Masked square crops of a frame's masks: the input every image-network encoder sees."""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def masked_square_crops(rgb: np.ndarray | torch.Tensor, masks: torch.Tensor, size: int, fill: torch.Tensor,
                        padding: float = 0.1) -> torch.Tensor:
    """Each mask's bounding square (plus ``padding``), pixels outside the mask set to ``fill``.

    The background is replaced so that it does not leak into the region's feature (the paper's
    masked crops); the square keeps the region's aspect ratio; parts beyond the image are ``fill``.

    Args:
        rgb: [H, W, 3] float colour in [0, 1].
        masks: [M, H, W] bool, none empty.
        size: side of the output crops (pixels).
        fill: [3] colour of everything outside the mask, in the units of ``rgb``.
        padding: fraction of the box side added on each side.
    Returns:
        [M, 3, size, size] float32 crops in the units of ``rgb`` (not normalised).
    """
    img = torch.as_tensor(np.ascontiguousarray(rgb) if isinstance(rgb, np.ndarray) else rgb).permute(2, 0, 1).float()
    if masks.ndim != 3 or tuple(masks.shape[1:]) != tuple(img.shape[1:]):
        raise ValueError(f"masks must be [M, {img.shape[1]}, {img.shape[2]}], got {tuple(masks.shape)}")
    fill = fill.float().view(3, 1, 1)
    h, w = img.shape[1:]
    out = []
    for m in masks:
        ys, xs = torch.nonzero(m, as_tuple=True)
        if ys.numel() == 0:
            raise ValueError("masked_square_crops got an empty mask")
        y0, y1, x0, x1 = int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1
        side = max(y1 - y0, x1 - x0)
        side += 2 * int(round(padding * side))
        cy, cx = (y0 + y1) // 2, (x0 + x1) // 2
        top, left = cy - side // 2, cx - side // 2
        canvas = fill.expand(3, side, side).clone()
        sy0, sx0 = max(top, 0), max(left, 0)
        sy1, sx1 = min(top + side, h), min(left + side, w)
        region = img[:, sy0:sy1, sx0:sx1]
        keep = m[sy0:sy1, sx0:sx1]
        canvas[:, sy0 - top:sy1 - top, sx0 - left:sx1 - left] = torch.where(keep[None], region, fill.expand_as(region))
        out.append(F.interpolate(canvas[None], size=(size, size), mode="bilinear", align_corners=False,
                                 antialias=True)[0])
    if not out:
        return torch.zeros((0, 3, size, size))
    return torch.stack(out)
