"""The Warp rasterizer against the dense PyTorch reference, finite differences and bad input."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
import warp as wp

from stamics_warp.camera import Intrinsics, pose_matrix
from stamics_warp.kernels.rasterize import tile_pixel, value_vector
from stamics_warp.render import IntersectionBudget, RenderSettings, rasterize_warp, render
from stamics_warp.render_reference import render_reference

K = Intrinsics(fx=40.0, fy=42.0, cx=23.5, cy=17.5, width=48, height=36)  # 3x3 tiles, partial edges
FIELDS = ("color", "depth", "silhouette", "features", "depth_sq")


def random_scene(seed: int, n: int = 80, c: int = 2, spread: float = 0.5) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "means": torch.randn(n, 3, generator=g) * spread + torch.tensor([0.0, 0.0, 2.0]),
        "log_radii": torch.log(torch.rand(n, generator=g) * 0.1 + 0.03),
        "opacity_logits": torch.randn(n, generator=g) * 1.5,
        "colors": torch.rand(n, 3, generator=g),
        "features": torch.randn(n, c, generator=g),
    }


def assert_forward_matches(scene: dict, w2c: torch.Tensor, settings: RenderSettings = RenderSettings(), atol=1e-5):
    out = render(**scene, w2c=w2c, intrinsics=K, settings=settings)
    ref = render_reference(**{k: v.double() for k, v in scene.items()}, w2c=w2c.double(), intrinsics=K, settings=settings)
    for name in FIELDS:
        got, want = getattr(out, name), getattr(ref, name).float()
        assert got.shape == want.shape, name
        # depth_sq scales with depth^2 (~4 here): compare relative to that scale.
        tol = atol * (8 if name == "depth_sq" else 1)
        err = (got - want).abs().max().item() if got.numel() else 0.0
        assert err <= tol, f"{name}: max |warp - reference| = {err:.3g} > {tol}"
    return out


# ------------------------------------------------------------------------------------ forward
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("tile", [None, 1, 8, 16])
def test_forward_matches_reference_random(seed, tile):
    assert_forward_matches(random_scene(seed), torch.eye(4), RenderSettings(tile_size=tile))


@wp.kernel
def _tile_pixels(tiles_x: int, tile_size: int, out: wp.array(dtype=wp.vec2i)):
    tid = wp.tid()
    out[tid] = tile_pixel(tid, tid // (tile_size * tile_size), tiles_x, tile_size)


@pytest.mark.parametrize("tile", [4, 8, 16, 24, 32])
def test_tile_pixel_covers_each_pixel_once(tile):
    """The threads' pixels: every pixel of the tiles exactly once; with edges that are multiples
    of 8 each 32 consecutive threads (a CUDA warp) form one 8 x 4 block."""
    tiles_x, tiles_y = 3, 2
    out = wp.empty(tiles_x * tiles_y * tile * tile, dtype=wp.vec2i, device="cpu")
    wp.launch(_tile_pixels, dim=out.shape[0], inputs=[tiles_x, tile], outputs=[out], device="cpu")
    xy = out.numpy()
    assert len({tuple(p) for p in xy}) == xy.shape[0]
    assert xy.min() == 0 and xy[:, 0].max() == tiles_x * tile - 1 and xy[:, 1].max() == tiles_y * tile - 1
    if tile % 8 == 0:
        warps = xy.reshape(-1, 32, 2)
        assert ((warps.max(1) - warps.min(1)) == [7, 3]).all()


def test_forward_matches_reference_hard_cases():
    s = random_scene(3, n=40)
    # behind the camera, at the near plane, far off screen, huge and tiny radii, saturating opacity
    s["means"][0] = torch.tensor([0.0, 0.0, -1.0])
    s["means"][1] = torch.tensor([0.0, 0.0, 0.005])
    s["means"][2] = torch.tensor([50.0, 0.0, 2.0])
    s["means"][3] = torch.tensor([0.0, -40.0, 1.0])
    s["log_radii"][4] = math.log(3.0)  # covers every tile
    s["log_radii"][5] = math.log(1e-4)  # well under a pixel
    s["opacity_logits"][6:20] = 12.0  # opacity 1 - 6e-6: clamped to alpha_max
    s["means"][6:20, :2] *= 0.1  # overlapping saturated stack: early termination
    out = assert_forward_matches(s, torch.eye(4))
    assert out.silhouette.max() > 0.999  # termination reached somewhere


def test_forward_with_pose_and_no_features():
    s = random_scene(4, c=0)
    w2c = pose_matrix(torch.tensor([0.98, 0.1, -0.05, 0.12]), torch.tensor([0.1, -0.05, 0.2]))
    out = assert_forward_matches(s, w2c)
    assert out.features.shape == (K.height, K.width, 0)


def test_empty_map_and_everything_culled():
    empty = random_scene(0, n=0)
    out = assert_forward_matches(empty, torch.eye(4))
    assert torch.all(out.silhouette == 0) and torch.all(out.color == 0)
    behind = random_scene(0, n=10)
    behind["means"][:, 2] = -2.0
    out = assert_forward_matches(behind, torch.eye(4))
    assert torch.all(out.silhouette == 0)


def test_single_gaussian_is_analytic():
    # One Gaussian at the principal point: silhouette at its centre equals its opacity.
    s = {"means": torch.tensor([[0.0, 0.0, 2.0]]), "log_radii": torch.tensor([math.log(0.1)]),
         "opacity_logits": torch.tensor([0.0]), "colors": torch.tensor([[1.0, 0.5, 0.25]]), "features": torch.zeros(1, 0)}
    k = Intrinsics(50.0, 50.0, 16.0, 16.0, 33, 33)
    out = render(**s, w2c=torch.eye(4), intrinsics=k)
    assert out.silhouette[16, 16].item() == pytest.approx(0.5, abs=1e-6)
    assert out.depth[16, 16].item() == pytest.approx(1.0, abs=1e-6)  # 0.5 * 2 m
    # one screen std away (fx r / z = 2.5 px) alpha falls by exp(-1/2)
    off = 0.5 * math.exp(-0.5 * (2.0 / 2.5) ** 2)
    assert out.silhouette[16, 18].item() == pytest.approx(off, abs=1e-6)


# ------------------------------------------------------------------------------------ gradients
GRAD_SETTINGS = RenderSettings(min_alpha=1e-7)  # no visible alpha cut-off jumps under finite differences
PARAMS = ("means", "log_radii", "opacity_logits", "colors", "features", "quat", "trans")


def _loss_fn(seed: int, c: int):
    g = torch.Generator().manual_seed(100 + seed)
    wc = torch.randn(K.height, K.width, 3 + c, generator=g, dtype=torch.float64)
    wd = torch.randn(K.height, K.width, generator=g, dtype=torch.float64)
    wa = torch.randn(K.height, K.width, generator=g, dtype=torch.float64)

    def loss(out) -> torch.Tensor:
        img = torch.cat([out.color, out.features], dim=-1).double()
        return (img * wc).sum() + (out.depth.double() * wd).sum() + (out.silhouette.double() * wa).sum()

    return loss


def _evaluate(renderer, params: dict, loss, dtype, settings=GRAD_SETTINGS, grad=True):
    ps = {k: v.detach().to(dtype).requires_grad_(grad) for k, v in params.items()}
    w2c = pose_matrix(ps["quat"], ps["trans"])
    out = renderer(ps["means"], ps["log_radii"], ps["opacity_logits"], ps["colors"], ps["features"], w2c, K, settings)
    value = loss(out)
    if not grad:
        return value.item(), None
    value.backward()
    return value.item(), {k: (v.grad if v.grad is not None else torch.zeros_like(v)).double() for k, v in ps.items()}


def assert_gradients_match(got: dict, want: dict, rel: float) -> None:
    """Every input's gradient within ``rel`` of the largest entry of the reference's (float32
    kernels against a float64 reference); inputs with no entries (C = 0 features) are skipped."""
    for name in PARAMS:
        if want[name].numel() == 0:
            continue
        scale = want[name].abs().max().item() + 1e-12
        err = (got[name].double().cpu() - want[name]).abs().max().item()
        assert err <= rel * scale, f"d loss / d {name}: max error {err:.3g} vs scale {scale:.3g}"


def _params(seed: int, c: int = 2, n: int = 50) -> dict:
    p = random_scene(seed, n=n, c=c, spread=0.4)
    p["log_radii"] = p["log_radii"] + 0.5  # larger screen footprints: more pixels per Gaussian
    g = torch.Generator().manual_seed(200 + seed)
    p["quat"] = torch.tensor([1.0, 0.0, 0.0, 0.0]) + 0.05 * torch.randn(4, generator=g)
    p["trans"] = 0.05 * torch.randn(3, generator=g)
    return p


@pytest.mark.parametrize("seed, tile", [(0, None), (1, 16), (2, 8)])
def test_gradients_match_reference_autograd(seed, tile):
    params, loss = _params(seed), _loss_fn(seed, 2)
    _, g_warp = _evaluate(render, params, loss, torch.float32, settings=RenderSettings(min_alpha=1e-7, tile_size=tile))
    _, g_ref = _evaluate(render_reference, params, loss, torch.float64)
    assert_gradients_match(g_warp, g_ref, 1e-4)


@pytest.mark.parametrize("dilation", [0.3, 2.0])
def test_screen_dilation_forward_and_gradients_match_reference(dilation):
    """sigma = sqrt((f r / z)^2 + dilation): the kernels against the dense reference."""
    settings = RenderSettings(min_alpha=1e-7, screen_dilation=dilation)
    assert_forward_matches(random_scene(4), torch.eye(4), RenderSettings(screen_dilation=dilation))
    params, loss = _params(4), _loss_fn(4, 2)
    _, g_warp = _evaluate(render, params, loss, torch.float32, settings=settings)
    _, g_ref = _evaluate(render_reference, params, loss, torch.float64, settings=settings)
    _, g_plain = _evaluate(render_reference, params, loss, torch.float64)
    assert (g_ref["log_radii"] - g_plain["log_radii"]).abs().max() > 1e-3  # the dilation matters here
    assert_gradients_match(g_warp, g_ref, 1e-4)


@pytest.mark.parametrize("seed", [0, 1])
def test_gradients_match_finite_differences(seed):
    """Warp backward against central differences of the Warp forward, for every input.

    Float32 forward: eps = 1e-3 and a tolerance of 2 % of the gradient scale plus 2e-2 absolute
    (the float32 loss carries about 1e-4 rounding noise, divided by 2 eps).
    """
    params, loss = _params(seed), _loss_fn(seed, 2)
    _, g_warp = _evaluate(render, params, loss, torch.float32)
    rng = np.random.default_rng(seed)
    eps = 1e-3
    for name in PARAMS:
        flat = params[name].reshape(-1)
        grad = g_warp[name].reshape(-1)
        # the entries with the largest gradients plus a few random ones
        idx = set(torch.topk(grad.abs(), k=min(4, flat.numel())).indices.tolist())
        idx |= set(rng.choice(flat.numel(), size=min(3, flat.numel()), replace=False).tolist())
        for i in sorted(idx):
            plus, minus = {k: v.clone() for k, v in params.items()}, {k: v.clone() for k, v in params.items()}
            plus[name].reshape(-1)[i] += eps
            minus[name].reshape(-1)[i] -= eps
            lp, _ = _evaluate(render, plus, loss, torch.float32, grad=False)
            lm, _ = _evaluate(render, minus, loss, torch.float32, grad=False)
            fd = (lp - lm) / (2 * eps)
            tol = 0.02 * grad.abs().max().item() + 2e-2
            assert abs(fd - grad[i].item()) <= tol, f"{name}[{i}]: finite difference {fd:.5g} vs backward {grad[i].item():.5g}"


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available() or not wp.is_cuda_available(), reason="no CUDA device"))])
def test_pose_only_gradient_matches_full_backward(device):
    """Tracking's path (map detached: the backward skips appearance gradients) gives the same
    pose gradient as the full backward."""
    params, loss = _params(3), _loss_fn(3, 2)

    def pose_grad(map_grad: bool):
        ps = {k: v.detach().to(device).requires_grad_(map_grad or k in ("quat", "trans")) for k, v in params.items()}
        w2c = pose_matrix(ps["quat"], ps["trans"])
        out = render(ps["means"], ps["log_radii"], ps["opacity_logits"], ps["colors"], ps["features"], w2c, K, GRAD_SETTINGS)
        loss(type(out)(*[x.cpu() for x in (out.color, out.depth, out.silhouette, out.features, out.depth_sq)])).backward()
        return torch.cat([ps["quat"].grad, ps["trans"].grad]).cpu()

    full, pose_only = pose_grad(True), pose_grad(False)
    assert full.abs().max() > 0
    assert torch.allclose(pose_only, full, rtol=1e-5, atol=1e-6 * full.abs().max().item())


@pytest.mark.skipif(not torch.cuda.is_available() or not wp.is_cuda_available(), reason="no CUDA device")
@pytest.mark.parametrize("staged", [True, False])
def test_cuda_pose_only_gradient_in_a_crowded_scene(staged):
    """The pose-only backward on CUDA where a tile lists more Gaussians than one shared-memory
    batch holds (2000 on 3 x 3 tiles, some pixels terminating early), staged and per pixel:
    the same pose gradient as the full backward, and as the float64 reference."""
    params = random_scene(21, n=2000, c=0, spread=0.5)
    g = torch.Generator().manual_seed(5)
    params["quat"] = torch.tensor([1.0, 0.0, 0.0, 0.0]) + 0.05 * torch.randn(4, generator=g)
    params["trans"] = 0.05 * torch.randn(3, generator=g)
    loss = _loss_fn(21, 0)
    settings = RenderSettings(staged=staged, screen_dilation=0.3)

    def pose_grad(map_grad: bool, renderer=render, dtype=torch.float32, device="cuda"):
        ps = {k: v.detach().to(device, dtype).requires_grad_(map_grad or k in ("quat", "trans")) for k, v in params.items()}
        w2c = pose_matrix(ps["quat"], ps["trans"])
        out = renderer(ps["means"], ps["log_radii"], ps["opacity_logits"], ps["colors"], ps["features"], w2c, K, settings)
        loss(type(out)(*[x.cpu() for x in (out.color, out.depth, out.silhouette, out.features, out.depth_sq)])).backward()
        return torch.cat([ps["quat"].grad, ps["trans"].grad]).double().cpu()

    reference = pose_grad(False, render_reference, torch.float64, "cpu")
    full, pose_only = pose_grad(True), pose_grad(False)
    scale = reference.abs().max().item()
    assert scale > 0
    assert (pose_only - full).abs().max().item() <= 1e-4 * scale
    assert (pose_only - reference).abs().max().item() <= 1e-3 * scale


def test_gradients_with_saturated_and_terminated_pixels():
    params = _params(5, c=0)
    params["opacity_logits"][:25] = 8.0  # many near-opaque Gaussians: clamp and early termination
    params["means"][:25, :2] *= 0.2
    loss = _loss_fn(5, 0)
    _, g_warp = _evaluate(render, params, loss, torch.float32)
    _, g_ref = _evaluate(render_reference, params, loss, torch.float64)
    assert_gradients_match(g_warp, g_ref, 2e-4)  # C = 0: the feature gradient has no entries


def test_tape_front_matches_torch_front():
    """A Warp-native caller gets the same gradients through wp.Tape as torch autograd gives."""
    s = random_scene(7, n=40, c=1)
    vec = value_vector(4)
    arrays = {
        "means": wp.array(s["means"].numpy(), dtype=wp.vec3, requires_grad=True),
        "log_radii": wp.array(s["log_radii"].numpy(), dtype=float, requires_grad=True),
        "opacity_logits": wp.array(s["opacity_logits"].numpy(), dtype=float, requires_grad=True),
        "values": wp.array(torch.cat([s["colors"], s["features"]], 1).numpy(), dtype=vec, requires_grad=True),
        "w2c": wp.array(np.eye(4, dtype=np.float32).reshape(1, 4, 4), dtype=wp.mat44, requires_grad=True),
    }
    weights = torch.randn(K.height * K.width, generator=torch.Generator().manual_seed(1))
    w_wp = wp.array(weights.numpy(), dtype=float)
    loss = wp.zeros(1, dtype=float, requires_grad=True)
    tape = wp.Tape()
    with tape:
        out = rasterize_warp(*arrays.values(), intrinsics=K, tape=tape)
        wp.launch(_weighted_sum, dim=K.width * K.height, inputs=[out["depth"], out["alpha"], out["values"], w_wp], outputs=[loss])
    tape.backward(loss)

    ts = {k: v.clone().requires_grad_(True) for k, v in s.items()}
    w2c = torch.eye(4, requires_grad=True)
    o = render(**ts, w2c=w2c, intrinsics=K)
    w = weights.reshape(K.height, K.width)
    value = (w * o.depth).sum() + (w * o.silhouette).sum() + (w * o.features[..., 0]).sum()
    value.backward()
    assert loss.numpy()[0] == pytest.approx(value.item(), rel=1e-5)
    np.testing.assert_allclose(arrays["means"].grad.numpy(), ts["means"].grad.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(arrays["log_radii"].grad.numpy(), ts["log_radii"].grad.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(arrays["opacity_logits"].grad.numpy(), ts["opacity_logits"].grad.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(arrays["values"].grad.numpy()[:, 3], ts["features"].grad.numpy()[:, 0], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(arrays["w2c"].grad.numpy()[0], w2c.grad.numpy(), rtol=1e-4, atol=1e-4)
    assert np.abs(arrays["means"].grad.numpy()).max() > 0


@wp.kernel
def _weighted_sum(depth: wp.array(dtype=float), alpha: wp.array(dtype=float), values: wp.array(dtype=wp.types.vector(length=4, dtype=float)),
                  w: wp.array(dtype=float), out: wp.array(dtype=float)):
    i = wp.tid()
    wp.atomic_add(out, 0, w[i] * (depth[i] + alpha[i] + values[i][3]))


# ------------------------------------------------------------------------------------ staged kernels
@pytest.fixture
def cpu_blocks():
    """Warp's (experimental) CPU thread blocks, under which the staged kernels, CUDA's default,
    run on the CPU too: the machines without a GPU check their shared-memory batches here."""
    if not hasattr(wp.config, "enable_cpu_blocks"):
        pytest.skip("this Warp has no CPU thread blocks")
    before = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = True
    yield
    wp.config.enable_cpu_blocks = before


@pytest.mark.parametrize("tile", [8, 16])
def test_staged_kernels_match_reference(cpu_blocks, tile):
    """Shared-memory batches of tile^2 Gaussians: 300 Gaussians span several batches per tile;
    the saturated stack ends whole blocks early; gradients against the float64 reference."""
    staged = RenderSettings(tile_size=tile, staged=True)
    assert_forward_matches(random_scene(0, n=300), torch.eye(4), staged)
    s = random_scene(3, n=120)
    s["opacity_logits"][:60] = 12.0
    s["means"][:60, :2] *= 0.1
    out = assert_forward_matches(s, torch.eye(4), staged)
    assert out.silhouette.max() > 0.999
    for seed in (0, 5):
        params, loss = _params(seed), _loss_fn(seed, 2)
        if seed == 5:  # clamped alphas and terminated pixels in the backward
            params["opacity_logits"][:25] = 8.0
            params["means"][:25, :2] *= 0.2
        settings = RenderSettings(min_alpha=1e-7, tile_size=tile, staged=True)
        _, g_warp = _evaluate(render, params, loss, torch.float32, settings=settings)
        _, g_ref = _evaluate(render_reference, params, loss, torch.float64)
        assert_gradients_match(g_warp, g_ref, 2e-4)


def test_staged_kernels_on_cpu_need_cpu_blocks():
    if getattr(wp.config, "enable_cpu_blocks", False):
        pytest.skip("CPU thread blocks are on in this process")
    with pytest.raises(ValueError, match="enable_cpu_blocks"):
        render(**_good(), settings=RenderSettings(staged=True))
    assert RenderSettings().staged_for("cpu") is False and RenderSettings().staged_for("cuda:0") is True


# ------------------------------------------------------------------------------------ bad input
def _good():
    return dict(random_scene(0, n=5), w2c=torch.eye(4), intrinsics=K)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda a: a.update(means=torch.zeros(5, 2)), "means must have shape"),
        (lambda a: a.update(log_radii=torch.zeros(4)), "log_radii must have shape"),
        (lambda a: a.update(colors=torch.zeros(5, 3, dtype=torch.float64)), "colors is torch.float64 but means is torch.float32"),
        (lambda a: a.update(features=torch.zeros(5, 2, dtype=torch.float16)), "features must be float32 .or float64"),
        (lambda a: a.update(features=torch.zeros(4, 2)), "features must have shape"),
        (lambda a: a["means"].__setitem__((0, 0), float("nan")), "non-finite values .* means"),
        (lambda a: a["opacity_logits"].__setitem__(0, float("inf")), "non-finite values .* opacity_logits"),
        (lambda a: a.update(w2c=torch.eye(4) * 2), "not a rigid transform"),
        (lambda a: a.update(w2c=torch.eye(3)), "w2c must have shape"),
        (lambda a: a["w2c"].__setitem__((3, 0), 1.0), "last row"),
        (lambda a: a.update(intrinsics=(40, 40, 20, 20, 48, 36)), "Intrinsics"),
        (lambda a: a.update(means=a["means"].numpy()), "must be a torch.Tensor"),
    ],
)
def test_bad_input_raises_value_error(change, message):
    args = _good()
    change(args)
    with pytest.raises(ValueError, match=message):
        render(**args)


def test_cuda_tile_must_fill_whole_warps():
    with pytest.raises(ValueError, match="whole warps"):
        RenderSettings(tile_size=4).tile_for("cuda:0")
    assert RenderSettings(tile_size=8).tile_for("cuda:0") == 8
    assert RenderSettings(tile_size=4).tile_for("cpu") == 4


@pytest.mark.parametrize("bad", [dict(fx=-1.0), dict(width=0), dict(cy=float("nan")), dict(height=2.5)])
def test_bad_camera_raises(bad):
    kw = dict(fx=40.0, fy=40.0, cx=20.0, cy=20.0, width=40, height=40)
    kw.update(bad)
    with pytest.raises(ValueError, match="Intrinsics"):
        Intrinsics(**kw)


# ------------------------------------------------------------------------------------ devices
@pytest.mark.skipif(not torch.cuda.is_available() or not wp.is_cuda_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    s = random_scene(9)
    cpu = render(**s, w2c=torch.eye(4), intrinsics=K)
    gpu = render(**{k: v.cuda() for k, v in s.items()}, w2c=torch.eye(4).cuda(), intrinsics=K)
    for name in FIELDS:
        assert torch.allclose(getattr(cpu, name), getattr(gpu, name).cpu(), atol=1e-5), name


@pytest.mark.skipif(not torch.cuda.is_available() or not wp.is_cuda_available(), reason="no CUDA device")
@pytest.mark.parametrize("channels, n", [(0, 50), (2, 50), (0, 1500)])
def test_cuda_staged_matches_per_pixel(channels, n):
    """CUDA's two kernel forms (shared-memory batches, the default, and per pixel) agree; with
    colour alone the staged warps skip the Gaussians that reach none of their pixels (1500
    Gaussians: several batches a tile, pixels that terminate)."""
    params, loss = _params(6, c=channels, n=n), _loss_fn(6, channels)
    params = {k: v.cuda() for k, v in params.items()}
    results = {}
    for staged in (True, False):
        settings = RenderSettings(min_alpha=1e-7, staged=staged)
        ps = {k: v.detach().clone().requires_grad_(True) for k, v in params.items()}
        w2c = pose_matrix(ps["quat"], ps["trans"])
        out = render(ps["means"], ps["log_radii"], ps["opacity_logits"], ps["colors"], ps["features"], w2c, K, settings)
        cpu_out = type(out)(*[x.cpu() for x in (out.color, out.depth, out.silhouette, out.features, out.depth_sq)])
        loss(cpu_out).backward()
        results[staged] = (cpu_out, {k: (v.grad if v.grad is not None else torch.zeros_like(v)).cpu() for k, v in ps.items()})
    for name in FIELDS:
        assert torch.allclose(getattr(results[True][0], name), getattr(results[False][0], name), atol=1e-5), name
    for name in PARAMS:
        a, b = results[True][1][name], results[False][1][name]
        if b.numel():  # no feature channels: an empty gradient
            assert (a - b).abs().max() <= 1e-4 * (b.abs().max() + 1e-12), name


@pytest.mark.skipif(not torch.cuda.is_available() or not wp.is_cuda_available(), reason="no CUDA device")
@pytest.mark.parametrize("direct_lanes", [8, 0, 32])
@pytest.mark.parametrize("seed, channels", [(0, 2), (1, 2), (0, 0), (1, 0)])
def test_cuda_gradients_match_reference(seed, channels, direct_lanes):
    """CUDA's backward against the float64 reference: with 2 feature channels (a width-16
    reduce-scatter of the per-Gaussian sums) and colour alone (one scale: width 8 with the
    opacity, the warps skipping what misses their pixels: mapping's iterations); Gaussians that
    few lanes use added by those lanes (4, the default), never (0) or always (32)."""
    params, loss = _params(seed, c=channels), _loss_fn(seed, channels)
    _, g_ref = _evaluate(render_reference, params, loss, torch.float64)

    ps = {k: v.detach().cuda().requires_grad_(True) for k, v in params.items()}
    w2c = pose_matrix(ps["quat"], ps["trans"])
    settings = dataclasses.replace(GRAD_SETTINGS, direct_lanes=direct_lanes)
    out = render(ps["means"], ps["log_radii"], ps["opacity_logits"], ps["colors"], ps["features"], w2c, K, settings)
    cpu_out = type(out)(*[x.cpu() for x in (out.color, out.depth, out.silhouette, out.features, out.depth_sq)])
    value = loss(cpu_out)
    value.backward()
    assert_gradients_match({name: ps[name].grad for name in PARAMS}, g_ref, 2e-4)


# ------------------------------------------------------------------------------------ budgets
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available() or not wp.is_cuda_available(), reason="no CUDA device"))]


def _render_with_grads(scene: dict, w2c: torch.Tensor, budget=None):
    ps = {k: v.detach().clone().requires_grad_(True) for k, v in scene.items()}
    out = render(**ps, w2c=w2c, intrinsics=K, settings=RenderSettings(), budget=budget)
    (out.color.sum() + out.depth.sum() + 0.5 * out.silhouette.sum() + out.features.sum()).backward()
    return out, {k: v.grad for k, v in ps.items()}


@pytest.mark.parametrize("reuse_buffers", [False, True])
@pytest.mark.parametrize("device", DEVICES)
def test_budget_render_equals_exact_render(device, reuse_buffers):
    """Renders sized by a budget (no host sync, padded sort), with or without shared buffers,
    equal exactly sized ones: outputs bit for bit, gradients too on the CPU (on CUDA the order
    of the backward's atomic additions varies from run to run, so there they agree to rounding)."""
    scene = {k: v.to(device) for k, v in random_scene(11).items()}
    w2c = torch.eye(4, device=device)
    exact, g_exact = _render_with_grads(scene, w2c)
    budget = IntersectionBudget(headroom=3.0, reuse_buffers=reuse_buffers)  # most of the sort is padding
    budget.begin()
    pointers = []
    for _ in range(2):  # the first render calibrates, the second uses the capacity
        out, g = _render_with_grads(scene, w2c, budget)
        pointers.append(out.depth.data_ptr())
        for name in FIELDS:
            assert torch.equal(getattr(out, name), getattr(exact, name)), name
        for name in g:
            if device == "cpu":
                assert torch.equal(g[name], g_exact[name]), name
            else:
                assert torch.allclose(g[name], g_exact[name], rtol=1e-5, atol=1e-6 * g_exact[name].abs().max().item()), name
    assert budget.end()
    if reuse_buffers:  # the second render wrote into the first one's arrays
        assert pointers[0] == pointers[1] and budget.buffers


@pytest.mark.parametrize("device", DEVICES)
def test_budget_overflow_is_detected_and_grown(device):
    scene = {k: v.to(device) for k, v in random_scene(12, n=200).items()}
    few = {k: v[:10] for k, v in scene.items()}
    w2c = torch.eye(4, device=device)
    exact = render(**scene, w2c=w2c, intrinsics=K)
    budget = IntersectionBudget()
    budget.begin()
    render(**few, w2c=w2c, intrinsics=K, budget=budget)  # calibrates on 10 Gaussians
    small = budget.capacity
    short = render(**scene, w2c=w2c, intrinsics=K, budget=budget)  # 200 do not fit
    assert not torch.equal(short.silhouette, exact.silhouette)  # it dropped intersections...
    assert not budget.end()  # ...and the budget says so
    assert budget.capacity > small
    budget.begin()
    redone = render(**scene, w2c=w2c, intrinsics=K, budget=budget)
    assert budget.end()
    assert torch.equal(redone.silhouette, exact.silhouette) and torch.equal(redone.color, exact.color)


@pytest.mark.parametrize("device", DEVICES)
def test_a_companion_budgets_overflow_fails_its_parent(device):
    """A second render size in one series (mapping's semantic pass at the front end's resolution)
    has a budget of its own; the parent's end() reports its overflow, and both are begun together."""
    scene = {k: v.to(device) for k, v in random_scene(12, n=200).items()}
    few = {k: v[:10] for k, v in scene.items()}
    w2c = torch.eye(4, device=device)
    half = K.scaled(K.width // 2, K.height // 2)
    parent = IntersectionBudget(reuse_buffers=True)
    child = parent.companion("semantic")
    assert parent.companion("semantic") is child and child.buffers is not None and child.buffers is not parent.buffers
    parent.begin()
    render(**scene, w2c=w2c, intrinsics=K, budget=parent)  # the parent fits (it calibrates on all 200)
    render(**few, w2c=w2c, intrinsics=half, budget=child)  # the child calibrates on 10...
    small = child.capacity
    render(**scene, w2c=w2c, intrinsics=half, budget=child)  # ...and then overflows
    assert not parent.end()
    assert child.capacity > small
    parent.begin()  # begins the child too: it fits now
    render(**scene, w2c=w2c, intrinsics=K, budget=parent)
    render(**scene, w2c=w2c, intrinsics=half, budget=child)
    assert parent.end()


def test_budget_rejects_headroom_below_one():
    with pytest.raises(ValueError, match="headroom"):
        IntersectionBudget(headroom=0.5)
    for refit in (0.9, 2.5):
        with pytest.raises(ValueError, match="refit"):
            IntersectionBudget(headroom=2.0, refit=refit)


def test_budget_refit_re_sizes_only_past_its_margin():
    """A calibrating render keeps the capacity while the count is within refit x of it (a kept
    graph's buffers stay), and sizes it to headroom x the count once the count outgrows that."""
    scene = random_scene(12, n=200)
    w2c = torch.eye(4)

    def capacities(refit):
        budget, seen = IntersectionBudget(headroom=1.5, refit=refit), []
        for n in (100, 110, 200):  # 110 meet a few more intersections than 100, 200 many more
            budget.begin()
            render(**{k: v[:n] for k, v in scene.items()}, w2c=w2c, intrinsics=K, budget=budget)
            assert budget.end()
            seen.append(budget.capacity)
        return seen

    every_growth = capacities(refit=1.5)  # the default: sized again whenever the count grew
    assert every_growth[0] < every_growth[1] < every_growth[2]
    margin = capacities(refit=1.1)
    assert margin[0] == every_growth[0] and margin[1] == margin[0]  # within 1.5 / 1.1 of the first count
    assert margin[2] == every_growth[2]


def test_non_finite_gaussians_are_culled_not_binned():
    """A NaN mean or radius (a diverging optimisation) must not corrupt the binning: the
    Gaussian is culled and the others render as without it."""
    s = random_scene(13, n=30)
    settings = RenderSettings(check_inputs=False)  # the loops skip the finiteness check
    clean = render(**{k: v[1:] for k, v in s.items()}, w2c=torch.eye(4), intrinsics=K, settings=settings)
    for field, value in (("means", float("nan")), ("log_radii", float("nan")), ("log_radii", float("inf"))):
        bad = {k: v.clone() for k, v in s.items()}
        bad[field][0] = value
        out = render(**bad, w2c=torch.eye(4), intrinsics=K, settings=settings)
        assert torch.allclose(out.color, clean.color, atol=1e-6), field


# ------------------------------------------------------------------------------------ binning
def _bin(scene: dict, intrinsics: Intrinsics, settings: RenderSettings):
    """The render's binning state (raster_forward with Warp arrays), on the CPU."""
    from stamics_warp.render import raster_forward

    values = torch.cat([scene["colors"], scene["features"]], dim=1).contiguous()
    with wp.ScopedDevice("cpu"):
        return raster_forward(
            wp.from_torch(scene["means"].contiguous(), dtype=wp.vec3), wp.from_torch(scene["log_radii"].contiguous()),
            wp.from_torch(scene["opacity_logits"].contiguous()), wp.from_torch(values, dtype=value_vector(values.shape[1])),
            wp.from_torch(torch.eye(4).reshape(1, 4, 4).contiguous(), dtype=wp.mat44), intrinsics, settings)


def test_binning_skips_a_tile_the_footprint_only_grazes():
    """A Gaussian near the corner of four 16x16 tiles whose bounding square reaches all four but
    whose alpha reaches min_alpha on three: it is binned to those three."""
    cam = Intrinsics(fx=100.0, fy=100.0, cx=0.0, cy=0.0, width=32, height=32)
    settings = RenderSettings(tile_size=16)
    z, o = 2.0, 0.9
    extent = math.sqrt(2 * math.log(o * 255))  # 3.29 std: alpha below 1/255 beyond
    # centre at pixel (13.5, 13.5), std 1 px: the diagonal tile's nearest pixel (16, 16) lies 3.54 std away
    scene = {"means": torch.tensor([[13.5 * z / 100, 13.5 * z / 100, z]]), "log_radii": torch.tensor([math.log(z / 100)]),
             "opacity_logits": torch.tensor([math.log(o / (1 - o))]), "colors": torch.ones(1, 3),
             "features": torch.zeros(1, 0)}
    assert 13.5 + extent > 16 and math.hypot(2.5, 2.5) > extent
    st = _bin(scene, cam, settings)
    assert st.tile_rect.numpy()[0].tolist() == [0, 0, 2, 2] and st.tile_count.numpy()[0] == 3
    starts, ends = st.tile_start.numpy(), st.tile_end.numpy()
    assert (ends - starts).tolist() == [1, 1, 1, 0]  # tiles 0, 1, 2 hold it; tile 3 (the diagonal) does not
    out = render(**scene, w2c=torch.eye(4), intrinsics=cam, settings=settings)
    assert float(out.silhouette[16:, 16:].max()) == 0.0 and float(out.silhouette[:16, 16:].max()) > 0.0


@pytest.mark.parametrize("tile", [4, 16])
def test_every_binned_tile_has_a_pixel_the_gaussian_reaches(tile):
    """No Gaussian-tile pair is emitted where the Gaussian stays below min_alpha at every pixel
    centre of the tile (the pairs the raster kernels would test and skip), and the render still
    matches the reference."""
    scene = random_scene(21, n=200, c=0)
    settings = RenderSettings(tile_size=tile)
    st = _bin(scene, K, settings)
    m = int(st.tile_count.numpy().sum())
    ids = st.sorted_ids.numpy()[:m]
    keys_tile = np.repeat(np.arange(st.tiles_x * st.tiles_y), st.tile_end.numpy() - st.tile_start.numpy())
    assert len(keys_tile) == m
    xy, inv_sigma, opacity = st.xy.numpy()[ids], st.inv_sigma.numpy()[ids], st.opacity.numpy()[ids]
    ty, tx = np.divmod(keys_tile, st.tiles_x)
    best = np.full(m, np.inf)
    for oy in range(tile):
        for ox in range(tile):
            d2 = ((tx * tile + ox - xy[:, 0]) * inv_sigma[:, 0]) ** 2 + ((ty * tile + oy - xy[:, 1]) * inv_sigma[:, 1]) ** 2
            best = np.minimum(best, d2)
    alpha = opacity * np.exp(-0.5 * best)
    assert alpha.min() >= settings.min_alpha * (1 - 1e-3)
    assert_forward_matches(scene, torch.eye(4), settings)


# ------------------------------------------------------------------------------------ feature channels
@pytest.mark.parametrize("device", DEVICES)
def test_feature_loss_kept_off_the_geometry(device):
    """With feature_geometry_grad=False a loss on the feature channels reaches the channels only:
    the geometry's gradients are those of the same loss without its feature term, the channels'
    those of the full loss."""
    scene = {k: v.to(device) for k, v in random_scene(5, c=16).items()}
    w2c = torch.eye(4, device=device)
    weights = torch.randn(K.height, K.width, 16, generator=torch.Generator().manual_seed(1)).to(device)

    def grads(settings: RenderSettings, with_features: bool) -> dict[str, torch.Tensor]:
        ps = {k: v.detach().clone().requires_grad_(True) for k, v in scene.items()}
        out = render(**ps, w2c=w2c, intrinsics=K, settings=settings)
        loss = out.color.sum() + out.depth.sum() + 0.5 * out.silhouette.sum()
        if with_features:
            loss = loss + (weights * out.features).sum()
        loss.backward()
        return {k: v.grad for k, v in ps.items()}

    full, no_features = grads(RenderSettings(), True), grads(RenderSettings(), False)
    kept_off = grads(RenderSettings(feature_geometry_grad=False), True)
    for name in ("means", "log_radii", "opacity_logits"):
        torch.testing.assert_close(kept_off[name], no_features[name], rtol=1e-4, atol=1e-6)
        assert not torch.allclose(full[name], no_features[name], rtol=1e-3, atol=1e-5), name  # the term does move them
    torch.testing.assert_close(kept_off["features"], full["features"], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(kept_off["colors"], full["colors"], rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("device", DEVICES)
def test_feature_loss_moves_the_pose_in_tracking(device):
    """Tracking's semantic term (the map fixed, a loss on the feature channels alone) moves the
    pose whatever feature_geometry_grad says (it concerns the Gaussians): the pose-only backward
    gives the float64 reference's gradient either way."""
    scene = random_scene(5, c=16)
    weights = torch.randn(K.height, K.width, 16, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    quat, trans = torch.tensor([0.99, 0.04, -0.03, 0.02]), torch.tensor([0.02, -0.03, 0.05])

    def pose_grad(settings: RenderSettings, renderer=render, dtype=torch.float32, dev=device) -> torch.Tensor:
        q, t = (x.to(dev, dtype).clone().requires_grad_(True) for x in (quat, trans))
        out = renderer(**{k: v.to(dev, dtype) for k, v in scene.items()}, w2c=pose_matrix(q, t), intrinsics=K,
                       settings=settings)
        (weights.to(dev) * out.features.double()).sum().backward()
        return torch.cat([q.grad, t.grad]).double().cpu()

    want = pose_grad(RenderSettings(), render_reference, torch.float64, "cpu")
    assert want.abs().max() > 1e-3
    for settings in (RenderSettings(), RenderSettings(feature_geometry_grad=False)):
        got = pose_grad(settings)
        assert (got - want).abs().max() <= 1e-4 * want.abs().max(), settings.feature_geometry_grad


def test_sixteen_feature_channels_match_the_reference():
    """The SLAM's channel width (16, a 19-float value vector) renders like the float64 reference."""
    assert_forward_matches(random_scene(7, c=16), torch.eye(4))


# ------------------------------------------------------------------------------ CPU threads
@pytest.mark.parametrize("map_grad", [True, False])  # mapping's backward, and tracking's (pose only)
def test_cpu_threads_render_like_one_thread(map_grad):
    """A CPU render split among threads: the same pixels exactly, the same gradients up to the
    order of their sums (the pose-only backward's bit for bit), and the same bits again for the
    same thread count."""
    params, loss = _params(6), _loss_fn(6, 2)

    def run(threads: int, budget: IntersectionBudget | None = None):
        ps = {k: v.detach().clone().requires_grad_(map_grad or k in ("quat", "trans")) for k, v in params.items()}
        out = render(ps["means"], ps["log_radii"], ps["opacity_logits"], ps["colors"], ps["features"],
                     pose_matrix(ps["quat"], ps["trans"]), K, RenderSettings(min_alpha=1e-7, cpu_threads=threads),
                     budget)
        loss(out).backward()
        return out, {k: v.grad for k, v in ps.items() if v.grad is not None}

    assert RenderSettings().tile_for("cpu") == 4 and (K.width // 4) * (K.height // 4) > 8 * 4  # runs for every thread
    (one, g_one), (three, g_three), (eight, g_eight) = run(1), run(3), run(8)
    # the SLAM loops' way: a budget whose renders share their arrays, the helpers' gradients included
    budget = IntersectionBudget(reuse_buffers=True)
    budget.begin()
    run(3, budget)
    again, g_again = run(3, budget)  # into the first one's arrays, cleared
    assert budget.end()
    # mapping's helpers accumulate into arrays of their own; the pose-only backward's threads
    # add to their tiles' rows, disjoint, and need none
    assert any(".thread2" in name for name in budget.buffers) == map_grad
    assert set(g_one) == ({"means", "log_radii", "opacity_logits", "colors", "features", "quat", "trans"}
                          if map_grad else {"quat", "trans"})
    for name in FIELDS:
        for out in (three, eight):
            assert torch.equal(getattr(out, name), getattr(one, name)), name
    for name, want in g_one.items():
        assert want.abs().max() > 0, name
        for got in (g_three, g_eight):
            if map_grad:
                torch.testing.assert_close(got[name], want, rtol=1e-5, atol=1e-6 * want.abs().max().item())
            else:  # per-tile rows summed in one order whatever the thread count: the same bits
                assert torch.equal(got[name], want), name
        assert torch.equal(g_again[name], g_three[name]), name


@pytest.mark.parametrize("bad", [-1, 33, 2.0, None])
def test_direct_lanes_must_be_an_integer_from_0_to_32(bad):
    with pytest.raises(ValueError, match="direct_lanes"):
        RenderSettings(direct_lanes=bad)


def test_direct_lanes_choose_the_backward_build():
    from stamics_warp.kernels.rasterize import make_rasterize_kernels  # noqa: PLC0415

    bwd4 = make_rasterize_kernels(3, 16, True, one_scale=True)[2]  # built, not compiled
    assert bwd4 is make_rasterize_kernels(3, 16, True, one_scale=True, direct_lanes=RenderSettings().direct_lanes)[2]
    assert make_rasterize_kernels(3, 16, True, one_scale=True, direct_lanes=0)[2] is not bwd4


@pytest.mark.parametrize("bad", [0, -2, 1.5])
def test_cpu_threads_must_be_a_positive_integer(bad):
    with pytest.raises(ValueError, match="cpu_threads"):
        RenderSettings(cpu_threads=bad)


def test_cpu_threads_default_to_the_usable_cores():
    from stamics_warp.render import usable_cores  # noqa: PLC0415

    assert RenderSettings().threads_for("cpu") == usable_cores() >= 1
    assert RenderSettings(cpu_threads=5).threads_for("cpu") == 5
    assert RenderSettings(cpu_threads=5).threads_for("cuda:0") == 1
