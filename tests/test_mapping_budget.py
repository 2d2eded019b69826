"""The map's Gaussian budget: per-Gaussian contributions against the dense reference, and
map_budget's choice of what to keep."""
from __future__ import annotations

import pytest
import torch
import warp as wp

from stamics_warp.camera import Intrinsics, pose_matrix
from stamics_warp.config import MappingConfig, load_config
from stamics_warp.gaussians import GaussianMap
import stamics_warp.mapping as mapping_module
from stamics_warp.mapping import budget_views, contributions, map_budget
from stamics_warp.render import RenderSettings, render
from stamics_warp.render_reference import render_reference

K = Intrinsics(fx=40.0, fy=42.0, cx=23.5, cy=17.5, width=48, height=36)
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available() or not wp.is_cuda_available(), reason="no CUDA device"))]


def random_map(seed: int, n: int = 60, device: str = "cpu") -> GaussianMap:
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * 0.5 + torch.tensor([0.0, 0.0, 2.0])
    radii = torch.rand(n, generator=g) * 0.1 + 0.03
    gmap = GaussianMap.from_points(means, torch.rand(n, 3, generator=g), radii)
    gmap.opacity_logits = torch.randn(n, generator=g) * 1.5
    return gmap.to(device)


def reference_contributions(gmap: GaussianMap, w2c: torch.Tensor) -> torch.Tensor:
    """[N] sum_p w_i(p) from the dense reference renderer, in float64: each Gaussian gets a colour
    that is 1 in its own channel of an N-channel feature image, so feature i summed over pixels is
    its weights' sum (the reference's own compositing, no gradient involved)."""
    n = len(gmap)
    one_hot = torch.eye(n, dtype=torch.float64)  # [N, N]
    ref = render_reference(gmap.means.double().cpu(), gmap.log_radii.double().cpu(), gmap.opacity_logits.double().cpu(),
                           gmap.colors.double().cpu(), one_hot, w2c.double().cpu(), K)
    return ref.features.sum(dim=(0, 1))  # [N]


@pytest.mark.parametrize("device", DEVICES)
def test_contributions_match_the_dense_reference(device):
    gmap = random_map(0, device=device)
    views = [torch.eye(4, device=device), pose_matrix(torch.tensor([0.99, 0.0, 0.1, 0.0]), torch.tensor([0.1, 0.0, 0.1])).to(device)]
    got = contributions(gmap, views, K, RenderSettings())
    want = torch.maximum(*[reference_contributions(gmap, v) for v in views])
    assert got.shape == (len(gmap),) and got.device.type == device
    assert (want > 1.0).sum() > 10  # most Gaussians cover pixels: the comparison is not of zeros
    torch.testing.assert_close(got.double().cpu(), want, atol=2e-3, rtol=1e-4)


def test_one_views_contributions_sum_to_its_silhouette():
    gmap = random_map(1)
    w2c = torch.eye(4)
    got = contributions(gmap, [w2c], K, RenderSettings())
    silhouette = render(gmap.means, gmap.log_radii, gmap.opacity_logits, gmap.colors, None, w2c, K).silhouette
    assert float(got.sum()) == pytest.approx(float(silhouette.sum()), rel=1e-4)


def wall_with_hidden_and_outside() -> GaussianMap:
    """An opaque wall of Gaussians at 2 m, one Gaussian hidden behind it at 3 m, one behind the
    camera and one far off screen, and one faint Gaussian in front of the wall."""
    ys, xs = torch.meshgrid(torch.linspace(-0.7, 0.7, 12), torch.linspace(-1.0, 1.0, 16), indexing="ij")
    depths = 2.0 + 1e-3 * torch.arange(xs.numel()) / xs.numel()  # no ties in the depth order
    wall = torch.stack([xs.reshape(-1), ys.reshape(-1), depths], dim=1)
    extra = torch.tensor([[0.0, 0.0, 3.0], [0.0, 0.0, -1.0], [20.0, 0.0, 2.0], [0.1, 0.1, 1.5]])
    means = torch.cat([wall, extra])
    radii = torch.cat([torch.full((len(wall),), 0.2), torch.full((4,), 0.1)])
    gmap = GaussianMap.from_points(means, torch.rand(len(means), 3), radii, opacity=0.99)
    gmap.opacity_logits[-1] = -4.0  # the faint one: opacity 0.018
    return gmap


def test_hidden_and_unseen_gaussians_contribute_nothing():
    gmap = wall_with_hidden_and_outside()
    got = contributions(gmap, [torch.eye(4)], K, RenderSettings())
    hidden, behind, outside, faint = got[-4:].tolist()
    assert hidden == 0.0 and behind == 0.0 and outside == 0.0
    assert 0.0 < faint < float(got[:-4].median())


def test_budget_removes_the_unseen_first_then_the_least_seen():
    gmap = wall_with_hidden_and_outside()
    n = len(gmap)
    unseen = torch.zeros(n, dtype=torch.bool)
    unseen[-4:-1] = True  # hidden, behind the camera, off screen
    cfg = MappingConfig(max_gaussians=n - 1, budget_fill=(n - 3) / (n - 1))
    kept, removed = map_budget(gmap, cfg, [torch.eye(4)], K, RenderSettings())
    assert removed == 3 and torch.equal(kept.means, gmap.means[~unseen])  # the rest in their order
    # two more: the two of the smallest contribution by the reference renderer
    reference = reference_contributions(gmap, torch.eye(4))
    reference[unseen] = -1.0
    least = torch.argsort(reference)[3:5]
    assert float(reference[least].max()) < float(reference[~unseen].median())
    kept, removed = map_budget(gmap, MappingConfig(max_gaussians=n - 1, budget_fill=(n - 5) / (n - 1)), [torch.eye(4)], K,
                               RenderSettings())
    gone = unseen.clone()
    gone[least] = True
    assert removed == 5 and torch.equal(kept.means, gmap.means[~gone])


def test_budget_leaves_a_map_within_it_alone():
    gmap = random_map(2)
    for budget in (0, len(gmap)):
        kept, removed = map_budget(gmap, MappingConfig(max_gaussians=budget), [torch.eye(4)], K, RenderSettings())
        assert kept is gmap and removed == 0


def test_budget_keeps_the_semantic_fields_of_what_it_keeps():
    gmap = wall_with_hidden_and_outside()
    n = len(gmap)
    gmap.features = torch.arange(n, dtype=torch.float32)[:, None].repeat(1, 4)
    gmap.instance_ids = torch.arange(n)
    kept, _ = map_budget(gmap, MappingConfig(max_gaussians=n - 1, budget_fill=(n - 3) / (n - 1)), [torch.eye(4)], K,
                         RenderSettings())
    assert kept.instance_ids.tolist() == [*range(n - 4), n - 1]
    assert torch.equal(kept.features[:, 0].long(), kept.instance_ids)


@pytest.mark.parametrize("key, value, message", [("max_gaussians", "-1", "max_gaussians"),
                                                 ("budget_max_views", "-1", "budget_max_views"),
                                                 ("budget_fill", "0", "budget_fill"),
                                                 ("budget_fill", "1.5", "budget_fill")])
def test_budget_rejects_bad_values(key, value, message):
    with pytest.raises(ValueError, match=message):
        load_config("default", [f"mapping.{key}={value}"])


def test_budget_views_are_every_keyframes_pose_and_the_current_frames():
    poses = [torch.eye(4) * (j + 1) for j in range(13)]  # told apart by their scale
    picked = budget_views(poses, 12, keyframe_every=5)
    assert [int(p[0, 0]) - 1 for p in picked] == [0, 5, 10, 12]
    assert [int(p[0, 0]) - 1 for p in budget_views(poses, 10, keyframe_every=5)] == [0, 5, 10]  # no view twice
    assert [int(p[0, 0]) - 1 for p in budget_views(poses, 0, keyframe_every=5)] == [0]
    with pytest.raises(ValueError, match="frame 13 has no pose"):
        budget_views(poses, 13, keyframe_every=5)
    # capped: spread evenly from the first keyframe to the latest, the current frame always in
    many = [torch.eye(4) * (j + 1) for j in range(101)]
    assert [int(p[0, 0]) - 1 for p in budget_views(many, 100, keyframe_every=5, max_views=3)] == [0, 50, 95, 100]
    assert len(budget_views(many, 100, keyframe_every=5, max_views=20)) == 21  # 20 keyframes: all of them
    assert len(budget_views(many, 100, keyframe_every=1, max_views=7)) == 8


def test_a_surface_only_an_old_keyframe_saw_survives_the_budget():
    """Two walls, the left seen from frame 0 only, the right from frame 5 on: scored against every
    keyframe's pose the left wall keeps its share; against the current view alone it is removed,
    which is what scoring against the held keyframes did once max_keyframes had evicted frame 0."""
    ys, xs = torch.meshgrid(torch.linspace(-0.6, 0.6, 8), torch.linspace(-0.8, 0.8, 10), indexing="ij")
    wall = torch.stack([xs.reshape(-1), ys.reshape(-1), torch.full((xs.numel(),), 2.0)], dim=1)
    left, right = wall - torch.tensor([5.0, 0.0, 0.0]), wall + torch.tensor([5.0, 0.0, 0.0])
    gmap = GaussianMap.from_points(torch.cat([left, right]), torch.rand(2 * len(wall), 3), torch.full((2 * len(wall),), 0.2),
                                   opacity=0.99)
    at_left = pose_matrix(torch.tensor([1.0, 0.0, 0.0, 0.0]), torch.tensor([5.0, 0.0, 0.0]))  # w2c: x + 5
    at_right = pose_matrix(torch.tensor([1.0, 0.0, 0.0, 0.0]), torch.tensor([-5.0, 0.0, 0.0]))
    poses = [at_left] + [at_right] * 7
    cfg = MappingConfig(max_gaussians=len(gmap) - 1, budget_fill=(len(wall) + 0.5) / (len(gmap) - 1))  # keeps one wall's worth
    kept, removed = map_budget(gmap, cfg, budget_views(poses, 7, keyframe_every=5), K, RenderSettings())
    on_left = kept.means[:, 0] < 0
    assert removed == len(wall) and len(kept) == len(wall)
    assert int(on_left.sum()) > len(wall) // 4 and int((~on_left).sum()) > len(wall) // 4  # both walls keep a share
    kept, _ = map_budget(gmap, cfg, [poses[7]], K, RenderSettings())
    assert torch.equal(kept.means, right)  # the current view alone: the left wall goes whole


@pytest.mark.parametrize("device", DEVICES)
def test_contributions_through_a_budget_equal_exactly_sized_renders(device, monkeypatch):
    """contributions renders its views through one IntersectionBudget sized by the first view:
    a later view meeting many more intersections (the camera close to the Gaussians) overflows
    it and the series reruns; the result is that of exactly sized renders (bit for bit on the CPU)."""
    gmap = random_map(3, n=120, device=device)
    # 10 m away: few intersections even in CUDA's 16-pixel tiles (at 5 m the nearer views fitted
    # the far view's budget there, 9 tiles in all: no rerun; H200)
    far = pose_matrix(torch.tensor([1.0, 0.0, 0.0, 0.0]), torch.tensor([0.0, 0.0, 8.0])).to(device)
    views = [far, torch.eye(4, device=device),
             pose_matrix(torch.tensor([0.99, 0.05, 0.1, 0.0]), torch.tensor([0.1, 0.0, 0.8])).to(device)]
    calls = []
    real = mapping_module.run_with_budget

    def counting(series, headroom=1.25, attempts=3):
        def counted(budget):
            calls.append(budget is not None)
            return series(budget)
        return real(counted, headroom, attempts)

    monkeypatch.setattr(mapping_module, "run_with_budget", counting)
    got = contributions(gmap, views, K, RenderSettings())
    assert len(calls) >= 2 and calls[0]  # the first view's budget did not hold the nearer ones: a rerun
    settings = RenderSettings()
    want = torch.zeros(len(gmap), device=device)
    for w2c in views:
        colors = gmap.colors.detach().clone().zero_().requires_grad_(True)
        out = render(gmap.means, gmap.log_radii, gmap.opacity_logits, colors, None, w2c, K, settings)
        (weights,) = torch.autograd.grad(out.color[..., 0].sum(), colors)
        want = torch.maximum(want, weights[:, 0])
    if device == "cpu":
        assert torch.equal(got, want)
    else:  # CUDA's atomic adds sum a Gaussian's weights in any order
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
