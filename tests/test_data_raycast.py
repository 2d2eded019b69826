"""Raycasting (stamics_warp.data.raycast, kernels/raycast.py) and mesh reading (data/mesh.py):
Warp's BVH against Open3D's RaycastingScene on the generated scene, Warp's barycentric
convention, the binary PLY reader against Open3D's, and bad meshes."""
import sys
from pathlib import Path

import numpy as np
import pytest

from stamics_warp.camera import Intrinsics
from stamics_warp.data.generated import SceneSpec, build_scene
from stamics_warp.data.mesh import read_triangle_mesh
from stamics_warp.data.raycast import RaycastBackend, RayCaster, WarpRayCaster, camera_rays, make_ray_caster

sys.path.insert(0, str(Path(__file__).parent))
from conftest import shared_data_root  # noqa: E402
from layouts import write_binary_ply  # noqa: E402


def _scene_casters(backends):
    spec = SceneSpec(seed=4, num_frames=6, width=80, height=60)
    scene = build_scene(spec)
    casters = [make_ray_caster(spec.intrinsics(), b) for b in backends]
    for inst in scene.room.instances:
        mesh = inst.mesh()
        for c in casters:
            c.add_mesh(mesh.vertices, mesh.triangles)
    return scene, casters


def test_warp_hits_match_open3d_on_the_generated_scene():
    pytest.importorskip("open3d")
    scene, (o3d_caster, warp_caster) = _scene_casters([RaycastBackend.OPEN3D, RaycastBackend.WARP])
    assert isinstance(o3d_caster, RayCaster) and isinstance(warp_caster, WarpRayCaster)
    for c2w in scene.c2w[::2]:
        a, b = o3d_caster.cast(c2w), warp_caster.cast(c2w)
        assert np.mean(a.valid == b.valid) > 0.999
        both = a.valid & b.valid
        np.testing.assert_allclose(b.depth[both], a.depth[both], rtol=1e-4, atol=1e-5)
        assert np.mean(a.geometry_ids[both] == b.geometry_ids[both]) > 0.999
        same = both & (a.geometry_ids == b.geometry_ids) & (a.primitive_ids == b.primitive_ids)
        assert same.mean() > 0.99 * both.mean()  # a ray through a shared edge may take either triangle
        np.testing.assert_allclose(b.barycentric[same], a.barycentric[same], atol=1e-3)
        np.testing.assert_allclose(b.points[both], a.points[both], atol=1e-4)
        assert (b.depth[~b.valid] == 0).all() and (b.primitive_ids[~b.valid] == -1).all()


def test_warp_barycentrics_follow_open3d_convention():
    """p = (1 - u - v) p0 + u p1 + v p2 reproduces the hit point; z-depth is the ray parameter."""
    K = Intrinsics(fx=20.0, fy=20.0, cx=7.5, cy=5.5, width=16, height=12)
    caster = WarpRayCaster(K, device="cpu")
    verts = np.array([[-3.0, -3.0, 2.0], [3.0, -3.0, 2.5], [0.0, 3.0, 3.0]])
    tris = np.array([[0, 1, 2]])
    caster.add_mesh(verts + 100.0, tris)  # a second geometry, out of view: ids count from 0
    assert caster.add_mesh(verts, tris) == 1
    hits = caster.cast(np.eye(4))
    assert hits.valid.mean() > 0.5 and set(np.unique(hits.geometry_ids[hits.valid])) == {1}
    assert (hits.primitive_ids[hits.valid] == 0).all()
    u, v = hits.barycentric[..., 0:1], hits.barycentric[..., 1:2]
    p = (1 - u - v) * verts[0] + u * verts[1] + v * verts[2]
    np.testing.assert_allclose(p[hits.valid], hits.points[hits.valid], atol=1e-4)
    np.testing.assert_allclose(hits.points[..., 2][hits.valid], hits.depth[hits.valid], atol=1e-5)
    np.testing.assert_allclose((camera_rays(K) * hits.depth[..., None])[hits.valid], hits.points[hits.valid], atol=1e-4)
    with pytest.raises(ValueError, match="add a mesh first"):
        WarpRayCaster(K, device="cpu").cast(np.eye(4))
    with pytest.raises(ValueError, match="triangle indices"):
        caster.add_mesh(verts, np.array([[0, 1, 3]]))


@pytest.mark.parametrize("endian", ["<", ">"])
def test_binary_ply_reader(tmp_path, endian):
    verts = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    faces = [[0, 1, 2], [0, 2, 3]]
    path = write_binary_ply(tmp_path / "m.ply", verts, faces, colours=[[255, 0, 0], [0, 255, 0], [0, 0, 255], [51, 51, 51]],
                             endian=endian)
    v, f, c = read_triangle_mesh(path)
    np.testing.assert_array_equal(v, verts)
    np.testing.assert_array_equal(f, faces)
    np.testing.assert_allclose(c[3], [0.2, 0.2, 0.2])
    assert read_triangle_mesh(write_binary_ply(tmp_path / "plain.ply", verts, faces))[2] is None


def test_bad_meshes_are_named(tmp_path):
    verts, faces = [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]
    with pytest.raises(FileNotFoundError, match="nope.ply"):
        read_triangle_mesh(tmp_path / "nope.ply")
    good = write_binary_ply(tmp_path / "good.ply", verts, faces).read_bytes()
    (tmp_path / "cut.ply").write_bytes(good[:-6])
    with pytest.raises(ValueError, match="cut.ply: truncated"):
        read_triangle_mesh(tmp_path / "cut.ply")
    with pytest.raises(ValueError, match="quad.ply: faces must all be triangles"):
        read_triangle_mesh(write_binary_ply(tmp_path / "quad.ply", verts, faces, face_n=4))
    with pytest.raises(ValueError, match="far.ply: face indices outside"):
        read_triangle_mesh(write_binary_ply(tmp_path / "far.ply", verts, [[0, 1, 7]]))
    with pytest.raises(ValueError, match="empty.ply: cannot read a triangle mesh"):
        read_triangle_mesh(write_binary_ply(tmp_path / "empty.ply", verts, np.zeros((0, 3), int)))


def test_office0_mesh_reads_as_open3d_reads_it():
    o3d = pytest.importorskip("open3d")
    path = shared_data_root() / "replica" / "office0_mesh.ply"
    if not path.is_file():
        pytest.skip("office0 mesh not available (../shared/data)")
    v, f, c = read_triangle_mesh(path)
    mesh = o3d.t.io.read_triangle_mesh(str(path))
    np.testing.assert_array_equal(v, mesh.vertex.positions.numpy().astype(np.float64))
    np.testing.assert_array_equal(f, mesh.triangle.indices.numpy().astype(np.int64))
    expected = mesh.vertex.colors.numpy().astype(np.float64)
    if mesh.vertex.colors.dtype == o3d.core.uint8:
        expected /= 255.0
    np.testing.assert_allclose(c, expected, atol=1e-6)


def test_auto_backend_without_cuda_is_open3d_where_installed():
    import warp as wp

    pytest.importorskip("open3d")
    K = Intrinsics(fx=10.0, fy=10.0, cx=3.5, cy=3.5, width=8, height=8)
    expected = WarpRayCaster if wp.is_cuda_available() else RayCaster
    assert isinstance(make_ray_caster(K), expected)
    assert isinstance(make_ray_caster(K, "warp"), WarpRayCaster)
    with pytest.raises(ValueError):
        make_ray_caster(K, "embree")
