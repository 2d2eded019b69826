"""Load what an export needs from a SLAM output folder, a SLAM checkpoint or a saved map."""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from stamics_warp.camera import Intrinsics, validate_pose
from stamics_warp.gaussians import GaussianMap
from stamics_warp.gravity import UpDirection
from stamics_warp.run_folder import CHECKPOINT_NAME


class ExportInputs(NamedTuple):
    """A map and, for SLAM checkpoints, the estimated trajectory, its camera and the dataset's up.

    Attributes:
        gmap: the Gaussian map (CPU), at least one Gaussian.
        poses_c2w: [T, 4, 4] float64 estimated camera-to-world poses, or None.
        intrinsics: camera intrinsics, or None.
        up: the up direction the dataset knew (stamics_warp.gravity.dataset_up), or None.
    """

    gmap: GaussianMap
    poses_c2w: np.ndarray | None
    intrinsics: Intrinsics | None
    up: UpDirection | None = None


def _poses(value, source: Path) -> np.ndarray | None:
    if value is None:
        return None
    try:
        poses = value.detach().cpu().double().numpy() if isinstance(value, torch.Tensor) else np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: poses_c2w is not a numeric array ({exc})") from None
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"{source}: poses_c2w must be [T, 4, 4], got shape {list(poses.shape)}")
    if len(poses) == 0:
        return None
    for t, pose in enumerate(poses):
        try:
            validate_pose(pose, f"poses_c2w[{t}]")
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from None
    return poses


def _intrinsics(value, source: Path) -> Intrinsics | None:
    if value is None:
        return None
    if isinstance(value, Intrinsics):
        return value
    if not isinstance(value, dict):
        raise ValueError(f"{source}: intrinsics must be a dict from Intrinsics.as_dict(), got {type(value).__name__}")
    try:
        return Intrinsics(**{k: value[k] for k in ("fx", "fy", "cx", "cy", "width", "height")})
    except KeyError as exc:
        raise ValueError(f"{source}: intrinsics lack {exc}") from None
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: invalid intrinsics ({exc})") from None


def load_checkpoint_for_export(path: str | Path) -> ExportInputs:
    """Load a map (and trajectory, where there is one) to export.

    Args:
        path: a SLAM output folder (holding ``checkpoint.pt``), a SLAM checkpoint file
            (``{"map": ..., "poses_c2w": ..., "intrinsics": ...}``), or a ``GaussianMap.save`` file.
    Returns:
        ``(gmap, poses_c2w | None, intrinsics | None, up | None)`` as :class:`ExportInputs`.
    Raises:
        FileNotFoundError: the folder has no checkpoint, or the file does not exist.
        ValueError: unreadable or malformed checkpoint, or an empty map.
    """
    path = Path(path).expanduser()
    if path.is_dir():
        folder, path = path, path / CHECKPOINT_NAME
        if not path.is_file():
            raise FileNotFoundError(f"no {CHECKPOINT_NAME} in output folder {folder}")
    elif not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        state = torch.load(str(path), map_location="cpu", weights_only=True)  # data, never code
    except Exception as exc:  # torch raises several types for corrupt or foreign files
        raise ValueError(f"{path}: cannot read checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict):
        raise ValueError(f"{path}: not a stamics-warp checkpoint (got {type(state).__name__})")
    up = None
    if "map" in state:
        gmap = GaussianMap.from_state_dict(state["map"], source=str(path))
        poses, intrinsics = _poses(state.get("poses_c2w"), path), _intrinsics(state.get("intrinsics"), path)
        up = UpDirection.from_dict(state.get("up"), source=str(path))
    else:
        gmap, poses, intrinsics = GaussianMap.from_state_dict(state, source=str(path)), None, None
    if len(gmap) == 0:
        raise ValueError(f"{path}: the Gaussian map is empty, nothing to export")
    return ExportInputs(gmap, poses, intrinsics, up)
