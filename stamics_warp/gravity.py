"""Which way is up in a run's world frame, and the rotation that makes an export upright.

A run's world frame is its first camera (OpenCV axes: y down, z forward), so a map exported as
it is stands upside down in a Y-up application and leans by the first camera's pitch and roll
(17.6 degrees on the default scene). :func:`export_up` picks the up direction an export is
levelled by, best first:

1. the dataset's, where it knows gravity exactly (:func:`dataset_up`): a generated scene's world
   is z up by construction (stamics_warp.data.procedural), as is Replica's ``traj.txt`` world;
2. the map's (:func:`floor_up`): the normal of the lowest large horizontal plane of Gaussian
   centres (a floor, else a table top), found by RANSAC below the cameras, pointing toward them;
   near the dataset's measured gravity where it has one (a TUM sequence's ``accelerometer.txt``
   at the first frame), which is used as it is when no plane is found there;
3. the cameras' (:func:`camera_up`): the mean of their up axes (people hold cameras upright on
   average; their mean pitch is not removed), with a warning.

:func:`upright_transform` turns an up direction into the rotation a USD stage carries on its
root prim (the data keeps the SLAM frame) and the PLY applies to its positions.
"""
from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np

#: TUM's accelerometer.txt: the Kinect's accelerometer axes are the colour camera's turned half
#: a revolution about its optical axis (x left, y up, z forward), and it reads the specific force,
#: which points up at rest: up = (-ax, -ay, az). On freiburg1_rpy this agrees with the ground
#: truth's z axis to 4.9 degrees (median over the sequence; the camera is shaken by hand).
TUM_ACCEL_TO_CAMERA = np.diag([-1.0, -1.0, 1.0])
#: Accelerometer samples within this many seconds of the first frame are averaged.
TUM_ACCEL_WINDOW_S = 0.05
ACCELEROMETER_NAME = "accelerometer.txt"
#: RANSAC works on at most this many candidate centres (a random subsample beyond).
_MAX_CANDIDATES = 50_000


class UpSource(str, Enum):
    """Where an up direction came from (written into checkpoints and exports)."""

    GENERATED_SCENE = "generated scene (world z up)"
    REPLICA_WORLD = "Replica world frame (z up)"
    TUM_ACCELEROMETER = "TUM accelerometer.txt"
    FLOOR_PLANE = "floor plane of the map"
    CAMERAS = "mean camera up axis"

    @property
    def exact(self) -> bool:
        """Known by construction (a dataset's world frame), not measured or estimated."""
        return self in (UpSource.GENERATED_SCENE, UpSource.REPLICA_WORLD)


@dataclass(frozen=True)
class UpDirection:
    """The up direction (against gravity) in a run's world frame.

    Attributes:
        vector: [3] float64 unit vector in the run's world frame (its first camera).
        source: where it came from.
    """

    vector: np.ndarray
    source: UpSource

    def __post_init__(self) -> None:
        v = np.asarray(self.vector, dtype=np.float64).reshape(-1)
        norm = float(np.linalg.norm(v)) if v.shape == (3,) else 0.0
        if not (np.isfinite(v).all() and norm > 1e-9):
            raise ValueError(f"up direction must be a finite non-zero 3-vector, got {self.vector!r}")
        object.__setattr__(self, "vector", v / norm)

    def to_dict(self) -> dict:
        """Plain types for a checkpoint (``torch.load(weights_only=True)`` reads them)."""
        return {"vector": [float(x) for x in self.vector], "source": self.source.value}

    @staticmethod
    def from_dict(d: dict | None, source: str = "checkpoint") -> "UpDirection | None":
        """Inverse of :meth:`to_dict`; None for a checkpoint without one."""
        if d is None:
            return None
        try:
            return UpDirection(np.asarray(d["vector"], dtype=np.float64), UpSource(d["source"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{source}: malformed up direction {d!r} ({exc})") from None


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two vectors in degrees."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


# ----------------------------------------------------------------------------- the dataset's gravity
def _world_z_up(first_c2w: np.ndarray | None) -> np.ndarray | None:
    """World +z in the first camera's frame (R^T e_z), for datasets whose world is z up."""
    if first_c2w is None:
        return None
    return np.asarray(first_c2w, np.float64)[:3, :3].T @ np.array([0.0, 0.0, 1.0])


def _generated_mode(path: Path) -> str | None:
    """``mode`` of a generated scene's scene.json ("procedural" or "mesh"), None if unreadable."""
    try:
        desc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return desc.get("mode") if isinstance(desc, dict) else None


def read_tum_accelerometer(path: Path, timestamp: float, window_s: float = TUM_ACCEL_WINDOW_S) -> np.ndarray | None:
    """The up direction in the colour camera's frame from a TUM ``accelerometer.txt``.

    Args:
        path: ``timestamp ax ay az`` per line (``#`` comments).
        timestamp: the frame's time (seconds).
        window_s: samples within this many seconds are averaged (the nearest one at least).
    Returns:
        [3] unit vector, or None when no sample lies within 2 x ``window_s``.
    Raises:
        ValueError: a malformed line (file and line named).
    """
    rows = []
    for line_no, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            if len(parts) != 4:
                raise ValueError
            rows.append([float(v) for v in parts])
        except ValueError:
            raise ValueError(f"{path} line {line_no}: expected 'timestamp ax ay az', got {line!r}") from None
    if not rows:
        return None
    a = np.asarray(rows, np.float64)
    dt = np.abs(a[:, 0] - timestamp)
    if dt.min() > 2 * window_s:
        return None
    near = a[(dt <= window_s) | (dt == dt.min()), 1:].mean(axis=0)
    if not (np.isfinite(near).all() and np.linalg.norm(near) > 1.0):  # m/s^2: gravity is 9.8
        return None
    up = TUM_ACCEL_TO_CAMERA @ near
    return up / np.linalg.norm(up)


def dataset_up(ds) -> UpDirection | None:
    """The up direction a dataset knows, in the frame of its first selected frame (a run's world).

    Args:
        ds: an opened :class:`~stamics_warp.data.RGBDDataset`.
    Returns:
        The direction, or None where the dataset does not know gravity (ScanNet, a rendered
        mesh of unknown orientation, TUM without a usable accelerometer.txt: a malformed one
        gives a warning naming the file and line).
    """
    from stamics_warp.data.replica import ReplicaDataset
    from stamics_warp.data.tum import TUMDataset

    if isinstance(ds, TUMDataset):
        path = ds.root / ACCELEROMETER_NAME
        if not path.is_file():
            return None
        try:
            up = read_tum_accelerometer(path, float(ds.timestamps()[0]))
        except ValueError as exc:  # an auxiliary file: the run goes on, levelled by the map's floor
            warnings.warn(f"{exc}; exports are levelled by the map's floor plane instead", stacklevel=2)
            return None
        return UpDirection(up, UpSource.TUM_ACCELEROMETER) if up is not None else None
    if isinstance(ds, ReplicaDataset):
        scene = ds.root / "scene.json"
        if scene.is_file():
            if _generated_mode(scene) != "procedural":  # a mesh rendered along a trajectory: the mesh's frame
                return None
            source = UpSource.GENERATED_SCENE
        else:
            source = UpSource.REPLICA_WORLD
        poses = ds.gt_c2w()
        up = _world_z_up(poses[0]) if poses is not None else None
        return UpDirection(up, source) if up is not None else None
    return None


# ----------------------------------------------------------------------------- the map's floor
def camera_up(c2w: np.ndarray) -> UpDirection:
    """The mean of the cameras' up axes (OpenCV: -y). Args: c2w [T, 4, 4] in the run's world."""
    return UpDirection(-np.asarray(c2w, np.float64)[:, :3, 1].mean(axis=0), UpSource.CAMERAS)


def _ransac_plane(points: np.ndarray, axis: np.ndarray, max_tilt_deg: float, inlier_m: float, iterations: int,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, int] | None:
    """The plane (normal, a point, inlier count) within ``max_tilt_deg`` of ``axis`` holding the
    most ``points`` within ``inlier_m``, refined by least squares over its inliers."""
    cos_tilt = math.cos(math.radians(max_tilt_deg))
    best, best_count = None, 0
    for _ in range(iterations):
        p = points[rng.choice(len(points), 3, replace=False)]
        n = np.cross(p[1] - p[0], p[2] - p[0])
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        if abs(n @ axis) < cos_tilt:
            continue
        count = int((np.abs((points - p[0]) @ n) < inlier_m).sum())
        if count > best_count:
            best, best_count = (n, p[0]), count
    if best is None:
        return None
    n, centre = best
    for _ in range(3):  # refit to the inliers, which then change a little
        inliers = points[np.abs((points - centre) @ n) < inlier_m]
        if len(inliers) < 3:
            return None
        centre = inliers.mean(axis=0)
        n = np.linalg.svd(inliers - centre, full_matrices=False)[2][-1]
    return n, centre, len(inliers)


def floor_up(means: np.ndarray, c2w: np.ndarray, prior: UpDirection | None = None, *, inlier_m: float = 0.02,
             lowest: float = 0.1, min_share: float = 0.02, iterations: int = 256, seed: int = 0) -> UpDirection | None:
    """The normal of the lowest large horizontal plane of the map (a floor, else a table top),
    pointing toward the cameras.

    Two passes: the Gaussian centres in the lowest ``lowest`` share along an axis and below
    every camera are the candidates, and RANSAC finds the plane holding most of them within
    ``inlier_m``, near that axis. The first pass's axis is ``prior`` (within 15 degrees), else
    the cameras' mean up axis (within 45); the second pass's is the first's normal, whose lowest
    centres are the floor's rather than a mix of floor and furniture. Measured against the
    datasets' own gravity: 0.4 degrees on the default scene, 1.0 on Replica room0, 1.2 on TUM
    fr1_rpy (its ground truth's z axis) with the demo's maps.

    Args:
        means: [N, 3] Gaussian centres (metres, the run's world frame).
        c2w: [T, 4, 4] camera-to-world poses.
        prior: an approximate up direction (a measured one, e.g. an accelerometer's).
        inlier_m: plane distance of an inlier.
        lowest: share of the centres, lowest first, that are candidates.
        min_share: the plane must hold at least this share of all centres (and 50 of them).
        iterations: RANSAC draws per pass.
        seed: RANSAC's random seed (the result is deterministic).
    Returns:
        The up direction, or None when no such plane is found.
    """
    means = np.asarray(means, np.float64).reshape(-1, 3)
    c2w = np.asarray(c2w, np.float64)
    if len(means) < 50 or len(c2w) == 0:
        return None
    centres = c2w[:, :3, 3]
    axis = (prior or camera_up(c2w)).vector
    rng = np.random.default_rng(seed)
    need = max(50, int(min_share * len(means)))
    plane = None
    for tilt in (15.0 if prior is not None else 45.0, 15.0):
        heights = means @ axis
        cand = means[(heights <= np.quantile(heights, lowest)) & (heights < (centres @ axis).min())]
        kept = min(len(cand), _MAX_CANDIDATES)
        if kept < len(cand):  # a subsample holds its share of the plane's centres
            cand, need_here = cand[rng.choice(len(cand), kept, replace=False)], need * kept / len(cand)
        else:
            need_here = need
        if len(cand) < need_here:
            return None
        plane = _ransac_plane(cand, axis, tilt, inlier_m, iterations, rng)
        if plane is None or plane[2] < need_here:
            return None
        n, centre, _ = plane
        axis = -n if (centres.mean(axis=0) - centre) @ n < 0 else n  # toward the cameras: up
    return UpDirection(axis, UpSource.FLOOR_PLANE)


def export_up(known: UpDirection | None, means: np.ndarray, c2w: np.ndarray | None) -> UpDirection | None:
    """The up direction an export is levelled by.

    Exact knowledge (a generated scene's or Replica's world frame) is used as it is. A measured
    one (TUM's accelerometer: 5.2 degrees from the ground truth's z axis on fr1_rpy's first
    frame, where the hand-held camera accelerates) is refined by the map's floor plane near it.
    Without either, the floor plane, else the cameras' mean up axis (with a warning).

    Args:
        known: the dataset's up direction (the checkpoint's), or None.
        means: [N, 3] Gaussian centres.
        c2w: [T, 4, 4] camera poses, or None (then only ``known`` can help).
    Returns:
        The direction, or None when nothing is known (no poses, no dataset gravity).
    """
    if known is not None and known.source.exact:
        return known
    if c2w is None or len(c2w) == 0:
        return known
    up = floor_up(means, c2w, prior=known)
    if up is not None:
        return up
    if known is not None:
        return known
    warnings.warn("no floor plane found in the map: the export is levelled by the cameras' mean up axis "
                  "(their mean pitch stays)", stacklevel=2)
    return camera_up(c2w)


# ----------------------------------------------------------------------------- the export's rotation
def upright_transform(up: UpDirection | np.ndarray, first_c2w: np.ndarray | None = None, up_axis: str = "Y") -> np.ndarray:
    """The rotation from a run's world to an upright stage frame.

    The stage's up axis (+Y, or +Z with ``up_axis="Z"``) is ``up``; the first camera looks along
    the stage's -Z (Y up: the default view direction of Y-up applications) or +Y (Z up), its
    heading kept, so the first view of the export is the first frame's, levelled.

    Args:
        up: up direction in the run's world frame.
        first_c2w: [4, 4] the first camera's pose (None: the identity, the run's world).
        up_axis: "Y" or "Z".
    Returns:
        [4, 4] float64 rigid transform (rotation only) from the run's world to the stage.
    """
    u = up.vector if isinstance(up, UpDirection) else np.asarray(up, np.float64) / np.linalg.norm(up)
    r0 = np.eye(3) if first_c2w is None else np.asarray(first_c2w, np.float64)[:3, :3]
    forward = r0[:, 2] - (r0[:, 2] @ u) * u  # the first camera's viewing direction, made horizontal
    if np.linalg.norm(forward) < 1e-6:  # it looks straight up or down: its image-down axis instead
        forward = r0[:, 1] - (r0[:, 1] @ u) * u
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, u)  # x = y x z for (right, up, -forward)
    rot = np.eye(4)
    if str(up_axis).upper() == "Z":
        rot[:3, :3] = np.stack([right, forward, u])  # Z up, the camera looking along +Y
    else:
        rot[:3, :3] = np.stack([right, u, -forward])  # Y up, the camera looking along -Z
    return rot
