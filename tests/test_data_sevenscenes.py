"""7-Scenes (frame-%06d.color.png / .depth.png / .pose.txt), on a generated scene written in its
layout: camera-intrinsics.txt or the Kinect v1 default, 65535 as no measurement, bad input."""
from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("open3d")

from layouts import small_scene, write_seven_scenes  # noqa: E402

from stamics_warp.camera import Intrinsics  # noqa: E402
from stamics_warp.config import load_config  # noqa: E402
from stamics_warp.data import DatasetKind, detect_kind, open_dataset  # noqa: E402
from stamics_warp.data.base import LoadOptions  # noqa: E402
from stamics_warp.data.consistency import relative_pose, warp_residual  # noqa: E402
from stamics_warp.data.sevenscenes import KINECT_V1_INTRINSICS, SevenScenesDataset  # noqa: E402


def _raises(exc, *fragments: str):
    return pytest.raises(exc, match=".*".join(re.escape(f) for f in fragments))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return small_scene(tmp_path_factory.mktemp("7scenes"), frames=6)


def test_seven_scenes_reads_what_was_written(tmp_path: Path, scene) -> None:
    root = write_seven_scenes(scene, tmp_path / "chess" / "seq-01")
    assert detect_kind(root) is DatasetKind.SEVEN_SCENES
    ds = open_dataset(None, root)
    assert isinstance(ds, SevenScenesDataset) and len(ds) == 6 and ds.depth_scale == 1000.0
    i, ref = ds.intrinsics, scene.intrinsics  # from ../camera-intrinsics.txt (six decimals)
    assert (i.width, i.height) == (128, 96) and abs(i.fx - ref.fx) < 1e-6 and abs(i.cy - ref.cy) < 1e-6
    for k in range(6):
        a, b = ds[k], scene[k]
        assert np.array_equal(a.rgb, b.rgb) and np.abs(a.depth - b.depth).max() <= 0.0005 + 1e-6
        np.testing.assert_allclose(a.c2w, b.c2w, atol=1e-8)  # %.9e in the pose files
    a, b = ds[0], ds[4]
    gt, still = warp_residual(a, b, relative_pose(a.c2w, b.c2w)), warp_residual(a, b, np.eye(4))
    assert gt.depth_median < 0.5 * still.depth_median and gt.photometric_mean < 0.2 * still.photometric_mean


def test_kinect_default_and_invalid_depth(tmp_path: Path, scene) -> None:
    root = write_seven_scenes(scene, tmp_path / "seq-01", intrinsics_file=False)
    # 7-Scenes' own frames are 640x480 for the published Kinect intrinsics: make one that size
    depth = np.full((480, 640), 2000, np.uint16)
    depth[:10] = 65535  # 7-Scenes' "no measurement"
    for n in range(6):
        cv2.imwrite(str(root / f"frame-{n:06d}.color.png"), np.full((480, 640, 3), 80, np.uint8))
        cv2.imwrite(str(root / f"frame-{n:06d}.depth.png"), depth)
    ds = SevenScenesDataset(root)
    assert ds.intrinsics == Intrinsics(*KINECT_V1_INTRINSICS, 640, 480)
    f = ds[2]
    assert (f.depth[:10] == 0).all() and np.allclose(f.depth[10:], 2.0)
    # the depth window (7-Scenes depth beyond 4-5 m is noise) and given intrinsics
    ds = SevenScenesDataset(root, LoadOptions(depth_max=1.5), intrinsics=[500.0, 500.0, 319.5, 239.5])
    assert ds.intrinsics.fx == 500.0
    with _raises(ValueError, str(root / "frame-000000.depth.png"), "no valid depth", "depth window"):
        ds[0]
    cv2.imwrite(str(root / "frame-000003.depth.png"), np.full((480, 640), 65535, np.uint16))
    with _raises(ValueError, str(root / "frame-000003.depth.png"), "every pixel is 65535"):
        SevenScenesDataset(root)[3]


def test_config(tmp_path: Path, scene) -> None:
    from stamics_warp.slam import open_sequence

    root = write_seven_scenes(scene, tmp_path / "seq-02")
    cfg = load_config("sevenscenes", [f"data.root={root}", "data.resize=[64, 48]"])
    assert cfg.data.kind is DatasetKind.SEVEN_SCENES
    ds = open_sequence(cfg)
    assert len(ds) == 6 and ds.intrinsics.width == 64


# ----------------------------------------------------------------------------- bad input
def test_bad_intrinsics_file(tmp_path: Path, scene) -> None:
    root = write_seven_scenes(scene, tmp_path / "s" / "seq-01")
    k_file = root.parent / "camera-intrinsics.txt"
    k_file.write_text("585 0 320\n0 585 240\n")  # two rows
    with _raises(ValueError, str(k_file), "4x4 or 3x3"):
        SevenScenesDataset(root)
    k_file.write_text("585 0 320\n0 585\n0 0 1\n")
    with _raises(ValueError, str(k_file), "line 2", "expected 3 numbers"):
        SevenScenesDataset(root)
    k_file.write_text("585 0 900\n0 585 240\n0 0 1\n")
    with _raises(ValueError, str(k_file), "principal point", "outside"):
        SevenScenesDataset(root)
    k_file.unlink()
    with _raises(ValueError, "intrinsics must be [fx, fy, cx, cy]"):
        SevenScenesDataset(root, intrinsics=[585.0, 585.0])
    with _raises(ValueError, "depth_scale must be a finite positive number, got 0.0"):
        SevenScenesDataset(root, depth_scale=0.0)


def test_bad_poses(tmp_path: Path, scene) -> None:
    root = write_seven_scenes(scene, tmp_path / "seq-01")
    pose = root / "frame-000002.pose.txt"
    m = scene[2].c2w.copy()
    m[0, 3] = np.nan
    np.savetxt(pose, m)
    with _raises(ValueError, str(pose), "non-finite"):
        SevenScenesDataset(root)
    m = scene[2].c2w.copy()
    m[:3, :3] *= 1.0003
    np.savetxt(pose, m)
    with _raises(ValueError, str(pose), "not rigid"):
        SevenScenesDataset(root)
    pose.unlink()
    with _raises(FileNotFoundError, str(pose), "1 of 6 frames"):
        SevenScenesDataset(root)
    for p in root.glob("*.pose.txt"):  # no pose file at all: a sequence without ground truth
        p.unlink()
    assert SevenScenesDataset(root).gt_c2w() is None


def test_colour_and_depth_counts_that_differ(tmp_path: Path, scene) -> None:
    root = write_seven_scenes(scene, tmp_path / "seq-01")
    (root / "frame-000004.depth.png").unlink()
    with _raises(FileNotFoundError, str(root / "frame-000004.depth.png"), str(root / "frame-000004.color.png")):
        SevenScenesDataset(root)
    root = write_seven_scenes(scene, tmp_path / "seq-02")
    (root / "frame-000001.color.png").unlink()
    with _raises(FileNotFoundError, "colour image not found", str(root / "frame-000001.depth.png"), "6 depth, 5 colour"):
        SevenScenesDataset(root)
