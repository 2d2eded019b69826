"""Simple RGB-D sensor noise for generated sequences.

Depth: zero-mean Gaussian with a standard deviation growing quadratically with distance
(the Kinect model of Nguyen et al. 2012: sigma(z) = a + b (z - 0.4)^2), holes at depth
discontinuities (where structured-light sensors lose the pattern) and sparse random dropouts.
RGB: additive Gaussian noise.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class NoiseSpec:
    """Sensor noise options (all off unless ``enabled``).

    Attributes:
        enabled: apply any noise at all.
        depth_sigma_base: a of sigma(z) = a + b (z - 0.4)^2, metres.
        depth_sigma_quadratic: b, metres per square metre.
        edge_threshold: depth jump to a 4-neighbour (metres) that marks a depth edge.
        edge_hole_prob: probability that a pixel within one pixel of a depth edge is dropped.
        dropout_prob: probability that any pixel is dropped.
        rgb_sigma: standard deviation of the colour noise (colour in [0, 1]).
    """

    enabled: bool = False
    depth_sigma_base: float = 0.0012
    depth_sigma_quadratic: float = 0.0019
    edge_threshold: float = 0.05
    edge_hole_prob: float = 0.6
    dropout_prob: float = 0.002
    rgb_sigma: float = 0.01

    def depth_sigma(self, depth: np.ndarray) -> np.ndarray:
        """Noise standard deviation at ``depth`` (metres). Returns: same shape as ``depth``."""
        return self.depth_sigma_base + self.depth_sigma_quadratic * (depth - 0.4) ** 2


def depth_edges(depth: np.ndarray, threshold: float) -> np.ndarray:
    """Pixels next to a depth jump larger than ``threshold``. Args: depth [H, W]. Returns: [H, W] bool."""
    jump = np.zeros(depth.shape, dtype=bool)
    dx = np.abs(np.diff(depth, axis=1)) > threshold
    dy = np.abs(np.diff(depth, axis=0)) > threshold
    jump[:, 1:] |= dx
    jump[:, :-1] |= dx
    jump[1:] |= dy
    jump[:-1] |= dy
    return cv2.dilate(jump.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)


def add_depth_noise(depth: np.ndarray, spec: NoiseSpec, rng: np.random.Generator) -> np.ndarray:
    """Noisy copy of ``depth`` [H, W] metres (0 stays 0). Returns: [H, W] float32."""
    if not spec.enabled:
        return depth.copy()
    depth = depth.astype(np.float32, copy=False)
    valid = depth > 0
    sigma = np.float32(spec.depth_sigma_base) + np.float32(spec.depth_sigma_quadratic) * (depth - np.float32(0.4)) ** 2
    out = depth + rng.standard_normal(depth.shape, dtype=np.float32) * sigma
    u = rng.random(depth.shape, dtype=np.float32)  # one draw serves both hole kinds (disjoint ranges)
    holes = (depth_edges(depth, spec.edge_threshold) & (u < spec.edge_hole_prob)) | (u > 1.0 - spec.dropout_prob)
    out[holes | ~valid | (out <= 0)] = 0.0
    return out.astype(np.float32)


def add_rgb_noise(rgb: np.ndarray, spec: NoiseSpec, rng: np.random.Generator) -> np.ndarray:
    """Noisy copy of ``rgb`` [H, W, 3] in [0, 1]. Returns: [H, W, 3] float32 clipped to [0, 1]."""
    if not spec.enabled or spec.rgb_sigma <= 0:
        return rgb.copy()
    noisy = rgb + rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(spec.rgb_sigma)
    return np.clip(noisy, 0.0, 1.0, out=noisy)
