"""The camera of every layout: given intrinsics, depth scale and distortion take precedence and
are checked; the depth window; a run's config.yaml names the camera it assumed; a TUM-layout
recording given fr1's intrinsics tracks exactly as with the published fr1 camera."""
from __future__ import annotations

import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from stamics_warp.camera import Intrinsics
from stamics_warp.config import ConfigError, config_to_dict, load_config
from stamics_warp.data import DatasetKind, open_dataset
from stamics_warp.data.base import LoadOptions
from stamics_warp.data.replica import ReplicaDataset, write_cam_params
from stamics_warp.data.trajectory import write_traj_txt
from stamics_warp.data.tum import TUM_DISTORTION, TUM_INTRINSICS, TUMCamera, TUMDataset, infer_tum_camera

W, H = 32, 24
INTR = Intrinsics(30.0, 30.0, 15.5, 11.5, W, H)
FR1 = list(TUM_INTRINSICS[TUMCamera.FR1])
FR1_DIST = list(TUM_DISTORTION[TUMCamera.FR1])


def _raises(exc, *fragments: str):
    return pytest.raises(exc, match=".*".join(re.escape(f) for f in fragments))


def _replica(root: Path, n: int = 3, cam_params: bool = True) -> Path:
    (root / "results").mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(root / "results" / f"frame{i:06d}.png"), np.full((H, W, 3), 90 + i, np.uint8))
        depth = np.full((H, W), 13107, np.uint16)  # 2 m at 6553.5
        depth[:, : W // 2] = 3277  # 0.5 m
        cv2.imwrite(str(root / "results" / f"depth{i:06d}.png"), depth)
    write_traj_txt(root / "traj.txt", np.tile(np.eye(4), (n, 1, 1)))
    if cam_params:
        write_cam_params(root / "cam_params.json", INTR, 6553.5)
    return root


def _tum(root: Path, n: int = 3, header: str = "# color images") -> Path:
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb, depth = [header], ["# depth maps"]
    for i in range(n):
        t = 100.0 + i / 30
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), np.full((H, W, 3), 100, np.uint8))
        cv2.imwrite(str(root / "depth" / f"{t:.6f}.png"), np.full((H, W), 5000, np.uint16))
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth.append(f"{t:.6f} depth/{t:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(depth) + "\n")
    return root


# ----------------------------------------------------------------------------- precedence
def test_given_camera_takes_precedence_over_the_layout(tmp_path: Path) -> None:
    root = _replica(tmp_path / "rep")
    ds = ReplicaDataset(root)
    assert ds.intrinsics == INTR and ds.depth_scale == 6553.5 and ds[0].depth[0, -1] == pytest.approx(2.0)
    ds = ReplicaDataset(root, intrinsics=[40.0, 41.0, 16.0, 12.0], depth_scale=13107.0)
    assert ds.intrinsics == Intrinsics(40.0, 41.0, 16.0, 12.0, W, H)  # the size stays the layout's
    assert ds[0].depth[0, -1] == pytest.approx(1.0)
    # no camera file: given intrinsics suffice, the size comes from the images
    bare = _replica(tmp_path / "bare", cam_params=False)
    with _raises(FileNotFoundError, "cam_params.json", "data.intrinsics"):
        ReplicaDataset(bare)
    assert ReplicaDataset(bare, intrinsics=(40.0, 41.0, 16.0, 12.0)).intrinsics == Intrinsics(40.0, 41.0, 16.0, 12.0, W, H)
    # resizing rescales given intrinsics like the layout's
    small = ReplicaDataset(bare, LoadOptions(resize=(16, 12)), intrinsics=(40.0, 40.0, 15.5, 11.5))
    assert small.intrinsics == Intrinsics(40.0, 40.0, 15.5, 11.5, W, H).scaled(16, 12)


def test_tum_layout_of_another_camera(tmp_path: Path) -> None:
    root = _tum(tmp_path / "my_recording")  # neither the name nor rgb.txt tells a TUM camera
    assert infer_tum_camera(root) is None
    with _raises(ValueError, "cannot tell the camera", "data.intrinsics"):
        TUMDataset(root)
    ds = TUMDataset(root, intrinsics=[25.0, 25.0, 15.5, 11.5], depth_scale=1000.0)
    assert ds.camera is None and ds.intrinsics == Intrinsics(25.0, 25.0, 15.5, 11.5, W, H)  # size of the first image
    assert ds[0].depth.mean() == pytest.approx(5.0)
    assert ds.distortion is None  # nothing published for this camera
    with _raises(ValueError, "undistort", "distortion", "unknown", "data.distortion"):
        TUMDataset(root, intrinsics=[25.0, 25.0, 15.5, 11.5], undistort=True)
    ds = TUMDataset(root, intrinsics=[25.0, 25.0, 15.5, 11.5], distortion=[0.3, 0, 0, 0, 0], undistort=True)
    np.testing.assert_array_equal(ds.distortion, [0.3, 0, 0, 0, 0])
    f = ds[0]  # barrel model: the corners of the undistorted image come from outside the sensor
    assert f.depth[0, 0] == 0 and f.depth[H // 2, W // 2] == 1.0 and f.rgb[0, 0].max() < f.rgb[H // 2, W // 2].min()


@pytest.mark.parametrize("kwargs, fragments", [
    (dict(intrinsics=[30.0, 30.0, 15.5]), ("intrinsics", "[fx, fy, cx, cy]", "4 numbers")),
    (dict(intrinsics=[30.0, 0.0, 15.5, 11.5]), ("intrinsics", "positive")),
    (dict(intrinsics=[30.0, float("nan"), 15.5, 11.5]), ("intrinsics", "finite")),
    (dict(intrinsics=[30.0, 30.0, 40.0, 11.5]), ("principal point", "(40.0, 11.5)", "outside the 32x24 image")),
    (dict(intrinsics=[30.0, 30.0, 15.5, -3.0]), ("principal point", "outside")),
    (dict(depth_scale=0.0), ("depth_scale", "finite positive")),
    (dict(depth_scale=float("inf")), ("depth_scale", "finite positive")),
    (dict(distortion=[0.1, 0.2]), ("distortion", "[k1, k2, p1, p2, k3]")),
    (dict(undistort=True, intrinsics=[30.0, 30.0, 15.5, 11.5]), ("undistort", "data.distortion")),
])
def test_bad_given_camera_is_refused(tmp_path: Path, kwargs: dict, fragments: tuple) -> None:
    with _raises(ValueError, *fragments):
        ReplicaDataset(_replica(tmp_path / "rep"), **kwargs)


def test_bad_camera_in_config_names_the_key() -> None:
    for override, message in [("data.intrinsics=[1, 2, 3]", "data: intrinsics must be [fx, fy, cx, cy]"),
                              ("data.depth_scale=0", "data: depth_scale must be a finite positive number"),
                              ("data.distortion=[0.1]", "data: distortion must be [k1, k2, p1, p2, k3]"),
                              ("data.depth_max=0.5", "data: depth_max must be a finite number > depth_min"),
                              ("data.depth_min=-1", "data: depth_min must be a finite number >= 0")]:
        with pytest.raises(ConfigError, match=re.escape(message)):
            load_config("default", [override, "data.depth_min=1.0"] if "depth_max" in override else [override])


def test_depth_window_removes_depth_outside_it(tmp_path: Path) -> None:
    root = _replica(tmp_path / "rep")
    assert (ReplicaDataset(root)[0].depth > 0).all()
    near = ReplicaDataset(root, LoadOptions(depth_max=1.0))[0].depth
    assert np.allclose(near[:, : W // 2], 0.5, atol=1e-3) and (near[:, W // 2:] == 0).all()
    far = ReplicaDataset(root, LoadOptions(depth_min=1.0, resize=(16, 12)))[0].depth  # applied before resizing
    assert (far[:, :8] == 0).all() and np.allclose(far[:, 8:], 2.0)
    with _raises(ValueError, str(root / "results" / "depth000001.png"), "frame 1", "no valid depth",
                 "depth window [3.0, None]"):
        ReplicaDataset(root, LoadOptions(depth_min=3.0))[1]
    with pytest.raises(ValueError, match="depth_max must be"):
        LoadOptions(depth_min=2.0, depth_max=1.0)


# ----------------------------------------------------------------------------- the run says which camera
def test_run_config_names_the_assumed_camera(tmp_path: Path) -> None:
    from stamics_warp.slam import open_sequence, with_assumed_camera

    root = _replica(tmp_path / "rep")
    cfg = load_config("replica", [f"data.root={root}"])
    assert cfg.data.intrinsics is None and cfg.data.depth_scale is None
    assumed = with_assumed_camera(cfg, open_sequence(cfg))
    assert assumed.data.intrinsics == [30.0, 30.0, 15.5, 11.5] and assumed.data.depth_scale == 6553.5
    assert assumed.data.distortion == [0.0] * 5
    # written as a run writes it and read back, it opens the sequence with the same camera
    written = tmp_path / "config.yaml"
    written.write_text(yaml.safe_dump(config_to_dict(assumed), sort_keys=False))
    reread = load_config(written)
    assert reread.data.intrinsics == assumed.data.intrinsics
    again = open_sequence(reread)
    assert again.native_intrinsics == INTR and again.depth_scale == 6553.5


# ----------------------------------------------------------------------------- TUM: given fr1 == published fr1
def _tum_copy(src: Path, dst: Path, frames: int) -> Path:
    """The sequence under a name that says nothing of its camera, rgb.txt without its header."""
    dst.mkdir()
    for sub in ("rgb", "depth"):
        (dst / sub).symlink_to(src / sub, target_is_directory=True)
    for name in ("rgb.txt", "depth.txt"):
        lines = [ln for ln in (src / name).read_text().splitlines() if ln.strip() and not ln.startswith("#")]
        (dst / name).write_text("\n".join(lines[: frames + 2]) + "\n")
    shutil.copy(src / "groundtruth.txt", dst / "groundtruth.txt")
    return dst


def test_tum_loader_given_fr1_reads_what_published_fr1_reads(shared_data: Path, tmp_path: Path) -> None:
    copy = _tum_copy(shared_data / "tum_fr1_rpy", tmp_path / "my_camera", frames=4)
    assert infer_tum_camera(copy) is None
    opts = LoadOptions(end=4, resize=(160, 120))
    published = TUMDataset(copy, opts, camera="fr1", undistort=True)
    given = TUMDataset(copy, opts, intrinsics=FR1, distortion=FR1_DIST, undistort=True)
    assert given.intrinsics == published.intrinsics and given.depth_scale == published.depth_scale
    for k in range(len(given)):
        a, b = published[k], given[k]
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth) and np.array_equal(a.c2w, b.c2w)
    # fr1's published distortion is not assumed for given intrinsics, even with the camera named
    with _raises(ValueError, "undistort", "belongs to its own intrinsics", "data.distortion"):
        TUMDataset(copy, opts, camera="fr1", intrinsics=FR1, undistort=True)
    with _raises(ValueError, "undistort", "the layout states none", "data.distortion"):
        TUMDataset(copy, opts, intrinsics=FR1, undistort=True)


def test_tum_slam_given_fr1_intrinsics_gives_the_fr1_trajectory(shared_data: Path, tmp_path: Path) -> None:
    """The issue's bar: a TUM-layout copy of tum_fr1_rpy with data.intrinsics set to fr1's values
    gives the same trajectory as data.tum_camera: fr1 (configs/tum.yaml, undistorted, few
    iterations on the CPU)."""
    from stamics_warp.slam import run_slam

    copy = _tum_copy(shared_data / "tum_fr1_rpy", tmp_path / "my_camera", frames=4)
    quick = [f"data.root={copy}", "device=cpu", "data.end=4", "data.resize=[64, 48]", "tracking.iters=6",
             "tracking.coarse_iters=0", "mapping.iters=4", "mapping.first_frame_iters=8", "semantics.enabled=false",
             "output.export_usd=false", "output.export_ply=false", "output.image_frames=0"]
    runs = {}
    for name, camera in (("published", ["data.tum_camera=fr1"]),
                         ("given", [f"data.intrinsics={FR1}", f"data.distortion={FR1_DIST}"])):
        runs[name] = run_slam(load_config("tum", quick + camera), tmp_path / name, progress=False)
    a, b = runs["published"].est_c2w, runs["given"].est_c2w
    assert a.shape == (4, 4, 4)
    assert np.abs(a[1:, :3, 3] - a[0, :3, 3]).max() > 1e-3  # the camera moved: a real trajectory
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-6)
    for name in runs:  # each run's config.yaml names the camera it assumed: fr1's
        data = yaml.safe_load((tmp_path / name / "config.yaml").read_text())["data"]
        assert data["intrinsics"] == FR1 and data["depth_scale"] == 5000.0 and data["distortion"] == FR1_DIST


def test_open_dataset_passes_the_camera_to_every_layout(tmp_path: Path) -> None:
    root = _tum(tmp_path / "rec")
    ds = open_dataset(DatasetKind.TUM, root, intrinsics=[25.0, 25.0, 15.5, 11.5])
    assert ds.intrinsics.fx == 25.0
