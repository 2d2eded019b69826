"""Keyframe overlap and selection against their definitions (stamics_warp/keyframes.py)."""
from __future__ import annotations

import math

import pytest
import torch

from stamics_warp.camera import Intrinsics
from stamics_warp.keyframes import BORDER_PX, Keyframe, backproject, keyframe_overlaps, select_keyframes

K = Intrinsics(100.0, 100.0, 63.5, 47.5, 128, 96)
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"))]


def yaw_pose(angle: float, x: float = 0.0) -> torch.Tensor:
    """World-to-camera of a camera at (x, 0, 0) turned by ``angle`` about the vertical axis."""
    c, s = math.cos(angle), math.sin(angle)
    c2w = torch.tensor([[c, 0.0, s, x], [0.0, 1.0, 0.0, 0.0], [-s, 0.0, c, 0.0], [0.0, 0.0, 0.0, 1.0]])
    return torch.linalg.inv(c2w)


def keyframes(device: str, count: int = 7) -> list[Keyframe]:
    empty = torch.zeros(K.height, K.width, device=device)
    return [Keyframe(i, yaw_pose(0.25 * i - 0.6, 0.1 * i).to(device), empty.unsqueeze(-1).repeat(1, 1, 3), empty)
            for i in range(count)]


def overlap_one_by_one(depth, w2c, kfs, samples, seed):
    """The definition, one keyframe at a time: the share of sampled valid-depth pixels that land
    inside the keyframe's image (BORDER_PX in) and in front of it."""
    g = torch.Generator().manual_seed(seed)
    valid = torch.nonzero(depth > 0)
    pick = torch.randint(0, valid.shape[0], (min(samples, valid.shape[0]),), generator=g)
    pixels = valid[pick.to(valid.device)].flip(1)
    pts = backproject(depth, K, pixels) @ torch.linalg.inv(w2c)[:3, :3].T + torch.linalg.inv(w2c)[:3, 3]
    out = []
    for kf in kfs:
        p = pts @ kf.w2c[:3, :3].T + kf.w2c[:3, 3]
        z = p[:, 2]
        u = K.fx * p[:, 0] / z.clamp_min(1e-6) + K.cx
        v = K.fy * p[:, 1] / z.clamp_min(1e-6) + K.cy
        inside = (z > 0) & (u >= BORDER_PX) & (u < K.width - BORDER_PX) & (v >= BORDER_PX) & (v < K.height - BORDER_PX)
        out.append(float(inside.float().mean()))
    return torch.tensor(out)


@pytest.mark.parametrize("device", DEVICES)
def test_overlaps_match_the_definition(device):
    depth = (1.0 + torch.rand(K.height, K.width, generator=torch.Generator().manual_seed(2))).to(device)
    depth[:10] = 0.0  # no depth there: never sampled
    w2c = yaw_pose(0.0).to(device)
    empty = torch.zeros(K.height, K.width, 3, device=device)
    # the views of keyframes(), the current view itself and the view behind it
    kfs = keyframes(device) + [Keyframe(7, w2c.clone(), empty, depth), Keyframe(8, yaw_pose(math.pi).to(device), empty, depth)]
    got = keyframe_overlaps(depth, w2c, kfs, K, 500, torch.Generator().manual_seed(5))
    expected = overlap_one_by_one(depth, w2c, kfs, 500, 5)
    assert got.shape == (len(kfs),) and got.device.type == "cpu"
    torch.testing.assert_close(got, expected, rtol=0, atol=1.5 / 500)  # at most a sample on a border apart
    # the current view: exactly the samples away from the border; the view behind: none
    g = torch.Generator().manual_seed(5)
    valid = torch.nonzero(depth.cpu() > 0)
    ys, xs = valid[torch.randint(0, valid.shape[0], (500,), generator=g)].T
    interior = ((xs >= BORDER_PX) & (xs < K.width - BORDER_PX) & (ys >= BORDER_PX) & (ys < K.height - BORDER_PX)).float()
    assert abs(float(got[7]) - float(interior.mean())) <= 0.01  # pixels on the border line may round either way
    assert float(got[8]) == 0.0


def test_no_keyframes_and_no_depth():
    w2c = torch.eye(4)
    assert keyframe_overlaps(torch.ones(K.height, K.width), w2c, [], K, 100, torch.Generator()).numel() == 0
    got = keyframe_overlaps(torch.zeros(K.height, K.width), w2c, keyframes("cpu", 3), K, 100, torch.Generator())
    assert got.tolist() == [0.0, 0.0, 0.0]


def test_selection_takes_the_best_and_the_latest():
    overlaps = torch.tensor([0.9, 0.0, 0.5, 0.7, 0.1, 0.2])
    assert select_keyframes(overlaps, 4) == [0, 3, 5]  # window - 2 best with overlap > 0, then the latest
    assert select_keyframes(torch.tensor([0.0, 0.0]), 4) == [1]
    assert select_keyframes(torch.zeros(0), 4) == []


def test_eviction_drops_the_view_another_keyframe_covers_best():
    """Two nearly identical views among distinct ones: one of the pair goes; the distinct views
    and the new keyframe stay."""
    from stamics_warp.keyframes import keyframe_points, keyframe_to_evict

    depth = torch.full((K.height, K.width), 2.0)
    empty = torch.zeros(K.height, K.width, 3)
    views = [yaw_pose(0.7), yaw_pose(0.0), yaw_pose(0.02), yaw_pose(-0.7)]  # the last is the new keyframe
    kfs = [Keyframe(i, w2c, empty, depth) for i, w2c in enumerate(views)]
    points = [keyframe_points(kf, K, 400) for kf in kfs]
    poses = torch.stack(views)
    assert keyframe_to_evict(points, poses, K) in (1, 2)
    # the same points again for the same frame (a resumed run judges as the uninterrupted one)
    torch.testing.assert_close(keyframe_points(kfs[2], K, 400), points[2], rtol=0, atol=0)
    # nothing covered anywhere: the oldest goes, never the new one
    apart = [torch.zeros(0, 3)] * 3
    assert keyframe_to_evict(apart, poses[:3], K) == 0
    with pytest.raises(ValueError, match="two keyframes"):
        keyframe_to_evict(points[:1], poses[:1], K)
