"""Semantics inside the SLAM loop (CPU, small generated scene): decoded instances against ground
truth, the USD a DCC user opens, resuming the front end's state, and frames the front end cannot use."""
from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch

from stamics_warp.data import DatasetKind, LoadOptions, open_dataset
from stamics_warp.slam import load_checkpoint, run_slam
from test_slam import FRAMES, small_config, small_scene  # noqa: F401  (the fixture)


def semantic_config(scene, *extra):
    return small_config(scene, "semantics.enabled=true", "semantics.segmenter=gt", "output.export_usd=true", *extra)


@pytest.fixture(scope="module")
def semantic_run(small_scene, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("semantic") / "run"
    return run_slam(semantic_config(small_scene), out, progress=False)


def test_decoded_instances_match_ground_truth(semantic_run, small_scene):  # noqa: F811
    m = semantic_run.metrics
    # the map's decoded instance renders against the generated scene's instance images
    # 96x72 pixels: slivers at the border (1-2 px wide) are most of what the map misses (the demo
    # scene, docs/semantics.md, reaches 0.98 with these masks). The bounds sit below the run's
    # spread: perturbations that change nothing but the last bits of sums (1-3 render threads,
    # a learning rate x (1 + 1e-6), the sort keys' depth code) gave mIoU 0.742-0.776, class mIoU
    # 0.721-0.786 and consistency 0.889-0.944 over 11 runs (docs/benchmarks.md, 2026-12-25)
    assert m["semantic_miou"] > 0.70, m
    assert m["semantic_consistency"] >= 0.85, m
    assert m["semantic_agreement"] > 0.95, m
    assert m["semantic_gt_instances"] >= 2
    # the class-level mIoU semantic SLAM papers report: classes through the labels each instance covers
    assert m["semantic_gt_classes"] >= 2 and m["semantic_class_miou"] > 0.68, m
    # every Gaussian decoded from its own channels: most carry an instance, and the ids are the run's
    gmap = semantic_run.gmap
    assert float((gmap.instance_ids >= 0).float().mean()) > 0.95
    assert set(gmap.instance_ids[gmap.instance_ids >= 0].unique().tolist()) <= set(gmap.instance_names)
    # class names come from the scene's labels.json through the ground truth each instance covers
    ds = open_dataset(DatasetKind.GENERATED, small_scene, LoadOptions())
    truth = set(ds.labels.class_names.values())
    assert set(gmap.class_names.values()) <= truth, gmap.class_names
    # each Gaussian's class is that of the ground-truth instance at its pixel in the first frame
    frame = ds[0]
    w2c = torch.eye(4)
    p = gmap.means @ w2c[:3, :3].T + w2c[:3, 3]
    K = ds.intrinsics
    u = (K.fx * p[:, 0] / p[:, 2] + K.cx).round().long()
    v = (K.fy * p[:, 1] / p[:, 2] + K.cy).round().long()
    inside = (p[:, 2] > 0) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height) & (gmap.class_ids >= 0)
    gt_instance = torch.from_numpy(frame.instance_ids)[v[inside], u[inside]]
    gt_class = torch.tensor([ds.labels.instance_class_ids.get(int(i), -1) for i in gt_instance.tolist()])
    agree = float((gt_class == gmap.class_ids[inside]).float().mean())
    assert agree > 0.9, agree


def test_outputs_carry_the_semantics(semantic_run):
    out = semantic_run.out_dir
    assert (out / "semantics_strip.png").is_file()
    assert len(list((out / "semantics").glob("instance*.png"))) == FRAMES  # every frame's final target
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("semantic_miou", "semantic_consistency", "semantic_agreement", "seg_l1", "frontend_miou",
                "semantics_seconds_per_frame"):
        assert key in metrics, key
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ckpt["format"] == 2 and ckpt["semantics"] is not None
    assert torch.equal(ckpt["map"]["instance_ids"], semantic_run.gmap.instance_ids)


def test_usd_has_one_labelled_instancer_per_seen_instance(semantic_run, small_scene):  # noqa: F811
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom, UsdSemantics

    from stamics_warp.export import export_usd

    path = export_usd(semantic_run.gmap, semantic_run.out_dir / "check.usda")
    stage = Usd.Stage.Open(str(path))
    instancers = [p for p in Usd.PrimRange(stage.GetPrimAtPath("/World/Gaussians/Instancers")) if p.IsA(UsdGeom.PointInstancer)]
    labelled = {}
    for prim in instancers:
        if not prim.HasAPI(UsdSemantics.LabelsAPI, "instance"):
            continue
        query = UsdSemantics.LabelsQuery("class", Usd.TimeCode.Default())
        classes = query.ComputeUniqueInheritedLabels(prim)
        labelled[prim.GetAttribute("stamics:instanceId").Get()] = (list(classes), prim)
    # one labelled instancer per instance the map holds, under a class prim labelled with its name
    assert set(labelled) == set(semantic_run.gmap.instance_ids[semantic_run.gmap.instance_ids >= 0].unique().tolist())
    ds = open_dataset(DatasetKind.GENERATED, small_scene, LoadOptions())
    seen_gt = {int(i) for k in range(FRAMES) for i, n in zip(*np.unique(ds[k].instance_ids, return_counts=True))
               if i and n >= 64}
    assert len(labelled) >= len(seen_gt)
    names = {c for classes, _ in labelled.values() for c in classes}
    assert names <= set(ds.labels.class_names.values()) and names
    # a DCC user selects "the ball" (or whatever class is there) by its class prim
    some_class = sorted(names)[0]
    selected = [prim for classes, prim in labelled.values() if some_class in classes]
    assert selected and all(prim.GetParent().GetAttribute("stamics:className").Get() == some_class for prim in selected)


def test_resume_restores_the_front_end_and_gives_the_same_result(small_scene, semantic_run, tmp_path):  # noqa: F811
    cfg = semantic_config(small_scene)
    out = tmp_path / "resumed"
    run_slam(cfg, out, progress=False, stop_after=3)
    state, _ = load_checkpoint(out / "checkpoint.pt", torch.device("cpu"))
    assert state.semantics["frontend"]["pending"]  # the open window's frames travel with it
    resumed = run_slam(cfg, out, progress=False, resume=True)
    np.testing.assert_allclose(resumed.est_c2w, semantic_run.est_c2w, atol=1e-6)
    torch.testing.assert_close(resumed.gmap.features, semantic_run.gmap.features)
    assert torch.equal(resumed.gmap.instance_ids, semantic_run.gmap.instance_ids)
    assert resumed.metrics["semantic_miou"] == pytest.approx(semantic_run.metrics["semantic_miou"])


OVERLAPPED = ("semantics.pipeline=overlapped", "semantics.overlap_iters=4")


@pytest.fixture(scope="module")
def overlapped_run(small_scene, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("overlapped") / "run"
    return run_slam(semantic_config(small_scene, *OVERLAPPED), out, progress=False)


def test_overlapped_pipeline_keeps_the_geometry_and_the_semantics(overlapped_run, semantic_run):
    """Frames labelled during their mapping iterations (the GPU's default) instead of before: with
    geometry_grad off the semantic terms never move the geometry, so poses and centres are those of
    the serial run; the map's instances nearly as good (measured 0.750 against 0.768 here, where a
    frame's 12 iterations are few; the demo scene: docs/semantics.md)."""
    np.testing.assert_allclose(overlapped_run.est_c2w, semantic_run.est_c2w, atol=1e-6)
    torch.testing.assert_close(overlapped_run.gmap.means, semantic_run.gmap.means)
    m, ref = overlapped_run.metrics, semantic_run.metrics
    assert m["semantic_miou"] >= ref["semantic_miou"] - 0.05, (m["semantic_miou"], ref["semantic_miou"])
    assert m["semantic_consistency"] >= 0.85, m  # the serial run's bound (its spread, above)
    assert m["semantic_agreement"] > 0.95, m
    assert len(list((overlapped_run.out_dir / "semantics").glob("instance*.png"))) == FRAMES
    assert float((overlapped_run.gmap.instance_ids >= 0).float().mean()) > 0.95


def test_overlapped_pipeline_labelled_before_the_first_iteration_is_the_serial_one(small_scene, semantic_run, tmp_path):  # noqa: F811
    """overlap_iters 0: the frame is labelled before its first mapping iteration, and the new
    Gaussians, made with zero channels, take their pixel's code from label_unlabelled: exactly the
    serial pipeline's map."""
    run = run_slam(semantic_config(small_scene, "semantics.pipeline=overlapped", "semantics.overlap_iters=0"),
                   tmp_path / "run", progress=False)
    torch.testing.assert_close(run.gmap.features, semantic_run.gmap.features, rtol=0, atol=0)
    assert run.metrics["semantic_miou"] == semantic_run.metrics["semantic_miou"]


def test_old_checkpoint_format_is_refused_clearly(small_scene, tmp_path):  # noqa: F811
    out = tmp_path / "old"
    out.mkdir()
    torch.save({"format": 1, "map": {}}, out / "checkpoint.pt")
    with pytest.raises(ValueError, match="format 1.*format 2.*without --resume"):
        run_slam(semantic_config(small_scene), out, progress=False, resume=True)


class FlakySegmenter:
    """The scene's own masks, except for one frame without any and one with masks of another size."""

    def segment(self, frame):
        from stamics_warp.semantics.masks import masks_from_instance_map

        if frame.index == 2:
            return torch.zeros(0, *frame.depth.shape, dtype=torch.bool)
        if frame.index == 4:
            return torch.ones(1, frame.depth.shape[0] + 1, frame.depth.shape[1], dtype=torch.bool)
        return masks_from_instance_map(frame.instance_ids)[0]


def test_frames_the_front_end_cannot_use_are_skipped_with_a_warning(small_scene, tmp_path, monkeypatch):  # noqa: F811
    import stamics_warp.semantics.frontend as frontend

    monkeypatch.setattr(frontend, "build_segmenter", lambda cfg: FlakySegmenter())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = run_slam(semantic_config(small_scene), tmp_path / "flaky", progress=False)
    messages = [str(w.message) for w in caught]
    assert any("frame 2" in m and "no mask" in m for m in messages), messages
    assert any("frame 4" in m and "skipped for semantics" in m for m in messages), messages
    assert res.metrics["frames"] == FRAMES and res.metrics["semantic_miou"] > 0.5


def test_segmenting_beside_tracking_gives_the_same_targets(small_scene):  # noqa: F811
    """prefetch (the GPU runs' worker thread) changes when frames are segmented, not the result."""
    from stamics_warp.semantics.config import SemanticsConfig
    from stamics_warp.semantics.map_semantics import MapSemantics

    ds = open_dataset(DatasetKind.GENERATED, small_scene, LoadOptions())
    cfg = SemanticsConfig(segmenter="gt")
    inline, worker = MapSemantics(cfg, torch.device("cpu")), MapSemantics(cfg, torch.device("cpu"), background=True)
    for i in range(FRAMES):
        frame = ds[i]
        worker.prefetch(frame)
        a = inline.observe(frame, frame.c2w)
        b = worker.observe(frame, frame.c2w)
        assert torch.equal(a.ids, b.ids)


def test_evaluate_script_reproduces_the_semantic_metrics(semantic_run):
    import scripts_evaluate as mod

    before = json.loads((semantic_run.out_dir / "metrics.json").read_text())
    assert mod.main([str(semantic_run.out_dir), "--device", "cpu", "--no-progress"]) == 0
    after = json.loads((semantic_run.out_dir / "metrics.json").read_text())
    for key in ("semantic_miou", "semantic_consistency", "semantic_agreement", "seg_l1", "frontend_miou"):
        assert after[key] == pytest.approx(before[key], rel=1e-6), key


def test_instance_table_and_queries_on_the_finished_run(semantic_run, small_scene, capsys):  # noqa: F811
    """semantics/instances.json names every instance; query.py finds one by name and by pixel."""
    import scripts_query as query

    out = semantic_run.out_dir
    rows = json.loads((out / "semantics" / "instances.json").read_text())["instances"]
    gmap = semantic_run.gmap
    counts = {int(i): int((gmap.instance_ids == i).sum()) for i in gmap.instance_ids.unique().tolist() if i > 0}
    assert {r["id"]: r["gaussians"] for r in rows if r["gaussians"]} == counts
    named = [r for r in rows if r["source"] == "labels"]
    assert named and all(r["name"] == f"{r['class']}_{r['id']}" and r["confidence"] == 1.0 for r in named)

    # by name: the class of the instance with the most Gaussians
    biggest = max(named, key=lambda r: r["gaussians"])
    capsys.readouterr()
    assert query.main([str(out), biggest["class"], "--out", str(out / "q1")]) == 0
    printed = capsys.readouterr().out
    assert biggest["name"] in printed
    answer = json.loads((out / "q1" / "matches.json").read_text())
    assert biggest["id"] in [m["id"] for m in answer["matches"]]
    assert (out / "q1" / "render.png").is_file() and (out / "q1" / "matches.ply").is_file()
    from stamics_warp.export.ply import read_ply

    sub = read_ply(out / "q1" / "matches.ply")
    wanted = {m["id"] for m in answer["matches"]}
    assert len(sub) == sum(counts[i] for i in wanted) and set(sub.instance_ids.unique().tolist()) == wanted

    # by pixel: the instance the map shows where frame 0's ground truth has its largest object
    ds = open_dataset(DatasetKind.GENERATED, small_scene, LoadOptions())
    gt = ds[0].instance_ids
    ids, n = np.unique(gt[gt > 0], return_counts=True)
    target = int(ids[n.argmax()])
    vs, us = np.nonzero(gt == target)
    k = len(vs) // 2
    assert query.main([str(out), "--pixel", "0", str(us[k]), str(vs[k]), "--out", str(out / "q2"), "--no-export"]) == 0
    hit = json.loads((out / "q2" / "matches.json").read_text())["matches"][0]
    row = {r["id"]: r for r in rows}[hit["id"]]
    assert row["class"] == ds.labels.instance_classes[target]

    # no match: says so and lists what the map knows; bad input: one line, exit 2
    capsys.readouterr()
    assert query.main([str(out), "zebra crossing", "--no-render", "--no-export"]) == 1
    assert "no instance matches" in capsys.readouterr().out
    # a pixel the map shows no instance at: said so, exit 1
    import stamics_warp.semantics.query as q

    real = q.render_instances
    q.render_instances = lambda run, frame, device="cpu", width=None: (np.zeros_like(real(run, frame)[0]), None)
    try:
        capsys.readouterr()
        assert query.main([str(out), "--pixel", "0", "1", "1", "--no-render", "--no-export"]) == 1
        assert "no instance at pixel (1, 1) of frame 0" in capsys.readouterr().out
    finally:
        q.render_instances = real
    assert query.main([str(out), "  "]) == 2
    assert query.main([str(out), "--pixel", "0", "5000", "1"]) == 2
    assert query.main([str(out), "--pixel", "99", "1", "1"]) == 2
    assert query.main([str(out / "nope"), "ball"]) == 2
    err = capsys.readouterr().err
    assert "empty query" in err and "outside the" in err and "not found" in err


class BallClassifier:
    """Says "soccer ball" for every mask: the namer's path without a network."""

    def classify(self, frame, masks):
        from stamics_warp.semantics.vocabulary import imagenet_classes

        probs = torch.full((masks.shape[0], 1000), 0.4 / 999)
        probs[:, imagenet_classes().index("soccer ball")] = 0.6
        return probs


def test_classifier_names_flow_into_classes_and_the_instance_table(small_scene, tmp_path):  # noqa: F811
    from stamics_warp.semantics.config import NamingConfig, SemanticsConfig
    from stamics_warp.semantics.frontend import SemanticFrontEnd
    from stamics_warp.semantics.map_semantics import MapSemantics, NameSource

    ds = open_dataset(DatasetKind.GENERATED, small_scene, LoadOptions())
    cfg = SemanticsConfig(segmenter="gt", window_size=3, naming=NamingConfig(every=1))  # every frame's masks
    sem = MapSemantics(cfg, torch.device("cpu"), tmp_path, labels=None,
                       frontend=SemanticFrontEnd(cfg, classifier=BallClassifier()))
    for i in range(FRAMES):
        sem.observe(ds[i], ds[i].c2w)
    sem.flush()
    classes = sem.instance_classes()
    assert classes and all(c.source is NameSource.IMAGENET and c.class_name == "ball" for c in classes.values())
    assert len({c.class_id for c in classes.values()}) == 1  # one class id per word
    assert all(c.confidence == pytest.approx(0.6 + 8 * 0.4 / 999, rel=1e-4) for c in classes.values())  # 9 ball classes
    features = torch.stack([sem.codes.code(i) for i in sorted(classes)])
    inst, cls, names, instance_names = sem.decode_gaussians(features)
    assert set(names.values()) == {"ball"} and all(n == f"ball_{i}" for i, n in instance_names.items())
    rows = json.loads(sem.write_instance_table(inst).read_text())["instances"]
    assert {r["id"] for r in rows} == set(classes) and all(r["gaussians"] == 1 and r["views"] >= 1 for r in rows)
