"""Loaders on the real sequences in ../shared/data (skipped when the data is absent)."""
from __future__ import annotations

import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from stamics_warp.data import DatasetKind, detect_kind, open_dataset
from stamics_warp.data.base import LoadOptions
from stamics_warp.data.consistency import relative_pose, warp_residual
from stamics_warp.data.replica import ReplicaDataset
from stamics_warp.data.tum import TUMCamera, TUMDataset, infer_tum_camera, read_file_list


def _data_root() -> Path:
    return Path(os.environ.get("STAMICS_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def _need(sub: str) -> Path:
    path = _data_root() / sub
    if not path.is_dir():
        pytest.skip(f"real data not available: {path}")
    return path


# ----------------------------------------------------------------------------- Replica room0
def test_replica_room0_sizes_intrinsics_depth_scale() -> None:
    root = _need("replica/room0")
    ds = ReplicaDataset(root)
    assert detect_kind(root) is DatasetKind.REPLICA
    assert len(ds) == 20 and ds.name == "room0"
    i = ds.intrinsics
    assert (i.width, i.height, i.fx, i.fy, i.cx, i.cy) == (1200, 680, 600.0, 600.0, 599.5, 339.5)  # from ../cam_params.json
    assert ds.depth_scale == 6553.5
    f = ds[3]
    assert f.rgb.shape == (680, 1200, 3) and f.rgb.dtype == np.float32 and 0.0 <= f.rgb.min() and f.rgb.max() <= 1.0
    assert f.depth.shape == (680, 1200) and f.depth.dtype == np.float32
    assert 1.0 < np.median(f.depth[f.depth > 0]) < 5.0  # a room, in metres
    assert f.c2w.shape == (4, 4) and f.index == 3 and f.instance_ids is None
    assert ds.gt_c2w().shape == (20, 4, 4)


def test_replica_room0_poses_fit_images() -> None:
    ds = ReplicaDataset(_need("replica/room0"))
    a, b = ds[0], ds[6]
    gt = warp_residual(a, b, relative_pose(a.c2w, b.c2w))
    still = warp_residual(a, b, np.eye(4))
    assert gt.depth_median < 0.003 and gt.depth_median < 0.05 * still.depth_median
    assert gt.photometric_median < 0.5 * still.photometric_median
    # the check is sensitive: TUM's depth scale on Replica depth leaves a much larger residual
    small = LoadOptions(resize=(600, 340))
    right, wrong = ReplicaDataset(ds.root, small), ReplicaDataset(ds.root, small, depth_scale=5000.0)
    res = [warp_residual(d[0], d[6], relative_pose(d[0].c2w, d[6].c2w)).depth_median for d in (right, wrong)]
    assert res[1] > 3 * res[0]


def test_replica_slicing_resize_crop_relative() -> None:
    root = _need("replica/room0")
    opts = LoadOptions(start=2, end=17, stride=5, resize=(600, 340), crop_edge=10, relative_to_first=True)
    ds = ReplicaDataset(root, opts)
    full = ReplicaDataset(root)
    assert len(ds) == 3 and ds.frame_positions == [2, 7, 12]
    i = ds.intrinsics
    assert (i.width, i.height) == (580, 320) and i.fx == 300.0 and i.cx == pytest.approx((599.5 + 0.5) / 2 - 0.5 - 10)
    f0, f1 = ds[0], ds[1]
    assert f0.rgb.shape == (320, 580, 3) and f0.depth.shape == (320, 580)
    np.testing.assert_allclose(f0.c2w, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(f1.c2w, np.linalg.inv(full[2].c2w) @ full[7].c2w, atol=1e-12)
    np.testing.assert_allclose(ds.gt_c2w()[1], f1.c2w, atol=1e-12)
    # depth resized by nearest: values are a subset of the full-resolution values
    assert np.isin(f0.depth[::7, ::7], full[2].depth).all()
    # the rescaled, cropped intrinsics still fit the poses
    gt = warp_residual(f0, f1, relative_pose(f0.c2w, f1.c2w))
    still = warp_residual(f0, f1, np.eye(4))
    assert gt.depth_median < 0.01 and gt.depth_median < 0.1 * still.depth_median


# ----------------------------------------------------------------------------- TUM fr1_rpy
def test_tum_fr1_rpy_association_sizes_intrinsics() -> None:
    root = _need("tum_fr1_rpy")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # every RGB frame has partners here: no drop warning
        ds = TUMDataset(root)
    assert detect_kind(root) is DatasetKind.TUM
    assert ds.camera is TUMCamera.FR1 and ds.num_dropped == 0 and len(ds) == 120
    i = ds.intrinsics
    assert (i.fx, i.fy, i.cx, i.cy, i.width, i.height) == (517.3, 516.5, 318.6, 255.3, 640, 480)
    assert ds.depth_scale == 5000.0
    # our association agrees with the sequence's associations.txt (made by TUM-style associate.py)
    pairs = {}
    for line in (root / "associations.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            rt, _, dt, dfile = line.split()
            pairs[float(rt)] = dfile
    for k in range(len(ds)):
        assert ds._depth[k].value == pairs[ds._rgb[k].timestamp]
    ts = ds.timestamps()
    assert np.all(np.diff(ts) > 0)
    f = ds[10]
    assert f.rgb.shape == (480, 640, 3) and f.depth.shape == (480, 640)
    assert 0.3 < np.median(f.depth[f.depth > 0]) < 4.0
    assert f.timestamp == ts[10]


def test_tum_fr1_rpy_poses_fit_images() -> None:
    ds = open_dataset(DatasetKind.TUM, _need("tum_fr1_rpy"))
    gt_depth, ratios, photo = [], [], []
    for i in range(0, 115, 15):  # 5-frame baselines spread over the sequence (fast rotation, some blur)
        a, b = ds[i], ds[i + 5]
        gt = warp_residual(a, b, relative_pose(a.c2w, b.c2w))
        still = warp_residual(a, b, np.eye(4))
        gt_depth.append(gt.depth_median)
        ratios.append(gt.depth_median / still.depth_median)
        photo.append(gt.photometric_mean / still.photometric_mean)
    assert np.median(gt_depth) < 0.025 and np.median(ratios) < 0.2 and np.median(photo) < 0.6


def test_tum_fr1_rpy_exposure_changes_replica_does_not() -> None:
    """Surfaces matched through the ground truth change brightness between frames on TUM (auto
    exposure: frames 32 -> 33 darker by 15%, 55 -> 60 by 6-12% each), not on Replica's renders:
    what tracking.exposure models."""
    tum = open_dataset(DatasetKind.TUM, _need("tum_fr1_rpy"), LoadOptions(end=61))

    def ratio(ds, i):
        return warp_residual(ds[i], ds[i + 1], relative_pose(ds[i].c2w, ds[i + 1].c2w), border=8).brightness_ratio
    assert ratio(tum, 32) < 0.9 and ratio(tum, 33) > 1.1
    assert all(ratio(tum, i) < 0.95 for i in range(55, 59))
    assert abs(ratio(tum, 10) - 1) < 0.01  # a steady stretch
    replica = ReplicaDataset(_need("replica/room0"), LoadOptions(end=6))
    assert all(abs(ratio(replica, i) - 1) < 0.003 for i in range(5))


def test_tum_undistortion() -> None:
    root = _need("tum_fr1_rpy")
    raw, und = TUMDataset(root, LoadOptions(end=3)), TUMDataset(root, LoadOptions(end=3), undistort=True)
    assert und.intrinsics == raw.intrinsics  # undistorted into the same pinhole K
    a, b = raw[0], und[0]
    # the centre barely moves, the corners move by many pixels (k1 > 0 barrel model of fr1)
    assert np.abs(a.rgb[230:280, 300:340] - b.rgb[230:280, 300:340]).mean() < 0.03
    assert (b.depth == 0).mean() > (a.depth == 0).mean()  # pixels mapped from outside the sensor are empty
    assert np.abs(a.rgb - b.rgb).mean() > 0.02


def test_tum_list_lines_and_camera_from_header(tmp_path: Path) -> None:
    root = _need("tum_fr1_rpy")
    rows = read_file_list(root / "rgb.txt")
    assert len(rows) == 120 and rows[0].line_no == 4  # three comment lines before
    (tmp_path / "sequence").mkdir()
    shutil.copy(root / "rgb.txt", tmp_path / "sequence" / "rgb.txt")
    assert infer_tum_camera(tmp_path / "sequence") is TUMCamera.FR1  # "# file: 'rgbd_dataset_freiburg1_rpy.bag'"


# ----------------------------------------------------------------------------- mesh mode on real geometry
def test_mesh_mode_renders_office0_like_the_real_frames(tmp_path: Path) -> None:
    pytest.importorskip("open3d")
    from stamics_warp.data.generated import render_mesh_sequence

    root = _need("replica")
    if not (root / "office0_mesh.ply").is_file():
        pytest.skip("office0 mesh not available")
    real = ReplicaDataset(root / "office0", LoadOptions(resize=(300, 170)))
    out = render_mesh_sequence(root / "office0_mesh.ply", root / "office0" / "traj.txt", tmp_path / "office0",
                               real.intrinsics, end=4, stride=3)
    rendered = ReplicaDataset(out)
    assert len(rendered) == 2 and rendered.intrinsics == real.intrinsics
    for k, pos in enumerate((0, 3)):
        a, b = real[pos], rendered[k]
        np.testing.assert_allclose(b.c2w, a.c2w, atol=1e-12)
        both = (a.depth > 0) & (b.depth > 0)
        assert both.mean() > 0.98
        err = np.abs(a.depth - b.depth)[both]
        # the mesh is decimated to 50k faces: millimetres in the median, centimetres at most in the tail
        assert np.median(err) < 0.01 and np.mean(err < 0.05) > 0.95
