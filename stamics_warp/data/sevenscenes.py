"""Microsoft 7-Scenes (one ``seq-XX`` folder of a scene), also as 3DMatch repackages it.

Layout::

    <seq>/frame-%06d.color.png          colour, 640x480 (.jpg also accepted)
    <seq>/frame-%06d.depth.png          uint16 depth in millimetres; 0 and 65535 = no measurement
    <seq>/frame-%06d.pose.txt           4x4 camera-to-world, four lines of four numbers
    <seq>/camera-intrinsics.txt         optional 3x3 (or 4x4) K, looked up beside the frames, then
                                        in the scene folder (its parent), as 3DMatch ships it

Without ``camera-intrinsics.txt`` the Kinect v1 values the dataset publishes are used:
fx = fy = 585, cx = 320, cy = 240. The published colour and depth images are not registered
to each other (the dataset states it); the depth is used as it is, as other RGB-D SLAM systems
do. Poses are OpenCV camera-to-world (x right, y down, z forward).
"""
from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from stamics_warp.camera import Intrinsics
from stamics_warp.data.base import DEPTH_SATURATED, IntrinsicsArg, LoadOptions, RawFrame, RGBDDataset, check_finite_positive, \
    check_pose, image_size, read_color, read_depth, read_matrix_file

SEVEN_SCENES_DEPTH_SCALE = 1000.0
#: Kinect v1 intrinsics published with 7-Scenes (640x480): (fx, fy, cx, cy).
KINECT_V1_INTRINSICS = (585.0, 585.0, 320.0, 240.0)
INTRINSICS_NAME = "camera-intrinsics.txt"
COLOR_RE = re.compile(r"^frame-(\d+)\.color\.(png|jpg|jpeg)$")
DEPTH_RE = re.compile(r"^frame-(\d+)\.depth\.png$")


def is_seven_scenes(root: Path) -> bool:
    """True when ``root`` holds 7-Scenes frames (``frame-N.color.png|jpg``)."""
    return any(COLOR_RE.match(p.name) for p in root.glob("frame-*.color.*"))


class SevenScenesDataset(RGBDDataset):
    """One 7-Scenes sequence.

    Args:
        root: the sequence folder (``seq-01``), holding ``frame-%06d.*`` files.
        options: slicing, resizing and the depth window.
        intrinsics: [fx, fy, cx, cy]; None reads camera-intrinsics.txt, else the Kinect v1 values.
        depth_scale: depth units per metre (None: 1000, millimetres).
        distortion, undistort: see :class:`RGBDDataset` (7-Scenes states no distortion).
        fps: frame rate used for timestamps (the dataset has none; the Kinect records at 30 Hz).
    """

    def __init__(
        self,
        root: str | Path,
        options: LoadOptions | None = None,
        intrinsics: IntrinsicsArg = None,
        depth_scale: float | None = None,
        distortion: Sequence[float] | None = None,
        undistort: bool = False,
        fps: float = 30.0,
    ) -> None:
        super().__init__(root, options, intrinsics=intrinsics, depth_scale=depth_scale, distortion=distortion,
                         undistort=undistort)
        self.fps = check_finite_positive(fps, "fps")
        colour: dict[int, Path] = {}
        depth: dict[int, Path] = {}
        for entry in self.root.iterdir():
            if m := COLOR_RE.match(entry.name):
                n = int(m.group(1))
                if n in colour:
                    raise ValueError(f"SevenScenesDataset: frame {n} has two colour images: {colour[n]} and {entry}")
                colour[n] = entry
            elif m := DEPTH_RE.match(entry.name):
                depth[int(m.group(1))] = entry
        self._ids = sorted(colour)
        self._colour, self._depth = colour, depth
        for n in self._ids:
            if n not in depth:
                raise FileNotFoundError(f"SevenScenesDataset: depth image {self._path(n, 'depth.png')} not found for {colour[n]}")
        extra = sorted(set(depth) - set(colour))
        if extra:
            raise FileNotFoundError(f"SevenScenesDataset: colour image not found for {depth[extra[0]]} "
                                    f"({len(extra)} depth image(s) without colour: {len(depth)} depth, {len(colour)} colour)")

        # ground truth: every frame's pose file, or none at all (a sequence without ground truth)
        pose_paths = [self._path(n, "pose.txt") for n in self._ids]
        present = [p.is_file() for p in pose_paths]
        self._poses: dict[int, np.ndarray] | None = None
        if any(present):
            missing = [p for p, ok in zip(pose_paths, present) if not ok]
            if missing:
                raise FileNotFoundError(f"SevenScenesDataset: pose file {missing[0]} not found ({len(missing)} of "
                                        f"{len(pose_paths)} frames lack one)")
            self._poses = {}
            for n, path in zip(self._ids, pose_paths):
                m = read_matrix_file(path, allow_nonfinite=True)
                if m.shape != (4, 4):
                    raise ValueError(f"{path}: a pose must be a 4x4 matrix, got shape {m.shape}")
                self._poses[n] = check_pose(m, str(path))

        candidates = [self.root / INTRINSICS_NAME, self.root.parent / INTRINSICS_NAME]
        found = next((c for c in candidates if c.is_file()), None)
        first_depth = depth[self._ids[0]] if self._ids else None
        layout = None
        if self._ids:
            width, height = image_size(first_depth, "depth")
            if found is not None:
                K = read_matrix_file(found)
                fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
                source = str(found)
            else:
                fx, fy, cx, cy = KINECT_V1_INTRINSICS
                source = f"the Kinect v1 intrinsics of 7-Scenes (no {candidates[0]} or {candidates[1]})"
            try:
                layout = Intrinsics(fx, fy, cx, cy, width, height)
            except ValueError as exc:
                raise ValueError(f"{source}: {exc}") from None
        else:
            source = str(self.root)
        native = self._set_camera(layout, SEVEN_SCENES_DEPTH_SCALE, None, source, size_from=first_depth)
        self._setup(len(self._ids), native)

    def _path(self, n: int, suffix: str) -> Path:
        """frame n's file with this suffix, named like its colour image (frame-000012.pose.txt)."""
        stem = self._colour[n].name.split(".color.")[0]
        return self.root / f"{stem}.{suffix}"

    def _read(self, position: int) -> RawFrame:
        n = self._ids[position]
        rgb_path, depth_path = self._colour[n], self._depth[n]
        # 65535 is 7-Scenes' "no measurement", as 0 is
        return RawFrame(read_color(rgb_path), read_depth(depth_path, self.depth_scale, invalid=(DEPTH_SATURATED,)),
                        rgb_path, depth_path)

    def _pose(self, position: int) -> np.ndarray | None:
        return None if self._poses is None else self._poses[self._ids[position]]

    def _timestamp(self, position: int) -> float:
        return self._ids[position] / self.fps
