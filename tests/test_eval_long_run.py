"""Long-run figures (stamics_warp.eval.long_run) and scripts/benchmark_long_run.py on a small mesh."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from stamics_warp.camera import Intrinsics
from stamics_warp.data.replica import write_cam_params
from stamics_warp.data.trajectory import write_traj_txt
from stamics_warp.eval.long_run import FLAT_RATIO, frame_windows, is_flat, long_run_picture, windows_table

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from layouts import write_binary_ply  # noqa: E402


def _stats(seconds, gaussians=None, memory=True):
    rows = []
    for i, s in enumerate(seconds):
        row = {"frame": i, "frame_s": s, "gaussians": gaussians[i] if gaussians else 100 + i,
               "tracking_s": 0.25 * s, "mapping_s": 0.5 * s, "tracking_iters": 10 + i}
        if memory:
            row.update(torch_peak_mib=10.0 * i, warp_mempool_peak_mib=None, host_peak_rss_mib=500.0 + i,
                       device_used_mib=1000.0 + 5.0 * i)
        rows.append(row)
    return rows


def test_windows_leave_frame_zero_out_and_compare_with_the_first():
    stats = _stats([9.0, 1.0, 3.0, 2.0, 2.0, 4.0])  # frame 0's long first mapping is not a window's
    rows = frame_windows(stats, window=2)
    assert [(r.first, r.last) for r in rows] == [(1, 2), (3, 4), (5, 5)]
    assert [r.seconds_per_frame for r in rows] == [2.0, 2.0, 4.0]
    assert [r.ratio for r in rows] == [1.0, 1.0, 2.0]
    assert [r.gaussians for r in rows] == [102, 104, 105]
    assert rows[1].torch_peak_mib == 40.0 and rows[1].warp_mempool_peak_mib is None and rows[2].host_peak_rss_mib == 505.0
    assert rows[1].device_used_mib == 1020.0 and rows[1].cuda_graph_mib is None  # the window's largest
    assert not is_flat(rows) and is_flat(rows[:2]) and is_flat(rows, bound=2.0)
    assert frame_windows(stats[:1]) == []
    with pytest.raises(ValueError, match="window must be >= 1"):
        frame_windows(stats, 0)
    table = windows_table(rows)
    # the parts of the time: means over the window (semantics_s not recorded here)
    assert rows[0].tracking_s == 0.5 and rows[0].mapping_s == 1.0 and rows[0].tracking_iters == 11.5
    assert rows[0].semantics_s is None
    assert "| 5-5 | 4.000 | 2.00x | 1.000 | 2.000 | - | 15.0 | 105 | 50 | - | 505 |" in table


def test_picture_has_three_panels_and_copes_with_missing_memory():
    for memory in (True, False):
        stats = _stats([5.0] + [1.0 + 0.01 * i for i in range(30)], memory=memory)
        img = long_run_picture(stats, frame_windows(stats, 10), width=640, panel_height=150)
        assert img.shape == (450, 640, 3) and img.dtype == np.uint8
        assert (img != 255).any(axis=2)[:150].mean() > 0.01  # drawn, not blank
    assert FLAT_RATIO == 1.5


def _box_room(root: Path) -> tuple[Path, Path]:
    """A 4 m box with coloured corners, and three camera poses inside it."""
    corners = np.array([[x, y, z] for x in (-2, 2) for y in (-2, 2) for z in (-2, 2)], dtype=float)
    faces = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6], [0, 2, 6],
             [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    colours = (np.abs(corners) * 40 + np.arange(8)[:, None] * 20).astype(np.uint8)
    mesh = write_binary_ply(root / "box.ply", corners, faces, colours=colours)
    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    poses[:, 0, 3] = [0.0, 0.01, 0.02]
    (root / "seq").mkdir()
    write_traj_txt(root / "seq" / "traj.txt", poses)
    write_cam_params(root / "cam_params.json", Intrinsics(fx=40.0, fy=40.0, cx=31.5, cy=23.5, width=64, height=48), 6553.5)
    return mesh, root / "seq" / "traj.txt"


def test_benchmark_script_on_a_small_mesh(tmp_path, capsys):
    import benchmark_long_run as script

    mesh, traj = _box_room(tmp_path)
    args = ["--mesh", str(mesh), "--traj", str(traj), "--frames", "3", "--width", "32", "--height", "24",
            "--scene", str(tmp_path / "scene"), "--out", str(tmp_path / "bench"), "--device", "cpu", "--window", "1",
            "--no-progress", "--set", "semantics.enabled=false", "--set", "tracking.iters=3", "--set", "mapping.iters=3",
            "--set", "mapping.first_frame_iters=3", "--set", "output.export_usd=false", "--set", "output.export_ply=false",
            # at 32x24 a pixel's Gaussian is wider than a tenth of this small room: keep them (a map of 768)
            "--set", "mapping.prune_radius_factor=1"]
    with pytest.warns(UserWarning, match="LPIPS needs images of at least 31x31"):  # 32x24: LPIPS null, the run kept
        assert script.main(args) == 0
    report = json.loads((tmp_path / "bench" / "long_run.json").read_text())
    assert [w["first"] for w in report["windows"]] == [1, 2] and report["bound"] == 1.5
    per_frame = report["per_frame"]
    assert per_frame["frame"] == [0, 1, 2] and all(t > 0 for t in per_frame["frame_s"])
    assert per_frame["keyframe"][0] is True and per_frame["keyframe"][-1] is True  # the first and the last
    assert report["peaks_mib"]["host_peak_rss_mib"] > 0 and report["peaks_mib"]["torch_peak_mib"] is None
    assert (tmp_path / "bench" / "long_run.png").is_file() and "| 1-1 |" in (tmp_path / "bench" / "long_run.md").read_text()
    assert (tmp_path / "scene" / "scene.json").is_file()
    capsys.readouterr()
    assert script.main(args) == 2  # the run is there: --resume or --overwrite
    assert "--resume" in capsys.readouterr().err
    assert report["max_gaussians"] == 400_000 and max(w["gaussians"] for w in report["windows"]) == 768  # replica_long
    with pytest.warns(UserWarning, match="LPIPS"):  # the scene is reused, the run replaced (with a budget)
        assert script.main([*args, "--overwrite", "--set", "mapping.max_gaussians=600"]) == 0
    report = json.loads((tmp_path / "bench" / "long_run.json").read_text())
    assert report["max_gaussians"] == 600 and max(w["gaussians"] for w in report["windows"]) <= 600
    assert "budget (mapping.max_gaussians) 600" in capsys.readouterr().out
    assert script.main([*args[:1], str(tmp_path / "nope.ply"), *args[2:]]) == 2
    assert "nope.ply not found" in capsys.readouterr().err
    # --report writes the report from the checkpoint alone: the frames so far, no evaluation
    (tmp_path / "bench" / "long_run.json").unlink()
    assert script.main(["--out", str(tmp_path / "bench"), "--frames", "2000", "--window", "1", "--report"]) == 0
    report = json.loads((tmp_path / "bench" / "long_run.json").read_text())
    assert report["frames"] == 3 and report["finished"] is False and [w["first"] for w in report["windows"]] == [1, 2]
    assert report["peaks_mib"]["host_peak_rss_mib"] > 0
    assert "3 of 2000 frames run so far" in capsys.readouterr().out
    assert script.main(["--out", str(tmp_path / "elsewhere"), "--report"]) == 2
    assert "no checkpoint" in capsys.readouterr().err
