"""OpenUSD export of a Gaussian map and camera trajectory, for DCC tools and splat renderers.

Stage layout (``/World`` is the default prim; ``<class>``/``<instance>`` are names made valid
as USD identifiers)::

    /World                                 Xform, kind=assembly; xform = root_transform (upright)
      Gaussians                            Xform, kind=group; class/instance name tables
        Instancers                         Xform, kind=group, purpose=proxy
          <class>                          Xform, kind=group, SemanticsLabelsAPI:class
            <instance>                     PointInstancer, kind=component,
                                           SemanticsLabelsAPI:instance, per-Gaussian primvars
              Prototypes (class)           skipped by traversals, as UsdGeom recommends
                Sphere                     unit sphere prototype
        Splats                             ParticleField3DGaussianSplat, purpose=render,
                                           proxyPrim -> Instancers
      Camera                               Camera, one xform time sample per frame

Why one PointInstancer per (class, instance): SemanticsLabelsAPI labels whole prims, never
single points, and labels are inherited down namespace. Splitting the Gaussians by class and
then by instance gives each class and each instance a prim that carries its label, so a DCC
tool can pick, hide, isolate or re-colour a class (or one object) by selecting a prim or by a
``UsdSemantics.LabelsQuery``; per-Gaussian ids stay available as primvars as well.

Lengths (points, scales, radii, camera positions) are written in stage units, metres / metersPerUnit,
rather than as a scale on /World: GfCamera/GfFrustum give wrong view matrices for a camera
under a scaled transform (checked), and DCC tools expect unscaled cameras.

Every ``pxr`` import is inside a function: the rest of stamics-warp runs where usd-core is absent.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from stamics_warp import __version__
from stamics_warp.atomic import atomic_path
from stamics_warp.camera import Intrinsics, validate_pose
from stamics_warp.export._common import SH_C0, UpAxis, map_arrays, prepare_output_path
from stamics_warp.gaussians import GaussianMap

if TYPE_CHECKING:  # annotations only: pxr is imported inside the functions that use it
    from pxr import UsdVol

#: Version of the stage layout above, stored as ``stamics:layoutVersion`` on /World/Gaussians.
LAYOUT_VERSION = 1
CLASS_TAXONOMY = "class"
INSTANCE_TAXONOMY = "instance"
UNLABELED_CLASS_PRIM = "unlabeled"
UNASSIGNED_INSTANCE_PRIM = "unassigned"
#: Camera filmback width: 36 mm, the full-frame convention; only the ratios matter for imaging.
FILMBACK_WIDTH_M = 0.036
#: USD cameras look down -Z with +Y up; OpenCV cameras look down +Z with +Y down.
OPENCV_TO_USD_CAMERA = np.diag([1.0, -1.0, -1.0, 1.0])
_SPLAT_SUPPORT_SIGMA = 3.0  # the schema's kernel holds 99.7% of its mass within 3 sigma


@dataclass(frozen=True)
class UsdLayoutOptions:
    """Choices about the stage layout, beyond the units and axes of :func:`export_usd`.

    Attributes:
        sphere_sigma: instancer sphere radius in standard deviations. 1.0: the sphere is where
            the Gaussian falls to exp(-1/2) = 61% of its peak, which keeps neighbouring
            Gaussians of a dense SLAM map (seeded about a pixel footprint, i.e. about one
            sigma, apart) a closed surface without the bloat of 2-3 sigma spheres. ``primvars:radius`` always holds sigma.
        include_instancers: write the PointInstancer hierarchy (semantics, DCC selection).
        include_splats: write the ParticleField3DGaussianSplat (native splat renderers).
        root_transform: [4, 4] rigid transform (translation in metres) authored on /World, e.g.
            the upright rotation of :func:`stamics_warp.gravity.upright_transform` that turns the
            y-down SLAM world upright; the stored points stay in the SLAM world frame.
        up_source: what ``root_transform`` levels by, authored as ``stamics:upSource`` on /World.
        clipping_range_m: camera near/far planes in metres.
    """

    sphere_sigma: float = 1.0
    include_instancers: bool = True
    include_splats: bool = True
    root_transform: np.ndarray | None = None
    up_source: str | None = None
    clipping_range_m: tuple[float, float] = (0.01, 1000.0)


@dataclass
class UsdScene:
    """What :func:`read_usd_scene` recovers from a stage written by :func:`export_usd`.

    Attributes:
        gmap: the Gaussians in their original order.
        poses_c2w: [T, 4, 4] float64 camera-to-world (OpenCV camera axes), or None.
        intrinsics: camera intrinsics, or None.
        instance_names: instance id -> name.
        meters_per_unit: the stage's metersPerUnit.
        up_axis: the stage's up axis.
        fps: the stage's timeCodesPerSecond.
    """

    gmap: GaussianMap
    poses_c2w: np.ndarray | None = None
    intrinsics: Intrinsics | None = None
    instance_names: dict[int, str] = field(default_factory=dict)
    meters_per_unit: float = 1.0
    up_axis: UpAxis = UpAxis.Y
    fps: float = 30.0


# --------------------------------------------------------------------------- helpers
def _vt_vec3f(a: np.ndarray):
    from pxr import Vt

    return Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(a, dtype=np.float32))


def _vt_float(a: np.ndarray):
    from pxr import Vt

    return Vt.FloatArray.FromNumpy(np.ascontiguousarray(a, dtype=np.float32).reshape(-1))


def _vt_int(a: np.ndarray):
    from pxr import Vt

    return Vt.IntArray.FromNumpy(np.ascontiguousarray(a, dtype=np.int32))


def _extent(points: np.ndarray, half_size: np.ndarray):
    """Extent (float3[2]) of axis-aligned cubes of ``half_size`` [N] around ``points`` [N, 3]."""
    lo = (points - half_size[:, None]).min(axis=0)
    hi = (points + half_size[:, None]).max(axis=0)
    return _vt_vec3f(np.stack([lo, hi]))


def _primvar(prim, name: str, type_name, values, element_size: int = -1) -> None:
    from pxr import UsdGeom

    pv = UsdGeom.PrimvarsAPI(prim).CreatePrimvar(name, type_name, UsdGeom.Tokens.vertex, element_size)
    pv.Set(values)


def _custom(prim, name: str, type_name, value) -> None:
    prim.CreateAttribute(name, type_name, custom=True).Set(value)


def _unique_prim_name(label: str, fallback: str, taken: set[str]) -> str:
    from pxr import Tf

    name = Tf.MakeValidIdentifier(label) if label else fallback
    if name in taken:
        name = f"{name}_{fallback}"
    while name in taken:  # only when labels themselves look like "<name>_<fallback>"
        name += "_"
    taken.add(name)
    return name


def _group_bounds(keys: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) runs of equal values in sorted ``keys`` [N]."""
    cuts = np.flatnonzero(keys[1:] != keys[:-1]) + 1
    edges = np.concatenate([[0], cuts, [len(keys)]])
    return list(zip(edges[:-1].tolist(), edges[1:].tolist()))


def _apply_labels(prim, taxonomy: str, labels: list[str]) -> None:
    from pxr import UsdSemantics

    UsdSemantics.LabelsAPI.Apply(prim, taxonomy).CreateLabelsAttr(labels)


def _set_kind(prim, kind: str) -> None:
    from pxr import Usd

    Usd.ModelAPI(prim).SetKind(kind)


def _check_trajectory(trajectory_c2w, intrinsics) -> np.ndarray | None:
    if trajectory_c2w is None:
        return None
    poses = trajectory_c2w.detach().cpu().double().numpy() if isinstance(trajectory_c2w, torch.Tensor) else np.asarray(trajectory_c2w, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise ValueError(f"trajectory_c2w must be [T, 4, 4] with T >= 1, got shape {list(poses.shape)}")
    for t, pose in enumerate(poses):
        validate_pose(pose, f"trajectory_c2w[{t}]")
    if intrinsics is None:
        raise ValueError("trajectory_c2w needs intrinsics to describe the camera")
    return poses


# --------------------------------------------------------------------------- writing
def _write_instancers(stage, parent_path, a: dict, sphere_sigma: float, class_names: dict[int, str],
                      instance_names: dict[int, str]) -> None:
    from pxr import Kind, Sdf, UsdGeom

    order = np.lexsort((a["instance_ids"], a["class_ids"]))  # class major, instance minor, stable
    cls, inst = a["class_ids"][order], a["instance_ids"][order]
    means, radii = a["means"][order], a["radii"][order]
    colors, opac, logits = a["colors"][order], a["opacities"][order], a["opacity_logits"][order]
    feats = a["features"][order]
    c = feats.shape[1]
    class_taken = {UNLABELED_CLASS_PRIM}  # reserved names; _unique_prim_name adds the rest
    for c0, c1 in _group_bounds(cls):
        cid = int(cls[c0])
        if cid < 0:
            cname, label = UNLABELED_CLASS_PRIM, None
        else:
            label = class_names.get(cid, f"class_{cid}")
            cname = _unique_prim_name(label, f"class_{cid}", class_taken)
        group = UsdGeom.Xform.Define(stage, parent_path.AppendChild(cname)).GetPrim()
        _set_kind(group, Kind.Tokens.group)
        _custom(group, "stamics:classId", Sdf.ValueTypeNames.Int, cid)
        if label is not None:
            _custom(group, "stamics:className", Sdf.ValueTypeNames.String, label)
            _apply_labels(group, CLASS_TAXONOMY, [label])
        inst_taken = {UNASSIGNED_INSTANCE_PRIM}
        for g0, g1 in _group_bounds(inst[c0:c1]):
            s = slice(c0 + g0, c0 + g1)
            iid = int(inst[s.start])
            if iid < 0:
                iname, ilabel = UNASSIGNED_INSTANCE_PRIM, None
            else:
                ilabel = instance_names.get(iid, f"instance_{iid}")
                iname = _unique_prim_name(ilabel, f"instance_{iid}", inst_taken)
            pi_path = group.GetPath().AppendChild(iname)
            pi = UsdGeom.PointInstancer.Define(stage, pi_path)
            prim = pi.GetPrim()
            _set_kind(prim, Kind.Tokens.component)
            _custom(prim, "stamics:instanceId", Sdf.ValueTypeNames.Int, iid)
            if ilabel is not None:
                _custom(prim, "stamics:instanceName", Sdf.ValueTypeNames.String, ilabel)
                _apply_labels(prim, INSTANCE_TAXONOMY, [ilabel])
            protos = stage.CreateClassPrim(pi_path.AppendChild("Prototypes"))
            sphere = UsdGeom.Sphere.Define(stage, protos.GetPath().AppendChild("Sphere"))
            sphere.CreateRadiusAttr(1.0)
            sphere.CreateExtentAttr(_vt_vec3f(np.array([[-1, -1, -1], [1, 1, 1]])))
            pi.CreatePrototypesRel().SetTargets([sphere.GetPath()])

            n = s.stop - s.start
            r = radii[s]
            shown = r * np.float32(sphere_sigma)
            pi.CreatePositionsAttr(_vt_vec3f(means[s]))
            pi.CreateScalesAttr(_vt_vec3f(np.repeat(shown[:, None], 3, axis=1)))
            pi.CreateProtoIndicesAttr(_vt_int(np.zeros(n, np.int32)))
            pi.CreateExtentAttr(_extent(means[s], shown))
            T = Sdf.ValueTypeNames
            # display* are what a viewer draws (colour clamped to [0, 1]); color and opacityLogit
            # are the map's own values, which the reader takes back exactly (an opacity stored
            # as a float in [0, 1] saturates: logits above ~9.7 all read back as 16.1)
            _primvar(prim, "displayColor", T.Color3fArray, _vt_vec3f(np.clip(colors[s], 0.0, 1.0)))
            _primvar(prim, "displayOpacity", T.FloatArray, _vt_float(opac[s]))
            _primvar(prim, "color", T.Color3fArray, _vt_vec3f(colors[s]))
            _primvar(prim, "opacity", T.FloatArray, _vt_float(opac[s]))
            _primvar(prim, "opacityLogit", T.FloatArray, _vt_float(logits[s]))
            _primvar(prim, "radius", T.FloatArray, _vt_float(r))
            _primvar(prim, "classId", T.IntArray, _vt_int(cls[s]))
            _primvar(prim, "instanceId", T.IntArray, _vt_int(inst[s]))
            _primvar(prim, "gaussianIndex", T.IntArray, _vt_int(order[s]))
            if c > 0:  # a zero elementSize is invalid USD; C == 0 means there is nothing to say
                _primvar(prim, "semanticEmbedding", T.FloatArray, _vt_float(feats[s]), element_size=c)


def _write_splats(stage, path, a: dict) -> UsdVol.ParticleField3DGaussianSplat:
    from pxr import Sdf, Vt, UsdVol

    splat = UsdVol.ParticleField3DGaussianSplat.Define(stage, path)
    n = a["means"].shape[0]
    sigma = a["radii"]
    splat.CreatePositionsAttr(_vt_vec3f(a["means"]))
    # GfQuatf stores (i, j, k, real): identity is (0, 0, 0, 1) in memory order.
    quats = np.zeros((n, 4), np.float32)
    quats[:, 3] = 1.0
    splat.CreateOrientationsAttr(Vt.QuatfArray.FromNumpy(quats))
    splat.CreateScalesAttr(_vt_vec3f(np.repeat(sigma[:, None], 3, axis=1)))  # kernel has unit std
    splat.CreateOpacitiesAttr(_vt_float(a["opacities"]))
    splat.CreateRadianceSphericalHarmonicsDegreeAttr(0)
    splat.CreateRadianceSphericalHarmonicsCoefficientsAttr(_vt_vec3f((a["colors"] - 0.5) / SH_C0))
    splat.CreateExtentAttr(_extent(a["means"], sigma * np.float32(_SPLAT_SUPPORT_SIGMA)))
    prim = splat.GetPrim()
    T = Sdf.ValueTypeNames
    _primvar(prim, "displayColor", T.Color3fArray, _vt_vec3f(np.clip(a["colors"], 0.0, 1.0)))  # for viewers
    _primvar(prim, "displayOpacity", T.FloatArray, _vt_float(a["opacities"]))
    _primvar(prim, "opacityLogit", T.FloatArray, _vt_float(a["opacity_logits"]))
    _primvar(prim, "classId", Sdf.ValueTypeNames.IntArray, _vt_int(a["class_ids"]))
    _primvar(prim, "instanceId", Sdf.ValueTypeNames.IntArray, _vt_int(a["instance_ids"]))
    return splat


def _write_camera(stage, path, poses: np.ndarray, K: Intrinsics, meters_per_unit: float,
                  clipping_range_m: tuple[float, float]) -> None:
    from pxr import Gf, Sdf, UsdGeom

    cam = UsdGeom.Camera.Define(stage, path)
    # Lens and filmback are in tenths of a scene unit; square USD pixels, so fy != fx goes into
    # the vertical aperture. Offsets move the aperture window so its centre sits where the
    # principal point is (pixel centres at integer coordinates: the image centre is (W-1)/2).
    per_pixel = FILMBACK_WIDTH_M / meters_per_unit * 10.0 / K.width
    aspect = K.fx / K.fy
    cam.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    cam.CreateFocalLengthAttr(float(K.fx * per_pixel))
    cam.CreateHorizontalApertureAttr(float(K.width * per_pixel))
    cam.CreateVerticalApertureAttr(float(K.height * per_pixel * aspect))
    cam.CreateHorizontalApertureOffsetAttr(float((K.width / 2.0 - K.cx - 0.5) * per_pixel) + 0.0)
    cam.CreateVerticalApertureOffsetAttr(float((K.cy + 0.5 - K.height / 2.0) * per_pixel * aspect) + 0.0)
    near, far = (float(d) / meters_per_unit for d in clipping_range_m)
    cam.CreateClippingRangeAttr(Gf.Vec2f(near, far))
    prim = cam.GetPrim()
    for name, value in (("imageWidth", K.width), ("imageHeight", K.height)):
        _custom(prim, f"stamics:{name}", Sdf.ValueTypeNames.Int, int(value))
    for name in ("fx", "fy", "cx", "cy"):
        _custom(prim, f"stamics:{name}", Sdf.ValueTypeNames.Double, float(getattr(K, name)))
    op = cam.AddTransformOp()
    for t, c2w in enumerate(poses):
        # USD matrices act on row vectors: transpose the column-vector matrix.
        op.Set(Gf.Matrix4d((c2w @ OPENCV_TO_USD_CAMERA).T.tolist()), float(t))


def export_usd(
    gmap: GaussianMap,
    path: str | Path,
    *,
    trajectory_c2w: np.ndarray | torch.Tensor | None = None,
    intrinsics: Intrinsics | None = None,
    instance_names: dict[int, str] | None = None,
    ascii: bool | None = None,
    meters_per_unit: float = 1.0,
    up_axis: UpAxis | str = UpAxis.Y,
    fps: float = 30.0,
    options: UsdLayoutOptions = UsdLayoutOptions(),
) -> Path:
    """Write the map (and optionally the camera trajectory) as a USD stage.

    Args:
        gmap: N >= 1 Gaussians; means in metres in the SLAM world frame.
        path: ``.usd``, ``.usdc`` or ``.usda``; the folder is created if missing.
        trajectory_c2w: [T, 4, 4] camera-to-world poses (OpenCV camera axes), one USD time code
            per row (time code t = row t). Needs ``intrinsics``.
        intrinsics: camera intrinsics; without a trajectory no camera is written.
        instance_names: instance id -> name for the instance labels (default: the map's own
            ``gmap.instance_names``, then ``instance_<id>``).
        ascii: text (usda) or binary (usdc) encoding; None: ``.usda`` is text, others binary.
        meters_per_unit: stage unit; every length is written as metres / meters_per_unit.
        up_axis: stage up axis metadata (the data is not rotated; ``options.root_transform`` levels it,
            see :func:`stamics_warp.export.export_scene`'s ``up``).
        fps: stage timeCodesPerSecond and framesPerSecond.
        options: layout choices.
    Returns:
        The absolute path written.
    Raises:
        ValueError: empty map, non-finite values, bad trajectory, bad arguments.
        PermissionError / NotADirectoryError / IsADirectoryError / OSError: cannot write ``path``.
    """
    from pxr import Gf, Kind, Sdf, Tf, Usd, UsdGeom

    up_axis = UpAxis(up_axis.upper() if isinstance(up_axis, str) else up_axis)
    if not (np.isfinite(meters_per_unit) and meters_per_unit > 0):
        raise ValueError(f"meters_per_unit must be positive, got {meters_per_unit}")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    if not (np.isfinite(options.sphere_sigma) and options.sphere_sigma > 0):
        raise ValueError(f"sphere_sigma must be positive, got {options.sphere_sigma}")
    if not (options.include_instancers or options.include_splats):
        raise ValueError("nothing to write: include_instancers and include_splats are both off")
    root = None
    if options.root_transform is not None:
        root = np.array(options.root_transform, dtype=np.float64)
        validate_pose(root, "root_transform")
    poses = _check_trajectory(trajectory_c2w, intrinsics)
    a = map_arrays(gmap, "export to USD")
    path = prepare_output_path(path, (".usd", ".usdc", ".usda"))
    is_text = path.suffix.lower() == ".usda"
    if ascii is not None:
        if path.suffix.lower() == ".usda" and not ascii:
            raise ValueError(f"{path}: ascii=False contradicts the .usda suffix")
        if path.suffix.lower() == ".usdc" and ascii:
            raise ValueError(f"{path}: ascii=True contradicts the .usdc suffix")
        is_text = ascii
    unit = 1.0 / float(meters_per_unit)  # metres -> stage units
    a["means"] = a["means"] * np.float32(unit)
    a["radii"] = a["radii"] * np.float32(unit)
    if poses is not None:
        poses = poses.copy()
        poses[:, :3, 3] *= unit
    instance_names = dict(gmap.instance_names if instance_names is None else instance_names)

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(stage, float(meters_per_unit))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if up_axis is UpAxis.Y else UsdGeom.Tokens.z)
    stage.SetTimeCodesPerSecond(float(fps))
    stage.SetFramesPerSecond(float(fps))
    stage.GetRootLayer().customLayerData = {"generator": f"stamics-warp {__version__}"}

    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    _set_kind(world.GetPrim(), Kind.Tokens.assembly)
    if root is not None:
        root[:3, 3] *= unit
        world.AddTransformOp().Set(Gf.Matrix4d(root.T.tolist()))
        if options.up_source:
            _custom(world.GetPrim(), "stamics:upSource", Sdf.ValueTypeNames.String, str(options.up_source))

    gaussians_path = Sdf.Path("/World/Gaussians")
    gaussians = UsdGeom.Xform.Define(stage, gaussians_path).GetPrim()
    _set_kind(gaussians, Kind.Tokens.group)
    T = Sdf.ValueTypeNames
    _custom(gaussians, "stamics:layoutVersion", T.Int, LAYOUT_VERSION)
    _custom(gaussians, "stamics:numGaussians", T.Int, len(gmap))
    _custom(gaussians, "stamics:numFeatures", T.Int, gmap.num_features)
    _custom(gaussians, "stamics:sphereSigma", T.Float, float(options.sphere_sigma))
    cls_items = sorted(gmap.class_names.items())
    inst_items = sorted(instance_names.items())
    _custom(gaussians, "stamics:classIds", T.IntArray, _vt_int(np.array([k for k, _ in cls_items], np.int64)))
    _custom(gaussians, "stamics:classNames", T.StringArray, [str(v) for _, v in cls_items])
    _custom(gaussians, "stamics:instanceIds", T.IntArray, _vt_int(np.array([k for k, _ in inst_items], np.int64)))
    _custom(gaussians, "stamics:instanceNames", T.StringArray, [str(v) for _, v in inst_items])

    both = options.include_instancers and options.include_splats
    instancers = None
    if options.include_instancers:
        instancers = UsdGeom.Xform.Define(stage, gaussians_path.AppendChild("Instancers"))
        _set_kind(instancers.GetPrim(), Kind.Tokens.group)
        if both:  # spheres are the interactive stand-in; splats are what a render should draw
            instancers.CreatePurposeAttr(UsdGeom.Tokens.proxy)
        _write_instancers(stage, instancers.GetPath(), a, options.sphere_sigma, gmap.class_names, instance_names)
    if options.include_splats:
        splat = _write_splats(stage, gaussians_path.AppendChild("Splats"), a)
        if both:
            splat.CreatePurposeAttr(UsdGeom.Tokens.render)
            splat.CreateProxyPrimRel().SetTargets([instancers.GetPath()])

    if poses is not None:
        _write_camera(stage, Sdf.Path("/World/Camera"), poses, intrinsics, meters_per_unit, options.clipping_range_m)
        stage.SetStartTimeCode(0.0)
        stage.SetEndTimeCode(float(len(poses) - 1))

    with atomic_path(path) as tmp:  # a failed write (a full disk) keeps the previous file
        try:
            ok = stage.GetRootLayer().Export(str(tmp), args={"format": "usda" if is_text else "usdc"})
        except Tf.ErrorException as exc:
            raise OSError(f"{path}: failed to write USD stage ({exc})") from None
        if not ok:
            raise OSError(f"{path}: failed to write USD stage")
    stale = Sdf.Layer.Find(str(path))
    if stale is not None:  # a stage opened on this file earlier in the process would show old data
        stale.Reload()
    return path


# --------------------------------------------------------------------------- reading
def _open_stage(path: Path):
    from pxr import Sdf, Tf, Usd

    if not path.is_file():
        raise FileNotFoundError(f"USD file not found: {path}")
    try:
        layer = Sdf.Layer.Find(str(path))
        if layer is not None:  # a layer kept open elsewhere may predate the file on disk
            layer.Reload()
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as exc:
        raise ValueError(f"{path}: cannot open USD stage ({exc})") from None
    if stage is None:
        raise ValueError(f"{path}: cannot open USD stage")
    return stage


def _get(prim, name: str, path: Path, dtype=np.float32) -> np.ndarray:
    from pxr import UsdGeom

    pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar(name)
    value = pv.Get() if pv else None
    if value is None:
        raise ValueError(f"{path}: {prim.GetPath()} lacks primvars:{name}")
    return np.array(value, dtype=dtype)


def _get_first(prim, names: tuple[str, ...], path: Path, dtype=np.float32) -> np.ndarray:
    """The first of ``names`` the prim has as a primvar (newer exports first)."""
    from pxr import UsdGeom

    api = UsdGeom.PrimvarsAPI(prim)
    for name in names:
        pv = api.GetPrimvar(name)
        if pv and pv.Get() is not None:
            return np.array(pv.Get(), dtype=dtype)
    raise ValueError(f"{path}: {prim.GetPath()} lacks primvars:{names[0]}")


def _opacity_logits(prim, path: Path, opacities: np.ndarray | None = None) -> np.ndarray:
    """The exact logits where the export wrote them (primvars:opacityLogit), else the logit of
    the stored opacity (older exports: saturated above ~9.7)."""
    from pxr import UsdGeom

    pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("opacityLogit")
    if pv and pv.Get() is not None:
        return np.array(pv.Get(), np.float32)
    opac = _get(prim, "opacity", path) if opacities is None else opacities
    opac = np.clip(opac.astype(np.float64), 1e-7, 1 - 1e-7)
    return np.log(opac / (1 - opac)).astype(np.float32)


def _read_instancers(stage, instancers_prim, path: Path, n: int, c: int) -> dict[str, np.ndarray]:
    from pxr import Usd, UsdGeom

    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("index", "means", "radii", "colors", "logit", "cls", "inst", "feat")}
    for prim in Usd.PrimRange(instancers_prim):
        if not prim.IsA(UsdGeom.PointInstancer):
            continue
        pi = UsdGeom.PointInstancer(prim)
        m = len(pi.GetPositionsAttr().Get() or [])
        parts["means"].append(np.array(pi.GetPositionsAttr().Get(), np.float32).reshape(m, 3))
        parts["index"].append(_get(prim, "gaussianIndex", path, np.int64))
        parts["radii"].append(_get(prim, "radius", path))
        parts["colors"].append(_get_first(prim, ("color", "displayColor"), path).reshape(m, 3))
        parts["logit"].append(_opacity_logits(prim, path))
        parts["cls"].append(_get(prim, "classId", path, np.int64))
        parts["inst"].append(_get(prim, "instanceId", path, np.int64))
        parts["feat"].append(_get(prim, "semanticEmbedding", path).reshape(m, c) if c else np.zeros((m, 0), np.float32))
    if not parts["index"]:
        raise ValueError(f"{path}: {instancers_prim.GetPath()} holds no PointInstancer")
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    index = cat.pop("index")
    if len(index) != n or not np.array_equal(np.sort(index), np.arange(n)):
        raise ValueError(f"{path}: instancers hold {len(index)} Gaussians whose gaussianIndex is not a permutation of 0..{n - 1}")
    inverse = np.empty(n, np.int64)
    inverse[index] = np.arange(n)
    return {k: v[inverse] for k, v in cat.items()}


def _read_splats(prim, path: Path, n: int) -> dict[str, np.ndarray]:
    from pxr import UsdVol

    splat = UsdVol.ParticleField3DGaussianSplat(prim)
    means = np.array(splat.GetPositionsAttr().Get(), np.float32).reshape(-1, 3)
    if len(means) != n:
        raise ValueError(f"{path}: {prim.GetPath()} holds {len(means)} splats, expected {n}")
    sh = np.array(splat.GetRadianceSphericalHarmonicsCoefficientsAttr().Get(), np.float32).reshape(-1, 3)
    degree = int(splat.GetRadianceSphericalHarmonicsDegreeAttr().Get())
    sh = sh.reshape(n, (degree + 1) ** 2, 3)[:, 0]  # the DC band is first per particle
    scales = np.array(splat.GetScalesAttr().Get(), np.float32).reshape(n, 3)
    return {
        "means": means, "radii": np.exp(np.log(scales).mean(axis=1)).astype(np.float32),
        "colors": sh * np.float32(SH_C0) + np.float32(0.5),
        "logit": _opacity_logits(prim, path, np.array(splat.GetOpacitiesAttr().Get(), np.float32)),
        "cls": _get(prim, "classId", path, np.int64), "inst": _get(prim, "instanceId", path, np.int64),
        "feat": np.zeros((n, 0), np.float32),
    }


def _read_camera(stage, path: Path) -> tuple[np.ndarray | None, Intrinsics | None]:
    from pxr import Usd, UsdGeom

    prim = stage.GetPrimAtPath("/World/Camera")
    if not prim or not prim.IsA(UsdGeom.Camera):
        return None, None
    cam = UsdGeom.Camera(prim)
    try:
        K = Intrinsics(*(float(prim.GetAttribute(f"stamics:{k}").Get()) for k in ("fx", "fy", "cx", "cy")),
                       int(prim.GetAttribute("stamics:imageWidth").Get()), int(prim.GetAttribute("stamics:imageHeight").Get()))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: /World/Camera lacks valid stamics intrinsics ({exc})") from None
    times = cam.GetPrim().GetAttribute("xformOp:transform").GetTimeSamples() or [Usd.TimeCode.Default()]
    poses = np.stack([np.array(cam.GetLocalTransformation(t)).T @ OPENCV_TO_USD_CAMERA for t in times])
    return poses, K


def read_usd_scene(path: str | Path) -> UsdScene:
    """Read back a stage written by :func:`export_usd`.

    The Gaussians come from the PointInstancers (which carry every channel) when present, else
    from the splat prim (no feature channels there). Data is read in the stage's local frame
    (SLAM world; lengths converted back to metres with the stage's metersPerUnit), so
    ``root_transform`` on /World does not apply.

    Args:
        path: a ``.usd``/``.usdc``/``.usda`` file.
    Returns:
        The scene.
    Raises:
        FileNotFoundError: no such file.
        ValueError: not a stage, or not one written by stamics-warp.
    """
    from pxr import UsdGeom

    path = Path(path)
    stage = _open_stage(path)
    gaussians = stage.GetPrimAtPath("/World/Gaussians")
    attr = gaussians.GetAttribute("stamics:numGaussians") if gaussians else None
    if not attr or attr.Get() is None:
        raise ValueError(f"{path}: no /World/Gaussians with stamics:numGaussians, not a stamics-warp export")
    n = int(attr.Get())
    c = int(gaussians.GetAttribute("stamics:numFeatures").Get() or 0)
    instancers = stage.GetPrimAtPath("/World/Gaussians/Instancers")
    splats = stage.GetPrimAtPath("/World/Gaussians/Splats")
    if instancers:
        d = _read_instancers(stage, instancers, path, n, c)
    elif splats:
        d = _read_splats(splats, path, n)
    else:
        raise ValueError(f"{path}: /World/Gaussians holds neither Instancers nor Splats")

    def table(ids_name: str, names_name: str) -> dict[int, str]:
        ids = gaussians.GetAttribute(ids_name).Get()
        names = gaussians.GetAttribute(names_name).Get()
        return {int(i): str(s) for i, s in zip(ids or [], names or [])}

    mpu = float(UsdGeom.GetStageMetersPerUnit(stage))
    gmap = GaussianMap(
        means=torch.from_numpy((d["means"].astype(np.float64) * mpu).astype(np.float32)),
        log_radii=torch.from_numpy((np.log(np.maximum(d["radii"], 1e-30).astype(np.float64)) + np.log(mpu)).astype(np.float32)),
        opacity_logits=torch.from_numpy(np.ascontiguousarray(d["logit"], np.float32)),
        colors=torch.from_numpy(np.ascontiguousarray(d["colors"], np.float32)),
        features=torch.from_numpy(np.ascontiguousarray(d["feat"], np.float32)),
        instance_ids=torch.from_numpy(d["inst"]), class_ids=torch.from_numpy(d["cls"]),
        class_names=table("stamics:classIds", "stamics:classNames"),
        instance_names=table("stamics:instanceIds", "stamics:instanceNames"),
    )
    poses, K = _read_camera(stage, path)
    if poses is not None:
        poses[:, :3, 3] *= mpu
    return UsdScene(
        gmap=gmap, poses_c2w=poses, intrinsics=K,
        instance_names=table("stamics:instanceIds", "stamics:instanceNames"),
        meters_per_unit=mpu,
        up_axis=UpAxis(str(UsdGeom.GetStageUpAxis(stage))), fps=float(stage.GetTimeCodesPerSecond()),
    )


def read_usd(path: str | Path) -> GaussianMap:
    """The Gaussian map of a stage written by :func:`export_usd` (see :func:`read_usd_scene`)."""
    return read_usd_scene(path).gmap


# --------------------------------------------------------------------------- validation
def check_usd(path: str | Path, *, include_warnings: bool = False) -> list[str]:
    """Run OpenUSD's validators on a stage and return the problems found.

    Runs every validator registered with ``UsdValidation`` (each applies itself only to the
    schema types it covers), plus the legacy ``UsdUtils.ComplianceChecker`` where the installed
    usd-core still ships it (it was replaced by UsdValidation and is gone from usd-core 26.x).

    Args:
        path: the stage file.
        include_warnings: also report warnings, not only errors.
    Returns:
        One line per problem; empty when the stage is clean.
    Raises:
        FileNotFoundError / ValueError: as :func:`read_usd_scene`.
    """
    from pxr import UsdUtils, UsdValidation

    path = Path(path)
    stage = _open_stage(path)
    problems: list[str] = []
    registry = UsdValidation.ValidationRegistry()
    validators = [v for v in registry.GetOrLoadAllValidators() if not v.GetMetadata().isSuite]
    context = UsdValidation.ValidationContext(validators)
    for err in context.Validate(stage):
        if err.HasNoError():
            continue
        if err.GetType() == UsdValidation.ValidationErrorType.Error or include_warnings:
            problems.append(f"{err.GetName()}: {err.GetErrorAsString()}")
    checker_cls = getattr(UsdUtils, "ComplianceChecker", None)
    if checker_cls is not None:
        checker = checker_cls()
        checker.CheckCompliance(str(path))
        problems += [f"ComplianceChecker: {msg}" for msg in checker.GetErrors()]
        if include_warnings:
            problems += [f"ComplianceChecker: {msg}" for msg in checker.GetWarnings()]
    return problems
