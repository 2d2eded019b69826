"""Pinhole raycasting of triangle meshes with Open3D's RaycastingScene (CPU, multi-threaded).

One ray per pixel through the pixel centre (integer pixel coordinates, the convention of
:class:`stamics_warp.camera.Intrinsics`). Ray directions have unit z in the camera frame, so
the hit parameter is the z-depth directly.
"""
from __future__ import annotations

from dataclasses import dataclass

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
