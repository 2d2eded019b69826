"""Camera trajectories: ``traj.txt`` IO, look-at poses, smooth random paths, motion statistics.

All poses are camera-to-world 4x4 in the OpenCV camera convention (x right, y down, z forward).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stamics_warp.data.base import parse_matrix_rows


def read_traj_txt(path: str | Path) -> np.ndarray:
    """Read a Replica/NICE-SLAM ``traj.txt``: one row-major 4x4 c2w per line.

    Args:
        path: the file. Blank lines are not allowed (they would shift every later frame).
    Returns:
        [T, 4, 4] float64.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"trajectory file not found: {path}")
    lines = path.read_text().splitlines()
    while lines and not lines[-1].strip():  # trailing blank lines are harmless
        lines.pop()
    poses = []
    for line_no, line in enumerate(lines, start=1):
        if not line.strip():
            raise ValueError(f"{path} line {line_no}: blank line inside the trajectory")
        poses.append(parse_matrix_rows(line.split(), path, line_no))
    if not poses:
        raise ValueError(f"{path}: trajectory file is empty")
    return np.stack(poses)


def write_traj_txt(path: str | Path, c2w: np.ndarray) -> None:
    """Write ``c2w`` [T, 4, 4] as ``traj.txt`` (17 significant digits: round-trips float64 exactly)."""
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4):
        raise ValueError(f"c2w must be [T, 4, 4], got {c2w.shape}")
    lines = [" ".join(f"{v:.17g}" for v in pose.reshape(-1)) for pose in c2w]
    Path(path).write_text("\n".join(lines) + "\n")


def look_at_c2w(eye: np.ndarray, forward: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """OpenCV-convention c2w of a camera at ``eye`` looking along ``forward`` [3] with world ``up`` [3].

    Returns:
        [4, 4] float64; columns are the camera x (right), y (down), z (forward) axes in world.
    """
    z = np.asarray(forward, dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at_c2w: forward is parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose


def rotation_about_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation [3, 3] by ``angle`` radians about ``axis`` [3]."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def motion_per_frame(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (metres) and rotation (degrees) between consecutive poses.

    Args:
        c2w: [T, 4, 4].
    Returns:
        ([T-1] metres, [T-1] degrees).
    """
    dt = np.linalg.norm(np.diff(c2w[:, :3, 3], axis=0), axis=1)
    rel = np.einsum("tji,tjk->tik", c2w[:-1, :3, :3], c2w[1:, :3, :3])  # R_i^T R_{i+1}
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return dt, np.degrees(np.arccos(cos))


@dataclass(frozen=True)
class TrajectorySpec:
    """A smooth random walk of a hand-held camera inside a box.

    Attributes:
        region_min: [3] lower corner of the allowed camera positions (world, metres).
        region_max: [3] upper corner.
        max_step_m: largest translation between consecutive frames.
        max_step_deg: largest rotation between consecutive frames.
        pitch_deg: mean pitch (negative looks down).
        pitch_amplitude_deg: pitch oscillation amplitude.
        roll_amplitude_deg: roll oscillation amplitude.
        yaw_sweep_deg: yaw oscillation amplitude; the yaw also drifts so the camera turns around.
    """

    region_min: tuple[float, float, float]
    region_max: tuple[float, float, float]
    max_step_m: float = 0.006
    max_step_deg: float = 1.2
    pitch_deg: float = -18.0
    pitch_amplitude_deg: float = 8.0
    roll_amplitude_deg: float = 3.0
    yaw_sweep_deg: float = 60.0


def _curve(rng: np.random.Generator, spec: TrajectorySpec):
    """Random smooth functions of the path parameter s (sums of sines)."""
    lo, hi = np.array(spec.region_min), np.array(spec.region_max)
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    k = 3
    freqs = rng.uniform(0.4, 1.3, size=(k, 3))
    phases = rng.uniform(0, 2 * np.pi, size=(k, 3))
    amps = rng.dirichlet(np.ones(k), size=3).T * half  # per axis the amplitudes sum to the half extent
    yaw0 = rng.uniform(-np.pi, np.pi)
    yaw_drift = rng.choice([-1.0, 1.0]) * rng.uniform(2.0, 3.0) * np.pi  # radians per unit s: keeps turning
    yf, yp = rng.uniform(0.8, 1.6, size=2), rng.uniform(0, 2 * np.pi, size=2)
    pf, pp = rng.uniform(0.5, 1.5), rng.uniform(0, 2 * np.pi)
    rf, rp = rng.uniform(0.5, 1.5), rng.uniform(0, 2 * np.pi)

    def poses(s: np.ndarray) -> np.ndarray:
        pos = centre + np.einsum("kd,tkd->td", amps, np.sin(2 * np.pi * freqs[None] * s[:, None, None] + phases[None]))
        sweep = np.radians(spec.yaw_sweep_deg) * 0.5 * (np.sin(2 * np.pi * yf[0] * s + yp[0]) + np.sin(2 * np.pi * yf[1] * s + yp[1]))
        yaw = yaw0 + yaw_drift * s + sweep
        pitch = np.radians(spec.pitch_deg + spec.pitch_amplitude_deg * np.sin(2 * np.pi * pf * s + pp))
        roll = np.radians(spec.roll_amplitude_deg) * np.sin(2 * np.pi * rf * s + rp)
        out = []
        for p, yw, pt, rl in zip(pos, yaw, pitch, roll):
            fwd = np.array([np.cos(pt) * np.cos(yw), np.cos(pt) * np.sin(yw), np.sin(pt)])
            c2w = look_at_c2w(p, fwd)
            c2w[:3, :3] = c2w[:3, :3] @ rotation_about_axis(np.array([0.0, 0.0, 1.0]), rl)  # roll about optical axis
            out.append(c2w)
        return np.stack(out)

    return poses


def smooth_trajectory(num_frames: int, spec: TrajectorySpec, rng: np.random.Generator) -> np.ndarray:
    """A smooth camera path whose per-frame motion stays within the spec's limits.

    The path is a fixed random curve; its parameter step per frame is chosen so the largest
    translation or rotation step meets (and does not exceed) its limit.

    Args:
        num_frames: T >= 1.
        spec: region and speed limits.
        rng: source of randomness (the path is a pure function of its state).
    Returns:
        [T, 4, 4] float64 c2w.
    """
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    curve = _curve(rng, spec)
    if num_frames == 1:
        return curve(np.zeros(1))
    ds = 1e-3
    for _ in range(8):  # fixed point: the largest step depends on how far along the curve we go
        poses = curve(np.arange(num_frames) * ds)
        dt, dr = motion_per_frame(poses)
        ratio = min(spec.max_step_m / max(dt.max(), 1e-12), spec.max_step_deg / max(dr.max(), 1e-12))
        if 0.97 <= ratio <= 1.0:
            break
        ds *= ratio * 0.99 if ratio > 1.0 else ratio * 0.98
    poses = curve(np.arange(num_frames) * ds)
    dt, dr = motion_per_frame(poses)
    while dt.max() > spec.max_step_m or dr.max() > spec.max_step_deg:
        ds *= 0.95
        poses = curve(np.arange(num_frames) * ds)
        dt, dr = motion_per_frame(poses)
    return poses
