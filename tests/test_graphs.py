"""CUDA graphs of the optimisation iterations (stamics_warp.graphs): a replayed step does what
the eager one does, tracking and mapping give the same results with graphs as without, and a
step that cannot be captured falls back to eager steps with a warning."""
from __future__ import annotations

import dataclasses

import pytest
import torch
import warp as wp

from stamics_warp import graphs, mapping, tracking
from stamics_warp.config import MappingConfig, TrackingConfig, load_config
from stamics_warp.keyframes import Keyframe
from stamics_warp.render import RenderSettings, render_map
from test_tracking import K, observe, small_motion, wall_map  # the tracking tests' scene, on CUDA here

CUDA = pytest.mark.skipif(not torch.cuda.is_available() or not wp.is_cuda_available(), reason="no CUDA device")


@wp.kernel
def _add_one(a: wp.array(dtype=float)):
    i = wp.tid()
    a[i] = a[i] + 1.0


def _counting_step(x: torch.Tensor):
    """x += 1 twice: once by torch, once by a Warp kernel on the same memory."""
    wp.init()
    wx = wp.from_torch(x)

    def step(first: bool):
        x.add_(1.0)
        wp.launch(_add_one, dim=x.numel(), inputs=[wx], device=str(wx.device))

    return step


def test_step_graph_runs_eagerly_on_the_cpu():
    x = torch.zeros(8)
    step = graphs.StepGraph(_counting_step(x), torch.device("cpu"))
    for _ in range(4):
        step()
    assert not step.enabled and step.replays == 0
    assert torch.equal(x, torch.full((8,), 8.0))


@CUDA
def test_step_graph_replays_torch_and_warp_work():
    x = torch.zeros(1000, device="cuda")
    step = graphs.StepGraph(_counting_step(x), x.device)
    for _ in range(5):
        step()
    assert step.replays == 4  # the first call eager, then capture and replay
    assert torch.equal(x.cpu(), torch.full((1000,), 10.0))


def test_a_closed_step_graph_starts_again_with_an_eager_first_call():
    x = torch.zeros(4)
    firsts = []
    inner = _counting_step(x)

    def step(first: bool):
        firsts.append(first)
        inner(first)

    graph = graphs.StepGraph(step, torch.device("cpu"))
    graph()
    graph()
    graph.close()
    graph()
    assert firsts == [True, False, True]
    assert torch.equal(x, torch.full((4,), 6.0))


@CUDA
def test_a_closed_step_graph_gives_its_memory_back_and_replays_after_recapture():
    x = torch.zeros(1 << 20, device="cuda")

    def step(first: bool):
        x.add_(torch.ones_like(x))  # a temporary from the capture's private pool

    graph = graphs.StepGraph(step, x.device)
    for _ in range(3):
        graph()
    graph.close()
    torch.cuda.synchronize()
    reserved = torch.cuda.memory_reserved()
    torch.cuda.empty_cache()
    assert torch.cuda.memory_reserved() < reserved  # the destroyed graph's pool went back
    for _ in range(3):
        graph()
    assert graph.replays == 4  # 2 before the close; after it an eager call, then capture and replays again
    assert torch.equal(x.cpu(), torch.full((1 << 20,), 6.0))


@CUDA
def test_graphs_captured_and_closed_over_and_over_do_not_hold_memory():
    """The long-run leak: Warp arrays allocated inside a torch-driven capture and kept past it
    (like gradients handed to the optimiser) were freed only in Warp's deferred actions, which
    torch's synchronisation never runs; 600 frames of office0 left 46 GB of graph memory."""
    from stamics_warp.memory import memory_peaks

    wp.init()
    n = 4 << 20  # 16 MiB of float32
    kept = {}

    def step(first: bool):
        grad = wp.zeros(n, dtype=float, device="cuda:0")  # inside the capture after the first call
        wp.launch(_add_one, dim=n, inputs=[grad], device="cuda:0")
        kept["grad"] = grad  # outlives the capture, dropped by the next loop's first call

    def loop():
        graph = graphs.StepGraph(step, torch.device("cuda"))
        for _ in range(3):
            graph()
        graph.close()

    loop()
    before = memory_peaks("cuda")
    for _ in range(12):  # 12 loops x 16 MiB would show as 192 MiB
        loop()
    kept.clear()
    wp.synchronize_device("cuda:0")
    after = memory_peaks("cuda")
    assert after["cuda_graph_mib"] - before["cuda_graph_mib"] < 40.0
    assert after["device_used_mib"] - before["device_used_mib"] < 100.0


@CUDA
def test_a_step_that_syncs_falls_back_to_eager_with_a_warning():
    x = torch.zeros(4, device="cuda")
    seen = []

    def step(first: bool):
        x.add_(1.0)
        seen.append(float(x[0]))  # a host read: cannot be captured

    graphed = graphs.StepGraph(step, x.device)
    with pytest.warns(RuntimeWarning, match="CUDA graph capture"):
        for _ in range(4):
            graphed()
    assert not graphed.enabled and graphed.replays == 0
    assert torch.equal(x.cpu(), torch.full((4,), 4.0))  # every step ran exactly once
    assert seen[-1] == 4.0
    # the failed capture is over for torch's allocator too: its cache can still be emptied
    # (torch 2.11 left it "capturing", and empty_cache() then kept every block)
    torch.cuda.synchronize()
    block = torch.empty(64 * 2**20, dtype=torch.uint8, device="cuda")
    del block
    cached = torch.cuda.memory_reserved()
    torch.cuda.empty_cache()
    assert torch.cuda.memory_reserved() <= cached - 64 * 2**20


def _recording_step_graphs(monkeypatch, module) -> list:
    made = []

    class Recording(graphs.StepGraph):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(module, "StepGraph", Recording)
    return made


@CUDA
@pytest.mark.parametrize("exposure", [False, True])
def test_tracking_with_graphs_matches_tracking_without(monkeypatch, exposure):
    made = _recording_step_graphs(monkeypatch, tracking)
    gmap = wall_map().to("cuda")
    gt = small_motion(0.03, 0.02).to("cuda")
    out = render_map(gmap, gt, K)
    rgb, depth = out.color.detach(), (out.normalized_depth * (out.silhouette > 0.5)).detach()
    # A short fixed run: the order of float atomics differs from run to run, and over many
    # iterations near convergence that noise grows (measured on an H100: eager against eager,
    # 80 iterations at lr 2e-3, the poses 1 mm apart); over 16 the runs agree to 1e-7.
    cfg = TrackingConfig(iters=12, lr_rotation=1e-3, lr_translation=1e-3, early_stop_patience=0, exposure=exposure,
                         coarse_iters=4)
    settings = RenderSettings(check_inputs=False)
    init = torch.eye(4, device="cuda")
    graphed = tracking.track_frame(gmap, rgb, depth, K, init, cfg, settings)
    assert len(made) == 2 and all(g.enabled and g.replays > 0 for g in made)  # both stages replayed
    eager = tracking.track_frame(gmap, rgb, depth, K, init, cfg, dataclasses.replace(settings, cuda_graphs=False))
    assert not made[-1].enabled and made[-1].replays == 0
    assert graphed.iterations == eager.iterations == 16
    assert graphed.initial_loss == pytest.approx(eager.initial_loss, rel=1e-5)
    assert graphed.loss == pytest.approx(eager.loss, rel=1e-5)
    assert torch.allclose(graphed.w2c, eager.w2c, atol=1e-5)
    assert torch.allclose(graphed.exposure, eager.exposure, atol=1e-5)
    # and the tracker moved towards the truth
    err = (torch.linalg.inv(graphed.w2c)[:3, 3] - torch.linalg.inv(gt)[:3, 3]).norm()
    assert float(err) < 0.8 * float(torch.linalg.inv(gt)[:3, 3].norm())


@CUDA
def test_mapping_with_graphs_matches_mapping_without(monkeypatch):
    made = _recording_step_graphs(monkeypatch, mapping)
    truth = wall_map(1).to("cuda")
    poses = [torch.eye(4, device="cuda"), small_motion(0.05, 0.03).to("cuda"), small_motion(-0.04, -0.02).to("cuda")]
    frames = []
    for i, w2c in enumerate(poses):
        out = render_map(truth, w2c, K)
        frames.append(Keyframe(i, w2c, out.color.detach(), (out.normalized_depth * (out.silhouette > 0.5)).detach()))
    settings = RenderSettings(check_inputs=False)
    cfg = MappingConfig(iters=40, lr_colors=0.02)
    results = {}
    for use_graphs in (True, False):
        gmap = wall_map(2).to("cuda")  # the same geometry, other colours: mapping has work to do
        res = mapping.map_frames(gmap, frames, K, cfg, dataclasses.replace(settings, cuda_graphs=use_graphs),
                                 torch.Generator().manual_seed(0))
        results[use_graphs] = (gmap, res)
        assert made[-1].enabled == use_graphs and (made[-1].replays == cfg.iters - 1) == use_graphs
    (g_map, g_res), (e_map, e_res) = results[True], results[False]
    assert g_res.loss == pytest.approx(e_res.loss, rel=1e-3)
    # Parameters are compared through their renders: with Adam's normalised steps a Gaussian
    # whose gradient is near zero moves by up to the learning rate either way on the order of
    # the float atomics, where the images agree.
    for kf in frames:
        g_out, e_out = render_map(g_map, kf.w2c, K), render_map(e_map, kf.w2c, K)
        assert (g_out.color - e_out.color).abs().mean() < 2e-3
        assert (g_out.depth - e_out.depth).abs().mean() < 2e-3
        before_err = (render_map(wall_map(2).to("cuda"), kf.w2c, K).color - kf.rgb).abs().mean()
        assert (g_out.color - kf.rgb).abs().mean() < 0.5 * before_err  # it did optimise


@CUDA
def test_mapping_with_semantics_alternates_two_graphs_and_matches_eager(monkeypatch):
    """With the semantic term every other iteration, mapping replays two graphs (one rendering
    the semantic channels, one not) over shared render buffers, and agrees with eager mapping."""
    from stamics_warp.semantics.codes import InstanceCodes
    from stamics_warp.semantics.map_semantics import SemanticTarget

    made = _recording_step_graphs(monkeypatch, mapping)
    codes = InstanceCodes(16)
    codes.add([1, 2])
    truth = wall_map(1).to("cuda")
    poses = [torch.eye(4, device="cuda"), small_motion(0.05, 0.03).to("cuda")]
    frames = []
    for i, w2c in enumerate(poses):
        out = render_map(truth, w2c, K)
        ids = torch.ones(K.height, K.width, dtype=torch.int64, device="cuda")
        ids[:, K.width // 2:] = 2
        frames.append(Keyframe(i, w2c, out.color.detach(), (out.normalized_depth * (out.silhouette > 0.5)).detach(),
                               SemanticTarget(ids, updated=i == 0)))
    cfg = MappingConfig(iters=30)
    loss = mapping.SemanticLoss(codes, every=2)
    results = {}
    for use_graphs in (True, False):
        gmap = wall_map(2).to("cuda")
        gmap.features = torch.zeros(len(gmap), 16, device="cuda")
        settings = RenderSettings(check_inputs=False, cuda_graphs=use_graphs)
        mapping.map_frames(gmap, frames, K, cfg, settings, torch.Generator().manual_seed(0), semantics=loss)
        plain, semantic = made[-2], made[-1]
        if use_graphs:
            assert plain.replays == 14 and semantic.replays == 14  # 15 calls each, the first eager
        results[use_graphs] = gmap
    for kf in frames:
        g_out, e_out = render_map(results[True], kf.w2c, K), render_map(results[False], kf.w2c, K)
        assert (g_out.color - e_out.color).abs().mean() < 2e-3
        g_ids = codes.decode(g_out.features / g_out.silhouette.clamp_min(1e-3)[..., None])
        e_ids = codes.decode(e_out.features / e_out.silhouette.clamp_min(1e-3)[..., None])
        covered = g_out.silhouette > 0.9
        assert float((g_ids[covered] == e_ids[covered]).float().mean()) > 0.99
        assert float((g_ids[covered] == kf.target.ids[covered]).float().mean()) > 0.9  # it learned the codes


def test_cuda_graphs_is_a_render_config_key():
    assert load_config("default").render.settings().cuda_graphs is True
    assert load_config("default", ["render.cuda_graphs=false"]).render.settings().cuda_graphs is False


def test_only_loops_with_shared_render_buffers_replay():
    from stamics_warp.render import IntersectionBudget

    on, off = RenderSettings(), RenderSettings(cuda_graphs=False)
    assert graphs.can_replay(on, IntersectionBudget(reuse_buffers=True))
    assert not graphs.can_replay(on, IntersectionBudget())  # its renders allocate their own arrays
    assert not graphs.can_replay(on, None)  # exactly sized renders read their size on the host
    assert not graphs.can_replay(off, IntersectionBudget(reuse_buffers=True))


# ------------------------------------------------------------------ graphs kept across frames
def _map_sequence(device: str, semantics: bool, graphs, steps=("grow", "shrink"), extra: int = 300,
                  new_instance: bool = False, on_call=None):
    """map_frames three times over a map that grows and shrinks between calls (as densification
    and pruning change it between frames), with ``graphs`` (MappingGraphs or None); with
    ``new_instance`` an instance id past the codes' tables joins before the second call. Returns
    the map after each call; ``on_call()`` runs after each."""
    from stamics_warp.semantics.codes import InstanceCodes
    from stamics_warp.semantics.map_semantics import SemanticTarget

    codes = InstanceCodes(8)
    codes.add([1, 2])
    truth = wall_map(1).to(device)
    frames = []
    for i, w2c in enumerate([torch.eye(4), small_motion(0.05, 0.03), small_motion(-0.04, -0.02)]):
        w2c = w2c.to(device)
        ids = torch.ones(K.height, K.width, dtype=torch.int64, device=device)
        ids[:, K.width // 2:] = 2
        frames.append(Keyframe(i, w2c, *observe(truth, w2c), SemanticTarget(ids, updated=i == 0) if semantics else None))
    loss = mapping.SemanticLoss(codes, every=2, stride=2) if semantics else None
    cfg = MappingConfig(iters=8, lr_colors=0.02)
    gmap = wall_map(2).to(device)
    gmap.features = torch.zeros(len(gmap), 8 if semantics else 0, device=device)
    more = wall_map(3).to(device).select(torch.arange(extra, device=device))
    more.features = torch.zeros(extra, 8 if semantics else 0, device=device)
    generator = torch.Generator().manual_seed(0)
    maps = []
    for step in ("first", *steps):
        if step == "grow":
            gmap = gmap.concat(more)
            if new_instance:
                codes.add([1000])  # the lookup table grows past its room: the semantic graph is made anew
        elif step == "shrink":
            gmap = gmap.select(torch.arange(len(gmap), device=device) % 3 != 0)
        mapping.map_frames(gmap, frames, K, cfg, SETTINGS_GRAPHS, generator, semantics=loss, graphs=graphs)
        maps.append(gmap.select(torch.ones(len(gmap), dtype=torch.bool, device=device)))
        if on_call is not None:
            on_call()
    return maps


SETTINGS_GRAPHS = RenderSettings(check_inputs=False)


@pytest.mark.parametrize("semantics", [False, True])
def test_mapping_graphs_kept_across_calls_map_as_fresh_iterations_do(semantics):
    """On the CPU (no graph replays) the kept slots, the emptied tail, Adam's cleared state and the
    kept budget give bit for bit what a fresh optimisation of each call gives."""
    kept = mapping.MappingGraphs()
    with_graphs = _map_sequence("cpu", semantics, kept)
    fresh = _map_sequence("cpu", semantics, None)
    assert kept.builds == 1  # 2,080 Gaussians, then 2,380 (within the 1.25 x 2,080 slots), then 1,586
    for a, b in zip(with_graphs, fresh):
        for name in mapping.PARAM_NAMES:
            assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert not torch.equal(with_graphs[0].colors, wall_map(2).colors)  # it did optimise
    kept.close()


def test_mapping_graphs_keep_their_render_buffers_while_a_graph_is_made_anew():
    """A graph made anew in a later call (the codes' tables grew) runs its first iteration eagerly;
    that render must not re-size the budget's buffers, which the other kept graph replays over
    (it did: an illegal address on an H200 400 frames into office0)."""
    kept = mapping.MappingGraphs()
    seen = []
    with_graphs = _map_sequence("cpu", True, kept, new_instance=True,
                                on_call=lambda: seen.append({k: id(v) for k, v in kept._budget.buffers.items()}))
    fresh = _map_sequence("cpu", True, None, new_instance=True)
    assert kept.builds == 1 and kept.reruns == 0
    for before, after in zip(seen, seen[1:]):
        assert all(after[name] == ident for name, ident in before.items()), "a kept graph's buffer was replaced"
    for a, b in zip(with_graphs, fresh):
        assert torch.equal(a.features, b.features) and torch.equal(a.means, b.means)


def test_mapping_graphs_are_made_again_when_the_map_outgrows_them():
    kept = mapping.MappingGraphs(spare=1.1)
    with_graphs = _map_sequence("cpu", False, kept, steps=("grow",), extra=400)  # 2,480 > 1.1 x 2,080 slots
    fresh = _map_sequence("cpu", False, None, steps=("grow",), extra=400)
    assert kept.builds == 2
    for a, b in zip(with_graphs, fresh):
        assert torch.equal(a.means, b.means) and torch.equal(a.colors, b.colors)


def test_mapping_graphs_run_the_iterations_again_after_an_overflow():
    kept = mapping.MappingGraphs(headroom=1.0)  # sized by one render: the others overflow it
    with_graphs = _map_sequence("cpu", False, kept)
    fresh = _map_sequence("cpu", False, None)
    assert kept.reruns >= 1
    for a, b in zip(with_graphs, fresh):
        assert torch.equal(a.means, b.means) and torch.equal(a.opacity_logits, b.opacity_logits)


def test_mapping_graphs_refuse_what_they_do_not_keep():
    with pytest.raises(ValueError, match="spare and headroom"):
        mapping.MappingGraphs(spare=0.5)
    gmap = wall_map(2)
    frame = Keyframe(0, torch.eye(4), *observe(wall_map(1), torch.eye(4)))
    with pytest.raises(ValueError, match="in_order or features_only"):
        mapping.map_frames(gmap, [frame], K, MappingConfig(iters=1), SETTINGS_GRAPHS, torch.Generator(), in_order=True,
                           graphs=mapping.MappingGraphs())



@CUDA
@pytest.mark.parametrize("semantics", [False, True])
def test_cuda_mapping_graphs_replay_across_calls_and_map_as_fresh_iterations_do(monkeypatch, semantics):
    made = _recording_step_graphs(monkeypatch, mapping)
    kept = mapping.MappingGraphs()
    with_graphs = _map_sequence("cuda", semantics, kept)
    graphs_made = len(made)
    # one graph per kind of iteration for all three calls: the later calls replay from their first iteration
    assert kept.builds == 1 and graphs_made == (2 if semantics else 1)
    plain = made[0]
    assert plain.enabled and plain.replays == plain._calls - 1 and plain._calls == (12 if semantics else 24)
    fresh = _map_sequence("cuda", semantics, None)
    for a, b in zip(with_graphs, fresh):
        for kf_pose in (torch.eye(4, device="cuda"), small_motion(0.05, 0.03).to("cuda")):
            ga, gb = render_map(a, kf_pose, K), render_map(b, kf_pose, K)
            assert (ga.color - gb.color).abs().mean() < 2e-3
            assert (ga.depth - gb.depth).abs().mean() < 2e-3
    kept.close()


def _track_sequence(device: str, graphs, coarse_iters: int = 4, exposure: bool = False, extra: int = 300):
    """track_frame over three frames whose map grows and shrinks between them, as the SLAM loop's
    frames meet it, with ``graphs`` (TrackingGraphs or None). Returns the results."""
    gmap = wall_map().to(device)
    more = wall_map(3).to(device).select(torch.arange(extra, device=device))
    cfg = TrackingConfig(iters=10, lr_rotation=1e-3, lr_translation=1e-3, early_stop_patience=0, exposure=exposure,
                         coarse_iters=coarse_iters)
    results = []
    for step, truth in (("first", small_motion(0.03, 0.02)), ("grow", small_motion(0.05, 0.01)),
                        ("shrink", small_motion(0.02, 0.03))):
        if step == "grow":
            gmap = gmap.concat(more)
        elif step == "shrink":
            gmap = gmap.select(torch.arange(len(gmap), device=device) % 4 != 0)
        out = render_map(gmap, truth.to(device), K)
        rgb, depth = out.color.detach(), (out.normalized_depth * (out.silhouette > 0.5)).detach()
        results.append(tracking.track_frame(gmap, rgb, depth, K, torch.eye(4, device=device), cfg,
                                            RenderSettings(check_inputs=False), graphs=graphs))
    return results


@pytest.mark.parametrize("exposure", [False, True])
def test_tracking_graphs_kept_across_calls_track_as_fresh_stages_do(exposure):
    """On the CPU, the kept map slots, frame, pose, Adam state and budget give bit for bit what
    each call's fresh stages give, coarse and fine."""
    kept = tracking.TrackingGraphs()
    with_graphs = _track_sequence("cpu", kept, exposure=exposure)
    fresh = _track_sequence("cpu", None, exposure=exposure)
    assert kept.builds == 2  # a coarse and a fine stage, each kept over the three frames
    for a, b in zip(with_graphs, fresh):
        assert torch.equal(a.w2c, b.w2c) and torch.equal(a.exposure, b.exposure)
        assert a.loss == b.loss and a.initial_loss == b.initial_loss and a.iterations == b.iterations
    assert not torch.equal(with_graphs[0].w2c, torch.eye(4))
    kept.close()


def test_tracking_graphs_keep_their_render_buffers_across_calls():
    """Each call's render at the initial pose counts the intersections (the budget calibrates);
    unless the count outgrew the budget's margin, that render must leave the buffers the stage's
    graph replays over as they are (sized to the count, it replaced them: an illegal address on an
    H200 in room0's tracking)."""
    kept = tracking.TrackingGraphs()
    seen = []
    real_run = tracking.TrackingGraphs.run

    def recording_run(self, *args, **kwargs):
        result = real_run(self, *args, **kwargs)
        seen.append({k: id(v) for k, v in self._stages[-1][1].budget.buffers.items()})
        return result

    tracking.TrackingGraphs.run = recording_run
    try:
        _track_sequence("cpu", kept, coarse_iters=0)
    finally:
        tracking.TrackingGraphs.run = real_run
    assert kept.builds == 1 and kept.recaptures == 0 and kept.reruns == 0 and len(seen) == 3
    for before, after in zip(seen, seen[1:]):
        assert all(after[name] == ident for name, ident in before.items()), "a kept graph's buffer was replaced"


def test_tracking_graphs_are_made_again_when_the_map_outgrows_them_and_grow_their_budget():
    kept = tracking.TrackingGraphs(spare=1.1, headroom=1.0, refit=1.0)  # 2,080 then 2,480 Gaussians: past 1.1 x 2,080
    with_graphs = _track_sequence("cpu", kept, coarse_iters=0, extra=400)
    fresh = _track_sequence("cpu", None, coarse_iters=0, extra=400)
    assert kept.builds == 2 and kept.recaptures + kept.reruns >= 1  # budgets sized by one render: later ones need more
    for a, b in zip(with_graphs, fresh):
        assert torch.equal(a.w2c, b.w2c) and a.loss == b.loss


@CUDA
def test_cuda_tracking_graphs_replay_across_calls_and_track_as_fresh_stages_do(monkeypatch):
    made = _recording_step_graphs(monkeypatch, tracking)
    kept = tracking.TrackingGraphs()
    with_graphs = _track_sequence("cuda", kept)
    assert kept.builds == 2 and len(made) == 2 and kept.recaptures == 0  # one graph per stage for the three calls
    assert all(g.enabled and g.replays == g._calls - 1 for g in made) and made[1]._calls == 30
    fresh = _track_sequence("cuda", None)
    for a, b in zip(with_graphs, fresh):
        assert a.iterations == b.iterations
        assert a.loss == pytest.approx(b.loss, rel=1e-5)
        assert torch.allclose(a.w2c, b.w2c, atol=1e-5)
    kept.close()


@pytest.mark.parametrize("kwargs", [{"spare": 0.9}, {"headroom": 1.05}, {"refit": 0.9}])
def test_tracking_graphs_reject_bad_margins(kwargs):
    with pytest.raises(ValueError, match="TrackingGraphs needs"):
        tracking.TrackingGraphs(**kwargs)
