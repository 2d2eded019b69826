"""End-to-end SLAM on a small generated scene (CPU): accuracy against ground truth, resuming,
outputs, and failure modes."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from stamics_warp.config import load_config
from stamics_warp.data.generated import SceneSpec, generate_scene
from stamics_warp.eval.trajectory import read_tum
from stamics_warp.slam import run_slam, warm_up

FRAMES = 6


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("scene") / "small"
    generate_scene(root, SceneSpec(seed=3, num_frames=FRAMES, width=96, height=72))
    return root


SCENE_KEYS = (f"data.scene_frames={FRAMES}", "data.scene_width=96", "data.scene_height=72", "data.scene_seed=3")


def small_config(scene: Path, *extra: str):
    # One render thread: on this 96x72 scene the last bits of the gradients' sums, which the
    # thread count moves (RenderSettings.cpu_threads), swing ATE over 0.14-0.25 cm (1-7 threads)
    # and the map's instance mIoU over 0.74-0.77 (1-3 threads, measured); the bounds below hold
    # for one count, whatever cores the machine has. test_render.py checks the threaded render.
    return load_config("default", [f"data.root={scene}", *SCENE_KEYS, "device=cpu", "mapping.iters=12", "render.cpu_threads=1",
                                   "output.checkpoint_every=2", "output.export_usd=false", *extra])


@pytest.fixture(scope="module")
def full_run(small_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "full"
    return run_slam(small_config(small_scene), out, progress=False)


def test_tracks_within_tolerance_of_ground_truth(full_run):
    from stamics_warp.eval.trajectory import ate

    m = full_run.metrics
    assert m["frames"] == FRAMES
    # 96x72 pixels, 40 tracking iterations: 0.18 cm measured (one render thread); the tolerance
    # is 0.25 cm, and half what a camera that never moved would score (the truth moves about
    # 1.2 cm: 0.40 cm).
    _, gt = read_tum(full_run.out_dir / "traj_gt.txt")
    static = ate(np.repeat(gt[:1], len(gt), axis=0), gt).rmse_m * 100
    assert m["ate_rmse_cm"] < 0.25, m
    assert m["ate_rmse_cm"] < 0.5 * static, (m["ate_rmse_cm"], static)
    assert m["psnr_db"] > 25.0, m
    assert m["depth_l1_cm"] < 2.0, m
    assert np.isfinite(full_run.est_c2w).all()


def test_outputs_written(full_run):
    out = full_run.out_dir
    for name in ("metrics.json", "traj_est.txt", "traj_gt.txt", "trajectory.png", "checkpoint.pt", "map.ply", "config.yaml"):
        assert (out / name).is_file(), name
    assert list((out / "renders").glob("*.png"))
    m = full_run.metrics  # memory high-water marks (MiB): the host's on the CPU, no GPU figures
    assert m["host_peak_rss_mib"] > 0 and m["torch_peak_mib"] is None and m["warp_mempool_peak_mib"] is None
    stats = torch.load(out / "checkpoint.pt", weights_only=True)["stats"]  # and every frame's
    assert len(stats) == FRAMES and all(s["host_peak_rss_mib"] > 0 for s in stats)
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"ate_rmse_cm", "ate_mean_cm", "psnr_db", "ssim", "depth_l1_cm", "seconds_per_frame",
            "first_frame_seconds", "seconds_per_frame_after_first", "mapping_seconds_per_frame",
            "first_frame_mapping_seconds", "startup_seconds"} <= set(metrics)
    assert metrics["startup_seconds"] > 0
    assert 0 < metrics["first_frame_mapping_seconds"] <= metrics["first_frame_seconds"]
    assert metrics["mapping_seconds_per_frame"] + metrics["tracking_seconds_per_frame"] <= metrics["seconds_per_frame"]
    assert metrics["seconds_per_frame"] == pytest.approx(
        (metrics["first_frame_seconds"] + (FRAMES - 1) * metrics["seconds_per_frame_after_first"]) / FRAMES)
    ts, est = read_tum(out / "traj_est.txt")
    assert est.shape == (FRAMES, 4, 4)
    np.testing.assert_allclose(est, full_run.est_c2w, atol=1e-5)


def test_warm_up_leaves_the_global_random_stream_alone(small_scene):
    cfg = small_config(small_scene, "tracking.coarse_iters=2")  # the coarse stage is warmed up too
    before = torch.get_rng_state()
    assert warm_up(cfg, torch.device("cpu")) > 0
    assert torch.equal(torch.get_rng_state(), before)


# Run in a process of its own: Warp loads a module once per process, so in the test process a
# kernel an earlier test launched would not show up as loaded whatever warm_up does.
WARM_UP_PROBE = textwrap.dedent("""
    import sys
    from stamics_warp import slam
    from stamics_warp.config import load_config

    warm_up = slam.warm_up

    def marked(*args):
        seconds = warm_up(*args)
        print("WARM-UP DONE", flush=True)
        return seconds

    slam.warm_up = marked
    slam.run_slam(load_config("default", sys.argv[2:]), sys.argv[1], progress=False, stop_after=3)
""")


def test_warm_up_loads_every_kernel_the_run_launches(small_scene, tmp_path):
    # frame 0 compiled what warm_up had left out: the semantic backward without the geometry's
    # gradients (semantics.geometry_grad off) and the strided semantic pass (0.5-0.9 s on an H100)
    keys = [f"data.root={small_scene}", *SCENE_KEYS, "device=cpu", "mapping.iters=6", "render.cpu_threads=1",
            "output.export_usd=false"]
    env = {**os.environ, "STAMICS_WARP_VERBOSE": "1"}  # Warp prints a line for every module it loads
    done = subprocess.run([sys.executable, "-c", WARM_UP_PROBE, str(tmp_path / "run"), *keys], capture_output=True,
                          text=True, timeout=600, cwd=Path(__file__).resolve().parents[1], env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    before, marker, after = done.stdout.partition("WARM-UP DONE")
    assert marker and re.search(r"load on device", before), done.stdout[-3000:]  # the probe sees loads
    assert not re.findall(r"^Module .*load on device.*$", after, flags=re.M), after


def test_resume_gives_the_same_result(small_scene, full_run, tmp_path):
    out = tmp_path / "resumed"
    cfg = small_config(small_scene)
    partial = run_slam(cfg, out, progress=False, stop_after=3)
    assert partial.est_c2w.shape[0] == 3 and (out / "checkpoint.pt").is_file()
    resumed = run_slam(cfg, out, progress=False, resume=True)
    np.testing.assert_allclose(resumed.est_c2w, full_run.est_c2w, atol=1e-6)
    assert len(resumed.gmap) == len(full_run.gmap)
    torch.testing.assert_close(resumed.gmap.means, full_run.gmap.means)


def test_resume_with_exposure_gives_the_same_result(small_scene, tmp_path):
    """The frames' estimated exposures are part of the checkpoint: resumed keyframes get the
    colours they were mapped with."""
    cfg = small_config(small_scene, "tracking.exposure=true")
    whole = run_slam(cfg, tmp_path / "whole", progress=False)
    run_slam(cfg, tmp_path / "resumed", progress=False, stop_after=3)
    resumed = run_slam(cfg, tmp_path / "resumed", progress=False, resume=True)
    np.testing.assert_allclose(resumed.est_c2w, whole.est_c2w, atol=1e-6)
    torch.testing.assert_close(resumed.gmap.colors, whole.gmap.colors)
    exposures = torch.load(tmp_path / "whole" / "checkpoint.pt", weights_only=False)["exposures"]
    assert len(exposures) == FRAMES and torch.equal(exposures[0], torch.zeros(2))
    assert all(torch.isfinite(e).all() and float(e.abs().max()) < 0.1 for e in exposures)  # the scene has none
    assert whole.metrics["ate_rmse_cm"] < 0.25


def test_resume_without_checkpoint_is_clear(small_scene, tmp_path):
    with pytest.raises(FileNotFoundError, match="checkpoint"):
        run_slam(small_config(small_scene), tmp_path / "none", progress=False, resume=True)


def test_empty_depth_frame_is_reported(small_scene, tmp_path):
    import shutil

    import cv2

    scene = tmp_path / "holes"
    shutil.copytree(small_scene, scene)
    depth_file = scene / "results" / "depth000002.png"
    d = cv2.imread(str(depth_file), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(depth_file), np.zeros_like(d))
    with pytest.raises(ValueError, match="frame 2.*no valid depth"):
        run_slam(small_config(scene), tmp_path / "out", progress=False)
    # the work before the bad frame is kept
    assert (tmp_path / "out" / "checkpoint.pt").is_file()


def test_reconstruct_cli_reports_bad_config(capsys):
    from scripts_reconstruct import main

    assert main(["--cfg", "default", "--set", "tracking.iterz=3"]) == 2
    assert "unknown key" in capsys.readouterr().err


@pytest.mark.parametrize("args, message", [
    (["--frames", "0"], "--frames must be >= 1"),
    (["--frames", "-3"], "--frames must be >= 1"),
    (["--set", "mapping.every=0"], "mapping: every must be >= 1"),
    (["--set", "output.checkpoint_every=0"], "checkpoint_every must be >= 1"),
    (["--set", "mapping.iters=-5"], "iters must be >= 0"),
    (["--set", "mapping.lr_means=.nan"], "lr_means must be a finite number"),
    (["--device", "gpu"], "device must be cpu, cuda"),
])
def test_reconstruct_cli_refuses_simple_mistakes_before_any_work(args, message, tmp_path, capsys):
    from scripts_reconstruct import main

    out = tmp_path / "out"
    assert main(["--cfg", "default", "--out", str(out), "--no-progress", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err  # one line, no traceback
    assert not out.exists()  # checked before anything was written


def test_reconstruct_cli_refuses_an_output_path_that_is_a_file(tmp_path, capsys):
    from scripts_reconstruct import main

    target = tmp_path / "taken"
    target.write_text("not a folder")
    assert main(["--cfg", "default", "--out", str(target), "--no-progress"]) == 2
    assert "is a file" in capsys.readouterr().err
    assert main(["--cfg", "default", "--out", str(target / "inside"), "--no-progress"]) == 2  # mkdir's OSError
    assert "is not writable" in capsys.readouterr().err
    assert target.read_text() == "not a folder"


def test_evaluate_script_reproduces_metrics(full_run):
    import scripts_evaluate as mod

    before = json.loads((full_run.out_dir / "metrics.json").read_text())
    renders = sorted(p.name for p in (full_run.out_dir / "renders").iterdir())
    (full_run.out_dir / "renders" / "frame000099.png").write_bytes(b"an earlier evaluation's picture")
    assert mod.main([str(full_run.out_dir), "--device", "cpu", "--no-progress"]) == 0
    after = json.loads((full_run.out_dir / "metrics.json").read_text())
    for key in ("ate_rmse_cm", "psnr_db", "depth_l1_cm", "frames"):
        assert after[key] == pytest.approx(before[key], rel=1e-6), key
    assert sorted(p.name for p in (full_run.out_dir / "renders").iterdir()) == renders  # no stale picture
    assert mod.main([str(full_run.out_dir / "nope"), "--no-progress"]) == 2


def test_reconstruct_cli_reports_missing_data(tmp_path, capsys):
    from scripts_reconstruct import main

    missing = tmp_path / "no_such_sequence"
    assert main(["--cfg", "replica", "--data", str(missing), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    assert str(missing) in capsys.readouterr().err


def test_losses_without_mask_indexing_match_indexed_definitions():
    """The sync-free losses (mask products) equal their boolean-indexed definitions."""
    from stamics_warp.config import MappingConfig, TrackingConfig
    from stamics_warp.mapping import mapping_loss
    from stamics_warp.render import RenderOutput
    from stamics_warp.tracking import tracking_loss, tracking_weights

    g = torch.Generator().manual_seed(0)
    h, w = 24, 32
    out = RenderOutput(color=torch.rand(h, w, 3, generator=g), depth=torch.rand(h, w, generator=g) * 2,
                       silhouette=torch.rand(h, w, generator=g) * 0.5 + 0.5, features=torch.zeros(h, w, 0),
                       depth_sq=torch.zeros(h, w))
    rgb, depth = torch.rand(h, w, 3, generator=g), torch.rand(h, w, generator=g) * 2
    depth[:5] = 0.0  # invalid rows
    mask = (depth > 0) & (out.silhouette > 0.7)
    cfg = TrackingConfig()
    sil = out.silhouette
    expected = (cfg.depth_weight * (out.depth / sil - depth).abs()[mask].sum()
                + cfg.color_weight * (out.color / sil[..., None] - rgb).abs().sum(-1)[mask].sum())
    assert torch.allclose(tracking_loss(out, rgb, depth, cfg, tracking_weights(mask, depth, cfg)), expected, rtol=1e-5)

    mcfg = MappingConfig(ssim_weight=0.0)
    valid = depth > 0
    expected_map = (mcfg.depth_weight * (out.depth / sil - depth).abs()[valid].mean()
                    + mcfg.color_weight * (out.color - rgb).abs().mean()
                    + mcfg.silhouette_weight * (1 - sil)[valid].mean())
    assert torch.allclose(mapping_loss(out, rgb, depth, mcfg), expected_map, rtol=1e-5)


def test_splatam_protocol_metrics(small_scene, full_run):
    """splatam_* figures: every n-th frame, images zeroed where depth is missing, PSNR over all
    pixels (SplaTAM's evaluation), computed here by hand from the same renders."""
    from stamics_warp.data import DatasetKind, LoadOptions, open_dataset
    from stamics_warp.outputs import evaluate_rendering
    from stamics_warp.render import render_map

    ds = open_dataset(DatasetKind.GENERATED, small_scene, LoadOptions())
    w2c = [torch.from_numpy(np.linalg.inv(c)).float() for c in full_run.est_c2w]
    metrics, _ = evaluate_rendering(full_run.gmap, ds, w2c, torch.device("cpu"), every=1, progress=False, splatam_every=2)
    assert metrics["splatam_evaluated_frames"] == [0, 2, 4]
    expected = []
    for i in (0, 2, 4):
        frame = ds[i]
        img = render_map(full_run.gmap, w2c[i], ds.intrinsics).color.clamp(0, 1).numpy()
        valid = (frame.depth > 0)[..., None]
        mse = np.mean((img * valid - frame.rgb * valid) ** 2)
        expected.append(10 * np.log10(1.0 / mse))
    assert abs(metrics["splatam_psnr_db"] - float(np.mean(expected))) < 1e-3
    assert metrics["evaluated_frames"] == FRAMES


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _cli_scene_args(scene: Path) -> list[str]:
    return ["--data", str(scene), "--device", "cpu", "--no-progress",
            *(a for key in SCENE_KEYS for a in ("--set", key))]


def test_rerunning_into_a_finished_folder_is_refused_before_any_work(small_scene, full_run, capsys):
    """The README demo run twice: one line naming the folder and --resume / --overwrite, exit 2,
    and the finished run's files (config.yaml, metrics, checkpoint, renders) as they were."""
    from scripts_reconstruct import main

    out = full_run.out_dir
    before = _snapshot(out)
    assert main(["--cfg", "default", "--out", str(out), *_cli_scene_args(small_scene)]) == 2
    err = capsys.readouterr().err
    assert f"output folder {out} already holds a run" in err and "--resume" in err and "--overwrite" in err, err
    assert err.count("\n") == 1, err
    assert _snapshot(out) == before


def test_overwrite_clears_the_previous_run_and_nothing_else(small_scene, full_run, tmp_path):
    import shutil

    out = tmp_path / "again"
    shutil.copytree(full_run.out_dir, out)
    (out / "renders" / "frame000099.png").write_bytes(b"stale")  # a picture no later evaluation writes
    (out / "notes.txt").write_text("mine")
    before = _snapshot(out)
    with pytest.raises(ValueError, match=r"holds files that no run wrote \(notes.txt\)"):
        run_slam(small_config(small_scene), out, progress=False, overwrite=True)
    assert _snapshot(out) == before
    (out / "notes.txt").unlink()
    partial = run_slam(small_config(small_scene, "mapping.iters=2"), out, progress=False, overwrite=True, stop_after=1)
    assert partial.est_c2w.shape[0] == 1
    # no stale metrics, maps, renders or later frames' targets: only what one frame of the new run wrote
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint.pt", "config.yaml", "semantics"]
    # the instance table of this run's checkpoint (and frame 0's target once its window has closed)
    assert {p.name for p in (out / "semantics").iterdir()} <= {"instance000000.png", "instances.json"}
    assert "iters: 2" in (out / "config.yaml").read_text()


def test_resume_with_fewer_frames_than_the_checkpoint_holds_is_refused(small_scene, full_run):
    out = full_run.out_dir
    before = _snapshot(out)
    with pytest.raises(ValueError, match=rf"{out / 'checkpoint.pt'} already holds {FRAMES} processed frames, more "
                                         r"than --frames 3: resume with --frames 6 or more"):
        run_slam(small_config(small_scene), out, progress=False, resume=True, max_frames=3)
    assert _snapshot(out) == before


@pytest.mark.parametrize("extra, differs", [
    (["data.kind=replica"], "kind generated (checkpoint) vs replica (given)"),  # the same folder read as Replica
    (["data.resize=[48,36]"], "resize None (checkpoint) vs [48, 36] (given)"),
    (["data.scene_seed=4"], "scene_seed 3 (checkpoint) vs 4 (given)"),
])
def test_resume_with_other_data_is_refused_naming_what_differs(small_scene, full_run, extra, differs):
    out = full_run.out_dir
    before = _snapshot(out)
    with pytest.raises(ValueError, match=re.escape(f"{out / 'checkpoint.pt'}: written for other data than this resume "
                                                   f"reads: ") + ".*" + re.escape(differs)):
        run_slam(small_config(small_scene, *extra), out, progress=False, resume=True)
    assert _snapshot(out) == before


def test_resume_cli_with_another_datasets_config_is_one_line(small_scene, full_run, tmp_path, capsys):
    """--cfg replica on a checkpoint of the generated scene (issue 19: PSNR 7.96 behind a warning)."""
    import shutil

    from scripts_reconstruct import main

    other = tmp_path / "room"
    shutil.copytree(small_scene, other)
    (other / "scene.json").unlink()  # now a plain Replica-layout folder of another name
    out = full_run.out_dir
    before = _snapshot(out)
    assert main(["--cfg", "replica", "--data", str(other), "--out", str(out), "--resume", "--device", "cpu",
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "kind generated (checkpoint) vs replica (given)" in err, err
    assert "name small (checkpoint) vs room (given)" in err, err
    assert _snapshot(out) == before


def test_evaluate_with_other_data_is_refused(small_scene, full_run, tmp_path, capsys):
    import shutil

    import scripts_evaluate as mod

    moved = tmp_path / "elsewhere" / "small"  # a moved copy keeps its name: accepted
    shutil.copytree(small_scene, moved)
    other = tmp_path / "other"
    shutil.copytree(small_scene, other)
    before = _snapshot(full_run.out_dir)
    assert mod.main([str(full_run.out_dir), "--data", str(other), "--device", "cpu", "--no-progress"]) == 2
    assert "written for other data than this evaluate reads: name small (checkpoint) vs other" in capsys.readouterr().err
    assert _snapshot(full_run.out_dir) == before
    assert mod.main([str(full_run.out_dir), "--data", str(moved), "--device", "cpu", "--no-progress"]) == 0


def test_the_run_records_its_data_and_gravity_and_levels_its_map(small_scene, full_run):
    """checkpoint.pt carries the data identity and the generated scene's up direction; map.ply is
    written levelled by it (Y up), so export_usd.py levels its stages the same way later."""
    from stamics_warp.data import DatasetKind, LoadOptions, open_dataset
    from stamics_warp.export import load_checkpoint_for_export
    from stamics_warp.export.ply import _parse_header
    from stamics_warp.gravity import UpSource, dataset_up

    payload = torch.load(full_run.out_dir / "checkpoint.pt", weights_only=True)
    assert payload["data"]["kind"] == "generated" and payload["data"]["name"] == small_scene.name
    expected = dataset_up(open_dataset(DatasetKind.GENERATED, small_scene, LoadOptions()))
    up = load_checkpoint_for_export(full_run.out_dir).up
    assert up.source is UpSource.GENERATED_SCENE
    np.testing.assert_allclose(up.vector, expected.vector, atol=1e-12)
    ply = full_run.out_dir / "map.ply"
    comments = _parse_header(ply, ply.read_bytes()).comments
    level = np.array(json.loads(next(c for c in comments if c.startswith("stamics_world_to_file ")).split(" ", 1)[1]))
    np.testing.assert_allclose(level[:3, :3] @ up.vector, [0.0, 1.0, 0.0], atol=1e-9)


def test_keyframe_cap_bounds_the_keyframes_and_keeps_tracking(small_scene, tmp_path):
    """mapping.max_keyframes: a keyframe every frame, at most 3 held; the run still tracks, the
    checkpoint holds 3 keyframes, the latest among them, and a resumed run (which judges its
    held keyframes again) ends where an uninterrupted one does."""
    cfg = small_config(small_scene, "mapping.keyframe_every=1", "mapping.max_keyframes=3")
    capped = run_slam(cfg, tmp_path / "capped", progress=False)
    held = torch.load(tmp_path / "capped" / "checkpoint.pt", weights_only=False)["keyframe_ids"]
    assert len(held) == 3 and held[-1] == FRAMES - 1 and held == sorted(held)
    assert capped.metrics["ate_rmse_cm"] < 0.25, capped.metrics
    run_slam(cfg, tmp_path / "resumed", progress=False, stop_after=4)
    resumed = run_slam(cfg, tmp_path / "resumed", progress=False, resume=True)
    np.testing.assert_allclose(resumed.est_c2w, capped.est_c2w, atol=1e-6)
    assert torch.load(tmp_path / "resumed" / "checkpoint.pt", weights_only=False)["keyframe_ids"] == held


def test_gaussian_budget_bounds_the_map_and_keeps_tracking(small_scene, full_run, tmp_path):
    """mapping.max_gaussians below the first frame's map (6,912): no frame ends over it, the run
    still tracks and maps within the full run's bounds, and a resumed run ends where an
    uninterrupted one does."""
    budget = 7000  # the full run ends at 7,551
    cfg = small_config(small_scene, f"mapping.max_gaussians={budget}")
    capped = run_slam(cfg, tmp_path / "capped", progress=False)
    stats = torch.load(tmp_path / "capped" / "checkpoint.pt", weights_only=True)["stats"]
    assert max(s["gaussians"] for s in stats) <= budget
    assert sum(s["over_budget_removed"] for s in stats) > 0
    assert len(capped.gmap) < len(full_run.gmap)
    # measured: ATE 0.185 cm, PSNR 33.8 dB, depth L1 1.45 cm (full run: 0.180, 34.1, 1.11)
    assert capped.metrics["ate_rmse_cm"] < 0.25, capped.metrics
    assert capped.metrics["psnr_db"] > full_run.metrics["psnr_db"] - 1.0, capped.metrics
    assert capped.metrics["depth_l1_cm"] < 2.0, capped.metrics
    run_slam(cfg, tmp_path / "resumed", progress=False, stop_after=3)
    resumed = run_slam(cfg, tmp_path / "resumed", progress=False, resume=True)
    np.testing.assert_allclose(resumed.est_c2w, capped.est_c2w, atol=1e-6)
    assert len(resumed.gmap) == len(capped.gmap)


@pytest.mark.parametrize("value, message", [("1", "at least 2"), ("-1", "max_keyframes")])
def test_keyframe_cap_rejects_bad_values(value, message):
    with pytest.raises(ValueError, match=message):
        load_config("default", [f"mapping.max_keyframes={value}"])


def test_an_interrupted_run_says_what_it_keeps_and_resumes_to_the_same_result(small_scene, full_run, tmp_path, capsys,
                                                                              monkeypatch):
    """Ctrl-C during a run: one line naming the checkpoint, its frames and --resume, exit 130; the
    same command with --resume then finishes with the uninterrupted run's poses."""
    import stamics_warp.slam as slam_module
    from scripts_reconstruct import main

    real_run_slam = slam_module.run_slam

    def stopped_after_frame_4(*args, **kwargs):
        real_run_slam(*args, **{**kwargs, "stop_after": 4})
        raise KeyboardInterrupt

    out = tmp_path / "stopped"
    args = ["--cfg", "default", "--out", str(out), *_cli_scene_args(small_scene),
            "--set", "mapping.iters=12", "--set", "render.cpu_threads=1", "--set", "output.checkpoint_every=2",
            "--set", "output.export_usd=false"]
    monkeypatch.setattr(slam_module, "run_slam", stopped_after_frame_4)
    assert main(args) == 130
    err = capsys.readouterr().err.strip()
    assert err == (f"interrupted: {out / 'checkpoint.pt'} keeps 4 frames; add --resume to the same command to "
                   "continue from there"), err
    monkeypatch.setattr(slam_module, "run_slam", real_run_slam)
    assert main([*args, "--resume"]) == 0
    resumed = np.loadtxt(out / "traj_est.txt")
    assert np.array_equal(resumed, np.loadtxt(full_run.out_dir / "traj_est.txt"))


def test_check_step_refuses_non_finite_poses_and_jumps(tmp_path):
    from stamics_warp.camera import pose_matrix
    from stamics_warp.config import load_config
    from stamics_warp.slam import SLAMDiverged, check_step

    cfg = load_config("default")  # tracking.max_step_m 0.5
    prev = pose_matrix(torch.tensor([0.9, 0.1, 0.3, 0.2]), torch.tensor([0.3, -0.2, 1.0]))
    rot = pose_matrix(torch.tensor([0.8, 0.6, 0.0, 0.0]), torch.zeros(3))  # a 74 degree turn in place
    # the step is the camera centres' distance: the same centre under another rotation is no step
    centre = -prev[:3, :3].T @ prev[:3, 3]
    turned = rot @ prev
    check_step(turned, prev, 3, cfg, tmp_path / "checkpoint.pt")
    moved = prev.clone()
    moved[:3, 3] -= prev[:3, :3] @ torch.tensor([0.0, 0.6, 0.0])  # the centre 0.6 m along y
    assert torch.allclose(-moved[:3, :3].T @ moved[:3, 3], centre + torch.tensor([0.0, 0.6, 0.0]), atol=1e-6)
    with pytest.raises(SLAMDiverged, match=r"frame 3: tracked camera jumped 0\.60 m .*checkpoint\.pt"):
        check_step(moved, prev, 3, cfg, tmp_path / "checkpoint.pt")
    nan = prev.clone()
    nan[0, 3] = float("nan")
    with pytest.raises(SLAMDiverged, match="frame 4: tracking produced a non-finite pose"):
        check_step(nan, prev, 4, cfg, tmp_path / "checkpoint.pt")
