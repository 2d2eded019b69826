"""The strip picture: frames across the top, their instance ids in stable colours below."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from stamics_warp.atomic import write_image


def id_colour(ids: np.ndarray) -> np.ndarray:
    """Stable colour of every id (golden-ratio hue walk, so neighbours in id differ strongly).

    Args:
        ids: [...] int ids, 0 = none (black).
    Returns:
        [..., 3] uint8 RGB.
    """
    ids = np.asarray(ids).astype(np.int64)
    hue = (ids * 0.618033988749895) % 1.0
    sat = 0.55 + 0.45 * ((ids * 7) % 3) / 2.0
    val = 0.70 + 0.30 * ((ids * 5) % 2)
    hsv = np.stack([hue * 179.0, sat * 255.0, val * 255.0], -1).astype(np.uint8)
    flat = hsv.reshape(-1, 1, 3)
    rgb = cv2.cvtColor(flat, cv2.COLOR_HSV2RGB).reshape(ids.shape + (3,))
    rgb[ids == 0] = 0
    return rgb


def colourise(instance_map: np.ndarray, rgb: np.ndarray | None = None, alpha: float = 1.0,
              label_ids: bool = True, labels: dict[int, str] | None = None) -> np.ndarray:
    """An instance map in stable colours, optionally blended over the image, ids written on.

    Args:
        instance_map: [H, W] int.
        rgb: [H, W, 3] float in [0, 1] or uint8 to blend under, or None.
        alpha: weight of the id colours where blended.
        label_ids: write each id at its region's most interior pixel.
        labels: the text written for an id instead of the id (instance names).
    Returns:
        [H, W, 3] uint8 RGB.
    """
    col = id_colour(instance_map).astype(np.float32)
    if rgb is not None:
        img = rgb.astype(np.float32) * (255.0 if rgb.dtype != np.uint8 else 1.0)
        col = np.where(instance_map[..., None] > 0, alpha * col + (1 - alpha) * img, img)
    out = np.ascontiguousarray(np.clip(col, 0, 255).astype(np.uint8))
    if label_ids:
        h, w = instance_map.shape
        scale = max(0.3, min(h, w) / 480.0)
        for i in np.unique(instance_map):
            if i == 0:
                continue
            m = (instance_map == i).astype(np.uint8)
            if m.sum() < 0.002 * h * w:
                continue
            dist = cv2.distanceTransform(np.pad(m, 1), cv2.DIST_L2, 3)[1:-1, 1:-1]  # borders count as outside
            y, x = np.unravel_index(int(np.argmax(dist)), dist.shape)
            text = labels.get(int(i), str(int(i))) if labels is not None else str(int(i))
            (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
            org = (int(np.clip(x - tw // 2, 0, w - tw)), int(np.clip(y + th // 2, th, h - 1)))
            cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def make_strip(images: Sequence[np.ndarray], rows: Sequence[tuple[str, Sequence[np.ndarray]]],
               frame_indices: Sequence[int] | None = None, width: int = 240,
               labels: dict[int, str] | None = None) -> np.ndarray:
    """Compose the strip picture.

    Args:
        images: per column [H, W, 3] float RGB in [0, 1] (the top row).
        rows: (title, per-column [H, W] instance maps) rows drawn under the images.
        frame_indices: labels of the columns.
        width: width of one tile in pixels.
        labels: text written on each id's region instead of the id (instance names).
    Returns:
        [H_total, W_total, 3] uint8 RGB.
    """
    if not images:
        raise ValueError("make_strip needs at least one frame")
    for title, maps in rows:
        if len(maps) != len(images):
            raise ValueError(f"strip row {title!r} has {len(maps)} maps for {len(images)} frames")
    h0, w0 = images[0].shape[:2]
    height = int(round(width * h0 / w0))
    gutter = 18
    tiles_rows = []
    titles = ["image"] + [t for t, _ in rows]
    for r, title in enumerate(titles):
        tiles = []
        for c, img in enumerate(images):
            if r == 0:
                tile = (np.clip(img, 0, 1) * 255).astype(np.uint8)
            else:
                ids = cv2.resize(np.asarray(rows[r - 1][1][c]).astype(np.int32), (width, height), interpolation=cv2.INTER_NEAREST)
                under = cv2.resize(np.clip(img, 0, 1).astype(np.float32), (width, height), interpolation=cv2.INTER_AREA)
                tile = colourise(ids, under, alpha=0.75, labels=labels)  # labelled at the tile's size: legible
            tile = cv2.resize(tile, (width, height), interpolation=cv2.INTER_AREA)
            tiles.append(np.pad(tile, ((0, 2), (0, 2), (0, 0)), constant_values=255))
        band = np.full((gutter, (width + 2) * len(images), 3), 255, np.uint8)
        label = title if r or frame_indices is None else "image"
        cv2.putText(band, label, (4, gutter - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        if r == 0 and frame_indices is not None:
            for c, fi in enumerate(frame_indices):
                cv2.putText(band, f"frame {fi}", (c * (width + 2) + width // 2 - 25, gutter - 5),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        tiles_rows.append(np.concatenate([band, np.concatenate(tiles, 1)], 0))
    return np.concatenate(tiles_rows, 0)


def save_strip(path: str | Path, strip: np.ndarray) -> Path:
    """Write an RGB strip as PNG (creating the folder)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_image(path, cv2.cvtColor(strip, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
