"""Exports a DCC user opens upright: the floor of the map faces the stage's up axis (stamics_warp.gravity)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from stamics_warp.data import DatasetKind, LoadOptions, open_dataset
from stamics_warp.data.generated import SceneSpec, generate_scene
from stamics_warp.export import export_ply, export_scene, read_ply
from stamics_warp.export.ply import _parse_header
from stamics_warp.gaussians import GaussianMap
from stamics_warp.gravity import (
    UpDirection, UpSource, angle_deg, dataset_up, export_up, floor_up, read_tum_accelerometer, upright_transform,
)

FLOOR = "floor"


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A small generated room (world z up, floor at z = 0) and its frames."""
    root = generate_scene(tmp_path_factory.mktemp("upright") / "room", SceneSpec(seed=0, num_frames=3, width=80, height=60))
    return open_dataset(DatasetKind.GENERATED, root, LoadOptions())


@pytest.fixture(scope="module")
def room_map(scene):
    """The frames' depth back-projected into the run's world (the first camera), labelled by class
    (what a SLAM map of the room holds), and the cameras' poses in that frame."""
    K = scene.intrinsics
    first = np.linalg.inv(scene[0].c2w)
    labels = scene.labels
    points, classes, c2w = [], [], []
    v, u = np.mgrid[0:K.height, 0:K.width]
    for i in range(len(scene)):
        f = scene[i]
        ok = f.depth > 0
        z = f.depth[ok]
        cam = np.stack([(u[ok] - K.cx) / K.fx * z, (v[ok] - K.cy) / K.fy * z, z, np.ones_like(z)])
        pose = first @ f.c2w
        points.append((pose @ cam)[:3].T)
        classes.append(np.array([labels.instance_class_ids.get(int(j), -1) for j in f.instance_ids[ok]]))
        c2w.append(pose)
    pts, cls = np.concatenate(points), np.concatenate(classes)
    n = len(pts)
    gmap = GaussianMap.from_points(torch.from_numpy(pts).float(), torch.full((n, 3), 0.5), torch.full((n,), 0.005),
                                   instance_ids=torch.from_numpy(cls), class_ids=torch.from_numpy(cls))
    gmap.class_names = dict(labels.class_names)
    floor_id = next(k for k, v in labels.class_names.items() if v == FLOOR)
    assert (cls == floor_id).sum() > 200, "the frames must see the floor"
    return gmap, np.stack(c2w), floor_id


def plane_normal(points: np.ndarray) -> np.ndarray:
    """Least-squares normal of [N, 3] points (its sign is arbitrary)."""
    return np.linalg.svd(points - points.mean(axis=0), full_matrices=False)[2][-1]


def stage_floor_normal(path: Path, floor_id: int, axis: np.ndarray) -> float:
    """Angle (degrees) between the stage-space floor normal and ``axis``: the floor class's
    PointInstancer positions through UsdGeom.XformCache (the root prim's transform applied)."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    cache = UsdGeom.XformCache()
    world = []
    for prim in Usd.PrimRange(stage.GetPrimAtPath("/World/Gaussians/Instancers")):
        if prim.IsA(UsdGeom.PointInstancer) and prim.GetParent().GetAttribute("stamics:classId").Get() == floor_id:
            m = np.array(cache.GetLocalToWorldTransform(prim)).T  # USD matrices act on row vectors
            p = np.array(UsdGeom.PointInstancer(prim).GetPositionsAttr().Get(), np.float64)
            world.append(p @ m[:3, :3].T + m[:3, 3])
    n = plane_normal(np.concatenate(world))
    return min(angle_deg(n, axis), angle_deg(-n, axis)), n


def test_generated_scene_knows_its_gravity(scene):
    up = dataset_up(scene)
    assert up.source is UpSource.GENERATED_SCENE and up.source.exact
    np.testing.assert_allclose(up.vector, scene[0].c2w[:3, :3].T @ [0, 0, 1], atol=1e-12)
    assert angle_deg(up.vector, [0, -1, 0]) > 5  # the first camera is not level: that is the point


@pytest.mark.parametrize("axis", ["Y", "Z"])
def test_usd_floor_normal_is_the_stage_up_axis(scene, room_map, tmp_path, axis):
    pytest.importorskip("pxr")
    gmap, c2w, floor_id = room_map
    target = np.array([0.0, 1.0, 0.0]) if axis == "Y" else np.array([0.0, 0.0, 1.0])
    up = dataset_up(scene)
    path = export_scene(gmap, tmp_path / "map.usda", poses_c2w=c2w, intrinsics=scene.intrinsics, up_axis=axis, up=up)
    tilt, n = stage_floor_normal(path, floor_id, target)
    assert tilt < 0.5, tilt
    # the root prim carries the rotation; the data keeps the SLAM frame
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    world = stage.GetPrimAtPath("/World")
    assert UsdGeom.Xformable(world).GetOrderedXformOps() and world.GetAttribute("stamics:upSource").Get() == up.source.value
    assert str(UsdGeom.GetStageUpAxis(stage)) == axis
    # and the first camera keeps its heading: it looks along -Z (Y up) / +Y (Z up), levelled
    view = upright_transform(up, c2w[0], axis)[:3, :3] @ c2w[0][:3, 2]
    horizontal = view - (view @ target) * target
    assert angle_deg(horizontal, [0, 0, -1] if axis == "Y" else [0, 1, 0]) < 1e-6


def test_without_levelling_the_room_is_upside_down_and_tilted(scene, room_map, tmp_path):
    """What issue 19 reported: the SLAM frame (first camera, y down) in a Y-up stage."""
    pytest.importorskip("pxr")
    gmap, c2w, floor_id = room_map
    path = export_scene(gmap, tmp_path / "raw.usda", poses_c2w=c2w, intrinsics=scene.intrinsics)
    _, n = stage_floor_normal(path, floor_id, np.array([0.0, 1.0, 0.0]))
    up = dataset_up(scene).vector
    n = n if n @ up > 0 else -n  # the floor's normal toward the room
    assert angle_deg(n, [0, 1, 0]) > 150  # upside down, and leaning by the first camera's pitch


def test_floor_plane_estimate_levels_a_map_without_dataset_gravity(scene, room_map, tmp_path):
    pytest.importorskip("pxr")
    gmap, c2w, floor_id = room_map
    means = gmap.means.numpy()
    est = export_up(None, means, c2w)
    assert est.source is UpSource.FLOOR_PLANE
    assert angle_deg(est.vector, dataset_up(scene).vector) < 2.0
    path = export_scene(gmap, tmp_path / "est.usdc", poses_c2w=c2w, intrinsics=scene.intrinsics, up=est)
    tilt, _ = stage_floor_normal(path, floor_id, np.array([0.0, 1.0, 0.0]))
    assert tilt < 2.0, tilt
    # a measured prior (an accelerometer's) is refined by the floor plane near it
    prior = UpDirection(dataset_up(scene).vector + [0.05, 0.0, 0.05], UpSource.TUM_ACCELEROMETER)
    refined = export_up(prior, means, c2w)
    assert refined.source is UpSource.FLOOR_PLANE and angle_deg(refined.vector, dataset_up(scene).vector) < 2.0
    # exact knowledge is kept as it is
    assert export_up(dataset_up(scene), means, c2w).source is UpSource.GENERATED_SCENE


def test_no_floor_falls_back_to_the_cameras_with_a_warning():
    rng = np.random.default_rng(0)
    wall = np.c_[rng.uniform(-1, 1, 500), rng.uniform(-1, 1, 500), np.full(500, 2.0)]  # only a wall ahead
    with pytest.warns(UserWarning, match="no floor plane"):
        up = export_up(None, wall, np.eye(4)[None])
    assert up.source is UpSource.CAMERAS and np.allclose(up.vector, [0, -1, 0])
    assert floor_up(wall, np.eye(4)[None]) is None
    assert export_up(None, wall, None) is None


def test_ply_positions_are_levelled_and_read_back_in_the_slam_frame(scene, room_map, tmp_path):
    gmap, c2w, floor_id = room_map
    up = dataset_up(scene)
    path = export_scene(gmap, tmp_path / "map.ply", poses_c2w=c2w, up=up)
    blob = path.read_bytes()
    header = _parse_header(path, blob)
    assert any(c.startswith("stamics_world_to_file [[") for c in header.comments)
    assert f'stamics_up_source "{up.source.value}"' in header.comments
    name, count, dtype = header.elements[0]
    raw = np.frombuffer(blob, dtype=dtype, count=count, offset=header.data_offset)
    floor = np.stack([raw["x"], raw["y"], raw["z"]], 1)[raw["class_id"] == floor_id].astype(np.float64)
    n = plane_normal(floor)
    assert min(angle_deg(n, [0, 1, 0]), angle_deg(-n, [0, 1, 0])) < 0.5
    back = read_ply(path)  # the recorded transform is undone
    torch.testing.assert_close(back.means, gmap.means, rtol=0, atol=2e-6)
    plain = read_ply(export_ply(gmap, tmp_path / "plain.ply"))
    assert torch.equal(plain.means, gmap.means)  # without a transform the round trip stays exact


def test_tum_accelerometer_gives_up_in_the_camera_frame(tmp_path):
    acc = tmp_path / "accelerometer.txt"
    acc.write_text("# accelerometer data\n# timestamp ax ay az\n"
                   "99.00 0.0 9.81 0.0\n"  # far from the frame: ignored
                   "100.00 0.5 7.8 -5.6\n100.02 0.7 7.8 -5.6\n")
    up = read_tum_accelerometer(acc, 100.01)
    expected = np.array([-0.6, -7.8, -5.6]) / np.linalg.norm([0.6, 7.8, 5.6])  # (-ax, -ay, az)
    np.testing.assert_allclose(up, expected, atol=1e-12)
    assert read_tum_accelerometer(acc, 200.0) is None  # no sample near the frame
    acc.write_text("100.0 1 2\n")
    with pytest.raises(ValueError, match=r"accelerometer.txt line 1: expected 'timestamp ax ay az'"):
        read_tum_accelerometer(acc, 100.0)


def test_a_malformed_tum_accelerometer_file_warns_and_the_run_goes_on(tmp_path):
    from test_data_errors import _tum

    root = _tum(tmp_path / "seq_fr1", n=2)
    (root / "accelerometer.txt").write_text("# accelerometer data\n100.0 0.5 7.8 -5.6\n100.01 0.5 seven -5.6\n")
    ds = open_dataset(DatasetKind.TUM, root, LoadOptions())
    with pytest.warns(UserWarning, match=r"accelerometer.txt line 3: .*levelled by the map's floor plane instead"):
        assert dataset_up(ds) is None
    (root / "accelerometer.txt").write_text("100.0 0.5 7.8 -5.6\n")
    up = dataset_up(ds)
    assert up.source is UpSource.TUM_ACCELEROMETER and up.vector[1] < -0.7  # the camera's up is -y, roughly
    (root / "accelerometer.txt").unlink()
    assert dataset_up(ds) is None


def test_tum_accelerometer_agrees_with_the_ground_truth(shared_data):
    """The axis convention (-ax, -ay, az), checked on fr1_rpy: against its ground truth's z axis
    at the first frame (5.2 degrees measured: the hand-held camera accelerates)."""
    root = shared_data / "tum_fr1_rpy"
    if not (root / "accelerometer.txt").is_file():
        pytest.skip("tum_fr1_rpy with accelerometer.txt not found")
    ds = open_dataset(DatasetKind.TUM, root, LoadOptions(end=1))
    up = dataset_up(ds)
    assert up.source is UpSource.TUM_ACCELEROMETER and not up.source.exact
    gt_up = ds.gt_c2w()[0][:3, :3].T @ [0, 0, 1]
    assert angle_deg(up.vector, gt_up) < 8.0


def test_replica_world_is_z_up(shared_data):
    root = shared_data / "replica" / "room0"
    if not root.is_dir():
        pytest.skip("replica/room0 not found")
    ds = open_dataset(DatasetKind.REPLICA, root, LoadOptions(end=1))
    up = dataset_up(ds)
    assert up.source is UpSource.REPLICA_WORLD
    np.testing.assert_allclose(up.vector, ds.gt_c2w()[0][:3, :3].T @ [0, 0, 1])
