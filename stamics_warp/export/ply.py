"""3D Gaussian Splatting PLY files, with the semantic channels as extra vertex properties.

Layout written (binary little endian, one ``vertex`` element, every property float32 unless
noted)::

    x y z  nx ny nz  f_dc_0 f_dc_1 f_dc_2  [f_rest_0 .. f_rest_44]  opacity
    scale_0 scale_1 scale_2  rot_0 rot_1 rot_2 rot_3  [instance_id class_id (int32)  sem_0 .. sem_{C-1}]

``f_dc = (colour - 0.5) / SH_C0``, ``opacity`` is the logit, ``scale_*`` the log of the standard
deviation (the same value three times: the map is isotropic), ``rot`` the identity quaternion
with w first, normals zero. Class names travel in a ``comment stamics_class_names <json>``
header line, instance names in ``comment stamics_instance_names <json>``. Positions are in the
SLAM world frame, or levelled by ``PlyOptions.transform`` (the export's upright rotation: a PLY
has no transform of its own), which then travels in ``comment stamics_world_to_file <json 4x4>``
so that :func:`read_ply` returns the SLAM frame again. Reading and writing go through numpy
structured arrays: no per-vertex Python.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from stamics_warp import __version__
from stamics_warp.atomic import atomic_path
from stamics_warp.camera import validate_pose
from stamics_warp.export._common import SH_C0, map_arrays, prepare_output_path
from stamics_warp.gaussians import GaussianMap

_CLASS_NAMES_COMMENT = "stamics_class_names"
_INSTANCE_NAMES_COMMENT = "stamics_instance_names"
_TRANSFORM_COMMENT = "stamics_world_to_file"
_UP_SOURCE_COMMENT = "stamics_up_source"
_NUM_SH_REST = 45  # degree-3 SH without the DC term: 15 coefficients x 3 colours

# PLY scalar type names (both spellings of the spec) -> numpy little-endian base codes.
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_NUMPY_TO_PLY = {"f4": "float", "i4": "int"}
_SEM_FIELD = re.compile(r"^sem_(\d+)$")


@dataclass(frozen=True)
class PlyOptions:
    """What goes into the PLY besides the core 3DGS fields.

    Attributes:
        include_sh_rest: also write 45 zero ``f_rest_*`` fields (SH degree 3), on by default:
            the original 3DGS loader (graphdeco-inria ``load_ply``) asserts all 45, and the
            viewers built on it refuse files without them. Off makes the file about 3x smaller
            for viewers that read the SH degree from the header.
        include_semantics: write ``instance_id``, ``class_id`` and ``sem_*`` extra properties.
        transform: [4, 4] rigid transform applied to the positions (e.g. the upright rotation of
            :func:`stamics_warp.gravity.upright_transform`; translation in metres), recorded in
            the header; None writes the SLAM world frame. Isotropic Gaussians need no rotation
            of their own.
        up_source: what ``transform`` levels by, recorded in the header (informative).
    """

    include_sh_rest: bool = True
    include_semantics: bool = True
    transform: np.ndarray | None = None
    up_source: str | None = None


def _vertex_dtype(num_features: int, options: PlyOptions) -> np.dtype:
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    if options.include_sh_rest:
        names += [f"f_rest_{i}" for i in range(_NUM_SH_REST)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    fields = [(name, "<f4") for name in names]
    if options.include_semantics:
        fields += [("instance_id", "<i4"), ("class_id", "<i4")]
        fields += [(f"sem_{i}", "<f4") for i in range(num_features)]
    return np.dtype(fields)


def export_ply(gmap: GaussianMap, path: str | Path, options: PlyOptions = PlyOptions()) -> Path:
    """Write ``gmap`` as a 3DGS PLY file.

    Args:
        gmap: the map (N >= 1 Gaussians, C feature channels).
        path: output file, suffix ``.ply``; its folder is created if missing.
        options: optional extra fields.
    Returns:
        The absolute path written.
    Raises:
        ValueError: empty map, non-finite values, wrong suffix.
        PermissionError / NotADirectoryError / IsADirectoryError: the path cannot be written.
    """
    transform = None
    if options.transform is not None:
        transform = np.array(options.transform, dtype=np.float64)
        validate_pose(transform, "PlyOptions.transform")
    path = prepare_output_path(path, (".ply",))
    a = map_arrays(gmap, "export to PLY")
    n, c = a["means"].shape[0], a["features"].shape[1]
    vertices = np.zeros(n, dtype=_vertex_dtype(c, options))  # zeros: normals and f_rest
    means = a["means"] if transform is None else _apply(transform, a["means"])
    for axis, name in enumerate("xyz"):
        vertices[name] = means[:, axis]
    dc = (a["colors"] - 0.5) / SH_C0
    for k in range(3):
        vertices[f"f_dc_{k}"] = dc[:, k]
        vertices[f"scale_{k}"] = a["log_radii"]
    vertices["opacity"] = a["opacity_logits"]
    vertices["rot_0"] = 1.0
    if options.include_semantics:
        vertices["instance_id"] = a["instance_ids"]
        vertices["class_id"] = a["class_ids"]
        for k in range(c):
            vertices[f"sem_{k}"] = a["features"][:, k]

    header = ["ply", "format binary_little_endian 1.0", f"comment generated by stamics-warp {__version__}"]
    for tag, table in ((_CLASS_NAMES_COMMENT, gmap.class_names), (_INSTANCE_NAMES_COMMENT, gmap.instance_names)):
        if table:
            # json.dumps escapes newlines, so the table always fits on one header line.
            names = json.dumps({str(k): v for k, v in sorted(table.items())}, ensure_ascii=True)
            header.append(f"comment {tag} {names}")
    if transform is not None:
        header.append(f"comment {_TRANSFORM_COMMENT} {json.dumps(transform.tolist())}")
        if options.up_source:
            header.append(f"comment {_UP_SOURCE_COMMENT} {json.dumps(options.up_source)}")
    header.append(f"element vertex {n}")
    for name in vertices.dtype.names:
        header.append(f"property {_NUMPY_TO_PLY[vertices.dtype[name].str[1:]]} {name}")
    header.append("end_header")
    with atomic_path(path) as tmp, open(tmp, "wb") as f:  # a failed write keeps the previous file
        f.write(("\n".join(header) + "\n").encode("ascii"))
        vertices.tofile(f)  # no intermediate bytes copy of the whole body
    return path


def _apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """[N, 3] float32 points moved by a [4, 4] transform (in float64)."""
    return (points.astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]).astype(np.float32)


@dataclass
class _PlyHeader:
    elements: list[tuple[str, int, np.dtype | None]]  # name, count, dtype (None: has list properties)
    comments: list[str]
    data_offset: int
    byte_order: str


def _parse_header(path: Path, blob: bytes) -> _PlyHeader:
    end = blob.find(b"end_header")
    if not blob.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file (no 'ply' magic or 'end_header')")
    newline = blob.find(b"\n", end)
    if newline < 0:
        raise ValueError(f"{path}: truncated PLY header")
    lines = blob[:end].decode("ascii", errors="replace").splitlines()
    byte_order, comments = "", []
    elements: list[list] = []
    for raw in lines[1:]:
        parts = raw.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1] if len(parts) > 1 else ""
            if fmt == "binary_little_endian":
                byte_order = "<"
            elif fmt == "binary_big_endian":
                byte_order = ">"
            else:
                raise ValueError(f"{path}: PLY format {fmt!r} is not supported (binary only)")
        elif parts[0] in ("comment", "obj_info"):
            comments.append(raw.split(None, 1)[1] if len(parts) > 1 else "")
        elif parts[0] == "element":
            if len(parts) != 3 or not parts[2].isdigit():
                raise ValueError(f"{path}: malformed PLY header line {raw!r}")
            elements.append([parts[1], int(parts[2]), [], False])
        elif parts[0] == "property":
            if not elements:
                raise ValueError(f"{path}: PLY property before any element: {raw!r}")
            if len(parts) >= 2 and parts[1] == "list":
                elements[-1][3] = True
                continue
            if len(parts) != 3 or parts[1] not in _PLY_TYPES:
                raise ValueError(f"{path}: unsupported PLY property line {raw!r}")
            elements[-1][2].append((parts[2], _PLY_TYPES[parts[1]]))
    if not byte_order:
        raise ValueError(f"{path}: PLY header has no format line")
    out = []
    for name, count, props, has_list in elements:
        dtype = None if has_list else np.dtype([(p, byte_order + t) for p, t in props])
        out.append((name, count, dtype))
    return _PlyHeader(out, comments, newline + 1, byte_order)


def read_ply(path: str | Path) -> GaussianMap:
    """Read a 3DGS PLY file (ours or another tool's) into an isotropic GaussianMap.

    Anisotropic files are reduced to isotropic Gaussians with the geometric-mean scale; rotations
    and higher SH bands are dropped. ``instance_id``/``class_id``/``sem_*`` are read when present
    (otherwise ids are -1 and there are no feature channels). Where the file records the
    transform its positions were written with (``stamics_world_to_file``), they are moved back
    into the SLAM world frame (to float32 rounding).

    Args:
        path: a binary PLY file with a ``vertex`` element holding x, y, z, f_dc_0..2, opacity
            and scale_0..2.
    Returns:
        The map, on the CPU.
    Raises:
        FileNotFoundError: no such file.
        ValueError: not a binary PLY, truncated, or missing a required field.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"PLY file not found: {path}")
    blob = path.read_bytes()
    header = _parse_header(path, blob)
    offset, vertices = header.data_offset, None
    for name, count, dtype in header.elements:
        if dtype is None:
            if name == "vertex":
                raise ValueError(f"{path}: vertex element with list properties is not a Gaussian splat file")
            break  # list-valued elements (faces) after the vertices are not ours to read
        size = count * dtype.itemsize
        if name == "vertex":
            if offset + size > len(blob):
                raise ValueError(f"{path}: truncated PLY, expected {size} bytes of vertex data, found {len(blob) - offset}")
            vertices = np.frombuffer(blob, dtype=dtype, count=count, offset=offset)
            break
        offset += size
    if vertices is None:
        raise ValueError(f"{path}: PLY file has no vertex element")
    required = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2"]
    missing = [f for f in required if f not in vertices.dtype.names]
    if missing:
        raise ValueError(f"{path}: not a Gaussian splat PLY, vertex element lacks {missing}")

    def col(name: str, dtype=np.float32) -> np.ndarray:
        return np.ascontiguousarray(vertices[name], dtype=dtype)

    n = len(vertices)
    means = np.stack([col("x"), col("y"), col("z")], axis=1)
    colors = np.stack([col(f"f_dc_{k}") for k in range(3)], axis=1) * np.float32(SH_C0) + np.float32(0.5)
    log_radii = np.mean(np.stack([col(f"scale_{k}", np.float64) for k in range(3)], axis=1), axis=1)
    sem = sorted((int(m.group(1)), name) for name in vertices.dtype.names if (m := _SEM_FIELD.match(name)))
    if [i for i, _ in sem] != list(range(len(sem))):
        raise ValueError(f"{path}: semantic fields are not sem_0..sem_{len(sem) - 1}: {[name for _, name in sem]}")
    features = np.stack([col(name) for _, name in sem], axis=1) if sem else np.zeros((n, 0), np.float32)
    ids = {k: col(k, np.int64) if k in vertices.dtype.names else np.full(n, -1, np.int64) for k in ("instance_id", "class_id")}

    tables: dict[str, dict[int, str]] = {_CLASS_NAMES_COMMENT: {}, _INSTANCE_NAMES_COMMENT: {}}
    for comment in header.comments:
        if comment.startswith(_TRANSFORM_COMMENT + " "):
            try:
                transform = np.array(json.loads(comment[len(_TRANSFORM_COMMENT) + 1:]), dtype=np.float64)
                validate_pose(transform, f"{_TRANSFORM_COMMENT} header comment")
            except (ValueError, TypeError) as exc:
                raise ValueError(f"{path}: malformed {_TRANSFORM_COMMENT} header comment ({exc})") from None
            means = _apply(np.linalg.inv(transform), means)
        for tag in tables:
            if comment.startswith(tag + " "):
                try:
                    tables[tag] = {int(k): str(v) for k, v in json.loads(comment[len(tag) + 1:]).items()}
                except (ValueError, AttributeError):
                    raise ValueError(f"{path}: malformed {tag} header comment") from None
    return GaussianMap(
        means=torch.from_numpy(means), log_radii=torch.from_numpy(log_radii.astype(np.float32)),
        opacity_logits=torch.from_numpy(col("opacity")), colors=torch.from_numpy(np.ascontiguousarray(colors)),
        features=torch.from_numpy(np.ascontiguousarray(features)),
        instance_ids=torch.from_numpy(ids["instance_id"]), class_ids=torch.from_numpy(ids["class_id"]),
        class_names=tables[_CLASS_NAMES_COMMENT], instance_names=tables[_INSTANCE_NAMES_COMMENT],
    )
