"""Procedural indoor scenes: analytic primitives, view-consistent textures, random room layouts.

World frame: z up, floor at z = 0, the room centred on the origin. Every primitive has an
exact signed distance function (used by the tests to check rendered depth) and a triangle
mesh (used for raycasting). Boxes are meshed exactly; cylinders and spheres are tessellated
with vertices on the true surface, so mesh points lie between the inscribed and the true
surface (at most ``radius * (1 - cos(pi / segments))`` inside).

Textures are functions of the 3D surface point (sums of sines in world coordinates), so they
are identical from every viewpoint and full of smooth photometric gradient.
"""
from __future__ import annotations

import colorsys
from dataclasses import dataclass, field
from enum import Enum

import numpy as np


# ----------------------------------------------------------------------------- meshes
@dataclass
class MeshData:
    """A triangle mesh with per-vertex normals.

    Attributes:
        vertices: [V, 3] float64.
        triangles: [F, 3] int64.
        normals: [V, 3] float64 unit vertex normals (duplicated vertices at creases).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray

    @staticmethod
    def merge(parts: list["MeshData"]) -> "MeshData":
        offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        return MeshData(
            np.concatenate([p.vertices for p in parts]),
            np.concatenate([p.triangles + o for p, o in zip(parts, offsets)]),
            np.concatenate([p.normals for p in parts]),
        )


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Box:
    """An oriented box: ``center`` [3], full ``size`` [3], rotation ``yaw`` (radians) about z."""

    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float = 0.0

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (negative inside). Args: points [N, 3]. Returns: [N]."""
        local = (points - np.asarray(self.center)) @ _rot_z(self.yaw)  # R^T (p - c), row vectors
        q = np.abs(local) - np.asarray(self.size) / 2
        return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)

    def mesh(self) -> MeshData:
        h = np.asarray(self.size) / 2
        verts, tris, norms = [], [], []
        for axis in range(3):
            for sign in (-1.0, 1.0):
                n = np.zeros(3)
                n[axis] = sign
                u, v = np.zeros(3), np.zeros(3)
                u[(axis + 1) % 3], v[(axis + 2) % 3] = 1.0, 1.0
                c = n * h
                corners = [c + su * u * h + sv * v * h for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
                base = len(verts)
                verts += corners
                norms += [n] * 4
                tris += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
        R = _rot_z(self.yaw)
        return MeshData(np.array(verts) @ R.T + np.asarray(self.center), np.array(tris), np.array(norms) @ R.T)

    def top(self) -> float:
        return float(self.center[2] + self.size[2] / 2)


@dataclass
class Cylinder:
    """A vertical cylinder: ``base`` [3] centre of the bottom disc, ``radius``, ``height``."""

    base: tuple[float, float, float]
    radius: float
    height: float
    segments: int = 48

    def sdf(self, points: np.ndarray) -> np.ndarray:
        d = points - np.asarray(self.base)
        radial = np.linalg.norm(d[:, :2], axis=1) - self.radius
        axial = np.abs(d[:, 2] - self.height / 2) - self.height / 2
        q = np.stack([radial, axial], axis=1)
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)

    def mesh(self) -> MeshData:
        n = self.segments
        a = np.linspace(0, 2 * np.pi, n, endpoint=False)
        ring = np.stack([np.cos(a), np.sin(a), np.zeros(n)], axis=1)
        b = np.asarray(self.base, dtype=np.float64)
        up = np.array([0.0, 0.0, self.height])
        side_v = np.concatenate([b + self.radius * ring, b + up + self.radius * ring])
        side_n = np.concatenate([ring, ring])
        i = np.arange(n)
        j = (i + 1) % n
        side_t = np.concatenate([np.stack([i, j, n + j], 1), np.stack([i, n + j, n + i], 1)])
        parts = [MeshData(side_v, side_t, side_n)]
        for z, nz in ((0.0, -1.0), (self.height, 1.0)):
            centre = b + np.array([0.0, 0.0, z])
            cv = np.concatenate([centre[None], centre + self.radius * ring])
            ct = np.stack([np.zeros(n, dtype=np.int64), 1 + i, 1 + j], 1)
            parts.append(MeshData(cv, ct, np.tile([0.0, 0.0, nz], (n + 1, 1))))
        return MeshData.merge(parts)

    def top(self) -> float:
        return float(self.base[2] + self.height)


@dataclass
class Sphere:
    """A sphere: ``center`` [3], ``radius``."""

    center: tuple[float, float, float]
    radius: float
    segments: int = 48

    def sdf(self, points: np.ndarray) -> np.ndarray:
        return np.linalg.norm(points - np.asarray(self.center), axis=1) - self.radius

    def mesh(self) -> MeshData:
        rings, seg = self.segments // 2, self.segments
        theta = np.linspace(0, np.pi, rings + 1)
        phi = np.linspace(0, 2 * np.pi, seg, endpoint=False)
        t, p = np.meshgrid(theta, phi, indexing="ij")
        n = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1).reshape(-1, 3)
        idx = np.arange((rings + 1) * seg).reshape(rings + 1, seg)
        a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
        c, d = idx[1:], np.roll(idx[1:], -1, axis=1)
        tris = np.concatenate([np.stack([a, c, d], -1).reshape(-1, 3), np.stack([a, d, b], -1).reshape(-1, 3)])
        return MeshData(np.asarray(self.center) + self.radius * n, tris, n)

    def top(self) -> float:
        return float(self.center[2] + self.radius)


Primitive = Box | Cylinder | Sphere


def tessellation_tolerance(prim: Primitive) -> float:
    """How far inside the true surface the mesh may lie (0 for boxes)."""
    if isinstance(prim, Box):
        return 0.0
    # a facet of a regular n-gon lies r(1 - cos(pi/n)) inside; the sphere's rings are spaced 2 pi / n too
    return float(prim.radius * (1 - np.cos(np.pi / prim.segments)) * (2.0 if isinstance(prim, Sphere) else 1.0))


# ----------------------------------------------------------------------------- textures
class PatternKind(str, Enum):
    """Texture families."""

    NOISE = "noise"  # smooth blotches (sum of random sines)
    STRIPES = "stripes"  # wavy stripes along a direction
    CHECKER = "checker"  # soft-edged checkerboard in a surface's two tangent directions
    MARBLE = "marble"  # stripes warped by noise


@dataclass
class Pattern:
    """A view-independent albedo field over 3D space.

    Attributes:
        kind: family.
        color_a: [3] RGB of the dark phase.
        color_b: [3] RGB of the light phase.
        waves: [K, 4] rows (wave vector kx, ky, kz in radians per metre, phase).
        axis_u: [3] first direction (stripes, checker, marble).
        axis_v: [3] second direction (checker).
        period: pattern period in metres.
    """

    kind: PatternKind
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    waves: list[list[float]]
    axis_u: tuple[float, float, float] = (1.0, 0.0, 0.0)
    axis_v: tuple[float, float, float] = (0.0, 1.0, 0.0)
    period: float = 0.3

    def _noise(self, P: np.ndarray) -> np.ndarray:
        """Sum of sines at planar points P [3, N]. Returns: [N], about unit variance."""
        w = np.asarray(self.waves, dtype=P.dtype)
        # planar [K, N] layout: every step is a contiguous SIMD loop (small matmuls are slow in numpy)
        x = w[:, 0:1] * P[0] + w[:, 1:2] * P[1] + w[:, 2:3] * P[2] + w[:, 3:4]
        np.sin(x, out=x)
        return x.sum(axis=0) * P.dtype.type(1.0 / np.sqrt(len(w) / 2))

    @staticmethod
    def _dot(P: np.ndarray, axis: tuple[float, float, float]) -> np.ndarray:
        a = [P.dtype.type(v) for v in axis]
        return a[0] * P[0] + a[1] * P[1] + a[2] * P[2]

    def albedo(self, points: np.ndarray) -> np.ndarray:
        """Colour at world points. Args: points [N, 3]. Returns: [N, 3] float32 in [0, 1]."""
        return self.albedo_planar(np.ascontiguousarray(np.asarray(points, dtype=np.float32).T)).T

    def albedo_planar(self, P: np.ndarray) -> np.ndarray:
        """Colour at world points in planar layout. Args: P [3, N] float32. Returns: [3, N] float32."""
        n = self._noise(P)
        u = self._dot(P, self.axis_u)
        f32 = np.float32
        if self.kind is PatternKind.NOISE:
            s = f32(0.5) + f32(0.5) * np.tanh(f32(1.3) * n)
        elif self.kind is PatternKind.STRIPES:
            s = f32(0.5) + f32(0.5) * np.sin(f32(2 * np.pi / self.period) * u + f32(0.8) * n)
        elif self.kind is PatternKind.MARBLE:
            s = (f32(0.5) + f32(0.5) * np.sin(f32(2 * np.pi / self.period) * u + f32(2.5) * n)) ** 2
        else:
            v = self._dot(P, self.axis_v)
            k = f32(np.pi / self.period)
            check = np.tanh(f32(4.0) * np.sin(k * u) * np.sin(k * v))
            s = f32(0.5) + f32(0.4) * check + f32(0.1) * np.tanh(n)
        a, b = np.asarray(self.color_a, dtype=f32)[:, None], np.asarray(self.color_b, dtype=f32)[:, None]
        return a + (b - a) * s[None, :]

    def to_json(self) -> dict:
        return {"kind": self.kind.value, "color_a": list(self.color_a), "color_b": list(self.color_b),
                "waves": self.waves, "axis_u": list(self.axis_u), "axis_v": list(self.axis_v), "period": self.period}

    @staticmethod
    def from_json(d: dict) -> "Pattern":
        return Pattern(PatternKind(d["kind"]), tuple(d["color_a"]), tuple(d["color_b"]), d["waves"],
                       tuple(d["axis_u"]), tuple(d["axis_v"]), float(d["period"]))


def random_pattern(rng: np.random.Generator, kind: PatternKind, axis_u=(1.0, 0.0, 0.0), axis_v=(0.0, 1.0, 0.0),
                   period: float | None = None, num_waves: int = 6) -> Pattern:
    """A pattern with a random two-tone palette and random wave vectors (periods 8-60 cm)."""
    hue = rng.uniform()
    dark = colorsys.hsv_to_rgb(hue, rng.uniform(0.45, 0.9), rng.uniform(0.2, 0.45))
    light = colorsys.hsv_to_rgb((hue + rng.uniform(0.05, 0.45)) % 1.0, rng.uniform(0.25, 0.75), rng.uniform(0.7, 0.95))
    dirs = rng.normal(size=(num_waves, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    k = 2 * np.pi / rng.uniform(0.08, 0.6, size=num_waves)
    waves = np.concatenate([dirs * k[:, None], rng.uniform(0, 2 * np.pi, size=(num_waves, 1))], axis=1)
    return Pattern(kind, tuple(float(c) for c in dark), tuple(float(c) for c in light), waves.round(6).tolist(),
                   tuple(float(c) for c in axis_u), tuple(float(c) for c in axis_v),
                   float(period if period is not None else rng.uniform(0.12, 0.4)))


# ----------------------------------------------------------------------------- scene
#: Class table of generated scenes; the class id is the index (0 = background).
SCENE_CLASSES: tuple[str, ...] = ("background", "floor", "wall", "ceiling", "cabinet", "table", "chair", "bin", "ball", "picture")


@dataclass
class Instance:
    """One object: an instance id, its class, primitives (the union is the object) and texture."""

    instance_id: int
    class_name: str
    primitives: list[Primitive]
    pattern: Pattern

    @property
    def class_id(self) -> int:
        return SCENE_CLASSES.index(self.class_name)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance to the union of the primitives. Args: points [N, 3]. Returns: [N]."""
        return np.min(np.stack([p.sdf(points) for p in self.primitives]), axis=0)

    def mesh(self) -> MeshData:
        return MeshData.merge([p.mesh() for p in self.primitives])

    def to_json(self) -> dict:
        prims = []
        for p in self.primitives:
            if isinstance(p, Box):
                prims.append({"type": "box", "center": list(p.center), "size": list(p.size), "yaw": p.yaw})
            elif isinstance(p, Cylinder):
                prims.append({"type": "cylinder", "base": list(p.base), "radius": p.radius, "height": p.height, "segments": p.segments})
            else:
                prims.append({"type": "sphere", "center": list(p.center), "radius": p.radius, "segments": p.segments})
        return {"id": self.instance_id, "class": self.class_name, "primitives": prims, "pattern": self.pattern.to_json()}

    @staticmethod
    def from_json(d: dict) -> "Instance":
        prims: list[Primitive] = []
        for p in d["primitives"]:
            if p["type"] == "box":
                prims.append(Box(tuple(p["center"]), tuple(p["size"]), float(p["yaw"])))
            elif p["type"] == "cylinder":
                prims.append(Cylinder(tuple(p["base"]), float(p["radius"]), float(p["height"]), int(p["segments"])))
            elif p["type"] == "sphere":
                prims.append(Sphere(tuple(p["center"]), float(p["radius"]), int(p["segments"])))
            else:
                raise ValueError(f"unknown primitive type {p['type']!r} in instance {d.get('id')}")
        return Instance(int(d["id"]), str(d["class"]), prims, Pattern.from_json(d["pattern"]))


@dataclass
class RoomScene:
    """A room and its objects.

    Attributes:
        size: (width x, depth y, height z) of the room interior in metres.
        instances: all instances, ids 1..N (floor, 4 walls, ceiling first).
        camera_region_min, camera_region_max: [3] box kept free for the camera.
    """

    size: tuple[float, float, float]
    instances: list[Instance] = field(default_factory=list)
    camera_region_min: tuple[float, float, float] = (0.0, 0.0, 0.0)
    camera_region_max: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def instance(self, instance_id: int) -> Instance:
        return self.instances[instance_id - 1]

    def to_json(self) -> dict:
        return {"size": list(self.size), "camera_region_min": list(self.camera_region_min),
                "camera_region_max": list(self.camera_region_max), "instances": [i.to_json() for i in self.instances]}

    @staticmethod
    def from_json(d: dict) -> "RoomScene":
        return RoomScene(tuple(d["size"]), [Instance.from_json(i) for i in d["instances"]],
                         tuple(d["camera_region_min"]), tuple(d["camera_region_max"]))


@dataclass(frozen=True)
class LayoutSpec:
    """Random room layout parameters (metres).

    Attributes:
        room_width, room_depth, room_height: (min, max) ranges of the interior size.
        num_objects: furniture pieces to place (fewer when they do not fit).
        num_pictures: flat boxes hung on the walls.
        camera_height: (min, max) camera height.
        camera_region_fraction: half-size of the free camera box relative to the room's.
    """

    room_width: tuple[float, float] = (4.5, 6.5)
    room_depth: tuple[float, float] = (4.0, 6.0)
    room_height: tuple[float, float] = (2.6, 3.0)
    num_objects: int = 10
    num_pictures: int = 3
    camera_height: tuple[float, float] = (1.2, 1.7)
    camera_region_fraction: float = 0.3


_WALL_T = 0.1  # wall/floor slab thickness; only the inner faces are visible


def _footprint_clear(xy: np.ndarray, radius: float, placed: list[tuple[np.ndarray, float]]) -> bool:
    return all(np.linalg.norm(xy - c) > radius + r + 0.05 for c, r in placed)


def build_room(rng: np.random.Generator, spec: LayoutSpec = LayoutSpec()) -> RoomScene:
    """A random furnished room.

    Tall objects stand along the walls; every object stays outside the camera region (plus
    clearance), so a camera moving inside it never enters an object.
    """
    W, D, H = rng.uniform(*spec.room_width), rng.uniform(*spec.room_depth), rng.uniform(*spec.room_height)
    hw, hd, t = W / 2, D / 2, _WALL_T
    insts: list[Instance] = []

    def add(cls: str, prims: list[Primitive], pattern: Pattern) -> Instance:
        inst = Instance(len(insts) + 1, cls, prims, pattern)
        insts.append(inst)
        return inst

    add("floor", [Box((0.0, 0.0, -t / 2), (W + 2 * t, D + 2 * t, t))],
        random_pattern(rng, PatternKind.CHECKER, (1, 0, 0), (0, 1, 0), period=rng.uniform(0.3, 0.6)))
    for cx, cy, sx, sy, along in ((-hw - t / 2, 0.0, t, D + 2 * t, (0, 1, 0)), (hw + t / 2, 0.0, t, D + 2 * t, (0, 1, 0)),
                                  (0.0, -hd - t / 2, W + 2 * t, t, (1, 0, 0)), (0.0, hd + t / 2, W + 2 * t, t, (1, 0, 0))):
        kind = PatternKind(rng.choice([PatternKind.STRIPES.value, PatternKind.NOISE.value, PatternKind.CHECKER.value]))
        add("wall", [Box((cx, cy, H / 2), (sx, sy, H + 2 * t))], random_pattern(rng, kind, along, (0, 0, 1)))
    add("ceiling", [Box((0.0, 0.0, H + t / 2), (W + 2 * t, D + 2 * t, t))], random_pattern(rng, PatternKind.NOISE))

    f = spec.camera_region_fraction
    reg_min = (-f * hw, -f * hd, spec.camera_height[0])
    reg_max = (f * hw, f * hd, spec.camera_height[1])
    clearance = 0.4

    def outside_region(xy: np.ndarray, radius: float) -> bool:
        dx = max(abs(xy[0]) - f * hw, 0.0)
        dy = max(abs(xy[1]) - f * hd, 0.0)
        return np.hypot(dx, dy) > radius + clearance

    placed: list[tuple[np.ndarray, float]] = []
    tops: list[tuple[np.ndarray, float, float]] = []  # (centre xy, half extent for a ball, top z)
    classes = ["cabinet", "table", "chair", "bin", "ball"]
    weights = np.array([0.25, 0.2, 0.2, 0.2, 0.15])
    for _ in range(spec.num_objects):
        cls = str(rng.choice(classes, p=weights))
        pattern = random_pattern(rng, PatternKind(rng.choice([k.value for k in PatternKind if k is not PatternKind.CHECKER])),
                                 axis_u=tuple(rng.normal(size=3) / np.sqrt(3)))
        if cls == "ball" and tops and rng.uniform() < 0.5:  # a ball resting on a cabinet or table
            centre, half, top = tops[int(rng.integers(len(tops)))]
            r = rng.uniform(0.08, min(0.2, half))
            xy = centre + rng.uniform(-1, 1, size=2) * max(half - r, 0.0)
            add("ball", [Sphere((float(xy[0]), float(xy[1]), top + r), r)], pattern)
            continue
        for _attempt in range(100):
            if cls == "cabinet":
                w, d, h = rng.uniform(0.5, 1.2), rng.uniform(0.35, 0.6), rng.uniform(0.7, 2.0)
                wall = int(rng.integers(4))
                # local x along the wall, local y towards the room, back against the wall
                yaw = (np.pi / 2 if wall < 2 else 0.0) + rng.normal(0, 0.03)
                if wall < 2:
                    along = rng.uniform(-hd + w / 2 + 0.1, hd - w / 2 - 0.1)
                    xy = np.array([(-1 if wall == 0 else 1) * (hw - d / 2 - 0.03), along])
                else:
                    along = rng.uniform(-hw + w / 2 + 0.1, hw - w / 2 - 0.1)
                    xy = np.array([along, (-1 if wall == 2 else 1) * (hd - d / 2 - 0.03)])
                radius = 0.5 * np.hypot(w, d)
                if not (_footprint_clear(xy, radius, placed) and outside_region(xy, radius)):
                    continue
                box = Box((float(xy[0]), float(xy[1]), h / 2), (w, d, h), float(yaw))
                prims: list[Primitive] = [box]
                tops.append((xy, min(w, d) / 2, h))
            elif cls == "table":
                w, d, h = rng.uniform(0.7, 1.4), rng.uniform(0.5, 0.9), rng.uniform(0.68, 0.78)
                xy = rng.uniform([-hw + 0.2, -hd + 0.2], [hw - 0.2, hd - 0.2])
                radius = 0.5 * np.hypot(w, d)
                if not (_footprint_clear(xy, radius, placed) and outside_region(xy, radius) and _inside(xy, radius, hw, hd)):
                    continue
                yaw = float(rng.uniform(-np.pi, np.pi))
                prims = [Box((float(xy[0]), float(xy[1]), h - 0.02), (w, d, 0.04), yaw)]
                R = _rot_z(yaw)[:2, :2]
                for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                    leg = xy + R @ np.array([sx * (w / 2 - 0.06), sy * (d / 2 - 0.06)])
                    prims.append(Box((float(leg[0]), float(leg[1]), (h - 0.04) / 2), (0.05, 0.05, h - 0.04), yaw))
                tops.append((xy, min(w, d) / 2, h))
            elif cls == "chair":
                s, seat_h, back_h = rng.uniform(0.4, 0.5), rng.uniform(0.42, 0.48), rng.uniform(0.35, 0.5)
                xy = rng.uniform([-hw + 0.2, -hd + 0.2], [hw - 0.2, hd - 0.2])
                radius = 0.75 * s
                if not (_footprint_clear(xy, radius, placed) and outside_region(xy, radius) and _inside(xy, radius, hw, hd)):
                    continue
                yaw = float(rng.uniform(-np.pi, np.pi))
                R = _rot_z(yaw)[:2, :2]
                prims = [Box((float(xy[0]), float(xy[1]), seat_h - 0.02), (s, s, 0.04), yaw)]
                for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                    leg = xy + R @ np.array([sx * (s / 2 - 0.03), sy * (s / 2 - 0.03)])
                    prims.append(Box((float(leg[0]), float(leg[1]), (seat_h - 0.04) / 2), (0.035, 0.035, seat_h - 0.04), yaw))
                back = xy + R @ np.array([0.0, s / 2 - 0.02])
                prims.append(Box((float(back[0]), float(back[1]), seat_h + back_h / 2), (s, 0.04, back_h), yaw))
            elif cls == "bin":
                r, h = rng.uniform(0.12, 0.3), rng.uniform(0.3, 0.9)
                xy = rng.uniform([-hw + r + 0.05, -hd + r + 0.05], [hw - r - 0.05, hd - r - 0.05])
                radius = r
                if not (_footprint_clear(xy, radius, placed) and outside_region(xy, radius)):
                    continue
                prims = [Cylinder((float(xy[0]), float(xy[1]), 0.0), r, h)]
                tops.append((xy, r * 0.7, h))
            else:
                r = rng.uniform(0.12, 0.3)
                xy = rng.uniform([-hw + r + 0.05, -hd + r + 0.05], [hw - r - 0.05, hd - r - 0.05])
                radius = r
                if not (_footprint_clear(xy, radius, placed) and outside_region(xy, radius)):
                    continue
                prims = [Sphere((float(xy[0]), float(xy[1]), r), r)]
            placed.append((xy, radius))
            add(cls, prims, pattern)
            break

    hung: list[tuple[int, float, float]] = []
    for _ in range(spec.num_pictures):
        for _attempt in range(50):
            wall = int(rng.integers(4))
            w, h = rng.uniform(0.5, 1.2), rng.uniform(0.4, 0.9)
            span = (hd if wall < 2 else hw) - w / 2 - 0.15
            along = rng.uniform(-span, span)
            if any(wl == wall and abs(al - along) < (w + ww) / 2 + 0.1 for wl, al, ww in hung):
                continue
            zc = rng.uniform(1.2, min(H - h / 2 - 0.15, 2.0))
            depth = 0.02
            if wall < 2:
                x = (-1 if wall == 0 else 1) * (hw - depth / 2)
                box = Box((float(x), float(along), float(zc)), (depth, w, h))
                u = (0.0, 1.0, 0.0)
            else:
                y = (-1 if wall == 2 else 1) * (hd - depth / 2)
                box = Box((float(along), float(y), float(zc)), (w, depth, h))
                u = (1.0, 0.0, 0.0)
            kind = PatternKind(rng.choice([PatternKind.MARBLE.value, PatternKind.STRIPES.value, PatternKind.NOISE.value]))
            add("picture", [box], random_pattern(rng, kind, axis_u=u, period=rng.uniform(0.08, 0.2)))
            hung.append((wall, along, w))
            break
    return RoomScene((float(W), float(D), float(H)), insts, tuple(map(float, reg_min)), tuple(map(float, reg_max)))


def _inside(xy: np.ndarray, radius: float, hw: float, hd: float) -> bool:
    return abs(xy[0]) + radius < hw - 0.02 and abs(xy[1]) + radius < hd - 0.02


# ----------------------------------------------------------------------------- shading
#: Fixed lights (world directions towards the light) and weights of the Lambertian shading.
LIGHTS: tuple[tuple[tuple[float, float, float], float], ...] = (((0.35, 0.25, 1.0), 0.5), ((-0.5, -0.8, 0.35), 0.25))
AMBIENT = 0.35


def lambert(normals: np.ndarray) -> np.ndarray:
    """View-independent shading factor: ambient + sum of clamped n.l. Args: normals [N, 3]. Returns: [N]."""
    out = np.full(len(normals), AMBIENT, dtype=normals.dtype)
    for direction, weight in LIGHTS:
        l = np.asarray(direction, dtype=normals.dtype) / np.linalg.norm(direction)
        out += np.asarray(weight, normals.dtype) * np.clip(normals @ l, 0.0, None)
    return out
