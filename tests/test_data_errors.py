"""Bad input gives errors that name the file (and line) at fault."""
from __future__ import annotations

import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from stamics_warp.camera import Intrinsics
from stamics_warp.data import open_dataset
from stamics_warp.data.base import LoadOptions
from stamics_warp.data.labels import SceneLabels
from stamics_warp.data.replica import ReplicaDataset, write_cam_params
from stamics_warp.data.scannet import ScanNetDataset
from stamics_warp.data.trajectory import read_traj_txt, write_traj_txt
from stamics_warp.data.tum import TUMDataset

W, H = 32, 24
INTR = Intrinsics(30.0, 30.0, 15.5, 11.5, W, H)


def _poses(n: int) -> np.ndarray:
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, 0, 3] = np.arange(n) * 0.01
    return out


def _replica(root: Path, n: int = 3) -> Path:
    (root / "results").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        cv2.imwrite(str(root / "results" / f"frame{i:06d}.jpg"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        cv2.imwrite(str(root / "results" / f"depth{i:06d}.png"), np.full((H, W), 13107, np.uint16))
    write_traj_txt(root / "traj.txt", _poses(n))
    write_cam_params(root / "cam_params.json", INTR, 6553.5)
    return root


def _tum(root: Path, n: int = 4) -> Path:
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines, depth_lines, gt_lines = ["# color images"], ["# depth maps"], ["# ground truth trajectory"]
    for i in range(n):
        t = 100.0 + i / 30
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), np.full((480, 640, 3), 100, np.uint8))
        cv2.imwrite(str(root / "depth" / f"{t + 0.004:.6f}.png"), np.full((480, 640), 5000, np.uint16))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
    for k in range(40):
        gt_lines.append(f"{99.9 + k * 0.01:.4f} 0.1 0.2 0.3 0 0 0 1")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    return root


def _raises(exc, *fragments: str):
    return pytest.raises(exc, match=".*".join(re.escape(f) for f in fragments))


def test_missing_folder(tmp_path: Path) -> None:
    for cls in (ReplicaDataset, TUMDataset, ScanNetDataset):
        with _raises(FileNotFoundError, str(tmp_path / "nope")):
            cls(tmp_path / "nope")
    with _raises(FileNotFoundError, str(tmp_path / "nope")):
        open_dataset(None, tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with _raises(FileNotFoundError, str(tmp_path / "empty" / "results")):
        ReplicaDataset(tmp_path / "empty")
    with _raises(FileNotFoundError, str(tmp_path / "empty" / "rgb.txt")):
        TUMDataset(tmp_path / "empty", camera="fr1")


def test_good_fixtures_load(tmp_path: Path) -> None:
    ds = ReplicaDataset(_replica(tmp_path / "rep"))
    assert len(ds) == 3 and np.allclose(ds[0].depth, 2.0) and ds.intrinsics == INTR
    tum = TUMDataset(_tum(tmp_path / "seq_fr2"))
    assert len(tum) == 4 and tum.camera.value == "fr2" and np.allclose(tum[1].depth, 1.0)
    np.testing.assert_allclose(tum[0].c2w[:3, 3], [0.1, 0.2, 0.3])


def test_missing_and_unreadable_images(tmp_path: Path) -> None:
    root = _replica(tmp_path / "rep")
    (root / "results" / "depth000001.png").unlink()
    with _raises(FileNotFoundError, str(root / "results" / "depth000001.png")):
        ReplicaDataset(root)
    root2 = _replica(tmp_path / "rep2")
    (root2 / "results" / "frame000002.jpg").write_bytes(b"not a jpeg")
    ds = ReplicaDataset(root2)
    ds[0]
    with _raises(ValueError, str(root2 / "results" / "frame000002.jpg"), "cannot read"):
        ds[2]
    root3 = _tum(tmp_path / "tum_fr1")
    victim = sorted((root3 / "rgb").iterdir())[1]
    victim.unlink()
    ds = TUMDataset(root3)
    with _raises(FileNotFoundError, str(victim), "rgb.txt", "line 3"):
        ds[1]
    depth_victim = sorted((root3 / "depth").iterdir())[0]
    cv2.imwrite(str(depth_victim), np.full((480, 640, 3), 7, np.uint8))  # 8-bit colour, not 16-bit depth
    with _raises(ValueError, str(depth_victim), "single-channel"):
        ds[0]


def test_rgb_depth_size_mismatch(tmp_path: Path) -> None:
    root = _replica(tmp_path / "rep")
    bad = root / "results" / "depth000001.png"
    cv2.imwrite(str(bad), np.zeros((H // 2, W // 2), np.uint16))
    ds = ReplicaDataset(root)
    with _raises(ValueError, str(root / "results" / "frame000001.jpg"), str(bad)):
        ds[1]
    root2 = _replica(tmp_path / "rep2")
    for name in ("frame000000.jpg", "depth000000.png"):  # consistent with each other, not with the intrinsics
        img = cv2.imread(str(root2 / "results" / name), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(root2 / "results" / name), cv2.resize(img, (W * 2, H * 2)))
    with _raises(ValueError, str(root2 / "results" / "depth000000.png"), "intrinsics"):
        ReplicaDataset(root2)[0]


def test_empty_sequences(tmp_path: Path) -> None:
    root = _replica(tmp_path / "rep", n=0)
    with _raises(ValueError, str(root / "traj.txt"), "empty"):
        ReplicaDataset(root)
    (root / "traj.txt").unlink()
    with _raises(ValueError, "no frames", str(root)):
        ReplicaDataset(root)
    root = _replica(tmp_path / "rep2", n=2)
    with _raises(ValueError, "selects no frame"):
        ReplicaDataset(root, LoadOptions(start=5))
    root = _tum(tmp_path / "tum_fr1", n=0)
    with _raises(ValueError, "no frames", str(root)):
        TUMDataset(root)
    (tmp_path / "tum_x").mkdir()
    shutil.copy(root / "rgb.txt", tmp_path / "tum_x" / "rgb.txt")
    with _raises(ValueError, "cannot tell the camera"):
        TUMDataset(tmp_path / "tum_x")
    with pytest.raises(ValueError, match="stride"):
        LoadOptions(stride=0)


def test_malformed_traj_lines(tmp_path: Path) -> None:
    root = _replica(tmp_path / "rep")
    lines = (root / "traj.txt").read_text().splitlines()
    good = list(lines)
    lines[1] = " ".join(lines[1].split()[:15])
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    with _raises(ValueError, str(root / "traj.txt"), "line 2", "16 numbers"):
        ReplicaDataset(root)
    lines = list(good)
    lines[2] = lines[2].replace(lines[2].split()[3], "abc", 1)
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    with _raises(ValueError, str(root / "traj.txt"), "line 3", "not a number"):
        read_traj_txt(root / "traj.txt")
    scaled = _poses(3)
    scaled[1, :3, :3] *= 2.0  # not a rotation
    write_traj_txt(root / "traj.txt", scaled)
    with _raises(ValueError, str(root / "traj.txt"), "line 2", "rotation"):
        ReplicaDataset(root)
    write_traj_txt(root / "traj.txt", _poses(2))  # fewer poses than frames
    with _raises(ValueError, str(root / "traj.txt"), "line 3"):
        ReplicaDataset(root)


def test_malformed_tum_lines(tmp_path: Path) -> None:
    root = _tum(tmp_path / "tum_fr3")
    gt = root / "groundtruth.txt"
    lines = gt.read_text().splitlines()
    lines[5] = "100.0 0.1 0.2 0.3 0 0 1"  # seven numbers
    gt.write_text("\n".join(lines) + "\n")
    with _raises(ValueError, str(gt), "line 6", "8 numbers"):
        TUMDataset(root)
    lines[5] = "100.0 0.1 0.2 0.3 0 0 0 2"  # not a unit quaternion
    gt.write_text("\n".join(lines) + "\n")
    with _raises(ValueError, str(gt), "line 6", "quaternion"):
        TUMDataset(root)
    rgb = root / "rgb.txt"
    rgb.write_text(rgb.read_text() + "100.5\n")
    with _raises(ValueError, str(rgb), "line 6"):
        TUMDataset(root)


def test_tum_drops_unpartnered_frames_with_a_warning(tmp_path: Path) -> None:
    root = _tum(tmp_path / "tum_fr1", n=4)
    depth_txt = root / "depth.txt"
    lines = depth_txt.read_text().splitlines()
    depth_txt.write_text("\n".join(lines[:-1]) + "\n")  # the last RGB frame loses its depth partner
    with pytest.warns(UserWarning, match="dropped 1 of 4 RGB frames"):
        ds = TUMDataset(root)
    assert len(ds) == 3 and ds.num_dropped == 1


def test_bad_labels_and_cam_params(tmp_path: Path) -> None:
    root = _replica(tmp_path / "rep")
    (root / "cam_params.json").write_text('{"camera": {"w": 32, "h": 24, "fx": 30.0,\n "cx": 15.5, "cy": 11.5}}')
    with _raises(ValueError, str(root / "cam_params.json"), "fy"):
        ReplicaDataset(root)
    (root / "cam_params.json").write_text('{"camera": {"w": 32,\n "h": 24,, }}')
    with _raises(ValueError, str(root / "cam_params.json"), "line 2"):
        ReplicaDataset(root)
    (root / "cam_params.json").unlink()
    with _raises(FileNotFoundError, "cam_params.json"):
        ReplicaDataset(root)
    assert ReplicaDataset(root, intrinsics=INTR).intrinsics == INTR
    (root / "labels.json").write_text('{"classes": {}, "instances": {"1": {"class": "floor"}}}')
    with _raises(ValueError, str(root / "labels.json")):
        SceneLabels.load(root / "labels.json")


# ----------------------------------------------------------------------------- issue 19: silent wrong results
def test_truncated_jpeg_is_refused(tmp_path: Path) -> None:
    """libjpeg only prints "Premature end of JPEG file" and OpenCV returns a half-grey image."""
    root = _replica(tmp_path / "rep")
    victim = root / "results" / "frame000001.jpg"
    ds = ReplicaDataset(root)
    good = ds[1].rgb
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) * 2 // 3])
    assert cv2.imread(str(victim)) is not None  # what made it silent
    ds[0]
    with _raises(ValueError, str(victim), "truncated JPEG"):
        ds[1]
    victim.write_bytes(data + b"\x00" * 16)  # padding after the end-of-image marker is harmless
    assert np.array_equal(ds[1].rgb, good)


def test_saturated_or_empty_depth_frame_is_refused(tmp_path: Path) -> None:
    root = _replica(tmp_path / "rep")
    saturated = root / "results" / "depth000001.png"
    cv2.imwrite(str(saturated), np.full((H, W), 65535, np.uint16))  # would read as 10 m everywhere
    empty = root / "results" / "depth000002.png"
    cv2.imwrite(str(empty), np.zeros((H, W), np.uint16))
    ds = ReplicaDataset(root)
    with _raises(ValueError, str(saturated), "every pixel is 65535", "saturated"):
        ds[1]
    with _raises(ValueError, str(empty), "frame 2 has no valid depth pixel"):
        ds[2]
    partly = np.full((H, W), 13107, np.uint16)
    partly[0] = 65535  # some saturated pixels are depth values like any other here (Replica states no invalid value)
    cv2.imwrite(str(saturated), partly)
    assert ds[1].depth.max() == pytest.approx(65535 / 6553.5)


def test_tum_groundtruth_without_poses_warns(tmp_path: Path) -> None:
    root = _tum(tmp_path / "tum_fr1")
    gt = root / "groundtruth.txt"
    gt.write_text("# ground truth trajectory\n# file: 'x.bag'\n# timestamp tx ty tz qx qy qz qw\n")
    with pytest.warns(UserWarning, match=re.escape(str(gt)) + ".*no poses.*ATE cannot be computed"):
        ds = TUMDataset(root)
    assert len(ds) == 4 and ds.gt_c2w() is None


def test_pose_off_rigid_fails_when_loading_with_the_writers_tolerance(tmp_path: Path) -> None:
    """A traj.txt pose 1.0003 off rigid used to load and fail only in write_tum after the run."""
    from stamics_warp.eval.trajectory import ROTATION_TOLERANCE, write_tum

    root = _replica(tmp_path / "rep")
    poses = _poses(3)
    poses[1, :3, :3] *= 1.0003
    write_traj_txt(root / "traj.txt", poses)
    with _raises(ValueError, str(root / "traj.txt"), "line 2", "not rigid", f"tolerance {ROTATION_TOLERANCE:g}"):
        ReplicaDataset(root)
    with pytest.raises(ValueError, match="not a rotation"):
        write_tum(tmp_path / "t.txt", np.arange(3.0), poses)
    # one bound for both: just inside it, the reader and the writer accept; just outside, both refuse
    for scale, ok in ((1 + 0.3 * ROTATION_TOLERANCE, True), (1 + 0.5 * ROTATION_TOLERANCE, False)):
        poses = _poses(3)
        poses[2, :3, :3] *= scale  # |det - 1| ~ 3 (scale - 1) decides
        write_traj_txt(root / "traj.txt", poses)
        if ok:
            ReplicaDataset(root)
            write_tum(tmp_path / "t.txt", np.arange(3.0), poses)
        else:
            with _raises(ValueError, str(root / "traj.txt"), "line 3", "not rigid"):
                ReplicaDataset(root)
            with pytest.raises(ValueError, match="not a rotation"):
                write_tum(tmp_path / "t.txt", np.arange(3.0), poses)
    poses = _poses(3)
    poses[0, 3, 3] = 2.0
    write_traj_txt(root / "traj.txt", poses)
    with _raises(ValueError, str(root / "traj.txt"), "line 1", "last row"):
        ReplicaDataset(root)
    poses = _poses(3)
    poses[1, 0, 3] = np.nan
    write_traj_txt(root / "traj.txt", poses)
    with _raises(ValueError, str(root / "traj.txt"), "line 2", "non-finite"):
        ReplicaDataset(root)
