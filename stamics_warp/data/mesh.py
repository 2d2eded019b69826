"""Vertex-coloured triangle meshes for mesh mode (``render_mesh_sequence``).

Binary PLY (the format of Replica's and ScanNet's meshes) is read here with numpy, so that mesh
mode works without Open3D (the GPU machine has none); other formats go through Open3D.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def read_triangle_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Read a triangle mesh.

    Args:
        path: a PLY file (binary little or big endian; vertex x, y, z and optional red, green,
            blue as uchar or float, faces as a vertex-index list of three), or any format Open3D
            reads.
    Returns:
        vertices [V, 3] float64, triangles [F, 3] int64, colours [V, 3] float64 in [0, 1] or None.
    Raises:
        FileNotFoundError, or ValueError naming the file and what is wrong with it.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh not found: {path}")
    with path.open("rb") as f:
        if f.read(4) == b"ply\n":
            header = _ply_header(f, path)
            if header is not None:
                return _read_binary_ply(f, header, path)
    return _read_with_open3d(path)


def _ply_header(f, path: Path):
    lines = []
    while True:
        line = f.readline()
        if not line:
            raise ValueError(f"{path}: PLY header without end_header")
        text = line.decode("ascii", errors="replace").strip()
        if text == "end_header":
            break
        lines.append(text.split())
    fmt = next((ln[1] for ln in lines if ln[0] == "format"), None)
    if fmt not in ("binary_little_endian", "binary_big_endian"):
        return None  # ascii: Open3D's reader
    endian = "<" if fmt == "binary_little_endian" else ">"
    elements = []  # (name, count, [(property, dtype or (count dtype, item dtype))])
    for ln in lines:
        if ln[0] == "element":
            elements.append((ln[1], int(ln[2]), []))
        elif ln[0] == "property" and elements:
            if ln[1] == "list":
                elements[-1][2].append((ln[4], (_ply_type(ln[2], path), _ply_type(ln[3], path))))
            else:
                elements[-1][2].append((ln[2], _ply_type(ln[1], path)))
    return endian, elements


def _ply_type(name: str, path: Path) -> str:
    if name not in _PLY_TYPES:
        raise ValueError(f"{path}: unknown PLY property type {name!r}")
    return _PLY_TYPES[name]


def _read_binary_ply(f, header, path: Path):
    endian, elements = header
    vertices = triangles = colours = None
    for name, count, props in elements:
        fields = []
        for prop, kind in props:
            if isinstance(kind, tuple):
                if name != "face" or len(props) != 1:
                    raise ValueError(f"{path}: list property {prop!r} in element {name!r} is not supported")
                fields += [("n", endian + kind[0]), ("idx", endian + kind[1], (3,))]
            else:
                fields.append((prop, endian + kind))
        data = np.fromfile(f, dtype=np.dtype(fields), count=count)
        if len(data) != count:
            raise ValueError(f"{path}: truncated: {name} holds {len(data)} of {count} entries")
        if name == "vertex":
            if not {"x", "y", "z"} <= set(data.dtype.names):
                raise ValueError(f"{path}: vertices without x, y, z")
            vertices = np.stack([data["x"], data["y"], data["z"]], axis=1).astype(np.float64)
            if {"red", "green", "blue"} <= set(data.dtype.names):
                colours = np.stack([data["red"], data["green"], data["blue"]], axis=1).astype(np.float64)
                if data["red"].dtype.kind in "ui":
                    colours /= float(np.iinfo(data["red"].dtype).max)
        elif name == "face":
            if "n" not in data.dtype.names or (data["n"] != 3).any():
                raise ValueError(f"{path}: faces must all be triangles (a list of 3 vertex indices)")
            triangles = data["idx"].astype(np.int64)
    if vertices is None or triangles is None or len(vertices) == 0 or len(triangles) == 0:
        raise ValueError(f"{path}: cannot read a triangle mesh (no vertices or no faces)")
    if triangles.min() < 0 or triangles.max() >= len(vertices):
        raise ValueError(f"{path}: face indices outside the {len(vertices)} vertices")
    return vertices, triangles, colours


def _read_with_open3d(path: Path):
    try:
        import open3d as o3d
    except ImportError as exc:
        raise ValueError(f"{path}: not a binary PLY, and reading other mesh formats needs open3d ({exc})") from exc
    mesh = o3d.t.io.read_triangle_mesh(str(path))
    if mesh.vertex.positions.shape[0] == 0 or "indices" not in mesh.triangle:
        raise ValueError(f"{path}: cannot read a triangle mesh (no vertices or no faces)")
    vertices = mesh.vertex.positions.numpy().astype(np.float64)
    triangles = mesh.triangle.indices.numpy().astype(np.int64)
    colours = None
    if "colors" in mesh.vertex:
        colours = mesh.vertex.colors.numpy().astype(np.float64)
        if mesh.vertex.colors.dtype == o3d.core.uint8:
            colours /= 255.0
    return vertices, triangles, colours
