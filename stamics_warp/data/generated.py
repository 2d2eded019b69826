"""The generated scene: a procedural furnished room and an RGB-D sequence through it.

``generate_scene`` writes the Replica layout (so :class:`ReplicaDataset` reads it) plus
per-pixel instance ids and a labels table::

    <out>/results/frame%06d.jpg     colour (JPEG quality 95, no chroma subsampling; or PNG)
    <out>/results/depth%06d.png     uint16 depth, 6553.5 per metre
    <out>/results/instance%06d.png  uint16 instance id (0 = nothing)
    <out>/traj.txt                  camera-to-world per frame (OpenCV camera axes)
    <out>/cam_params.json           intrinsics and depth scale
    <out>/labels.json               instance id -> class (see :mod:`stamics_warp.data.labels`)
    <out>/scene.json                the spec and the full scene description (written last)

Shading is Lambertian under two fixed directional lights plus ambient, without shadows or
specular terms, so a surface point has the same colour from every viewpoint (what a
Gaussian-splatting map without view-dependent colour models). Everything is a deterministic
function of ``SceneSpec`` (the seed included).
"""
from __future__ import annotations

import json
import math
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from enum import Enum
from pathlib import Path

import cv2
import numpy as np

from stamics_warp.atomic import write_text
from stamics_warp.camera import Intrinsics
from stamics_warp.data.labels import SceneLabels
from stamics_warp.data.procedural import SCENE_CLASSES, LayoutSpec, RoomScene, build_room, lambert
from stamics_warp.data.mesh import read_triangle_mesh
from stamics_warp.data.raycast import interpolate_vertex_attribute, make_ray_caster
from stamics_warp.data.replica import REPLICA_DEPTH_SCALE, read_cam_params, write_cam_params
from stamics_warp.data.sensor_noise import NoiseSpec, add_depth_noise, add_rgb_noise
from stamics_warp.data.trajectory import TrajectorySpec, read_traj_txt, smooth_trajectory, write_traj_txt

SCENE_FORMAT_VERSION = 1
_RESULT_PREFIXES = ("frame", "depth", "instance")


class ImageFormat(str, Enum):
    """Colour image file format."""

    JPG = "jpg"  # the Replica layout's format
    PNG = "png"  # lossless


@dataclass(frozen=True)
class SceneSpec:
    """Everything that defines a generated sequence.

    Attributes:
        seed: random seed of layout, textures, trajectory and noise.
        num_frames: frames to render.
        width, height: image size.
        hfov_deg: horizontal field of view (62 deg, about a Kinect's).
        layout: room and furniture parameters.
        max_step_m: largest camera translation between frames.
        max_step_deg: largest camera rotation between frames.
        noise: sensor noise.
        depth_scale: stored depth units per metre.
        rgb_format: colour file format.
        jpeg_quality: JPEG quality when ``rgb_format`` is JPG.
        fps: frame rate the loader uses for timestamps (written nowhere; informative).
    """

    seed: int = 0
    num_frames: int = 200
    width: int = 640
    height: int = 480
    hfov_deg: float = 62.0
    layout: LayoutSpec = LayoutSpec()
    max_step_m: float = 0.006
    max_step_deg: float = 1.2
    noise: NoiseSpec = NoiseSpec()
    depth_scale: float = REPLICA_DEPTH_SCALE
    rgb_format: ImageFormat = ImageFormat.JPG
    jpeg_quality: int = 95
    fps: float = 30.0

    def __post_init__(self) -> None:
        if self.num_frames < 1:
            raise ValueError(f"SceneSpec.num_frames must be >= 1, got {self.num_frames}")
        if self.width < 8 or self.height < 8:
            raise ValueError(f"SceneSpec image size must be at least 8x8, got {self.width}x{self.height}")
        if not 10.0 <= self.hfov_deg <= 150.0:
            raise ValueError(f"SceneSpec.hfov_deg must be in [10, 150], got {self.hfov_deg}")
        if self.max_step_m <= 0 or self.max_step_deg <= 0:
            raise ValueError("SceneSpec.max_step_m and max_step_deg must be positive")

    def intrinsics(self) -> Intrinsics:
        """Square-pixel pinhole intrinsics with the principal point at the image centre."""
        f = 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2)
        return Intrinsics(f, f, (self.width - 1) / 2, (self.height - 1) / 2, self.width, self.height)

    def to_json(self) -> dict:
        d = asdict(self)
        d["rgb_format"] = self.rgb_format.value
        for key in ("room_width", "room_depth", "room_height", "camera_height"):
            d["layout"][key] = list(d["layout"][key])
        return d

    @staticmethod
    def from_json(d: dict) -> "SceneSpec":
        d = dict(d)
        layout = dict(d.pop("layout"))
        for key in ("room_width", "room_depth", "room_height", "camera_height"):
            layout[key] = tuple(layout[key])
        return SceneSpec(layout=LayoutSpec(**layout), noise=NoiseSpec(**d.pop("noise")),
                         rgb_format=ImageFormat(d.pop("rgb_format")), **d)


#: The project's embedded default scene: small enough for a SLAM demo on a 2-core CPU.
DEFAULT_SCENE_SPEC = SceneSpec(seed=0, num_frames=60, width=320, height=240)


@dataclass
class GeneratedScene:
    """A scene and the camera path through it (nothing rendered yet).

    Attributes:
        spec: what it was made from.
        room: geometry, classes and textures.
        c2w: [T, 4, 4] camera-to-world per frame.
    """

    spec: SceneSpec
    room: RoomScene
    c2w: np.ndarray

    @property
    def intrinsics(self) -> Intrinsics:
        return self.spec.intrinsics()

    def labels(self) -> SceneLabels:
        """Instance and class tables."""
        return SceneLabels(
            instance_classes={i.instance_id: i.class_name for i in self.room.instances},
            instance_class_ids={i.instance_id: i.class_id for i in self.room.instances},
            class_names=dict(enumerate(SCENE_CLASSES)),
        )


def build_scene(spec: SceneSpec = SceneSpec()) -> GeneratedScene:
    """Layout, textures and trajectory of ``spec`` (deterministic; nothing is rendered)."""
    room = build_room(np.random.default_rng([spec.seed, 0]), spec.layout)
    traj_spec = TrajectorySpec(room.camera_region_min, room.camera_region_max, spec.max_step_m, spec.max_step_deg)
    c2w = smooth_trajectory(spec.num_frames, traj_spec, np.random.default_rng([spec.seed, 1]))
    return GeneratedScene(spec, room, c2w)


@dataclass
class RenderedView:
    """One rendered frame.

    Attributes:
        rgb: [H, W, 3] float32 in [0, 1].
        depth: [H, W] float32 metres (0 = no hit).
        instance_ids: [H, W] int32 (0 = no hit).
    """

    rgb: np.ndarray
    depth: np.ndarray
    instance_ids: np.ndarray


class SceneRenderer:
    """Noise-free renderer of a :class:`RoomScene`.

    Args:
        room: the scene.
        intrinsics: camera.
    """

    def __init__(self, room: RoomScene, intrinsics: Intrinsics) -> None:
        self.room = room
        self.caster = make_ray_caster(intrinsics)
        self._meshes = []
        self._flat_shade: list[np.ndarray | None] = []
        for inst in room.instances:
            mesh = inst.mesh()
            gid = self.caster.add_mesh(mesh.vertices, mesh.triangles)
            if gid != inst.instance_id - 1:
                raise RuntimeError(f"geometry id {gid} does not follow instance id {inst.instance_id}")
            mesh.normals32 = mesh.normals.astype(np.float32)
            tri_n = mesh.normals[mesh.triangles]  # [F, 3, 3]
            flat = np.allclose(tri_n, tri_n[:, :1], atol=1e-9)
            # flat-faced meshes (boxes): the shading is a per-triangle constant, looked up per pixel
            self._flat_shade.append(lambert(tri_n[:, 0]).astype(np.float32) if flat else None)
            self._meshes.append(mesh)
        self._instance_of_geometry = np.array([i.instance_id for i in room.instances], dtype=np.int32)

    def render(self, c2w: np.ndarray) -> RenderedView:
        """Render from ``c2w`` [4, 4]. Returns: RenderedView."""
        hits = self.caster.cast(c2w)
        h, w = hits.depth.shape
        gid = hits.geometry_ids.reshape(-1)
        rgb = np.zeros((3, h * w), dtype=np.float32)  # planar while shading
        points = hits.points_planar
        pids, bary = hits.primitive_ids.reshape(-1), hits.barycentric.reshape(-1, 2)
        order = np.argsort(gid.astype(np.int16), kind="stable")  # group pixels by geometry (radix sort)
        bounds = np.searchsorted(gid[order], np.arange(len(self._meshes) + 1))
        for g, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:])):
            if lo == hi:
                continue
            idx = order[lo:hi]
            mesh, inst = self._meshes[g], self.room.instances[g]
            flat = self._flat_shade[g]
            if flat is not None:
                shade = flat[pids[idx]]
            else:
                normals = interpolate_vertex_attribute(mesh.normals32, mesh.triangles, pids[idx], bary[idx])
                normals /= np.linalg.norm(normals, axis=1, keepdims=True)
                shade = lambert(normals)
            rgb[:, idx] = inst.pattern.albedo_planar(points[:, idx]) * shade[None, :]
        inst_ids = np.where(gid >= 0, self._instance_of_geometry[np.clip(gid, 0, None)], 0).astype(np.int32)
        np.clip(rgb, 0.0, 1.0, out=rgb)
        return RenderedView(np.ascontiguousarray(rgb.T).reshape(h, w, 3), hits.depth, inst_ids.reshape(h, w))


# ----------------------------------------------------------------------------- writing
def _prepare_output(out_dir: Path) -> Path:
    """Create ``out_dir/results``; clear old frames of an earlier generated scene; refuse foreign data."""
    results = out_dir / "results"
    if results.is_dir() and any(results.iterdir()) and not (out_dir / "scene.json").is_file():
        raise ValueError(f"{out_dir}: holds a results/ folder that is not a generated scene (no scene.json); "
                         "refusing to overwrite it")
    results.mkdir(parents=True, exist_ok=True)
    (out_dir / "scene.json").unlink(missing_ok=True)  # the completion marker goes last
    for entry in results.iterdir():
        if entry.name.startswith(_RESULT_PREFIXES) and entry.suffix in (".jpg", ".png"):
            entry.unlink()
    return results


def encode_depth(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """Depth metres [H, W] -> uint16 [H, W]; beyond the uint16 range becomes 0 (no measurement)."""
    q = np.round(depth.astype(np.float64) * depth_scale)
    q[(q > 65535) | ~np.isfinite(q)] = 0
    return q.astype(np.uint16)


def _write_frame(results: Path, i: int, rgb: np.ndarray, depth_u16: np.ndarray, inst: np.ndarray | None,
                 fmt: ImageFormat, quality: int) -> None:
    bgr = cv2.cvtColor((np.clip(rgb, 0, 1) * 255.0 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR)
    if fmt is ImageFormat.JPG:
        params = [cv2.IMWRITE_JPEG_QUALITY, int(quality), cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
    else:
        params = [cv2.IMWRITE_PNG_COMPRESSION, 1]
    for path, img, prm in ((results / f"frame{i:06d}.{fmt.value}", bgr, params),
                           (results / f"depth{i:06d}.png", depth_u16, [cv2.IMWRITE_PNG_COMPRESSION, 1]),
                           *(((results / f"instance{i:06d}.png", inst.astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 1]),)
                             if inst is not None else ())):
        if not cv2.imwrite(str(path), img, prm):
            raise OSError(f"cannot write {path}")


class _FrameWriter:
    """Encodes and writes frames on worker threads (OpenCV releases the GIL) while the next renders."""

    def __init__(self, results: Path, fmt: ImageFormat, quality: int, workers: int = 2) -> None:
        self.results, self.fmt, self.quality = results, fmt, quality
        self.pool = ThreadPoolExecutor(max_workers=workers)
        self.pending: list[Future] = []

    def submit(self, i: int, rgb: np.ndarray, depth_u16: np.ndarray, inst: np.ndarray | None) -> None:
        self.pending.append(self.pool.submit(_write_frame, self.results, i, rgb, depth_u16, inst, self.fmt, self.quality))
        while len(self.pending) > 4:
            self.pending.pop(0).result()

    def close(self) -> None:
        try:
            for f in self.pending:
                f.result()
        finally:
            self.pool.shutdown(wait=True)


def _progress(iterable, enabled: bool, desc: str):
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, unit="frame")


def generate_scene(out_dir: str | Path, spec: SceneSpec = SceneSpec(), progress: bool = False) -> Path:
    """Render ``spec`` into ``out_dir`` in the Replica layout (plus instances and labels).

    Args:
        out_dir: destination folder (created; frames of an earlier generated scene there are replaced).
        spec: the scene.
        progress: show a tqdm bar.
    Returns:
        ``out_dir`` as a Path.
    """
    out_dir = Path(out_dir)
    scene = build_scene(spec)
    results = _prepare_output(out_dir)
    renderer = SceneRenderer(scene.room, spec.intrinsics())
    writer = _FrameWriter(results, spec.rgb_format, spec.jpeg_quality)
    try:
        for i in _progress(range(spec.num_frames), progress, f"rendering {out_dir.name}"):
            view = renderer.render(scene.c2w[i])
            rgb, depth = view.rgb, view.depth
            if spec.noise.enabled:
                rng = np.random.default_rng([spec.seed, 2, i])
                depth = add_depth_noise(depth, spec.noise, rng)
                rgb = add_rgb_noise(rgb, spec.noise, rng)
            writer.submit(i, rgb, encode_depth(depth, spec.depth_scale), view.instance_ids)
    finally:
        writer.close()
    write_traj_txt(out_dir / "traj.txt", scene.c2w)
    write_cam_params(out_dir / "cam_params.json", spec.intrinsics(), spec.depth_scale)
    scene.labels().save(out_dir / "labels.json")
    description = {"format": "stamics-generated-scene", "version": SCENE_FORMAT_VERSION, "mode": "procedural",
                   "spec": spec.to_json(), "room": scene.room.to_json()}
    write_text(out_dir / "scene.json", json.dumps(description, indent=1))  # the completion marker, whole or absent
    return out_dir


def load_scene(path: str | Path) -> GeneratedScene:
    """Read back a generated scene's description (``scene.json`` and ``traj.txt``)."""
    path = Path(path)
    desc_path = path / "scene.json"
    if not desc_path.is_file():
        raise FileNotFoundError(f"not a generated scene: {desc_path} not found")
    try:
        desc = json.loads(desc_path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{desc_path} line {exc.lineno}: invalid JSON ({exc.msg})") from None
    if desc.get("mode") != "procedural":
        raise ValueError(f"{desc_path}: mode {desc.get('mode')!r} has no procedural scene description")
    try:
        spec, room = SceneSpec.from_json(desc["spec"]), RoomScene.from_json(desc["room"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{desc_path}: malformed scene description ({type(exc).__name__}: {exc})") from None
    return GeneratedScene(spec, room, read_traj_txt(path / "traj.txt"))


def _is_complete(path: Path, spec: SceneSpec) -> bool:
    desc_path = path / "scene.json"
    if not desc_path.is_file():
        return False
    try:
        desc = json.loads(desc_path.read_text())
    except json.JSONDecodeError:
        return False
    if desc.get("spec") != json.loads(json.dumps(spec.to_json())):
        return False
    ext = spec.rgb_format.value
    return all((path / "results" / f"{p}{spec.num_frames - 1:06d}.{e}").is_file()
               for p, e in (("frame", ext), ("depth", "png"), ("instance", "png")))


def ensure_default_scene(path: str | Path, spec: SceneSpec | None = None, progress: bool = False) -> Path:
    """Generate the default scene (or ``spec``) at ``path`` unless a complete copy is already there.

    Args:
        path: scene folder.
        spec: scene to make; None = :data:`DEFAULT_SCENE_SPEC`.
        progress: show a tqdm bar while generating.
    Returns:
        ``path`` as a Path.
    Raises:
        ValueError: ``path`` is a file, or a folder that holds other files and is not a generated
            scene (a user's data folder is never written into).
    """
    path = Path(path)
    spec = DEFAULT_SCENE_SPEC if spec is None else spec
    if _is_complete(path, spec):
        return path
    if path.exists() and (not path.is_dir() or (any(path.iterdir()) and not (path / "scene.json").is_file())):
        raise ValueError(f"{path}: not a generated scene (no scene.json) and not empty; the generated scene is "
                         "written only into a missing or empty folder or over an earlier generated scene. For "
                         "your own data pick its config (e.g. --cfg tum or --cfg replica), or give the generated "
                         "scene another folder")
    return generate_scene(path, spec, progress=progress)


# ----------------------------------------------------------------------------- mesh mode
def mesh_sequence_camera(traj_path: str | Path, width: int | None = None, height: int | None = None) -> Intrinsics:
    """The camera of a mesh sequence: ``cam_params.json`` beside ``traj_path`` or one folder up
    (Replica's layout), rescaled to ``width`` x ``height`` (one of them given: the other keeps the
    aspect ratio; neither: the native size).

    Raises:
        FileNotFoundError naming both places looked at.
    """
    traj_path = Path(traj_path)
    candidates = [traj_path.parent / "cam_params.json", traj_path.parent.parent / "cam_params.json"]
    found = next((c for c in candidates if c.is_file()), None)
    if found is None:
        raise FileNotFoundError(f"no cam_params.json at {candidates[0]} or {candidates[1]}")
    native, _ = read_cam_params(found)
    if not (width or height):
        return native
    w = width or round(native.width * height / native.height)
    h = height or round(native.height * width / native.width)
    return native.scaled(w, h)


def render_mesh_sequence(
    mesh_path: str | Path,
    traj_path: str | Path,
    out_dir: str | Path,
    intrinsics: Intrinsics | None = None,
    start: int = 0,
    end: int | None = None,
    stride: int = 1,
    noise: NoiseSpec = NoiseSpec(),
    seed: int = 0,
    depth_scale: float = REPLICA_DEPTH_SCALE,
    rgb_format: ImageFormat = ImageFormat.JPG,
    progress: bool = False,
) -> Path:
    """Render a vertex-coloured mesh (PLY) along a ``traj.txt`` into the Replica layout.

    The colour is the barycentric interpolation of the vertex colours (no extra shading: a
    scanned mesh's colours already hold its lighting). No instance images are written.

    Args:
        mesh_path: triangle mesh with vertex colours.
        traj_path: row-major 4x4 camera-to-world per line (OpenCV camera axes).
        out_dir: destination folder.
        intrinsics: camera; None reads cam_params.json beside ``traj_path`` (its folder, then the parent).
        start, end, stride: which poses to render (end exclusive).
        noise: sensor noise.
        seed: noise seed.
        depth_scale: stored depth units per metre.
        rgb_format: colour file format.
        progress: show a tqdm bar.
    Returns:
        ``out_dir`` as a Path.
    """
    mesh_path, traj_path, out_dir = Path(mesh_path), Path(traj_path), Path(out_dir)
    vertices, triangles, colors = read_triangle_mesh(mesh_path)
    if colors is None:
        colors = np.full((len(vertices), 3), 0.7)
    if intrinsics is None:
        intrinsics = mesh_sequence_camera(traj_path)
    poses = read_traj_txt(traj_path)[start:end:stride]
    if len(poses) == 0:
        raise ValueError(f"{traj_path}: start={start} end={end} stride={stride} selects no pose")
    results = _prepare_output(out_dir)
    caster = make_ray_caster(intrinsics)
    caster.add_mesh(vertices, triangles)
    writer = _FrameWriter(results, rgb_format, 95)
    try:
        for i in _progress(range(len(poses)), progress, f"rendering {mesh_path.name}"):
            hits = caster.cast(poses[i])
            valid = hits.valid.reshape(-1)
            rgb = np.zeros((valid.size, 3), dtype=np.float32)
            rgb[valid] = interpolate_vertex_attribute(colors, triangles, hits.primitive_ids.reshape(-1)[valid],
                                                      hits.barycentric.reshape(-1, 2)[valid])
            rgb = rgb.reshape(intrinsics.height, intrinsics.width, 3)
            depth = hits.depth
            if noise.enabled:
                rng = np.random.default_rng([seed, 2, i])
                depth, rgb = add_depth_noise(depth, noise, rng), add_rgb_noise(rgb, noise, rng)
            writer.submit(i, rgb, encode_depth(depth, depth_scale), None)
    finally:
        writer.close()
    write_traj_txt(out_dir / "traj.txt", poses)
    write_cam_params(out_dir / "cam_params.json", intrinsics, depth_scale)
    description = {"format": "stamics-generated-scene", "version": SCENE_FORMAT_VERSION, "mode": "mesh",
                   "mesh": str(mesh_path), "traj": str(traj_path), "start": start, "end": end, "stride": stride,
                   "noise": asdict(noise), "seed": seed, "depth_scale": depth_scale}
    write_text(out_dir / "scene.json", json.dumps(description, indent=1))  # the completion marker, whole or absent
    return out_dir
