"""Pose helpers of stamics_warp.camera against scipy, each other and finite differences."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from stamics_warp.camera import pose_matrix, quat_to_rotmat, rotmat_to_quat


@pytest.mark.parametrize("seed", range(4))
def test_pose_matrix_matches_scipy_and_quat_to_rotmat(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(4, generator=g, dtype=torch.float64) * 3.0  # not unit: pose_matrix normalises
    t = torch.randn(3, generator=g, dtype=torch.float64)
    P = pose_matrix(q, t)
    R = Rotation.from_quat(q[[1, 2, 3, 0]].numpy()).as_matrix()  # scipy: scalar last
    np.testing.assert_allclose(P[:3, :3].numpy(), R, atol=1e-12)
    np.testing.assert_allclose(P[:3, :3].numpy(), quat_to_rotmat(q).numpy(), atol=1e-12)
    assert torch.equal(P[:3, 3], t)
    assert P[3].tolist() == [0.0, 0.0, 0.0, 1.0]
    np.testing.assert_allclose(np.abs(rotmat_to_quat(P[:3, :3].numpy())), np.abs((q / q.norm()).numpy()), atol=1e-12)


def test_pose_matrix_gradcheck() -> None:
    q = torch.tensor([0.9, 0.1, -0.3, 0.2], dtype=torch.float64, requires_grad=True)
    t = torch.tensor([0.5, -0.2, 1.0], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(pose_matrix, (q, t))


def test_pose_matrix_float32_and_shapes() -> None:
    P = pose_matrix(torch.tensor([1.0, 0.0, 0.0, 0.0]), torch.zeros(3))
    assert P.dtype == torch.float32 and torch.equal(P, torch.eye(4))
    with pytest.raises(ValueError, match="q \\[4\\]"):
        pose_matrix(torch.ones(3), torch.zeros(3))
    with pytest.raises(ValueError, match="t \\[3\\]"):
        pose_matrix(torch.ones(4), torch.zeros(4))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_pose_matrix_cuda_matches_cpu() -> None:
    q, t = torch.tensor([0.9, 0.1, -0.3, 0.2]), torch.tensor([0.5, -0.2, 1.0])
    torch.testing.assert_close(pose_matrix(q.cuda(), t.cuda()).cpu(), pose_matrix(q, t))
