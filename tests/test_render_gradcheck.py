"""The rasterizer under ``torch.autograd.gradcheck``, and the edges of its input.

- the kernels' float64 build against the dense float64 reference and under gradcheck, for every
  input render() differentiates: means, log radii, opacity logits, colours, feature channels and
  the pose (quaternion + translation through ``pose_matrix``, and the 4x4 matrix itself), also
  through the pose-only backward that tracking runs (the map fixed);
- ``retain_graph`` (backward twice gives the same gradients) and no double backward (a clear
  error, also from ``gradgradcheck``);
- mixed precisions are refused;
- empty scenes of any tensor layout render the background with zero gradients;
- far depths (4 km to 10^6 km) sort behind the near ones, once in each of their tiles: the depth
  code saturates (from 2^24 m) instead of carrying into the key's tile bits.

The scenes are tiny (16x12 pixels, 4x3 tiles of 4 px, four Gaussians), and the tests share as
few kernel builds as they can (float64: the 5-channel per-pixel kernels at the CPU's tile of 4,
and the staged ones for their own check): Warp compiles each new build, seconds on a CPU.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp

from stamics_warp.camera import Intrinsics, pose_matrix
from stamics_warp.kernels.rasterize import value_vector
from stamics_warp.render import IntersectionBudget, RenderSettings, raster_forward, rasterize_warp, render
from stamics_warp.render_reference import render_reference

K = Intrinsics(fx=20.0, fy=21.0, cx=7.3, cy=5.6, width=16, height=12)  # 4x3 tiles of 4 px on the CPU
F64 = torch.float64
SCENE_INPUTS = ("means", "log_radii", "opacity_logits", "colors", "features")
OUTPUTS = ("color", "depth", "silhouette", "features")  # depth_sq is forward only


def gradcheck_scene(dtype=F64) -> dict[str, torch.Tensor]:
    """Four Gaussians overlapping at distinct depths (occlusion: each one's gradient depends on
    those in front and behind), one reaching past the image border, footprints over several tiles;
    opacities 0.35-0.85 (no pixel saturates or terminates) and a pose near the identity. The
    render is piecewise smooth (the min_alpha cut-off and the tile culling are steps); at these
    values no pixel lies within a finite-difference step of a step."""
    g = torch.Generator().manual_seed(3)
    s = {
        "means": torch.tensor([[0.00, 0.00, 2.0], [0.25, 0.10, 2.4], [-0.30, -0.15, 2.9], [0.80, 0.55, 2.2]]),
        "log_radii": torch.log(torch.tensor([0.22, 0.30, 0.38, 0.25])),
        "opacity_logits": torch.tensor([0.4, -0.6, 1.7, 0.0]),
        "colors": torch.rand(4, 3, generator=g),
        "features": torch.randn(4, 2, generator=g),
        "quat": torch.tensor([0.995, 0.03, -0.05, 0.02]),
        "trans": torch.tensor([0.03, -0.02, 0.05]),
    }
    return {k: v.to(dtype) for k, v in s.items()}


def _render(p: dict, settings: RenderSettings = RenderSettings(), renderer=render, **kw):
    w2c = p["w2c"] if "w2c" in p else pose_matrix(p["quat"], p["trans"])
    return renderer(p["means"], p["log_radii"], p["opacity_logits"], p["colors"], p["features"], w2c, K, settings, **kw)


def _outputs_of(names: tuple[str, ...], base: dict, settings: RenderSettings = RenderSettings()):
    """The function gradcheck differentiates: ``names``' tensors in, every differentiable output out."""

    def fn(*xs):
        out = _render({**base, **dict(zip(names, xs))}, settings)
        return tuple(getattr(out, name) for name in OUTPUTS)

    return fn


def _grads(out, p: dict, names: tuple[str, ...], seed: int = 0, **kw) -> tuple[torch.Tensor, ...]:
    """Gradients of a random linear loss on every differentiable output."""
    g = torch.Generator().manual_seed(seed)
    loss = sum((torch.randn(getattr(out, n).shape, generator=g, dtype=F64) * getattr(out, n)).sum() for n in OUTPUTS)
    return torch.autograd.grad(loss, [p[n] for n in names], **kw)


# ------------------------------------------------------------------------------------ float64 build
def test_float64_render_matches_the_float64_reference():
    """float64 kernels: outputs and every input's gradient equal the dense float64 reference to
    float64 rounding (a float32 step anywhere inside would show as ~1e-7)."""
    names = (*SCENE_INPUTS, "quat", "trans")
    p = {k: v.clone().requires_grad_(True) for k, v in gradcheck_scene().items()}
    q = {k: v.clone().requires_grad_(True) for k, v in gradcheck_scene().items()}
    out, ref = _render(p), _render(q, renderer=render_reference)
    for name in (*OUTPUTS, "depth_sq"):
        got, want = getattr(out, name), getattr(ref, name)
        assert got.dtype == F64
        assert (got - want).abs().max().item() < 1e-12, name
    assert ref.silhouette.max() > 0.5 and (ref.silhouette > 1e-3).float().mean() > 0.5  # a scene, not a few specks
    for name, got, want in zip(names, _grads(out, p, names), _grads(ref, q, names)):
        assert got.dtype == F64
        scale = want.abs().max().item()
        assert scale > 0 and (got - want).abs().max().item() <= 1e-10 * scale, name


def test_tape_front_runs_float64_too():
    """rasterize_warp (the wp.Tape front) takes float64 Warp arrays and runs the same float64
    kernels: outputs and the means' gradient equal the torch front's bit for bit."""
    s = gradcheck_scene()
    w2c = pose_matrix(s["quat"], s["trans"])
    values = torch.cat([s["colors"], s["features"]], 1)
    means = wp.array(s["means"].numpy(), dtype=wp.vec3d, requires_grad=True)
    arrays = [wp.array(s["log_radii"].numpy(), dtype=wp.float64), wp.array(s["opacity_logits"].numpy(), dtype=wp.float64),
              wp.array(values.numpy(), dtype=value_vector(5, wp.float64)),
              wp.array(w2c.numpy().reshape(1, 4, 4), dtype=wp.mat44d)]
    tape = wp.Tape()
    with tape:
        out = rasterize_warp(means, *arrays, intrinsics=K, tape=tape)
    weights = torch.randn(K.height * K.width, generator=torch.Generator().manual_seed(2), dtype=F64)
    tape.backward(grads={out["depth"]: wp.array(weights.numpy(), dtype=wp.float64)})

    p = {k: v.clone().requires_grad_(k == "means") for k, v in s.items()}
    ref = _render(p)
    (weights.reshape(K.height, K.width) * ref.depth).sum().backward()
    assert torch.equal(torch.from_numpy(out["depth"].numpy()).reshape(K.height, K.width), ref.depth.detach())
    assert torch.equal(torch.from_numpy(out["values"].numpy())[:, 3:].reshape(K.height, K.width, 2), ref.features.detach())
    assert torch.equal(torch.from_numpy(means.grad.numpy()), p["means"].grad) and p["means"].grad.abs().max() > 0


@pytest.mark.parametrize("dilation", [0.0, 0.3])
def test_gradcheck_every_input(dilation):
    """torch.autograd.gradcheck (float64 central differences against the backward kernels) for
    every differentiable input at once: means, log radii, opacity logits, colours, features,
    and the pose as a quaternion (normalised in pose_matrix) and a translation; with and without
    the screen-space dilation."""
    names = (*SCENE_INPUTS, "quat", "trans")
    base = gradcheck_scene()
    inputs = tuple(base[n].clone().requires_grad_(True) for n in names)
    assert torch.autograd.gradcheck(_outputs_of(names, base, RenderSettings(screen_dilation=dilation)), inputs)


@pytest.fixture
def cpu_blocks():
    """Warp's CPU thread blocks, under which the staged (shared-memory) kernels, CUDA's default,
    run on the CPU too (as in test_render.py)."""
    if not hasattr(wp.config, "enable_cpu_blocks"):
        pytest.skip("this Warp has no CPU thread blocks")
    before = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = True
    yield
    wp.config.enable_cpu_blocks = before


def test_gradcheck_staged_kernels(cpu_blocks):
    """The same check for the staged kernels (CUDA's form: batches of a tile's Gaussians through
    shared memory, the backward walking them back to front batch by batch), run on the CPU."""
    names = (*SCENE_INPUTS, "quat", "trans")
    base = gradcheck_scene()
    inputs = tuple(base[n].clone().requires_grad_(True) for n in names)
    assert torch.autograd.gradcheck(_outputs_of(names, base, RenderSettings(staged=True, tile_size=1)), inputs)


@pytest.mark.parametrize("staged", [False, True])
def test_gradcheck_pose_only(staged, request):
    """The pose-only backward (tracking's: every Gaussian fixed, so only the pose is
    differentiated) under gradcheck, quaternion and translation, with the screen-space dilation;
    per pixel and staged."""
    if staged:
        request.getfixturevalue("cpu_blocks")
    settings = RenderSettings(screen_dilation=0.3, staged=True, tile_size=1) if staged else RenderSettings(screen_dilation=0.3)
    base = gradcheck_scene()
    inputs = tuple(base[n].clone().requires_grad_(True) for n in ("quat", "trans"))
    assert torch.autograd.gradcheck(_outputs_of(("quat", "trans"), base, settings), inputs)


@pytest.mark.parametrize("form", ["per_pixel", "threads", "staged"])
def test_pose_only_backward_equals_the_full_one(form, request):
    """The pose gradient of the pose-only backward equals the full backward's (which sums each
    Gaussian's gradients and projects them back) to float64 rounding: per pixel on one thread and
    on three (their tiles' rows apart), and staged in tiles of 4 x 4."""
    settings = {"per_pixel": RenderSettings(screen_dilation=0.3), "threads": RenderSettings(cpu_threads=3, tile_size=2),
                "staged": RenderSettings(staged=True, tile_size=4)}[form]
    if form == "staged":
        request.getfixturevalue("cpu_blocks")

    def pose_grads(map_grad: bool):
        p = {k: v.clone().requires_grad_(map_grad or k in ("quat", "trans")) for k, v in gradcheck_scene().items()}
        return _grads(_render(p, settings), p, ("quat", "trans"))

    for got, want in zip(pose_grads(False), pose_grads(True)):
        scale = want.abs().max().item()
        assert scale > 0 and (got - want).abs().max().item() <= 1e-12 * scale


def test_gradcheck_pose_matrix():
    """The world-to-camera matrix itself, in every one of its 16 entries (check_inputs off: a
    finite-difference step leaves the rigid transforms, which the input check would refuse),
    through the pose-only backward (nothing else is differentiated)."""
    base = gradcheck_scene()
    w2c = pose_matrix(base.pop("quat"), base.pop("trans")).detach().requires_grad_(True)
    assert torch.autograd.gradcheck(_outputs_of(("w2c",), base, RenderSettings(check_inputs=False)), (w2c,))


# ------------------------------------------------------------------------------------ retain_graph
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_backward_twice_with_retain_graph(dtype):
    """Two backwards through one graph give the same gradients (bit for bit on the CPU), and
    .backward twice accumulates twice; a second backward without retain_graph says so."""
    names = (*SCENE_INPUTS, "quat", "trans")
    p = {k: v.clone().requires_grad_(True) for k, v in gradcheck_scene(dtype).items()}
    out = _render(p)
    first = _grads(out, p, names, retain_graph=True)
    second = _grads(out, p, names, retain_graph=True)
    for name, a, b in zip(names, first, second):
        assert torch.equal(a, b), name
    out.depth.sum().backward(retain_graph=True)
    once = p["means"].grad.clone()
    out.depth.sum().backward()  # the last one may free the graph
    torch.testing.assert_close(p["means"].grad, 2 * once, rtol=0, atol=0)
    with pytest.raises(RuntimeError, match="render a second time.*retain_graph=True"):
        out.depth.sum().backward()


def test_retain_graph_through_a_budget_with_shared_buffers():
    """A render of a budget's series with shared buffers writes its gradients into the series'
    arrays: a second backward through its kept graph must not overwrite what the first gave."""
    scene = gradcheck_scene(torch.float32)

    def two_backwards(budget):
        p = {k: v.clone().requires_grad_(True) for k, v in scene.items()}
        out = _render(p, budget=budget)
        out.depth.sum().backward(retain_graph=True)
        first = p["means"].grad.clone()
        out.color.sum().backward()
        return first, p["means"].grad

    exact_first, exact_total = two_backwards(None)
    budget = IntersectionBudget(reuse_buffers=True)
    budget.begin()
    first, total = two_backwards(budget)
    assert budget.end() and budget.buffers
    assert torch.equal(first, exact_first) and torch.equal(total, exact_total)
    assert not torch.equal(total, 2 * first)  # the two losses differ


# ------------------------------------------------------------------------------------ double backward
def test_double_backward_raises_a_clear_error():
    """The backward kernels are not differentiable: gradients taken with create_graph=True equal
    the plain ones and carry a graph, and differentiating them again (a gradient penalty,
    gradgradcheck) raises instead of silently leaving the render's share out."""
    names = ("means", "colors", "quat")
    p = {k: v.clone().requires_grad_(True) for k, v in gradcheck_scene().items()}
    plain = _grads(_render(p), p, names)
    tied = _grads(_render(p), p, names, create_graph=True)
    for a, b in zip(plain, tied):
        assert torch.equal(a, b) and b.requires_grad
    with pytest.raises(RuntimeError, match="no second derivative"):
        sum((g * g).sum() for g in tied).backward()
    base = gradcheck_scene()
    weights = torch.randn(K.height, K.width, generator=torch.Generator().manual_seed(1), dtype=F64)

    def weighted_depth(means):  # one output: gradgradcheck then perturbs one grad_output, not 16 x 12 x 7
        return (weights * _render({**base, "means": means}).depth).sum()

    with pytest.raises(RuntimeError, match="no second derivative"):
        torch.autograd.gradgradcheck(weighted_depth, (base["means"].clone().requires_grad_(True),))


# ------------------------------------------------------------------------------------ precisions
@pytest.mark.parametrize("check_inputs", [True, False])
def test_mixed_precisions_are_refused(check_inputs):
    p = gradcheck_scene(torch.float32)
    settings = RenderSettings(check_inputs=check_inputs)
    with pytest.raises(ValueError, match="colors is torch.float64 but means is torch.float32: pass every input in one"):
        _render({**p, "colors": p["colors"].double()}, settings)
    with pytest.raises(ValueError, match="w2c is torch.float32 but means is torch.float64"):
        _render({**gradcheck_scene(F64), "w2c": torch.eye(4)}, settings)
    with pytest.raises(ValueError, match="means must be float32 .or float64.*float16"):
        _render({k: v.half() for k, v in p.items()}, settings)


# ------------------------------------------------------------------------------------ empty scenes
def _empty(layout: str, dtype, c: int = 2) -> dict[str, torch.Tensor]:
    """An empty scene as a user might build it."""
    np_dtype = np.float32 if dtype == torch.float32 else np.float64
    if layout == "numpy":  # torch.from_numpy of an empty (0, k) array: strides (0, 0)
        make = lambda *shape: torch.from_numpy(np.zeros(shape, np_dtype))  # noqa: E731
    elif layout == "sliced":  # the first 0 rows of a scene
        make = lambda *shape: torch.zeros((5,) + shape[1:], dtype=dtype)[:0]  # noqa: E731
    elif layout == "transposed":
        make = lambda *shape: torch.zeros(shape[::-1], dtype=dtype).permute(*range(len(shape) - 1, -1, -1))  # noqa: E731
    else:
        make = lambda *shape: torch.zeros(shape, dtype=dtype)  # noqa: E731
    return {"means": make(0, 3), "log_radii": make(0), "opacity_logits": make(0), "colors": make(0, 3),
            "features": make(0, c)}


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("layout", ["numpy", "sliced", "transposed", "plain"])
def test_empty_scene_renders_the_background_with_zero_gradients(layout, dtype):
    scene = {k: v.requires_grad_(True) for k, v in _empty(layout, dtype).items()}
    if layout == "numpy":
        assert scene["means"].stride() == (0, 0)  # the layout wp.from_torch refused
    quat = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=dtype, requires_grad=True)
    trans = torch.zeros(3, dtype=dtype, requires_grad=True)
    out = _render({**scene, "quat": quat, "trans": trans})
    for name in (*OUTPUTS, "depth_sq"):
        t = getattr(out, name)
        assert t.dtype == dtype and t.shape[:2] == (K.height, K.width) and not t.any(), name
    assert out.features.shape == (K.height, K.width, 2)
    loss = sum(getattr(out, n).sum() for n in OUTPUTS)
    grads = torch.autograd.grad(loss, [*scene.values(), quat, trans], allow_unused=True)
    for (name, t), g in zip([*scene.items(), ("quat", quat), ("trans", trans)], grads):
        assert g is None or (g.shape == t.shape and not g.any()), name
    if dtype == torch.float32:  # (in float64 this would build 3-channel kernels for this one check)
        no_features = render(scene["means"], scene["log_radii"], scene["opacity_logits"], scene["colors"], None,
                             torch.eye(4, dtype=dtype), K)
        assert no_features.features.shape == (K.height, K.width, 0) and not no_features.silhouette.any()


# ------------------------------------------------------------------------------------ far depths
def _with_far(depths: list[float], c: int = 2) -> dict[str, torch.Tensor]:
    """Near Gaussians at 1.5-3 m, then one Gaussian at each of ``depths``, centred in the image
    and wide enough (r = 0.25 z) to cover every tile: it sits behind all the near ones."""
    g = torch.Generator().manual_seed(7)
    n = 12
    near = {
        "means": torch.cat([torch.rand(n, 2, generator=g) - 0.5, 1.5 + 1.5 * torch.rand(n, 1, generator=g)], 1),
        "log_radii": torch.log(0.04 + 0.06 * torch.rand(n, generator=g)),
        "opacity_logits": torch.randn(n, generator=g),
        "colors": torch.rand(n, 3, generator=g),
        "features": torch.randn(n, c, generator=g),
    }
    z = torch.tensor(depths, dtype=torch.float64)
    far = {
        "means": torch.stack([0.02 * z, -0.01 * z, z], 1).float(),
        "log_radii": torch.log(0.25 * z).float(),
        "opacity_logits": torch.full((len(depths),), 0.5),
        "colors": torch.rand(len(depths), 3, generator=g),
        "features": torch.randn(len(depths), c, generator=g),
    }
    return {k: torch.cat([near[k], far[k]]) for k in near}


def _tile_lists(scene: dict) -> list[list[int]]:
    """Each tile's Gaussians in their sorted (compositing) order, from the render's binning."""
    values = torch.cat([scene["colors"], scene["features"]], 1)
    with wp.ScopedDevice("cpu"):
        st = raster_forward(wp.from_torch(scene["means"], dtype=wp.vec3), wp.from_torch(scene["log_radii"]),
                            wp.from_torch(scene["opacity_logits"]), wp.from_torch(values, dtype=value_vector(values.shape[1])),
                            wp.from_torch(torch.eye(4).reshape(1, 4, 4), dtype=wp.mat44), K, RenderSettings())
    starts, ends, ids = st.tile_start.numpy(), st.tile_end.numpy(), st.sorted_ids.numpy()
    assert int((ends - starts).sum()) == int(st.tile_count.numpy().sum())  # every emitted pair is in a tile's range
    return [ids[a:b].tolist() for a, b in zip(starts, ends)]


def _assert_matches_reference(scene: dict, budget=None):
    out = render(**scene, w2c=torch.eye(4), intrinsics=K, budget=budget)
    ref = render_reference(**{k: v.double() for k, v in scene.items()}, w2c=torch.eye(4, dtype=F64), intrinsics=K)
    for name in ("color", "silhouette", "features"):
        err = (getattr(out, name).double() - getattr(ref, name)).abs().max().item()
        assert err < 2e-5, f"{name}: max |warp - reference| = {err:.3g}"
    # depth scales with the far Gaussians' depths: relative to it
    scale = max(1.0, ref.depth.abs().max().item())
    assert (out.depth.double() - ref.depth).abs().max().item() < 2e-6 * scale


@pytest.mark.parametrize("depth", [4096.0, 5000.0, 1e5, 1e9])
def test_a_gaussian_beyond_4096_m_is_drawn_once_in_each_of_its_tiles(depth):
    """Past 2^32 quantisation steps (4096 m) a former depth code carried into the tile id: the
    far Gaussian went to the wrong tiles (drawn twice in one, missing from another). Every tile
    holds it once and last, and the render is the reference's, also through a budget's padded
    sort (whose padding key must still sort after it); 10^9 m saturates today's code."""
    scene = _with_far([depth])
    far = scene["means"].shape[0] - 1
    lists = _tile_lists(scene)
    assert len(lists) == 12
    for t, held in enumerate(lists):
        assert held.count(far) == 1 and held[-1] == far, f"tile {t}: {held}"
        assert len(held) == len(set(held)), f"tile {t} holds a Gaussian twice: {held}"
    _assert_matches_reference(scene)
    budget = IntersectionBudget(headroom=2.0)
    budget.begin()
    for _ in range(2):  # calibrating, then padded to the capacity
        _assert_matches_reference(scene, budget=budget)
    assert budget.end()


def test_far_gaussians_leave_the_near_ones_order_unchanged():
    """With far Gaussians (5 km and 100 km) every tile lists the near Gaussians in the order it
    lists them without the far ones, and the far ones after them, in their depth order."""
    scene = _with_far([5000.0, 1e5])
    n_near = scene["means"].shape[0] - 2
    with_far = _tile_lists(scene)
    near_only = _tile_lists({k: v[:n_near] for k, v in scene.items()})
    assert sum(map(len, near_only)) > 12  # near Gaussians share tiles: there is an order to keep
    for t, (a, b) in enumerate(zip(with_far, near_only)):
        assert a == b + [n_near, n_near + 1], f"tile {t}: {a} vs {b}"
    _assert_matches_reference(scene)
