"""ATE, Umeyama alignment and TUM files, checked against evo and scipy (test-only dependencies)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from stamics_warp.eval import align_trajectories, ate, read_tum, write_tum
from stamics_warp.eval.trajectory import quat_xyzw_to_rotmat, rotmat_to_quat_xyzw


def random_trajectory(rng: np.random.Generator, n: int) -> np.ndarray:
    """A smooth random c2w trajectory [n, 4, 4]: random-walk positions, random-walk rotations."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, 3] = np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0)
    rotvecs = np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0)
    poses[:, :3, :3] = Rotation.from_rotvec(rotvecs).as_matrix()
    return poses


def perturbed(rng: np.random.Generator, gt: np.ndarray, sigma_m: float, scale: float = 1.0) -> np.ndarray:
    """gt mapped by a random similarity transform, then per-frame noise on positions and rotations."""
    n = gt.shape[0]
    g = np.eye(4)
    g[:3, :3] = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    g[:3, 3] = rng.normal(size=3)
    est = np.einsum("ij,tjk->tik", g, gt)
    est[:, :3, 3] = scale * est[:, :3, 3] + rng.normal(scale=sigma_m, size=(n, 3))
    noise_rot = Rotation.from_rotvec(rng.normal(scale=0.01, size=(n, 3))).as_matrix()
    est[:, :3, :3] = est[:, :3, :3] @ noise_rot
    return est


def evo_ape(est: np.ndarray, gt: np.ndarray, with_scale: bool) -> tuple[dict, np.ndarray]:
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D

    stamps = np.arange(gt.shape[0], dtype=float)
    traj_ref = PoseTrajectory3D(poses_se3=list(gt), timestamps=stamps)
    traj_est = PoseTrajectory3D(poses_se3=list(est), timestamps=stamps)
    traj_est.align(traj_ref, correct_scale=with_scale)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    stats = {k: ape.get_statistic(getattr(metrics.StatisticsType, k)) for k in ("rmse", "mean", "median", "max")}
    return stats, np.asarray(ape.error)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("with_scale", [False, True])
def test_ate_matches_evo(seed: int, with_scale: bool) -> None:
    pytest.importorskip("evo")
    rng = np.random.default_rng(seed)
    gt = random_trajectory(rng, 60)
    est = perturbed(rng, gt, sigma_m=0.02, scale=1.7 if with_scale else 1.0)
    ours = ate(est, gt, with_scale=with_scale)
    stats, errors = evo_ape(est, gt, with_scale)
    np.testing.assert_allclose(ours.per_frame_m, errors, rtol=1e-9, atol=1e-12)
    assert ours.rmse_m == pytest.approx(stats["rmse"], rel=1e-9)
    assert ours.mean_m == pytest.approx(stats["mean"], rel=1e-9)
    assert ours.median_m == pytest.approx(stats["median"], rel=1e-9)
    assert ours.max_m == pytest.approx(stats["max"], rel=1e-9)
    assert ours.rmse_m >= ours.mean_m  # RMSE >= mean by Jensen
    if with_scale:
        assert ours.alignment.scale == pytest.approx(1 / 1.7, rel=0.05)


@pytest.mark.parametrize("with_scale", [False, True])
def test_alignment_recovers_exact_transform(with_scale: bool) -> None:
    rng = np.random.default_rng(5)
    est = rng.normal(size=(40, 3))
    r_true = Rotation.random(random_state=3).as_matrix()
    t_true = np.array([0.3, -1.2, 2.0])
    s_true = 0.6 if with_scale else 1.0
    gt = s_true * est @ r_true.T + t_true
    r, t, s = align_trajectories(est, gt, with_scale=with_scale)
    np.testing.assert_allclose(r, r_true, atol=1e-12)
    np.testing.assert_allclose(t, t_true, atol=1e-12)
    assert s == pytest.approx(s_true, rel=1e-12)


def test_alignment_never_reflects() -> None:
    # gt is a mirror image of est: the best proper rotation must still have det +1.
    rng = np.random.default_rng(7)
    est = rng.normal(size=(30, 3))
    gt = est * np.array([1.0, 1.0, -1.0])
    r, _, _ = align_trajectories(est, gt)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)


def test_ate_is_invariant_to_a_rigid_change_of_frame_and_accepts_torch() -> None:
    rng = np.random.default_rng(11)
    gt = random_trajectory(rng, 25)
    est = perturbed(rng, gt, sigma_m=0.01)
    g = np.eye(4)
    g[:3, :3] = Rotation.from_rotvec([0.4, -1.0, 2.0]).as_matrix()
    g[:3, 3] = [5.0, -3.0, 1.0]
    moved = np.einsum("ij,tjk->tik", g, est)
    a = ate(est, gt)
    b = ate(torch.from_numpy(moved), torch.from_numpy(gt))
    assert b.rmse_m == pytest.approx(a.rmse_m, rel=1e-9)
    # the alignment applied to est reproduces the errors
    p = a.alignment.matrix() @ np.concatenate([est[:, :3, 3], np.ones((25, 1))], axis=1).T
    np.testing.assert_allclose(np.linalg.norm(p[:3].T - gt[:, :3, 3], axis=1), a.per_frame_m, atol=1e-12)


def test_ate_of_identical_trajectories_is_zero() -> None:
    gt = random_trajectory(np.random.default_rng(2), 10)
    res = ate(gt, gt)
    assert res.rmse_m < 1e-12 and res.max_m < 1e-12


def test_ate_errors() -> None:
    gt = random_trajectory(np.random.default_rng(2), 10)
    with pytest.raises(ValueError, match="est_c2w must have shape"):
        ate(gt[:, :3], gt)
    with pytest.raises(ValueError, match="same shape"):
        ate(gt[:5], gt)
    bad = gt.copy()
    bad[3, 0, 3] = np.nan
    with pytest.raises(ValueError, match="gt_c2w contains 1 non-finite"):
        ate(gt, bad)
    with pytest.raises(ValueError, match="all equal"):
        align_trajectories(np.zeros((4, 3)), np.ones((4, 3)), with_scale=True)


def test_quaternion_conversions_match_scipy() -> None:
    rots = Rotation.random(200, random_state=4)
    # include the hard cases: identity and 180-degree turns about each axis
    half_turn_xy = np.array([1.0, 1.0, 0.0]) * np.pi / np.sqrt(2.0)
    extra = Rotation.from_rotvec([[0, 0, 0], [np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi], half_turn_xy])
    mats = np.concatenate([rots.as_matrix(), extra.as_matrix()])
    q = rotmat_to_quat_xyzw(mats)
    q_ref = Rotation.from_matrix(mats).as_quat()  # scipy: scalar last
    q_ref[q_ref[:, 3] < 0] *= -1
    same = np.minimum(np.abs(q - q_ref).max(axis=1), np.abs(q + q_ref).max(axis=1))  # w = 0: sign free
    assert same.max() < 1e-12
    np.testing.assert_allclose(quat_xyzw_to_rotmat(q), mats, atol=1e-12)


def test_tum_round_trip_and_evo_interop(tmp_path) -> None:
    pytest.importorskip("evo")
    from evo.core.trajectory import PoseTrajectory3D
    from evo.tools import file_interface

    rng = np.random.default_rng(9)
    poses = random_trajectory(rng, 15)
    stamps = 1305031102.175304 + 0.033 * np.arange(15)
    ours = tmp_path / "est.txt"
    write_tum(ours, stamps, torch.from_numpy(poses))
    ts, c2w = read_tum(ours)
    np.testing.assert_array_equal(ts, stamps)
    np.testing.assert_allclose(c2w, poses, atol=1e-12)

    # evo reads our file to the same poses ...
    traj = file_interface.read_tum_trajectory_file(str(ours))
    np.testing.assert_allclose(traj.timestamps, stamps, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.stack(traj.poses_se3), poses, atol=1e-12)
    # ... and we read evo's file to the same poses
    theirs = tmp_path / "evo.txt"
    file_interface.write_tum_trajectory_file(str(theirs), PoseTrajectory3D(poses_se3=list(poses), timestamps=stamps))
    ts2, c2w2 = read_tum(theirs)
    np.testing.assert_allclose(ts2, stamps, atol=1e-6)
    np.testing.assert_allclose(c2w2, poses, atol=1e-6)  # evo writes with limited precision


@pytest.mark.parametrize(
    "line, message",
    [
        ("1.0 0 0 0 0 0 1", "expected 8 fields"),
        ("1.0 0 0 zero 0 0 0 1", "not a number"),
        ("1.0 0 0 nan 0 0 0 1", "non-finite"),
        ("1.0 0 0 0 0 0 0 0", "zero quaternion"),
    ],
)
def test_read_tum_errors_name_file_and_line(tmp_path, line: str, message: str) -> None:
    path = tmp_path / "bad.txt"
    path.write_text("# header\n0.0 0 0 0 0 0 0 1\n\n" + line + "\n")
    with pytest.raises(ValueError, match=rf"bad\.txt:4: {message}"):
        read_tum(path)


def test_read_tum_empty_and_write_errors(tmp_path) -> None:
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n")
    with pytest.raises(ValueError, match="empty.txt: no poses"):
        read_tum(empty)
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[1, :3, :3] *= 2.0
    with pytest.raises(ValueError, match=r"c2w\[1\] rotation block is not a rotation"):
        write_tum(tmp_path / "x.txt", np.arange(3.0), poses)
    with pytest.raises(ValueError, match="timestamps must have shape"):
        write_tum(tmp_path / "x.txt", np.arange(2.0), np.tile(np.eye(4), (3, 1, 1)))
