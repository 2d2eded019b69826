"""Pinhole raycasting of triangle meshes: Open3D's RaycastingScene (CPU, multi-threaded) or
Warp's BVH (kernels/raycast.py: CUDA, or one CPU thread), behind one interface.

:func:`make_ray_caster` picks: Warp where CUDA is present (the GPU machine has no Open3D, and a
GPU casts a frame in milliseconds), else Open3D, else Warp on the CPU. Both give the same hits up
to float rounding (tests/test_data_raycast.py).

One ray per pixel through the pixel centre (integer pixel coordinates, the convention of
:class:`stamics_warp.camera.Intrinsics`). Ray directions have unit z in the camera frame, so
the hit parameter is the z-depth directly.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from stamics_warp.camera import Intrinsics

INVALID = -1


@dataclass
class RayHits:
    """Per-pixel hits of one view.

    Attributes:
        depth: [H, W] float32 z-depth in metres, 0 where the ray hit nothing.
        geometry_ids: [H, W] int32 geometry index, -1 where nothing was hit.
        primitive_ids: [H, W] int32 triangle index within its geometry, -1 where nothing was hit.
        barycentric: [H, W, 2] float32 (u, v): point = (1-u-v) v0 + u v1 + v v2.
        points_planar: [3, H*W] float32 world hit points, planar layout (undefined where nothing was hit).
    """

    depth: np.ndarray
    geometry_ids: np.ndarray
    primitive_ids: np.ndarray
    barycentric: np.ndarray
    points_planar: np.ndarray

    @property
    def points(self) -> np.ndarray:
        """[H, W, 3] float32 world hit points (a view)."""
        h, w = self.depth.shape
        return self.points_planar.reshape(3, h, w).transpose(1, 2, 0)

    @property
    def valid(self) -> np.ndarray:
        """[H, W] bool, rays that hit something."""
        return self.geometry_ids >= 0


def camera_rays(intrinsics: Intrinsics) -> np.ndarray:
    """Camera-frame ray directions with z = 1 through every pixel centre. Returns: [H, W, 3] float64."""
    i = intrinsics
    u, v = np.meshgrid(np.arange(i.width, dtype=np.float64), np.arange(i.height, dtype=np.float64))
    return np.stack([(u - i.cx) / i.fx, (v - i.cy) / i.fy, np.ones_like(u)], axis=-1)


class RayCaster:
    """A set of meshes that can be rendered from pinhole cameras.

    Args:
        intrinsics: the camera.
    """

    def __init__(self, intrinsics: Intrinsics) -> None:
        import open3d as o3d  # heavy optional dependency

        self._o3d = o3d
        self.intrinsics = intrinsics
        self.scene = o3d.t.geometry.RaycastingScene()
        self._dirs_planar = np.ascontiguousarray(camera_rays(intrinsics).reshape(-1, 3).T, dtype=np.float32)  # [3, N]
        self.num_geometries = 0

    def add_mesh(self, vertices: np.ndarray, triangles: np.ndarray) -> int:
        """Add a mesh; returns its geometry id (0, 1, ... in order of addition).

        Args:
            vertices: [V, 3] world positions.
            triangles: [F, 3] vertex indices.
        """
        o3d = self._o3d
        gid = self.scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)),
        )
        self.num_geometries += 1
        return int(gid)

    def cast(self, c2w: np.ndarray) -> RayHits:
        """Render one view. Args: c2w [4, 4] OpenCV camera-to-world. Returns: RayHits."""
        o3d = self._o3d
        h, w = self.intrinsics.height, self.intrinsics.width
        R, t = np.asarray(c2w[:3, :3], dtype=np.float32), np.asarray(c2w[:3, 3], dtype=np.float32)
        d = self._dirs_planar
        # planar [3, N] arithmetic: contiguous SIMD loops (an [N, 3] @ [3, 3] matmul is several times slower)
        dirs = np.stack([R[i, 0] * d[0] + R[i, 1] * d[1] + R[i, 2] * d[2] for i in range(3)])
        rays = np.empty((h * w, 6), dtype=np.float32)
        rays[:, :3] = t
        rays[:, 3:] = dirs.T
        out = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t_hit = out["t_hit"].numpy()
        hit = np.isfinite(t_hit)
        # INVALID_ID is 2^32 - 1, which reads as -1 through an int32 view (no copy)
        gid = out["geometry_ids"].numpy().view(np.int32)
        pid = out["primitive_ids"].numpy().view(np.int32)
        depth = np.where(hit, t_hit, np.float32(0.0))
        points = t[:, None] + dirs * depth[None, :]  # float32: the rays' own precision
        return RayHits(
            depth=depth.reshape(h, w),
            geometry_ids=gid.reshape(h, w),
            primitive_ids=pid.reshape(h, w),
            barycentric=out["primitive_uvs"].numpy().reshape(h, w, 2),
            points_planar=points,
        )


class RaycastBackend(str, Enum):
    """Which ray caster renders meshes (:func:`make_ray_caster`)."""

    AUTO = "auto"  # Warp on CUDA, else Open3D where installed, else Warp on the CPU
    OPEN3D = "open3d"
    WARP = "warp"


class WarpRayCaster:
    """The :class:`RayCaster` interface on Warp's mesh BVH (kernels/raycast.py).

    The meshes added are concatenated into one ``wp.Mesh`` (built at the first cast after an
    addition); a hit's geometry is found from its face index.

    Args:
        intrinsics: the camera.
        device: a Warp device ("cpu", "cuda", "cuda:0"); None: CUDA where present, else the CPU.
        max_depth: rays are traced this far (metres).
    """

    def __init__(self, intrinsics: Intrinsics, device: str | None = None, max_depth: float = 1.0e4) -> None:
        import warp as wp

        wp.init()
        self._wp = wp
        self.device = device or ("cuda" if wp.is_cuda_available() else "cpu")
        self.intrinsics = intrinsics
        self.max_depth = float(max_depth)
        dirs = np.ascontiguousarray(camera_rays(intrinsics).reshape(-1, 3), dtype=np.float32)  # [N, 3]
        self._dirs_host = dirs
        self._dirs = wp.array(dirs, dtype=wp.vec3, device=self.device)
        self._vertices: list[np.ndarray] = []
        self._triangles: list[np.ndarray] = []
        self._face_offsets = np.zeros(1, dtype=np.int64)  # [G + 1] first face of each geometry
        self._mesh = None
        self.num_geometries = 0

    def add_mesh(self, vertices: np.ndarray, triangles: np.ndarray) -> int:
        """Add a mesh; returns its geometry id (0, 1, ... in order of addition).

        Args:
            vertices: [V, 3] world positions.
            triangles: [F, 3] vertex indices.
        """
        vertices = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
        triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        if len(triangles) and (triangles.min() < 0 or triangles.max() >= len(vertices)):
            raise ValueError(f"triangle indices must be in [0, {len(vertices)}), got {triangles.min()}..{triangles.max()}")
        first = sum(len(v) for v in self._vertices)
        self._vertices.append(vertices)
        self._triangles.append(triangles + first)
        self._face_offsets = np.append(self._face_offsets, self._face_offsets[-1] + len(triangles))
        self._mesh = None
        self.num_geometries += 1
        return self.num_geometries - 1

    def _built(self):
        if self._mesh is None:
            wp = self._wp
            if self._face_offsets[-1] == 0:
                raise ValueError("no triangles to cast rays against: add a mesh first")
            points = wp.array(np.concatenate(self._vertices), dtype=wp.vec3, device=self.device)
            indices = wp.array(np.concatenate(self._triangles).reshape(-1).astype(np.int32), dtype=wp.int32,
                               device=self.device)
            self._mesh = wp.Mesh(points=points, indices=indices)
        return self._mesh

    def cast(self, c2w: np.ndarray) -> RayHits:
        """Render one view. Args: c2w [4, 4] OpenCV camera-to-world. Returns: RayHits."""
        from stamics_warp.kernels.raycast import cast_pinhole_rays

        wp = self._wp
        mesh = self._built()
        h, w = self.intrinsics.height, self.intrinsics.width
        n = h * w
        R, t = np.asarray(c2w[:3, :3], dtype=np.float32), np.asarray(c2w[:3, 3], dtype=np.float32)
        depth = wp.empty(n, dtype=wp.float32, device=self.device)
        face = wp.empty(n, dtype=wp.int32, device=self.device)
        bary = wp.empty(n, dtype=wp.vec2, device=self.device)
        wp.launch(cast_pinhole_rays, dim=n, device=self.device,
                  inputs=[mesh.id, self._dirs, wp.mat33(*R.reshape(-1)), wp.vec3(*t), self.max_depth],
                  outputs=[depth, face, bary])
        depth, face, bary = depth.numpy(), face.numpy(), bary.numpy()
        hit = face >= 0
        gid = np.where(hit, np.searchsorted(self._face_offsets, face, side="right") - 1, INVALID).astype(np.int32)
        pid = np.where(hit, face - self._face_offsets[np.maximum(gid, 0)], INVALID).astype(np.int32)
        dirs = self._dirs_host @ R.T  # [N, 3] world directions
        points = (t[None, :] + dirs * depth[:, None]).T  # [3, N], float32
        return RayHits(depth=depth.reshape(h, w), geometry_ids=gid.reshape(h, w), primitive_ids=pid.reshape(h, w),
                       barycentric=bary.reshape(h, w, 2), points_planar=np.ascontiguousarray(points, dtype=np.float32))


def make_ray_caster(intrinsics: Intrinsics, backend: RaycastBackend | str = RaycastBackend.AUTO):
    """A ray caster for ``intrinsics`` (see the module docstring for what ``auto`` picks)."""
    backend = RaycastBackend(backend)
    if backend is RaycastBackend.AUTO:
        import warp as wp

        wp.init()
        if wp.is_cuda_available():
            backend = RaycastBackend.WARP
        else:
            try:
                import open3d  # noqa: F401
                backend = RaycastBackend.OPEN3D
            except ImportError:
                backend = RaycastBackend.WARP
    return RayCaster(intrinsics) if backend is RaycastBackend.OPEN3D else WarpRayCaster(intrinsics)


def interpolate_vertex_attribute(attr: np.ndarray, triangles: np.ndarray, primitive_ids: np.ndarray,
                                 barycentric: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of a per-vertex attribute at hit points.

    Args:
        attr: [V, C] per-vertex values.
        triangles: [F, 3] vertex indices.
        primitive_ids: [N] triangle of each hit.
        barycentric: [N, 2] (u, v) of each hit.
    Returns:
        [N, C].
    """
    tri = triangles[primitive_ids]
    u, v = barycentric[:, 0:1], barycentric[:, 1:2]
    return (1.0 - u - v) * attr[tri[:, 0]] + u * attr[tri[:, 1]] + v * attr[tri[:, 2]]
