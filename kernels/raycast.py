"""Pinhole raycasting of a triangle mesh against Warp's BVH (``wp.Mesh``), one thread per pixel.

The rays leave the camera centre through the pixel centres with camera-frame directions of unit
z (stamics_warp.data.raycast.camera_rays), so the hit parameter t is the pixel's z-depth. Warp
reports barycentrics (u_w, v_w) with p = u_w p0 + v_w p1 + (1 - u_w - v_w) p2; the kernel hands
back Open3D's convention, p = (1 - u - v) p0 + u p1 + v p2, i.e. u = v_w, v = 1 - u_w - v_w.
"""
import warp as wp


@wp.kernel(enable_backward=False)
def cast_pinhole_rays(
    mesh: wp.uint64,
    dirs: wp.array(dtype=wp.vec3),  # [N] camera-frame directions, z = 1
    rotation: wp.mat33,  # camera-to-world
    origin: wp.vec3,  # camera centre in the world
    max_depth: float,
    # outputs, [N]
    depth: wp.array(dtype=wp.float32),  # 0 where the ray hits nothing
    face: wp.array(dtype=wp.int32),  # -1 where the ray hits nothing
    barycentric: wp.array(dtype=wp.vec2),
):
    i = wp.tid()
    q = wp.mesh_query_ray(mesh, origin, rotation * dirs[i], max_depth)
    if q.result:
        depth[i] = q.t
        face[i] = q.face
        barycentric[i] = wp.vec2(q.v, 1.0 - q.u - q.v)
    else:
        depth[i] = 0.0
        face[i] = -1
        barycentric[i] = wp.vec2(0.0, 0.0)
