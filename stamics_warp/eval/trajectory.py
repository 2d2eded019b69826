"""Trajectory metrics: closed-form alignment, absolute trajectory error and TUM files.

Definitions (exact):

* Alignment (Umeyama 1991, "Least-squares estimation of transformation parameters between two
  point patterns"): the rotation ``R`` (det +1), translation ``t`` and, optionally, scale ``s``
  minimising ``sum_i |gt_i - (s R est_i + t)|^2`` over camera centres. Without scale, ``s = 1``
  (an SE(3) alignment, as SplaTAM and evo's ``--align`` do); with scale it is a Sim(3) alignment.
* ATE (absolute trajectory error, translation part): the per-frame error is
  ``e_i = |s R p_est_i + t - p_gt_i|`` in metres, where ``p`` is the translation column of a
  camera-to-world pose (the camera centre in world coordinates). ``rmse = sqrt(mean(e_i^2))``;
  ``mean``, ``median`` and ``max`` are those of ``e_i``. SplaTAM's tables print the MEAN under the
  name "ATE RMSE"; report ``rmse_m`` as ATE RMSE and ``mean_m`` labelled as the mean.
* TUM trajectory files: one pose per line, ``timestamp tx ty tz qx qy qz qw`` separated by
  whitespace, the pose camera-to-world, quaternion scalar last; lines starting with ``#`` and blank
  lines are ignored.

All computations run in float64 numpy. Inputs may be numpy arrays or torch tensors.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any, Union

import numpy as np

from stamics_warp.atomic import write_text

PathLike = Union[str, "os.PathLike[str]"]

#: Tolerance on |R^T R - I| (max abs entry) and |det R - 1| of a pose: the one bound of the
#: trajectory writer (``write_tum``) and of every dataset's pose reader (``stamics_warp.data``),
#: so a ground-truth pose that loads is one the run can write out at its end.
ROTATION_TOLERANCE = 1e-4

TUM_HEADER = "# timestamp tx ty tz qx qy qz qw"


def _as_float64(x: Any, name: str) -> np.ndarray:
    """Convert a numpy array / torch tensor / sequence to a finite float64 numpy array.

    Raises:
        ValueError: if ``x`` contains NaN or infinite values (the message names ``name``).
    """
    if hasattr(x, "detach"):  # torch.Tensor, without importing torch here
        x = x.detach().cpu().numpy()
    arr = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise ValueError(f"{name} contains {bad} non-finite (NaN or inf) values")
    return arr


def _check_points(arr: np.ndarray, name: str) -> None:
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape [T, 3], got {list(arr.shape)}")
    if arr.shape[0] < 1:
        raise ValueError(f"{name} must hold at least one point, got {list(arr.shape)}")


def rotation_errors(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How far each pose's rotation block is from a rotation.

    Args:
        c2w: [T, 4, 4] float64 poses.
    Returns:
        ([T] max abs entry of R^T R - I, [T] |det R - 1|), to compare with ``ROTATION_TOLERANCE``.
    """
    rot = c2w[:, :3, :3]
    ortho_err = np.abs(np.einsum("tji,tjk->tik", rot, rot) - np.eye(3)).max(axis=(1, 2))
    return ortho_err, np.abs(np.linalg.det(rot) - 1.0)


def _check_poses(arr: np.ndarray, name: str) -> None:
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise ValueError(f"{name} must have shape [T, 4, 4], got {list(arr.shape)}")
    if arr.shape[0] < 1:
        raise ValueError(f"{name} must hold at least one pose, got {list(arr.shape)}")


@dataclass(frozen=True)
class Alignment:
    """A similarity transform ``x -> scale * rotation @ x + translation`` (est frame -> gt frame).

    Attributes:
        rotation: [3, 3] float64 rotation matrix, det +1.
        translation: [3] float64, metres.
        scale: scale factor; exactly 1.0 for an SE(3) alignment.
    """

    rotation: np.ndarray
    translation: np.ndarray
    scale: float

    def matrix(self) -> np.ndarray:
        """The transform as a 4x4 matrix. Returns: [4, 4] float64 ``[[s R, t], [0, 1]]``."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform points. Args: points [T, 3]. Returns: [T, 3] ``s R p + t``."""
        return self.scale * points @ self.rotation.T + self.translation


def align_trajectories(est: Any, gt: Any, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Closed-form least-squares alignment of ``est`` onto ``gt`` (Umeyama 1991).

    Finds ``R`` (a proper rotation), ``t`` and ``s`` minimising ``sum_i |gt_i - (s R est_i + t)|^2``.

    Args:
        est: [T, 3] estimated points (for example camera centres), metres.
        gt: [T, 3] ground-truth points, same order as ``est``.
        with_scale: also estimate the scale ``s``; otherwise ``s = 1``.

    Returns:
        (R [3, 3], t [3], s) as float64 numpy arrays and a Python float.

    Raises:
        ValueError: on bad shapes, non-finite values, or ``with_scale`` with all ``est`` points equal.
    """
    e = _as_float64(est, "est")
    g = _as_float64(gt, "gt")
    _check_points(e, "est")
    _check_points(g, "gt")
    if e.shape != g.shape:
        raise ValueError(f"est and gt must have the same shape, got {list(e.shape)} and {list(g.shape)}")

    mean_e = e.mean(axis=0)
    mean_g = g.mean(axis=0)
    ce = e - mean_e
    cg = g - mean_g
    n = e.shape[0]
    cov = cg.T @ ce / n  # [3, 3] cross-covariance Sigma_{gt, est}
    u, d, vt = np.linalg.svd(cov)
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        sign[2] = -1.0  # avoid a reflection
    rotation = (u * sign) @ vt
    if with_scale:
        var_e = float(np.mean(np.sum(ce**2, axis=1)))
        if var_e <= 1e-24:
            raise ValueError("est points are all equal: the scale of the alignment is undefined")
        scale = float(np.dot(d, sign) / var_e)
    else:
        scale = 1.0
    translation = mean_g - scale * rotation @ mean_e
    return rotation, translation, scale


@dataclass(frozen=True)
class AteResult:
    """Absolute trajectory error (translation part) after alignment, in metres.

    Attributes:
        rmse_m: sqrt(mean(e_i^2)), the true RMSE.
        mean_m: mean(e_i) (what SplaTAM's tables call "ATE RMSE").
        median_m: median(e_i).
        max_m: max(e_i).
        per_frame_m: [T] float64 per-frame errors e_i.
        alignment: the transform applied to the estimated camera centres.
    """

    rmse_m: float
    mean_m: float
    median_m: float
    max_m: float
    per_frame_m: np.ndarray
    alignment: Alignment


def ate(est_c2w: Any, gt_c2w: Any, with_scale: bool = False) -> AteResult:
    """Absolute trajectory error of camera centres after closed-form alignment.

    Args:
        est_c2w: [T, 4, 4] estimated camera-to-world poses (metres).
        gt_c2w: [T, 4, 4] ground-truth camera-to-world poses, frame-associated with ``est_c2w``.
        with_scale: Sim(3) alignment (monocular-style) instead of SE(3).

    Returns:
        AteResult with errors in metres (multiply by 100 for the cm figures of SplaTAM's tables).

    Raises:
        ValueError: on bad shapes or non-finite poses.
    """
    e = _as_float64(est_c2w, "est_c2w")
    g = _as_float64(gt_c2w, "gt_c2w")
    _check_poses(e, "est_c2w")
    _check_poses(g, "gt_c2w")
    if e.shape != g.shape:
        raise ValueError(f"est_c2w and gt_c2w must have the same shape, got {list(e.shape)} and {list(g.shape)}")
    p_est = e[:, :3, 3]
    p_gt = g[:, :3, 3]
    rotation, translation, scale = align_trajectories(p_est, p_gt, with_scale=with_scale)
    alignment = Alignment(rotation=rotation, translation=translation, scale=scale)
    err = np.linalg.norm(alignment.apply(p_est) - p_gt, axis=1)
    return AteResult(
        rmse_m=float(np.sqrt(np.mean(err**2))),
        mean_m=float(np.mean(err)),
        median_m=float(np.median(err)),
        max_m=float(np.max(err)),
        per_frame_m=err,
        alignment=alignment,
    )


# ----------------------------------------------------------------------------------------------
# Quaternions (x, y, z, w: scalar last, as in TUM files)


def rotmat_to_quat_xyzw(rot: np.ndarray) -> np.ndarray:
    """Unit quaternions of rotation matrices (Shepperd's method), scalar last, ``w >= 0``.

    Args:
        rot: [T, 3, 3] rotation matrices.
    Returns:
        [T, 4] float64 quaternions (qx, qy, qz, qw).
    """
    r = np.asarray(rot, dtype=np.float64)
    m00, m11, m22 = r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]
    trace = m00 + m11 + m22
    # Four candidate formulas; pick per matrix the one with the largest (best-conditioned) pivot.
    pivots = np.stack([trace, m00, m11, m22], axis=1)
    choice = np.argmax(pivots, axis=1)
    q = np.empty((r.shape[0], 4))
    for k in range(r.shape[0]):
        a = r[k]
        c = choice[k]
        if c == 0:
            s = 2.0 * math.sqrt(max(1.0 + trace[k], 0.0))
            q[k] = [(a[2, 1] - a[1, 2]) / s, (a[0, 2] - a[2, 0]) / s, (a[1, 0] - a[0, 1]) / s, 0.25 * s]
        elif c == 1:
            s = 2.0 * math.sqrt(max(1.0 + a[0, 0] - a[1, 1] - a[2, 2], 0.0))
            q[k] = [0.25 * s, (a[0, 1] + a[1, 0]) / s, (a[0, 2] + a[2, 0]) / s, (a[2, 1] - a[1, 2]) / s]
        elif c == 2:
            s = 2.0 * math.sqrt(max(1.0 + a[1, 1] - a[0, 0] - a[2, 2], 0.0))
            q[k] = [(a[0, 1] + a[1, 0]) / s, 0.25 * s, (a[1, 2] + a[2, 1]) / s, (a[0, 2] - a[2, 0]) / s]
        else:
            s = 2.0 * math.sqrt(max(1.0 + a[2, 2] - a[0, 0] - a[1, 1], 0.0))
            q[k] = [(a[0, 2] + a[2, 0]) / s, (a[1, 2] + a[2, 1]) / s, 0.25 * s, (a[1, 0] - a[0, 1]) / s]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q


def quat_xyzw_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions (scalar last); each quaternion is normalised first.

    Args:
        q: [T, 4] quaternions (qx, qy, qz, qw), non-zero.
    Returns:
        [T, 3, 3] float64 rotation matrices.
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r = np.empty((q.shape[0], 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - z * w)
    r[:, 0, 2] = 2 * (x * z + y * w)
    r[:, 1, 0] = 2 * (x * y + z * w)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - x * w)
    r[:, 2, 0] = 2 * (x * z - y * w)
    r[:, 2, 1] = 2 * (y * z + x * w)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r


# ----------------------------------------------------------------------------------------------
# TUM files


def write_tum(path: PathLike, timestamps: Any, c2w: Any) -> None:
    """Write camera-to-world poses as a TUM trajectory file.

    Each line is ``timestamp tx ty tz qx qy qz qw`` with full float64 precision (shortest
    round-tripping repr); the file starts with a ``#`` header line.

    Args:
        path: output file; its folder must exist.
        timestamps: [T] seconds (or frame indices for datasets without time stamps).
        c2w: [T, 4, 4] camera-to-world poses; the rotation blocks must be proper rotations.

    Raises:
        ValueError: on bad shapes, non-finite values, or a rotation block that is not a rotation
            (the message names the frame index).
    """
    ts = _as_float64(timestamps, "timestamps")
    poses = _as_float64(c2w, "c2w")
    _check_poses(poses, "c2w")
    if ts.ndim != 1 or ts.shape[0] != poses.shape[0]:
        raise ValueError(f"timestamps must have shape [{poses.shape[0]}] to match c2w, got {list(ts.shape)}")
    ortho_err, det_err = rotation_errors(poses)
    bad = np.flatnonzero((ortho_err > ROTATION_TOLERANCE) | (det_err > ROTATION_TOLERANCE))
    if bad.size:
        k = int(bad[0])
        det = np.linalg.det(poses[k, :3, :3])
        raise ValueError(
            f"c2w[{k}] rotation block is not a rotation (|R^T R - I| = {ortho_err[k]:.3g}, det = {det:.6g}); "
            f"{bad.size} frame(s) affected"
        )
    quats = rotmat_to_quat_xyzw(poses[:, :3, :3])
    lines = [TUM_HEADER]
    for k in range(poses.shape[0]):
        values = [ts[k], *poses[k, :3, 3], *quats[k]]
        lines.append(" ".join(repr(float(v)) for v in values))
    write_text(path, "\n".join(lines) + "\n")


def read_tum(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory file.

    Args:
        path: file with lines ``timestamp tx ty tz qx qy qz qw``; ``#`` comment lines and blank
            lines are skipped. Quaternions are normalised.

    Returns:
        (timestamps [T] float64, c2w [T, 4, 4] float64 camera-to-world poses).

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: naming the file and the 1-based line number for a line with the wrong number of
            fields, a value that is not a number, a non-finite value or a zero quaternion; or when
            the file holds no poses.
    """
    rows: list[list[float]] = []
    with open(path, "r", encoding="utf-8") as f:
        for lineno, raw in enumerate(f, start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            fields = line.split()
            if len(fields) != 8:
                raise ValueError(
                    f"{os.fspath(path)}:{lineno}: expected 8 fields 'timestamp tx ty tz qx qy qz qw', "
                    f"got {len(fields)}: {line!r}"
                )
            try:
                values = [float(v) for v in fields]
            except ValueError:
                raise ValueError(f"{os.fspath(path)}:{lineno}: not a number in {line!r}") from None
            if not all(math.isfinite(v) for v in values):
                raise ValueError(f"{os.fspath(path)}:{lineno}: non-finite value in {line!r}")
            if math.sqrt(sum(v * v for v in values[4:])) < 1e-12:
                raise ValueError(f"{os.fspath(path)}:{lineno}: zero quaternion in {line!r}")
            rows.append(values)
    if not rows:
        raise ValueError(f"{os.fspath(path)}: no poses found")
    data = np.array(rows, dtype=np.float64)
    c2w = np.tile(np.eye(4), (data.shape[0], 1, 1))
    c2w[:, :3, :3] = quat_xyzw_to_rotmat(data[:, 4:8])
    c2w[:, :3, 3] = data[:, 1:4]
    return data[:, 0].copy(), c2w
