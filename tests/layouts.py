"""Test helpers: a small generated scene rewritten into the layouts of other datasets.

Each writer takes the generated scene's own frames (colour, metric depth, instance ids, ground
truth) and stores them as that layout stores them, so a loader test can compare what it reads
with what was written.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from stamics_warp.data.generated import SceneSpec, generate_scene
from stamics_warp.data.replica import ReplicaDataset
from stamics_warp.data.trajectory import write_traj_txt


def small_scene(base: Path, frames: int = 6, seed: int = 8) -> ReplicaDataset:
    """A 128x96 generated scene with instance labels, steps of up to 2 cm / 2 degrees."""
    return ReplicaDataset(generate_scene(base / "src", SceneSpec(seed=seed, num_frames=frames, width=128, height=96,
                                                                max_step_m=0.02, max_step_deg=2.0)))


def bgr8(rgb: np.ndarray) -> np.ndarray:
    """[H, W, 3] float RGB in [0, 1] -> uint8 BGR for cv2.imwrite (exact for decoded 8-bit images)."""
    return cv2.cvtColor(np.round(rgb * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)


def millimetres(depth: np.ndarray) -> np.ndarray:
    """[H, W] metres -> uint16 millimetres (0 stays 0)."""
    return np.round(depth * 1000).astype(np.uint16)


def write_seven_scenes(src: ReplicaDataset, root: Path, intrinsics_file: bool = True) -> Path:
    """frame-%06d.color.png / .depth.png (mm) / .pose.txt; camera-intrinsics.txt (3x3) in the
    scene folder above the sequence, as 3DMatch ships it."""
    root.mkdir(parents=True)
    for n in range(len(src)):
        f = src[n]
        cv2.imwrite(str(root / f"frame-{n:06d}.color.png"), bgr8(f.rgb))
        cv2.imwrite(str(root / f"frame-{n:06d}.depth.png"), millimetres(f.depth))
        np.savetxt(root / f"frame-{n:06d}.pose.txt", f.c2w, fmt="%.9e", delimiter="\t")
    if intrinsics_file:
        np.savetxt(root.parent / "camera-intrinsics.txt", src.intrinsics.matrix(), fmt="%.6f")
    return root


def write_semantic_nerf(src: ReplicaDataset, root: Path) -> Path:
    """rgb/rgb_N.png, depth/depth_N.png (mm), semantic_class/semantic_class_N.png (uint8 class
    ids), semantic_instance/semantic_instance_N.png (uint16 instance ids), traj_w_c.txt."""
    for sub in ("rgb", "depth", "semantic_class", "semantic_instance"):
        (root / sub).mkdir(parents=True)
    table = src.labels.instance_class_ids
    lut = np.zeros(max(table) + 1, dtype=np.uint8)
    for i, c in table.items():
        lut[i] = c
    for n in range(len(src)):
        f = src[n]
        cv2.imwrite(str(root / "rgb" / f"rgb_{n}.png"), bgr8(f.rgb))
        cv2.imwrite(str(root / "depth" / f"depth_{n}.png"), millimetres(f.depth))
        cv2.imwrite(str(root / "semantic_class" / f"semantic_class_{n}.png"), lut[f.instance_ids])
        cv2.imwrite(str(root / "semantic_instance" / f"semantic_instance_{n}.png"), f.instance_ids.astype(np.uint16))
    write_traj_txt(root / "traj_w_c.txt", src.gt_c2w())
    return root


def write_binary_ply(path: Path, verts, faces, colours=None, endian="<", face_n=3):
    """A binary PLY triangle mesh (optional uchar RGB + alpha); ``face_n`` the list length written."""
    fmt = "binary_little_endian" if endian == "<" else "binary_big_endian"
    head = ["ply", f"format {fmt} 1.0", f"element vertex {len(verts)}", "property float x", "property float y",
            "property float z"]
    vdt = [("x", endian + "f4"), ("y", endian + "f4"), ("z", endian + "f4")]
    if colours is not None:
        head += ["property uchar red", "property uchar green", "property uchar blue", "property uchar alpha"]
        vdt += [("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")]
    head += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    v = np.zeros(len(verts), dtype=vdt)
    v["x"], v["y"], v["z"] = np.asarray(verts, dtype=np.float32).T
    if colours is not None:
        v["red"], v["green"], v["blue"] = np.asarray(colours).T
        v["alpha"] = 255
    f = np.zeros(len(faces), dtype=[("n", "u1"), ("idx", endian + "i4", (3,))])
    f["n"], f["idx"] = face_n, faces
    path.write_bytes(("\n".join(head) + "\n").encode() + v.tobytes() + f.tobytes())
    return path
