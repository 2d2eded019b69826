"""Pinhole intrinsics and SE(3) pose helpers.

Convention everywhere in stamics-warp: OpenCV camera (x right, y down, z forward);
poses are 4x4 matrices, ``c2w`` camera-to-world and ``w2c`` world-to-camera.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera intrinsics in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(f"Intrinsics.{name} must be finite, got {value}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"Intrinsics focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if int(self.width) != self.width or int(self.height) != self.height or self.width <= 0 or self.height <= 0:
            raise ValueError(f"Intrinsics width/height must be positive integers, got {self.width}x{self.height}")

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """Intrinsics for the same camera resized to ``width`` x ``height``."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, width, height)

    def cropped(self, border: int) -> "Intrinsics":
        """Intrinsics after removing ``border`` pixels on every side."""
        return Intrinsics(self.fx, self.fy, self.cx - border, self.cy - border, self.width - 2 * border, self.height - 2 * border)

    def matrix(self) -> np.ndarray:
        """The 3x3 K matrix. Returns: [3, 3] float64."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def as_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrix of a quaternion (w, x, y, z); normalised first.

    Args:
        q: [..., 4] quaternion, scalar first.
    Returns:
        [..., 3, 3] rotation matrix.
    """
    if q.shape[-1] != 4:
        raise ValueError(f"quaternion must have last dimension 4, got shape {tuple(q.shape)}")
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation matrix [3, 3] (numpy, robust branch choice)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    return q / np.linalg.norm(q)


@functools.lru_cache(maxsize=None)
def _pose_constants(device: str, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(I [3, 3], Levi-Civita symbol [9, 3], the homogeneous unit [4, 4]) on ``device``."""
    eps = torch.zeros(3, 3, 3, dtype=dtype)
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        eps[i, j, k], eps[j, i, k] = 1.0, -1.0
    unit = torch.zeros(4, 4, dtype=dtype)
    unit[3, 3] = 1.0
    return torch.eye(3, dtype=dtype).to(device), eps.reshape(9, 3).to(device), unit.to(device)


def pose_matrix(q: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """4x4 pose from quaternion (w, x, y, z) [4] (normalised here) and translation [3], differentiable.

    R = ((w^2 - v.v) I + 2 v v^T + 2 w [v]x) / (q.q), v = (x, y, z): a dozen tensor operations
    where ``quat_to_rotmat``'s element-wise form takes some forty. Tracking builds this once per
    iteration, and on the GPU each operation and its backward is a launch paid in host time.
    """
    if q.shape != (4,) or t.shape not in ((3,), (3, 1)):
        raise ValueError(f"pose_matrix expects q [4] and t [3], got {tuple(q.shape)} and {tuple(t.shape)}")
    eye, levi_civita, unit = _pose_constants(str(q.device), q.dtype)
    w, v = q[0], q[1:]
    skew = -(levi_civita @ v).reshape(3, 3)  # [v]x
    R = ((w * w - v.dot(v)) * eye + 2.0 * torch.outer(v, v) + (2.0 * w) * skew) / q.dot(q)
    return torch.nn.functional.pad(torch.cat([R, t.reshape(3, 1).to(R.dtype)], dim=1), (0, 0, 0, 1)) + unit


def validate_pose(pose, name: str = "pose") -> None:
    """Raise ValueError unless ``pose`` is a finite rigid 4x4 transform."""
    P = pose.detach().cpu().double().numpy() if isinstance(pose, torch.Tensor) else np.asarray(pose, dtype=np.float64)
    if P.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 matrix, got shape {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError(f"{name} contains non-finite values")
    R = P[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise ValueError(f"{name} is not a rigid transform: its rotation block is not a rotation matrix (R R^T != I or det < 0)")
    if np.abs(P[3] - np.array([0, 0, 0, 1])).max() > 1e-6:
        raise ValueError(f"{name} last row must be [0, 0, 0, 1], got {P[3].tolist()}")


def invert_poses(poses: list[torch.Tensor]) -> np.ndarray:
    """Inverses of a list of [4, 4] poses (e.g. world-to-camera -> camera-to-world), in float64.

    Returns:
        [T, 4, 4] float64 numpy array ([0, 4, 4] for an empty list).
    """
    if not poses:
        return np.zeros((0, 4, 4))
    return np.linalg.inv(np.stack([p.detach().cpu().double().numpy() for p in poses]))
