"""The plain folder layout (color/, depth/, camera.yaml, poses.txt), on files the tests write:
a generated scene stored as a user's recording, each way of pairing, and every bad input."""
from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("open3d")

from layouts import bgr8, millimetres, small_scene  # noqa: E402

from stamics_warp.camera import rotmat_to_quat  # noqa: E402
from stamics_warp.data import DatasetKind, detect_kind, open_dataset  # noqa: E402
from stamics_warp.data.base import LoadOptions  # noqa: E402
from stamics_warp.data.consistency import relative_pose, warp_residual  # noqa: E402
from stamics_warp.data.folder import FolderDataset, Pairing  # noqa: E402
from stamics_warp.data.trajectory import write_traj_txt  # noqa: E402

FRAMES = 6


def _raises(exc, *fragments: str):
    return pytest.raises(exc, match=".*".join(re.escape(f) for f in fragments))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return small_scene(tmp_path_factory.mktemp("folder"), frames=FRAMES)


def _write(src, root: Path, names: str = "rs-convert", camera: str = "yaml", poses: str | None = "tum",
           depth_ext: str = "png") -> Path:
    """The scene as a recording: names "frame" (000012.jpg / 000012.png), "rs-convert"
    (frame_Color_<ms>.png / frame_Depth_<ms + 3>.png, metadata .txt beside), or "plain" (no numbers)."""
    (root / "color").mkdir(parents=True)
    (root / "depth").mkdir()
    stamps = 1_700_000_000_000.0 + 33.366 * np.arange(len(src))  # milliseconds, as rs-convert names them
    for n in range(len(src)):
        f = src[n]
        if names == "frame":
            c_name, d_name = f"{n:06d}.jpg", f"{n:06d}"
        elif names == "rs-convert":
            c_name, d_name = f"frame_Color_{stamps[n]:.14f}.png", f"frame_Depth_{stamps[n] + 3.1:.14f}"
            (root / "color" / f"frame_Color_metadata_{stamps[n]:.14f}.txt").write_text("Frame Info:\n")
        else:
            c_name, d_name = f"colour-{'abcdefgh'[n]}.png", f"range-{'abcdefgh'[n]}"
        cv2.imwrite(str(root / "color" / c_name), bgr8(f.rgb), [cv2.IMWRITE_JPEG_QUALITY, 100] if c_name.endswith(".jpg") else [])
        if depth_ext == "raw":
            (root / "depth" / f"{d_name}.raw").write_bytes(millimetres(f.depth).astype("<u2").tobytes())
        else:
            cv2.imwrite(str(root / "depth" / f"{d_name}.png"), millimetres(f.depth))
    i = src.intrinsics
    cam = {"intrinsics": [i.fx, i.fy, i.cx, i.cy], "depth_scale": 1000.0}
    if depth_ext == "raw":
        cam.update(width=i.width, height=i.height)
    if camera == "yaml":
        (root / "camera.yaml").write_text("\n".join(f"{k}: {v}" for k, v in cam.items()) + "\n")
    elif camera == "json":
        (root / "camera.json").write_text(json.dumps(cam))
    c2w = src.gt_c2w()
    if poses == "tum":  # timestamps of the colour images, in the names' unit
        lines = ["# timestamp tx ty tz qx qy qz qw"]
        for t, p in zip(stamps, c2w):
            w, x, y, z = rotmat_to_quat(p[:3, :3])
            lines.append(" ".join(repr(float(v)) for v in (t, *p[:3, 3], x, y, z, w)))
        (root / "poses.txt").write_text("\n".join(lines) + "\n")
    elif poses == "matrix":
        write_traj_txt(root / "poses.txt", c2w)
    return root


def _check_against(ds: FolderDataset, src, exact_rgb: bool = True) -> None:
    assert len(ds) == len(src) and ds.intrinsics == src.intrinsics and ds.depth_scale == 1000.0
    for k in range(len(ds)):
        a, b = ds[k], src[k]
        if exact_rgb:
            assert np.array_equal(a.rgb, b.rgb)
        else:
            assert np.abs(a.rgb - b.rgb).mean() < 0.01
        assert np.abs(a.depth - b.depth).max() <= 0.0005 + 1e-6  # millimetre quantisation
        if a.c2w is not None:
            np.testing.assert_allclose(a.c2w, b.c2w, atol=1e-9)


def test_recording_with_timestamps_in_the_names(tmp_path: Path, scene) -> None:
    """rs-convert names: colour and depth stamps differ by 3 ms, in milliseconds; TUM poses."""
    root = _write(scene, tmp_path / "rec")
    assert detect_kind(root) is DatasetKind.FOLDER
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # every frame pairs: no warning
        ds = open_dataset(None, root)
    assert isinstance(ds, FolderDataset) and ds.pairing is Pairing.NUMBER
    _check_against(ds, scene)
    np.testing.assert_allclose(np.diff(ds.timestamps()), 33.366, atol=1e-3)  # the names' own unit
    # the files fit together: the ground truth explains the motion between frames
    a, b = ds[0], ds[4]
    gt, still = warp_residual(a, b, relative_pose(a.c2w, b.c2w)), warp_residual(a, b, np.eye(4))
    assert gt.depth_median < 0.5 * still.depth_median and gt.photometric_mean < 0.2 * still.photometric_mean


def test_pairing_by_name_and_by_order(tmp_path: Path, scene) -> None:
    by_name = FolderDataset(_write(scene, tmp_path / "a", names="frame", camera="json", poses="matrix"))
    assert by_name.pairing is Pairing.NAME
    _check_against(by_name, scene, exact_rgb=False)  # JPEG colour
    by_order = FolderDataset(_write(scene, tmp_path / "b", names="plain", poses="matrix"))
    assert by_order.pairing is Pairing.ORDER
    _check_against(by_order, scene)
    assert by_order.timestamps()[1] == pytest.approx(1 / 30)


def test_raw_depth_and_slicing(tmp_path: Path, scene) -> None:
    ds = FolderDataset(_write(scene, tmp_path / "raw", depth_ext="raw"), LoadOptions(start=1, stride=2))
    assert len(ds) == 3
    np.testing.assert_allclose(ds[1].depth, scene[3].depth, atol=0.0005 + 1e-6)
    raw = sorted((tmp_path / "raw" / "depth").glob("*.raw"))[3]
    raw.write_bytes(raw.read_bytes()[:-2])
    with _raises(ValueError, str(raw), "bytes", "width and height"):
        ds[1]


def test_given_camera_makes_the_camera_file_optional(tmp_path: Path, scene) -> None:
    root = _write(scene, tmp_path / "rec", camera="none", poses=None)
    i = scene.intrinsics
    ds = FolderDataset(root, intrinsics=[i.fx, i.fy, i.cx, i.cy], depth_scale=1000.0)
    assert ds.intrinsics == i and ds.gt_c2w() is None
    (root / "camera.yaml").write_text("intrinsics: [100.0, 100.0, 64.0, 48.0]\ndepth_scale: 500.0\n")
    ds = FolderDataset(root, intrinsics=[i.fx, i.fy, i.cx, i.cy])  # given over the file; the file's scale stays
    assert ds.intrinsics == i and ds.depth_scale == 500.0


# ----------------------------------------------------------------------------- bad input
def test_missing_camera_file(tmp_path: Path, scene) -> None:
    root = _write(scene, tmp_path / "rec", camera="none")
    with _raises(FileNotFoundError, str(root / "camera.yaml"), "data.intrinsics"):
        FolderDataset(root)
    (root / "camera.yaml").write_text("depth_scale: 1000.0\n")
    with _raises(FileNotFoundError, str(root / "camera.yaml"), "has no 'intrinsics'"):
        FolderDataset(root)
    (root / "camera.yaml").write_text("intrinsics: [100.0, 100.0, 63.5, 47.5]\n")
    with _raises(ValueError, "no depth scale", str(root / "camera.yaml"), "data.depth_scale"):
        FolderDataset(root)


@pytest.mark.parametrize("text, fragments", [
    ("intrinsics: [100.0, 100.0, 63.5]\ndepth_scale: 1000\n", ("intrinsics must be [fx, fy, cx, cy]", "4 numbers")),
    ("intrinsics: [100.0, 100.0, 63.5, 47.5]\ndepth_scale: 0\n", ("depth_scale must be a finite positive number",)),
    ("intrinsics: [100.0, 100.0, 200.0, 47.5]\ndepth_scale: 1000\n", ("principal point", "outside the 128x96 image")),
    ("intrinsics: [100.0, 100.0, 63.5, 47.5]\ndepth_scale: 1000\ndistortion: [0.1]\n", ("distortion must be",)),
    ("intrinsics: [100.0, 100.0, 63.5, 47.5]\ndepth_scale: 1000\nfocal: 3\n", ("unknown key(s) ['focal']", "valid keys")),
    ("intrinsics: [100.0, 100.0, 63.5, 47.5]\ndepth_scale: 1000\nwidth: 128\n", ("both width and height",)),
    ("intrinsics: [100.0, 100.0\n", ("not valid YAML",)),
    ("- 1\n- 2\n", ("expected a mapping",)),
])
def test_bad_camera_file(tmp_path: Path, scene, text: str, fragments: tuple) -> None:
    root = _write(scene, tmp_path / "rec", camera="none")
    (root / "camera.yaml").write_text(text)
    with _raises(ValueError, str(root / "camera.yaml"), *fragments):
        FolderDataset(root)


def test_two_camera_files_are_ambiguous(tmp_path: Path, scene) -> None:
    root = _write(scene, tmp_path / "rec")
    (root / "camera.json").write_text("{}")
    with _raises(ValueError, str(root / "camera.yaml"), str(root / "camera.json"), "keep one"):
        FolderDataset(root)


def test_poses_with_nan_or_wrong_count(tmp_path: Path, scene) -> None:
    root = _write(scene, tmp_path / "rec", poses="tum")
    lines = (root / "poses.txt").read_text().splitlines()
    lines[3] = lines[3].rsplit(" ", 1)[0] + " nan"
    (root / "poses.txt").write_text("\n".join(lines) + "\n")
    with _raises(ValueError, str(root / "poses.txt"), "line 4", "non-finite"):
        FolderDataset(root)
    poses = scene.gt_c2w()
    poses[2, 1, 3] = np.nan
    write_traj_txt(root / "poses.txt", poses)
    with _raises(ValueError, str(root / "poses.txt"), "line 3", "non-finite"):
        FolderDataset(root)
    write_traj_txt(root / "poses.txt", scene.gt_c2w()[:4])
    with _raises(ValueError, str(root / "poses.txt"), "has 4 poses", "6 colour images"):
        FolderDataset(root)
    (root / "poses.txt").write_text("1 2 3 4 5\n")
    with _raises(ValueError, str(root / "poses.txt"), "5 numbers", "expected 8", "or 16"):
        FolderDataset(root)
    (root / "poses.txt").write_text("# timestamp tx ty tz qx qy qz qw\n")
    with pytest.warns(UserWarning, match=re.escape(str(root / "poses.txt")) + ".*no poses"):
        assert FolderDataset(root).gt_c2w() is None


def test_tum_poses_need_numbers_in_the_names(tmp_path: Path, scene) -> None:
    root = _write(scene, tmp_path / "rec", names="plain", poses=None)
    (root / "poses.txt").write_text("0.0 0 0 0 0 0 0 1\n")
    with _raises(ValueError, str(root / "poses.txt"), "carry no numbers", "one 4x4 per line"):
        FolderDataset(root)


def test_colour_and_depth_counts_that_differ(tmp_path: Path, scene) -> None:
    # by name: both directions are errors naming the file
    root = _write(scene, tmp_path / "a", names="frame", poses=None)
    (root / "depth" / "000003.png").unlink()
    with _raises(FileNotFoundError, str(root / "color" / "000003.jpg"), "6 colour, 5 depth"):
        FolderDataset(root)
    root = _write(scene, tmp_path / "b", names="frame", poses=None)
    (root / "color" / "000002.jpg").unlink()
    with _raises(FileNotFoundError, "no colour image", str(root / "depth" / "000002.png")):
        FolderDataset(root)
    # by order: the counts must agree
    root = _write(scene, tmp_path / "c", names="plain", poses=None)
    (root / "depth" / "range-f.png").unlink()
    with _raises(ValueError, str(root / "color"), "6 images", str(root / "depth"), "5", "colour-f.png"):
        FolderDataset(root)
    # by timestamp: a colour image without depth near it is dropped, with a warning (as TUM's loader does)
    root = _write(scene, tmp_path / "d", poses=None)
    sorted((root / "depth").glob("*.png"))[2].unlink()
    with pytest.warns(UserWarning, match="dropped 1 of 6 colour images"):
        ds = FolderDataset(root)
    assert len(ds) == 5 and np.array_equal(ds[2].rgb, scene[3].rgb)


def test_unreadable_depth_and_missing_folders(tmp_path: Path, scene) -> None:
    root = _write(scene, tmp_path / "rec", names="frame", poses=None)
    bad = root / "depth" / "000001.png"
    cv2.imwrite(str(bad), np.zeros((96, 128, 3), np.uint8))
    with _raises(ValueError, str(bad), "single-channel"):
        FolderDataset(root)[1]
    (tmp_path / "empty").mkdir()
    with _raises(FileNotFoundError, str(tmp_path / "empty" / "color")):
        FolderDataset(tmp_path / "empty")


def test_reconstruct_cli_reports_a_bad_recording_in_one_line(tmp_path: Path, scene, capsys) -> None:
    from scripts_reconstruct import main

    root = _write(scene, tmp_path / "rec", camera="none")
    out = tmp_path / "out"
    assert main(["--cfg", "folder", "--data", str(root), "--out", str(out), "--no-progress", "--device", "cpu"]) == 2
    err = capsys.readouterr().err
    assert str(root / "camera.yaml") in err and "data.intrinsics" in err and err.count("\n") == 1, err
    assert main(["--cfg", "folder", "--data", str(root), "--out", str(out), "--no-progress",
                 "--set", "data.intrinsics=[100, 100, 63.5]"]) == 2
    err = capsys.readouterr().err
    assert "data: intrinsics must be [fx, fy, cx, cy]" in err and err.count("\n") == 1, err
