"""The one frame type every dataset yields."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stamics_warp.camera import Intrinsics


@dataclass
class Frame:
    """One RGB-D frame.

    Attributes:
        index: position in the (sliced) sequence, 0-based.
        timestamp: seconds (dataset time; frame index / fps where the dataset has none).
        rgb: [H, W, 3] float32 in [0, 1].
        depth: [H, W] float32 metres, 0 = no measurement.
        intrinsics: pinhole intrinsics matching rgb/depth.
        c2w: [4, 4] float64 ground-truth camera-to-world (OpenCV camera axes), or None.
        instance_ids: [H, W] int32 per-pixel instance id (0 = none/background), or None.
        instance_classes: instance id -> class name, where the dataset has them.
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    c2w: np.ndarray | None = None
    instance_ids: np.ndarray | None = None
    instance_classes: dict[int, str] = field(default_factory=dict)
