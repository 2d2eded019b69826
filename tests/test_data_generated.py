"""The generated scene against its own analytic geometry, labels and trajectory."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("open3d")

from stamics_warp.data import DatasetKind, open_dataset  # noqa: E402
from stamics_warp.data.base import LoadOptions  # noqa: E402
from stamics_warp.data.consistency import relative_pose, warp_residual  # noqa: E402
from stamics_warp.data.generated import (  # noqa: E402
    DEFAULT_SCENE_SPEC,
    GeneratedScene,
    ImageFormat,
    SceneSpec,
    build_scene,
    ensure_default_scene,
    generate_scene,
    load_scene,
)
from stamics_warp.data.procedural import SCENE_CLASSES, Box, Cylinder, Sphere, tessellation_tolerance  # noqa: E402
from stamics_warp.data.replica import ReplicaDataset  # noqa: E402
from stamics_warp.data.sensor_noise import NoiseSpec  # noqa: E402
from stamics_warp.data.trajectory import motion_per_frame, read_traj_txt, write_traj_txt  # noqa: E402

SPEC = SceneSpec(seed=3, num_frames=12, width=160, height=120, max_step_m=0.02, max_step_deg=3.0)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return generate_scene(tmp_path_factory.mktemp("generated") / "scene", SPEC)


# ----------------------------------------------------------------------------- an independent analytic raycaster
def camera_rays(K) -> np.ndarray:
    """Rays through pixel centres (integer coordinates, the Intrinsics convention), z = 1. Returns: [H, W, 3]."""
    v, u = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    return np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)


def _hit_box(o: np.ndarray, d: np.ndarray, box: Box) -> np.ndarray:
    """Ray parameter of the first hit of rays o + t d [N, 3] with an oriented box (inf = miss)."""
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    Rt = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # world -> box axes
    lo_, do = (o - np.asarray(box.center)) @ Rt.T, d @ Rt.T
    half = np.asarray(box.size) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - lo_) / do, (half - lo_) / do
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    t = np.where(tmin > 1e-6, tmin, tmax)  # from inside (never here) the exit counts
    return np.where((tmax >= tmin) & (t > 1e-6), t, np.inf)


def _hit_sphere(o: np.ndarray, d: np.ndarray, sp: Sphere) -> np.ndarray:
    oc = o - np.asarray(sp.center)
    a, b, c = (d * d).sum(1), 2 * (oc * d).sum(1), (oc * oc).sum(1) - sp.radius**2
    disc = b * b - 4 * a * c
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    return np.where((disc >= 0) & (t > 1e-6), t, np.inf)


def _hit_cylinder(o: np.ndarray, d: np.ndarray, cy: Cylinder) -> np.ndarray:
    oc = o - np.asarray(cy.base)
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2 * (oc[:, 0] * d[:, 0] + oc[:, 1] * d[:, 1])
    c = oc[:, 0] ** 2 + oc[:, 1] ** 2 - cy.radius**2
    disc = b * b - 4 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        ts = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        z = oc[:, 2] + ts * d[:, 2]
        side = np.where((disc >= 0) & (ts > 1e-6) & (z >= 0) & (z <= cy.height), ts, np.inf)
        tc = np.where(oc[:, 2] > cy.height, (cy.height - oc[:, 2]) / d[:, 2], -oc[:, 2] / d[:, 2])
    p = oc + tc[:, None] * d
    cap = np.where((tc > 1e-6) & (p[:, 0] ** 2 + p[:, 1] ** 2 <= cy.radius**2), tc, np.inf)
    return np.minimum(side, cap)


def analytic_render(scene: GeneratedScene, c2w: np.ndarray):
    """Depth [H, W], instance id [H, W] and tolerance [H, W] from exact ray-primitive intersections."""
    dirs_cam = camera_rays(scene.intrinsics).reshape(-1, 3)
    d = dirs_cam @ c2w[:3, :3].T
    o = np.broadcast_to(c2w[:3, 3], d.shape)
    best = np.full(len(d), np.inf)
    inst = np.zeros(len(d), dtype=np.int32)
    tol = np.zeros(len(d))
    for instance in scene.room.instances:
        for prim in instance.primitives:
            hit = {Box: _hit_box, Sphere: _hit_sphere, Cylinder: _hit_cylinder}[type(prim)](o, d, prim)
            closer = hit < best
            best[closer], inst[closer], tol[closer] = hit[closer], instance.instance_id, tessellation_tolerance(prim)
    shape = (scene.intrinsics.height, scene.intrinsics.width)
    return best.reshape(shape), inst.reshape(shape), tol.reshape(shape)


def _interior(ids: np.ndarray) -> np.ndarray:
    """Pixels whose 8 neighbours carry the same id (away from silhouettes)."""
    pad = np.pad(ids, 1, mode="edge")
    same = np.ones(ids.shape, dtype=bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same &= pad[1 + dy: 1 + dy + ids.shape[0], 1 + dx: 1 + dx + ids.shape[1]] == ids
    return same


# ----------------------------------------------------------------------------- tests
def test_depth_and_instances_match_analytic_geometry(scene_dir: Path) -> None:
    scene = load_scene(scene_dir)
    ds = ReplicaDataset(scene_dir)
    assert len(ds) == SPEC.num_frames and ds.has_instances
    quant = 0.5 / ds.depth_scale + 2e-5  # uint16 rounding plus float32 ray precision
    for i in (0, 6, 11):
        frame = ds[i]
        depth_a, inst_a, tol = analytic_render(scene, frame.c2w)
        assert np.isfinite(depth_a).all(), "every ray must hit the closed room"
        inner = _interior(inst_a) & _interior(frame.instance_ids)
        assert inner.mean() > 0.8
        # instance ids agree with the analytic first hit everywhere away from silhouettes
        assert (frame.instance_ids[inner] == inst_a[inner]).mean() > 0.999
        flat = inner & (tol == 0) & (frame.instance_ids == inst_a)
        err = np.abs(frame.depth - depth_a)
        assert flat.sum() > 0.6 * flat.size
        assert err[flat].max() < quant, f"frame {i}: flat-surface depth error {err[flat].max() * 1000:.3f} mm"
        curved = inner & (tol > 0) & (frame.instance_ids == inst_a)
        if curved.any():
            # the tessellated mesh lies at most `tol` inside the true surface, i.e. slightly behind it
            slack = tol[curved] / np.clip(np.abs(camera_rays(scene.intrinsics)[..., 2][curved]), 1e-6, None)
            assert np.all(err[curved] < 4 * slack + quant)
        # floor pixels: depth of the ray-plane intersection z = 0, computed without any primitive code
        floor_id = next(x.instance_id for x in scene.room.instances if x.class_name == "floor")
        floor = inner & (frame.instance_ids == floor_id)
        if floor.any():
            d = camera_rays(frame.intrinsics)[floor] @ frame.c2w[:3, :3].T
            t_plane = -frame.c2w[2, 3] / d[:, 2]
            assert np.abs(t_plane - frame.depth[floor]).max() < quant


def test_labels_and_classes(scene_dir: Path) -> None:
    scene = load_scene(scene_dir)
    labels = json.loads((scene_dir / "labels.json").read_text())
    ds = ReplicaDataset(scene_dir)
    frame = ds[0]
    present = set(np.unique(frame.instance_ids).tolist())
    assert 0 not in present  # a closed room: every pixel sees an object
    for iid in present:
        inst = scene.room.instance(iid)
        assert frame.instance_classes[iid] == inst.class_name == labels["instances"][str(iid)]["class"]
        assert labels["classes"][str(inst.class_id)] == inst.class_name
    classes = {i.class_name for i in scene.room.instances}
    assert {"floor", "wall", "ceiling"} <= classes and len(classes - {"floor", "wall", "ceiling"}) >= 3
    assert classes <= set(SCENE_CLASSES)
    # the back-projected point of each pixel lies on the surface of its labelled instance
    K = frame.intrinsics
    v, u = np.mgrid[0:K.height, 0:K.width]
    pts_cam = np.stack([(u - K.cx) / K.fx * frame.depth, (v - K.cy) / K.fy * frame.depth, frame.depth], -1)
    pts = pts_cam.reshape(-1, 3) @ frame.c2w[:3, :3].T + frame.c2w[:3, 3]
    ids = frame.instance_ids.reshape(-1)
    for iid in present:
        sdf = scene.room.instance(iid).sdf(pts[ids == iid])
        assert np.median(np.abs(sdf)) < 1e-3
    # halving the size picks the odd pixels (nearest with pixel-centre alignment) for depth and ids
    half = ReplicaDataset(scene_dir, LoadOptions(resize=(80, 60), crop_edge=2))[0]
    assert np.array_equal(half.instance_ids, frame.instance_ids[1::2, 1::2][2:-2, 2:-2])
    assert np.array_equal(half.depth, frame.depth[1::2, 1::2][2:-2, 2:-2])


def test_trajectory_round_trip_and_motion(scene_dir: Path, tmp_path: Path) -> None:
    built = build_scene(SPEC)
    assert np.array_equal(read_traj_txt(scene_dir / "traj.txt"), built.c2w)  # 17 digits: exact
    assert np.array_equal(ReplicaDataset(scene_dir).gt_c2w(), built.c2w)
    write_traj_txt(tmp_path / "traj.txt", built.c2w)
    assert np.array_equal(read_traj_txt(tmp_path / "traj.txt"), built.c2w)
    # a realistic hand-held motion: within the limits and not far below them
    long = build_scene(SceneSpec(seed=5, num_frames=200))
    dt, dr = motion_per_frame(long.c2w)
    assert dt.max() <= long.spec.max_step_m + 1e-12 and dr.max() <= long.spec.max_step_deg + 1e-9
    assert max(dt.max() / long.spec.max_step_m, dr.max() / long.spec.max_step_deg) > 0.9
    # the camera stays clear of every surface
    centres = long.c2w[:, :3, 3]
    clearance = np.min([inst.sdf(centres) for inst in long.room.instances], axis=0)
    assert clearance.min() > 0.3


def test_views_are_photometrically_consistent(scene_dir: Path) -> None:
    ds = ReplicaDataset(scene_dir)
    a, b = ds[0], ds[4]
    gt = warp_residual(a, b, relative_pose(a.c2w, b.c2w), border=2)
    still = warp_residual(a, b, np.eye(4), border=2)
    # nearest-pixel depth lookup on slanted surfaces leaves about a millimetre at 160x120
    assert gt.depth_median < 3e-3 and gt.depth_median < 0.1 * still.depth_median
    assert gt.photometric_median < 0.01 and still.photometric_median > 3 * gt.photometric_median
    # textures give gradient almost everywhere (what photometric tracking needs)
    grey = a.rgb.mean(axis=2)
    grad = np.hypot(np.diff(grey, axis=1)[:-1], np.diff(grey, axis=0)[:, :-1])
    assert (grad > 2.0 / 255).mean() > 0.5


def test_deterministic_for_a_seed(tmp_path: Path) -> None:
    spec = SceneSpec(seed=11, num_frames=2, width=48, height=36, rgb_format=ImageFormat.PNG)
    a, b = generate_scene(tmp_path / "a", spec), generate_scene(tmp_path / "b", spec)
    c = generate_scene(tmp_path / "c", SceneSpec(seed=12, num_frames=2, width=48, height=36, rgb_format=ImageFormat.PNG))
    for name in ("results/frame000001.png", "results/depth000001.png", "results/instance000001.png", "traj.txt"):
        assert (a / name).read_bytes() == (b / name).read_bytes()
    assert (a / "traj.txt").read_bytes() != (c / "traj.txt").read_bytes()


def test_sensor_noise(tmp_path: Path) -> None:
    clean_spec = SceneSpec(seed=4, num_frames=1, width=160, height=120)
    noise = NoiseSpec(enabled=True)
    clean = ReplicaDataset(generate_scene(tmp_path / "clean", clean_spec))[0]
    noisy = ReplicaDataset(generate_scene(tmp_path / "noisy", SceneSpec(seed=4, num_frames=1, width=160, height=120, noise=noise)))[0]
    holes = (noisy.depth == 0) & (clean.depth > 0)
    assert 0.0005 < holes.mean() < 0.2
    from stamics_warp.data.sensor_noise import depth_edges

    edges = depth_edges(clean.depth, noise.edge_threshold)
    assert holes[edges].mean() > 0.3 and holes[~edges].mean() < 0.01  # holes concentrate at depth edges
    both = (noisy.depth > 0) & (clean.depth > 0) & ~edges
    z = (noisy.depth - clean.depth)[both] / noise.depth_sigma(clean.depth[both])
    assert abs(z.mean()) < 0.1 and 0.85 < z.std() < 1.15  # noise ~ N(0, sigma(z))
    rgb_err = (noisy.rgb - clean.rgb).std()
    assert 0.5 * noise.rgb_sigma < rgb_err < 2.0 * noise.rgb_sigma


def test_ensure_default_scene_and_open_dataset(tmp_path: Path) -> None:
    spec = SceneSpec(seed=1, num_frames=3, width=40, height=30)
    path = ensure_default_scene(tmp_path / "scene", spec)
    stamp = (path / "results" / "depth000002.png").stat().st_mtime_ns
    assert ensure_default_scene(path, spec) == path
    assert (path / "results" / "depth000002.png").stat().st_mtime_ns == stamp  # complete: not regenerated
    ds = open_dataset(DatasetKind.GENERATED, path, LoadOptions(stride=2))
    assert len(ds) == 2 and ds[1].rgb.shape == (30, 40, 3)
    assert open_dataset(None, path).intrinsics == spec.intrinsics()
    smaller = SceneSpec(seed=1, num_frames=2, width=40, height=30)
    ensure_default_scene(path, smaller)  # a different spec regenerates and leaves no stale frames
    assert len(ReplicaDataset(path)) == 2
    assert DEFAULT_SCENE_SPEC.width * DEFAULT_SCENE_SPEC.height <= 320 * 240


def test_generated_scene_is_never_written_into_a_users_data_folder(tmp_path: Path) -> None:
    """`--cfg default --data SOME_TUM_FOLDER` used to write a generated scene into that folder."""
    spec = SceneSpec(seed=1, num_frames=2, width=40, height=30)
    user = tmp_path / "tum_like"
    (user / "rgb").mkdir(parents=True)
    (user / "rgb.txt").write_text("# color images\n")
    before = sorted(p.relative_to(user) for p in user.rglob("*"))
    for target in (user, user / "rgb.txt"):
        with pytest.raises(ValueError, match="not a generated scene"):
            ensure_default_scene(target, spec)
    assert sorted(p.relative_to(user) for p in user.rglob("*")) == before  # nothing written
    (tmp_path / "empty").mkdir()
    assert (ensure_default_scene(tmp_path / "empty", spec) / "scene.json").is_file()  # empty: fine
