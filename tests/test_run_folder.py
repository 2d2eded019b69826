"""The rule for running into an output folder again (stamics_warp.run_folder)."""
from __future__ import annotations

import sys

import pytest

from stamics_warp.atomic import temporary_name
from stamics_warp.run_folder import RunFolderError, RunFolderMode, check_run_folder


def finished_run(folder):
    """The files a finished run with semantics leaves, plus a leftover temporary file of a kill."""
    (folder / "renders").mkdir(parents=True)
    (folder / "semantics").mkdir()
    for name in ("checkpoint.pt", "config.yaml", "metrics.json", "traj_est.txt", "traj_gt.txt", "trajectory.png",
                 "semantics_strip.png", "map.usdc", "map.ply", "scene.usda"):
        (folder / name).write_text("x")
    (folder / "renders" / "frame000012.png").write_text("x")
    (folder / "semantics" / "instance000003.png").write_text("x")
    (folder / "semantics" / "aliases.json").write_text("{}")
    temporary_name(folder / "map.usdc").write_text("half")
    temporary_name(folder / "semantics" / "instance000004.png").write_text("half")
    return folder


def test_missing_or_empty_folder_is_a_new_run(tmp_path):
    assert check_run_folder(tmp_path / "new").mode is RunFolderMode.NEW
    (tmp_path / "empty").mkdir()
    assert check_run_folder(tmp_path / "empty").mode is RunFolderMode.NEW
    assert check_run_folder(tmp_path / "empty", overwrite=True).mode is RunFolderMode.NEW


def test_a_finished_run_is_refused_without_a_flag(tmp_path):
    out = finished_run(tmp_path / "out")
    with pytest.raises(RunFolderError, match=r"out already holds a run \(.*checkpoint.pt.*\): --resume continues it, "
                                             r"--overwrite replaces it"):
        check_run_folder(out)
    assert check_run_folder(out, resume=True).mode is RunFolderMode.RESUME
    with pytest.raises(RunFolderError, match="contradict"):
        check_run_folder(out, resume=True, overwrite=True)


def test_overwrite_removes_exactly_the_run_files(tmp_path):
    out = finished_run(tmp_path / "out")
    plan = check_run_folder(out, overwrite=True)
    assert plan.mode is RunFolderMode.OVERWRITE
    assert (out / "checkpoint.pt").is_file()  # checking removes nothing
    plan.apply()
    assert out.is_dir() and list(out.iterdir()) == []


@pytest.mark.parametrize("extra, named", [
    ("notes.txt", "notes.txt"),
    ("renders/my_figure.png", "renders/my_figure.png"),
    ("semantics/labels_by_hand.json", "semantics/labels_by_hand.json"),
    ("backup/", "backup/"),
])
def test_overwrite_refuses_a_folder_holding_other_files(tmp_path, extra, named):
    out = finished_run(tmp_path / "out")
    target = out / extra.rstrip("/")
    target.mkdir() if extra.endswith("/") else target.write_text("mine")
    with pytest.raises(RunFolderError, match=rf"holds files that no run wrote \({named}\): --overwrite removes only"):
        check_run_folder(out, overwrite=True)
    assert target.exists() and (out / "checkpoint.pt").is_file()


def test_a_folder_of_other_files_is_no_run(tmp_path):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "rgb.txt").write_text("x")
    with pytest.raises(RunFolderError, match=r"data is not empty and holds no run \(rgb.txt\)"):
        check_run_folder(tmp_path / "data")
    (tmp_path / "file").write_text("x")
    with pytest.raises(RunFolderError, match="is a file"):
        check_run_folder(tmp_path / "file", overwrite=True)


def test_ablation_checks_every_run_folder_before_the_first_run(tmp_path, capsys):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("ablation", Path(__file__).resolve().parents[1] / "scripts" / "ablation.py")
    ablation = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ablation)
    finished_run(tmp_path / "default_with_semantics_seed0")  # the second run's folder holds an earlier run
    argv = ["--scenes", "default", "--variants", "without semantics", "with semantics", "--out", str(tmp_path),
            "--device", "cpu", "--no-progress"]
    assert ablation.main(argv) == 2
    assert "default_with_semantics_seed0 already holds a run" in capsys.readouterr().err
    assert not (tmp_path / "default_without_semantics_seed0").exists()  # the first run never started


def test_an_interruption_before_the_first_checkpoint_says_nothing_is_kept(tmp_path):
    from stamics_warp.run_folder import interrupted_message

    assert interrupted_message(tmp_path) == f"interrupted before the first checkpoint: {tmp_path} holds nothing to resume"
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")  # unreadable: the message still comes
    assert interrupted_message(tmp_path).startswith(f"interrupted: {tmp_path / 'checkpoint.pt'} keeps the frames of its last")


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_sigterm_stops_a_run_as_ctrl_c_does_and_its_handler_comes_back():
    import os
    import signal

    from stamics_warp.run_folder import sigterm_as_interrupt

    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        with sigterm_as_interrupt():
            os.kill(os.getpid(), signal.SIGTERM)  # Python runs the handler at its next instruction
            for _ in range(1000):
                pass
    assert signal.getsignal(signal.SIGTERM) == before
