"""USD export: round trip, stage layout, semantics labels, splat schema, camera, validation, errors."""
from __future__ import annotations

import numpy as np
import pytest
import torch

pxr = pytest.importorskip("pxr")

from pxr import Gf, Usd, UsdGeom, UsdSemantics, UsdVol  # noqa: E402

from stamics_warp.camera import Intrinsics  # noqa: E402
from stamics_warp.export import (  # noqa: E402
    SH_C0, UpAxis, UsdLayoutOptions, check_usd, export_usd, read_usd, read_usd_scene,
)
from stamics_warp.gaussians import GaussianMap  # noqa: E402

CLASS_NAMES = {0: "chair", 1: "table", 2: "wall plug"}
INSTANCE_NAMES = {1: "chair_a", 4: "the table"}


def make_map(n: int = 600, c: int = 5, seed: int = 0) -> GaussianMap:
    g = torch.Generator().manual_seed(seed)
    gmap = GaussianMap.from_points(
        torch.rand(n, 3, generator=g) * 3.0 - 1.0, torch.rand(n, 3, generator=g), torch.rand(n, generator=g) * 0.05 + 0.005,
        features=torch.randn(n, c, generator=g), num_features=c,
        instance_ids=torch.randint(-1, 6, (n,), generator=g), class_ids=torch.randint(-1, 3, (n,), generator=g),
    )
    gmap.opacity_logits = torch.randn(n, generator=g) * 2.0
    gmap.class_names = dict(CLASS_NAMES)
    return gmap


def make_poses(t: int = 4, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (t, 1, 1))
    for i in range(t):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        q = q @ np.diag(np.sign(np.diag(r)))
        poses[i, :3, :3] = q * np.linalg.det(q)  # a proper rotation
        poses[i, :3, 3] = rng.normal(size=3)
    return poses


K = Intrinsics(fx=525.0, fy=510.0, cx=300.3, cy=250.8, width=640, height=480)


def assert_maps_close(a: GaussianMap, b: GaussianMap, features: bool = True) -> None:
    torch.testing.assert_close(a.means, b.means, rtol=0, atol=1e-5)
    torch.testing.assert_close(a.radii, b.radii, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(a.colors, b.colors, rtol=0, atol=1e-6)
    torch.testing.assert_close(a.opacities, b.opacities, rtol=0, atol=1e-6)
    assert torch.equal(a.instance_ids, b.instance_ids)
    assert torch.equal(a.class_ids, b.class_ids)
    assert a.class_names == b.class_names
    if features:
        torch.testing.assert_close(a.features, b.features, rtol=0, atol=0)


@pytest.mark.parametrize("suffix", [".usdc", ".usda", ".usd"])
def test_round_trip_recovers_map_camera_and_names(tmp_path, suffix):
    gmap, poses = make_map(), make_poses()
    path = export_usd(gmap, tmp_path / f"scene{suffix}", trajectory_c2w=poses, intrinsics=K,
                      instance_names=INSTANCE_NAMES, fps=24.0)
    is_text = path.read_bytes().startswith(b"#usda")
    assert is_text == (suffix == ".usda")
    scene = read_usd_scene(path)
    assert_maps_close(scene.gmap, gmap)
    np.testing.assert_allclose(scene.poses_c2w, poses, atol=1e-12)
    assert scene.intrinsics == K
    assert scene.instance_names == INSTANCE_NAMES
    assert scene.fps == 24.0 and scene.up_axis is UpAxis.Y and scene.meters_per_unit == 1.0


def test_stage_metadata_and_validation_clean(tmp_path):
    path = export_usd(make_map(), tmp_path / "scene.usdc", trajectory_c2w=make_poses(), intrinsics=K,
                      up_axis="z", meters_per_unit=0.01)
    stage = Usd.Stage.Open(str(path))
    assert stage.GetDefaultPrim().GetPath() == "/World"
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.01)
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, 3.0)
    assert check_usd(path, include_warnings=True) == []
    # Without feature channels and with only one representation the stage is also clean.
    path0 = export_usd(make_map(c=0), tmp_path / "c0.usda", options=UsdLayoutOptions(include_splats=False))
    assert check_usd(path0, include_warnings=True) == []


def test_validation_is_not_vacuous(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "bad.usda"))
    UsdGeom.Sphere.Define(stage, "/A")
    UsdGeom.Sphere.Define(stage, "/A/B")  # nested gprims, no defaultPrim, upAxis or metersPerUnit
    stage.Save()
    problems = " ".join(check_usd(tmp_path / "bad.usda"))
    for name in ("InvalidNestedGprims", "MissingDefaultPrim", "MissingUpAxisMetadata", "MissingMetersPerUnitMetadata"):
        assert name in problems


def test_instancers_one_per_class_and_instance_with_labels(tmp_path):
    gmap = make_map()
    path = export_usd(gmap, tmp_path / "scene.usdc", instance_names=INSTANCE_NAMES)
    stage = Usd.Stage.Open(str(path))
    instancers = [p for p in Usd.PrimRange(stage.GetPrimAtPath("/World/Gaussians/Instancers")) if p.IsA(UsdGeom.PointInstancer)]
    pairs = set(zip(gmap.class_ids.tolist(), gmap.instance_ids.tolist()))
    assert len(instancers) == len(pairs)
    assert sum(len(UsdGeom.PointInstancer(p).GetPositionsAttr().Get()) for p in instancers) == len(gmap)

    # A DCC selection by class: every prim with the inherited "class" label holds exactly that class.
    query = UsdSemantics.LabelsQuery("class", Usd.TimeCode.Default())
    for cid, name in CLASS_NAMES.items():
        chosen = [p for p in instancers if query.HasInheritedLabel(p, name)]
        ids = np.concatenate([np.array(UsdGeom.PrimvarsAPI(p).GetPrimvar("classId").Get()) for p in chosen])
        assert len(ids) == int((gmap.class_ids == cid).sum()) and np.all(ids == cid)
    unlabeled = stage.GetPrimAtPath("/World/Gaussians/Instancers/unlabeled")
    assert unlabeled and not UsdSemantics.LabelsAPI.GetAll(unlabeled)
    wall = stage.GetPrimAtPath("/World/Gaussians/Instancers/wall_plug")  # name made a valid identifier
    assert wall.GetAttribute("stamics:className").Get() == "wall plug"

    inst_query = UsdSemantics.LabelsQuery("instance", Usd.TimeCode.Default())
    for p in instancers:
        iid = p.GetAttribute("stamics:instanceId").Get()
        labels = list(inst_query.ComputeUniqueDirectLabels(p))
        assert labels == ([] if iid < 0 else [INSTANCE_NAMES.get(iid, f"instance_{iid}")])
        pi = UsdGeom.PointInstancer(p)
        # Spheres of sphere_sigma * radius, unit sphere prototype hidden under a class prim.
        radius = np.array(UsdGeom.PrimvarsAPI(p).GetPrimvar("radius").Get())
        np.testing.assert_allclose(np.array(pi.GetScalesAttr().Get())[:, 0], radius)
        proto = stage.GetPrimAtPath(pi.GetPrototypesRel().GetTargets()[0])
        assert proto.IsA(UsdGeom.Sphere) and proto.GetParent().GetSpecifier() == pxr.Sdf.SpecifierClass
        assert np.all(np.array(pi.GetProtoIndicesAttr().Get()) == 0)
        emb = UsdGeom.PrimvarsAPI(p).GetPrimvar("semanticEmbedding")
        assert emb.GetElementSize() == gmap.num_features and emb.GetInterpolation() == UsdGeom.Tokens.vertex
        expected = UsdGeom.Boundable.ComputeExtentFromPlugins(pi, Usd.TimeCode.Default())
        np.testing.assert_allclose(np.array(pi.GetExtentAttr().Get()), np.array(expected), atol=1e-6)
        assert Usd.ModelAPI(p).GetKind() == "component"


def test_splat_prim_follows_particle_field_schema(tmp_path):
    gmap = make_map()
    stage = Usd.Stage.Open(str(export_usd(gmap, tmp_path / "scene.usdc")))
    prim = stage.GetPrimAtPath("/World/Gaussians/Splats")
    assert prim.IsA(UsdVol.ParticleField3DGaussianSplat)
    for api in (UsdVol.ParticleFieldPositionAttributeAPI, UsdVol.ParticleFieldScaleAttributeAPI,
                UsdVol.ParticleFieldOpacityAttributeAPI, UsdVol.ParticleFieldSphericalHarmonicsAttributeAPI,
                UsdVol.ParticleFieldKernelGaussianEllipsoidAPI):
        assert prim.HasAPI(api)
    splat = UsdVol.ParticleField3DGaussianSplat(prim)
    a = gmap.numpy()
    np.testing.assert_allclose(np.array(splat.GetPositionsAttr().Get()), a["means"], atol=1e-6)
    np.testing.assert_allclose(np.array(splat.GetScalesAttr().Get()), np.repeat(a["radii"][:, None], 3, 1), rtol=1e-6)
    np.testing.assert_allclose(np.array(splat.GetOpacitiesAttr().Get()), a["opacities"], atol=1e-7)
    assert splat.GetRadianceSphericalHarmonicsDegreeAttr().Get() == 0
    sh = np.array(splat.GetRadianceSphericalHarmonicsCoefficientsAttr().Get())
    np.testing.assert_allclose(0.5 + SH_C0 * sh, a["colors"], atol=1e-6)
    quats = splat.GetOrientationsAttr().Get()
    assert len(quats) == len(gmap) and all(q == Gf.Quatf(1, 0, 0, 0) for q in quats[:10])
    assert splat.GetPurposeAttr().Get() == UsdGeom.Tokens.render
    assert UsdGeom.Imageable(stage.GetPrimAtPath("/World/Gaussians/Instancers")).ComputePurpose() == UsdGeom.Tokens.proxy
    assert splat.GetProxyPrimRel().GetTargets() == ["/World/Gaussians/Instancers"]


def test_splats_only_stage_reads_back_without_features(tmp_path):
    gmap = make_map()
    path = export_usd(gmap, tmp_path / "s.usdc", options=UsdLayoutOptions(include_instancers=False))
    back = read_usd(path)
    assert back.num_features == 0
    assert_maps_close(back, gmap, features=False)


@pytest.mark.parametrize("instancers", [True, False])
def test_saturated_opacity_and_out_of_range_colours_round_trip_exactly(tmp_path, instancers):
    """Opacity logits far above what a float opacity in [0, 1] can hold (16.99 came back as 16.12
    before) and colours outside [0, 1] (a map's colours are unconstrained) read back exactly;
    what a viewer draws, displayColor, is clamped to [0, 1] on the instancers and the splats."""
    gmap = make_map(n=50)
    gmap.opacity_logits = torch.linspace(-20.0, 20.0, 50)
    gmap.colors = torch.linspace(-0.3, 1.4, 150).reshape(50, 3)
    path = export_usd(gmap, tmp_path / "sat.usdc", options=UsdLayoutOptions(include_instancers=instancers))
    back = read_usd(path)
    torch.testing.assert_close(back.opacity_logits, gmap.opacity_logits, rtol=0, atol=0)
    torch.testing.assert_close(back.colors, gmap.colors, rtol=0, atol=1e-6 if not instancers else 0)
    stage = Usd.Stage.Open(str(path))
    splats = stage.GetPrimAtPath("/World/Gaussians/Splats")
    prims = [splats] + ([p for p in Usd.PrimRange(stage.GetPrimAtPath("/World/Gaussians/Instancers"))
                         if p.IsA(UsdGeom.PointInstancer)] if instancers else [])
    for prim in prims:
        api = UsdGeom.PrimvarsAPI(prim)
        shown = np.array(api.GetPrimvar("displayColor").Get())
        assert shown.min() >= 0.0 and shown.max() <= 1.0, prim.GetPath()
        opacity = np.array(api.GetPrimvar("displayOpacity").Get())
        assert opacity.min() >= 0.0 and opacity.max() <= 1.0
    shown = np.array(UsdGeom.PrimvarsAPI(splats).GetPrimvar("displayColor").Get())
    np.testing.assert_allclose(shown, gmap.colors.clamp(0, 1).numpy(), atol=1e-7)


@pytest.mark.parametrize("mpu", [1.0, 0.01])
def test_camera_projects_like_the_intrinsics(tmp_path, mpu):
    poses = make_poses(3)
    root = np.diag([1.0, -1.0, -1.0, 1.0])  # y-down SLAM world turned Y-up
    root[:3, 3] = [0.5, 0.0, -1.0]
    gmap = make_map(50)
    path = export_usd(gmap, tmp_path / "cam.usda", trajectory_c2w=torch.from_numpy(poses), intrinsics=K,
                      meters_per_unit=mpu, options=UsdLayoutOptions(root_transform=root))
    stage = Usd.Stage.Open(str(path))
    cam = UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera"))
    assert len(cam.GetPrim().GetAttribute("xformOp:transform").GetTimeSamples()) == 3
    for t, c2w in enumerate(poses):
        x_cam = np.array([0.3, -0.2, 2.0])
        world = c2w[:3, :3] @ x_cam + c2w[:3, 3]
        uv = (K.matrix() @ x_cam)[:2] / x_cam[2]
        frustum = cam.GetCamera(Usd.TimeCode(t)).frustum
        stage_point = (root[:3, :3] @ world + root[:3, 3]) / mpu
        ndc = (frustum.ComputeViewMatrix() * frustum.ComputeProjectionMatrix()).Transform(Gf.Vec3d(*stage_point))
        pixel = ((ndc[0] + 1) / 2 * K.width - 0.5, (1 - ndc[1]) / 2 * K.height - 0.5)
        np.testing.assert_allclose(pixel, uv, atol=1e-3)
    # Lengths are in stage units; reading converts back to metres.
    pi = next(p for p in Usd.PrimRange(stage.GetPseudoRoot()) if p.IsA(UsdGeom.PointInstancer))
    assert np.abs(np.array(UsdGeom.PointInstancer(pi).GetPositionsAttr().Get())).max() > 0.9 / mpu
    scene = read_usd_scene(path)
    assert_maps_close(scene.gmap, gmap)
    np.testing.assert_allclose(scene.poses_c2w, poses, atol=1e-9)


def test_reexport_to_same_path_is_seen_by_reader(tmp_path):
    path = tmp_path / "scene.usdc"
    export_usd(make_map(seed=0), path)
    first = read_usd(path)
    export_usd(make_map(n=300, seed=5), path)
    assert len(read_usd(path)) == 300 and len(first) == 600


def test_export_errors(tmp_path):
    gmap = make_map()
    with pytest.raises(ValueError, match="empty"):
        export_usd(GaussianMap.empty(3), tmp_path / "e.usdc")
    with pytest.raises(ValueError, match="intrinsics"):
        export_usd(gmap, tmp_path / "t.usdc", trajectory_c2w=make_poses())
    with pytest.raises(ValueError, match=r"\[T, 4, 4\]"):
        export_usd(gmap, tmp_path / "t.usdc", trajectory_c2w=np.eye(4), intrinsics=K)
    bad = make_poses()
    bad[1, :3, :3] *= 2.0
    with pytest.raises(ValueError, match=r"trajectory_c2w\[1\]"):
        export_usd(gmap, tmp_path / "t.usdc", trajectory_c2w=bad, intrinsics=K)
    with pytest.raises(ValueError, match="suffix"):
        export_usd(gmap, tmp_path / "scene.ply")
    with pytest.raises(ValueError, match="contradicts"):
        export_usd(gmap, tmp_path / "scene.usdc", ascii=True)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(NotADirectoryError, match="file"):
        export_usd(gmap, blocker / "sub" / "scene.usdc")
    folder = tmp_path / "dir.usdc"
    folder.mkdir()
    with pytest.raises(IsADirectoryError):
        export_usd(gmap, folder)
    nan_map = make_map()
    nan_map.means[3, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite means"):
        export_usd(nan_map, tmp_path / "n.usdc")
    assert not [p for p in tmp_path.glob("*.usd*") if p.is_file()]  # nothing half-written


def test_read_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.usdc"):
        read_usd(tmp_path / "missing.usdc")
    junk = tmp_path / "junk.usdc"
    junk.write_bytes(b"\x00not a usd file" * 10)
    with pytest.raises(ValueError, match="junk.usdc"):
        read_usd(junk)
    foreign = Usd.Stage.CreateNew(str(tmp_path / "foreign.usda"))
    UsdGeom.Xform.Define(foreign, "/World")
    foreign.Save()
    with pytest.raises(ValueError, match="not a stamics-warp export"):
        read_usd(tmp_path / "foreign.usda")
