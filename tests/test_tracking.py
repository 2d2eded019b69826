"""Tracking and mapping loops: the early-stopping rule, and that reading the losses every few
iterations and sizing renders with an IntersectionBudget change nothing in the results."""
from __future__ import annotations

import math

import pytest
import torch

from stamics_warp import render as render_module
from stamics_warp.camera import Intrinsics, pose_matrix
from stamics_warp.config import ConfigError, MappingConfig, TrackingConfig, load_config
from stamics_warp.exposure import expose
from stamics_warp.gaussians import GaussianMap
from stamics_warp.keyframes import Keyframe
from stamics_warp.mapping import _MapOptimiser, map_frames
from stamics_warp.render import RenderSettings, render_map
from stamics_warp.tracking import _optimise_pose, downsample_frame, early_stop, track_frame, tracking_weights

K = Intrinsics(fx=60.0, fy=60.0, cx=31.5, cy=23.5, width=64, height=48)
SETTINGS = RenderSettings(check_inputs=False)


def wall_map(seed: int = 0) -> GaussianMap:
    """A textured, bumpy wall 2 m in front of the identity camera."""
    g = torch.Generator().manual_seed(seed)
    ys, xs = torch.meshgrid(torch.linspace(-0.9, 0.9, 40), torch.linspace(-1.2, 1.2, 52), indexing="ij")
    z = 2.0 + 0.2 * torch.sin(3 * xs) * torch.cos(2 * ys)
    pts = torch.stack([xs, ys, z], -1).reshape(-1, 3)
    colors = torch.rand(pts.shape[0], 3, generator=g)
    return GaussianMap.from_points(pts, colors, torch.full((pts.shape[0],), 0.04), opacity=0.9)


def observe(gmap: GaussianMap, w2c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    out = render_map(gmap, w2c, K)
    return out.color.detach(), (out.normalized_depth * (out.silhouette > 0.5)).detach()


def small_motion(dx: float, angle: float) -> torch.Tensor:
    half = angle / 2
    return pose_matrix(torch.tensor([math.cos(half), 0.0, math.sin(half), 0.0]), torch.tensor([dx, 0.01, 0.0]))


# ------------------------------------------------------------------------------ early stopping
def test_early_stop_rule():
    cfg = TrackingConfig(iters=10, early_stop_patience=3, early_stop_rel=0.0)
    assert early_stop([5.0, 4.0, 3.0], cfg) is None  # still improving
    assert early_stop([5.0, 4.0, 4.0, 4.0, 4.0], cfg) == (5, 2)  # three without improvement
    assert early_stop([5.0, 4.0, float("nan")], cfg) == (3, 2)  # non-finite: stop, best stands
    assert early_stop([float("inf")], cfg) == (1, 0)  # nothing finite: no best iteration
    assert early_stop([float(10 - i) for i in range(10)], cfg) == (10, 10)  # ran out of iterations
    rel = TrackingConfig(iters=10, early_stop_patience=2, early_stop_rel=0.1)
    assert early_stop([1.0, 0.95, 0.93], rel) == (3, 3)  # small gains do not reset patience
    assert early_stop([1.0, 0.95, 0.93], TrackingConfig(iters=10, early_stop_patience=0)) is None


def test_check_every_is_validated():
    with pytest.raises(ConfigError, match="check_every"):
        load_config("default", ["tracking.check_every=0"])


# ------------------------------------------------------------------------------ tracking
def test_tracking_result_does_not_depend_on_how_often_losses_are_read():
    gmap = wall_map()
    gt = small_motion(0.03, 0.02)
    rgb, depth = observe(gmap, gt)
    init = torch.eye(4)
    base = {"iters": 150, "lr_rotation": 2e-3, "lr_translation": 2e-3, "early_stop_patience": 10, "early_stop_rel": 1e-4}
    every = track_frame(gmap, rgb, depth, K, init, TrackingConfig(**base, check_every=1), SETTINGS)
    lagged = track_frame(gmap, rgb, depth, K, init, TrackingConfig(**base, check_every=6), SETTINGS)
    assert every.iterations < 150 and every.iterations % 6  # early stopping happened, between two reads
    assert lagged.iterations == every.iterations
    assert lagged.loss == every.loss and lagged.initial_loss == every.initial_loss
    assert torch.equal(lagged.w2c, every.w2c)
    # track_frame's renders share their buffers (run_with_budget); exactly sized fresh ones agree
    fresh = _optimise_pose(gmap, rgb, depth, K, init, TrackingConfig(**base, check_every=6), SETTINGS, None)
    assert fresh.iterations == every.iterations and torch.equal(fresh.w2c, every.w2c)
    # and the tracker did its job: closer to the true pose than it started
    assert centre_error(every.w2c, gt) < 0.3 * centre_error(init, gt)


def centre_error(w2c: torch.Tensor, gt: torch.Tensor) -> float:
    return float((torch.linalg.inv(w2c)[:3, 3] - torch.linalg.inv(gt)[:3, 3]).norm())


def test_downsample_frame_blocks_and_intrinsics():
    rgb = torch.rand(7, 9, 3)
    depth = torch.rand(7, 9) + 1.0
    depth[0, 1] = 0.0  # one hole: its block loses its depth, the others keep theirs
    small_rgb, small_depth, small_K = downsample_frame(rgb, depth, K, 2)
    assert small_rgb.shape == (3, 4, 3) and small_depth.shape == (3, 4)
    assert torch.allclose(small_rgb[1, 2], rgb[2:4, 4:6].mean(dim=(0, 1)))
    assert small_depth[0, 0] == 0 and torch.allclose(small_depth[1, 2], depth[2:4, 4:6].mean())
    assert (small_depth[1:] > 0).all()
    # a point seen at pixel centre (u, v) at full resolution lands at ((u + 0.5) / 2 - 0.5, ...)
    X = torch.tensor([0.3, -0.2, 2.0])
    u, v = K.fx * X[0] / X[2] + K.cx, K.fy * X[1] / X[2] + K.cy
    us, vs = small_K.fx * X[0] / X[2] + small_K.cx, small_K.fy * X[1] / X[2] + small_K.cy
    assert torch.allclose(torch.stack([us, vs]), torch.stack([(u + 0.5) / 2 - 0.5, (v + 0.5) / 2 - 0.5]))
    with pytest.raises(ValueError, match="too small"):
        downsample_frame(rgb[:1], depth[:1], K, 2)


def test_coarse_stage_recovers_a_large_motion():
    """A motion where full-resolution tracking from the identity stalls (0.043 of 0.12 m left
    after 80 iterations): 40 coarse + 40 full-resolution iterations get within 0.005 m."""
    gmap = wall_map()
    gt = small_motion(0.12, 0.06)
    rgb, depth = observe(gmap, gt)
    base = {"lr_rotation": 2e-3, "lr_translation": 4e-3, "early_stop_patience": 10}
    fine_only = track_frame(gmap, rgb, depth, K, torch.eye(4), TrackingConfig(iters=80, **base), SETTINGS)
    both = track_frame(gmap, rgb, depth, K, torch.eye(4), TrackingConfig(iters=40, coarse_iters=40, **base), SETTINGS)
    assert both.iterations > 40  # the coarse stage's iterations count
    assert centre_error(both.w2c, gt) < 0.05 * centre_error(torch.eye(4), gt)
    assert centre_error(both.w2c, gt) < 0.3 * centre_error(fine_only.w2c, gt)


def test_exposure_is_estimated_with_the_pose():
    """A frame seen 30% brighter and with a bias (an auto-exposure camera): tracking that
    estimates exposure finds it with the pose, and explains the frame (the loss left is what the
    pose error leaves); without it the brightness change stays in the loss."""
    gmap = wall_map()
    gt = small_motion(0.03, 0.02)
    out = render_map(gmap, gt, K)
    true_exposure = torch.tensor([math.log(1.3), -0.04])
    rgb = expose(out.color, out.silhouette, true_exposure).detach()
    depth = (out.normalized_depth * (out.silhouette > 0.5)).detach()
    base = {"iters": 200, "lr_rotation": 2e-3, "lr_translation": 2e-3, "early_stop_patience": 20, "color_weight": 1.0}
    plain = track_frame(gmap, rgb, depth, K, torch.eye(4), TrackingConfig(**base), SETTINGS)
    with_exposure = track_frame(gmap, rgb, depth, K, torch.eye(4), TrackingConfig(**base, exposure=True), SETTINGS)
    assert torch.equal(plain.exposure, torch.zeros(2))  # not estimated: the map's own
    torch.testing.assert_close(with_exposure.exposure, true_exposure, atol=0.02, rtol=0)
    assert centre_error(with_exposure.w2c, gt) < 0.1 * centre_error(torch.eye(4), gt)
    assert with_exposure.loss < 0.05 * plain.loss
    # the coarse stage hands its exposure on, and a given start is used
    coarse = track_frame(gmap, rgb, depth, K, torch.eye(4), TrackingConfig(**base, coarse_iters=20, exposure=True),
                         SETTINGS, init_exposure=true_exposure)
    torch.testing.assert_close(coarse.exposure, true_exposure, atol=0.02, rtol=0)


def test_tracking_weights_follow_the_depth_noise_model():
    """Depth term: depth_weight x (median masked depth / depth)^exponent inside the mask, so a
    pixel twice as far as the median weighs 1/8 at exponent 3; colour term: color_weight; 0
    outside the mask; exponent 0 leaves every pixel's weight alike."""
    depth = torch.tensor([[1.0, 2.0, 4.0], [2.0, 8.0, 0.0]])
    mask = depth > 0
    mask[1, 1] = False  # a pixel with depth left out (not covered): no weight, not in the median
    cfg = TrackingConfig(depth_weight=1.5, color_weight=0.7, depth_noise_exponent=3.0)
    w = tracking_weights(mask, depth, cfg)  # [2, 3, 2]; median of 1, 2, 4, 2 is 2 (torch: lower middle)
    want_depth = torch.tensor([[1.5 * 8.0, 1.5, 1.5 / 8.0], [1.5, 0.0, 0.0]])
    torch.testing.assert_close(w[..., 0], want_depth)
    torch.testing.assert_close(w[..., 1], 0.7 * mask.float())
    flat = tracking_weights(mask, depth, TrackingConfig(depth_weight=1.5, color_weight=0.7))
    torch.testing.assert_close(flat[..., 0], 1.5 * mask.float())
    nothing = tracking_weights(torch.zeros_like(mask), depth, cfg)
    assert not nothing.any()
    # a steep exponent stays finite: the pixel without depth is outside the mask
    steep = tracking_weights(mask, depth, TrackingConfig(depth_noise_exponent=8.0))
    assert torch.isfinite(steep).all() and steep[1, 2, 0] == 0
    with pytest.raises(ConfigError, match="depth_noise_exponent"):
        load_config("default", ["tracking.depth_noise_exponent=-1"])


def near_and_far_map(seed: int = 0) -> GaussianMap:
    """A bumpy textured patch 1 m in front of the identity camera, before a wall about 4 m away."""
    g = torch.Generator().manual_seed(seed)
    ys, xs = torch.meshgrid(torch.linspace(-0.5, 0.5, 30), torch.linspace(-0.35, 0.35, 22), indexing="ij")
    near = torch.stack([xs - 0.4, ys, 1.0 + 0.1 * torch.sin(8 * xs) * torch.cos(6 * ys)], -1).reshape(-1, 3)
    ys, xs = torch.meshgrid(torch.linspace(-2.0, 2.0, 40), torch.linspace(-1.0, 3.0, 40), indexing="ij")
    far = torch.stack([xs, ys, 4.0 + 0.3 * torch.sin(2 * xs)], -1).reshape(-1, 3)
    radii = torch.cat([torch.full((near.shape[0],), 0.025), torch.full((far.shape[0],), 0.09)])
    pts = torch.cat([near, far])
    return GaussianMap.from_points(pts, torch.rand(pts.shape[0], 3, generator=g), radii, opacity=0.9)


def test_depth_noise_weighting_tracks_closer_under_distance_dependent_noise():
    """Depth noise with a standard deviation of 0.005 z^2 (a structured-light sensor's form):
    weighting residuals by (median / z)^2 tracks closer than weighting them alike, for each
    noise draw (measured: 3.0-3.8 mm against 4.9-5.7 mm). All 150 iterations run: the weighted
    loss can rise for a while under Adam's first steps here, which a patience would stop at."""
    gmap = near_and_far_map()
    gt = small_motion(0.03, 0.02)
    rgb, depth = observe(gmap, gt)
    base = {"iters": 150, "lr_rotation": 2e-3, "lr_translation": 2e-3, "early_stop_patience": 0, "color_weight": 0.0}
    for seed in (10, 11):
        g = torch.Generator().manual_seed(seed)
        noisy = (depth + 0.005 * depth**2 * torch.randn(depth.shape, generator=g)) * (depth > 0)
        alike = track_frame(gmap, rgb, noisy, K, torch.eye(4), TrackingConfig(**base), SETTINGS)
        weighted = track_frame(gmap, rgb, noisy, K, torch.eye(4), TrackingConfig(**base, depth_noise_exponent=2.0), SETTINGS)
        assert centre_error(weighted.w2c, gt) < 0.85 * centre_error(alike.w2c, gt)


def test_coarse_settings_are_validated():
    for key, value in (("coarse_iters", -1), ("coarse_factor", 1), ("coarse_dilation", -0.1), ("lr_exposure", 0)):
        with pytest.raises(ConfigError, match=key):
            load_config("default", [f"tracking.{key}={value}"])


# ------------------------------------------------------------------------------ mapping
@pytest.mark.parametrize("headroom", [None, 1.0])
def test_mapping_with_budget_equals_exactly_sized_renders(monkeypatch, headroom):
    """With the default headroom, and with none (views that meet more tiles than the calibrating
    one overflow, and the mapping is redone), the map equals that of exactly sized renders."""
    overflows = []
    if headroom is not None:
        class TightBudget(render_module.IntersectionBudget):
            def __init__(self, headroom=1.0, reuse_buffers=False):
                super().__init__(1.0, reuse_buffers)

            def end(self):
                ok = super().end()
                overflows.append(not ok)
                return ok

        monkeypatch.setattr(render_module, "IntersectionBudget", TightBudget)  # what run_with_budget builds
    gmap = wall_map(1)
    views = [small_motion(0.5, 0.3), torch.eye(4), small_motion(0.1, 0.05), small_motion(-0.15, -0.08)]
    frames = [Keyframe(i, w, *observe(wall_map(2), w)) for i, w in enumerate(views)]
    cfg = MappingConfig(iters=6)
    budgeted = gmap.select(torch.ones(len(gmap), dtype=torch.bool))  # a copy
    result = map_frames(budgeted, frames, K, cfg, SETTINGS, torch.Generator().manual_seed(5))
    exact = _MapOptimiser(gmap, frames, K, cfg, SETTINGS, None)  # no budget: every render sized exactly
    exact.load(gmap, frames)
    loss = exact.run(frames, 6, torch.Generator().manual_seed(5))
    assert result.loss == float(loss.detach())
    for name, value in exact.params.items():
        assert torch.equal(getattr(budgeted, name), value.detach()), name
    assert not torch.equal(budgeted.means, gmap.means)  # it did optimise
    if headroom is not None:
        assert overflows[0] and not overflows[-1]  # an overflow, then a redo that fitted

