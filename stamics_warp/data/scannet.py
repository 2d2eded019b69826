"""ScanNet in the exported (SensReader) layout.

Layout::

    <scene>/color/N.jpg                       colour (1296x968 in ScanNet), resized to the depth size
    <scene>/depth/N.png                       uint16 depth, 1000 per metre (640x480)
    <scene>/pose/N.txt                        4x4 camera-to-world, four lines of four numbers
    <scene>/intrinsic/intrinsic_depth.txt     4x4 (or 3x3) K of the depth camera

Frames are ordered by N. Frames whose pose has non-finite values (ScanNet marks lost tracking
with -inf) are skipped with a warning. Poses are OpenCV camera-to-world (x right, y down,
z forward).
"""
from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from stamics_warp.camera import Intrinsics
from stamics_warp.data.base import IntrinsicsArg, LoadOptions, RawFrame, RGBDDataset, check_finite_positive, check_pose, \
    image_size, read_color, read_depth, read_matrix_file

__all__ = ["SCANNET_DEPTH_SCALE", "ScanNetDataset", "read_matrix_file"]

SCANNET_DEPTH_SCALE = 1000.0


class ScanNetDataset(RGBDDataset):
    """A ScanNet scene in the export layout.

    Args:
        root: the scene folder (color/, depth/, pose/, intrinsic/).
        options: slicing, resizing and the depth window.
        depth_scale: depth units per metre (None: 1000).
        fps: frame rate used for timestamps (the export has none; ScanNet records at 30 Hz).
        intrinsics: [fx, fy, cx, cy] of the depth images; None reads intrinsic_depth.txt
            (optional when given).
        distortion, undistort: see :class:`RGBDDataset` (the export states no distortion).
    """

    def __init__(
        self,
        root: str | Path,
        options: LoadOptions | None = None,
        depth_scale: float | None = None,
        fps: float = 30.0,
        intrinsics: IntrinsicsArg = None,
        distortion: Sequence[float] | None = None,
        undistort: bool = False,
    ) -> None:
        super().__init__(root, options, intrinsics=intrinsics, depth_scale=depth_scale, distortion=distortion,
                         undistort=undistort)
        self.fps = check_finite_positive(fps, "fps")
        for sub in ("color", "depth", "pose"):
            if not (self.root / sub).is_dir():
                raise FileNotFoundError(f"ScanNetDataset: folder {self.root / sub} not found")
        ids = sorted(int(p.stem) for p in (self.root / "color").glob("*.jpg") if p.stem.isdigit())
        kept, skipped = [], []
        self._poses: dict[int, np.ndarray] = {}
        for n in ids:
            depth_path = self.root / "depth" / f"{n}.png"
            if not depth_path.is_file():
                raise FileNotFoundError(f"ScanNetDataset: depth image {depth_path} not found for {self.root / 'color' / f'{n}.jpg'}")
            pose_path = self.root / "pose" / f"{n}.txt"
            pose = read_matrix_file(pose_path, allow_nonfinite=True)
            if pose.shape != (4, 4):
                raise ValueError(f"{pose_path}: pose must be 4x4, got {pose.shape}")
            if not np.all(np.isfinite(pose)):
                skipped.append(n)
                continue
            self._poses[n] = check_pose(pose, str(pose_path))
            kept.append(n)
        if skipped:
            warnings.warn(
                f"ScanNetDataset {self.root}: skipped {len(skipped)} of {len(ids)} frames with non-finite poses "
                f"(first: {skipped[:5]})",
                stacklevel=2,
            )
        self.skipped_frames = skipped
        self._ids = kept
        if not kept:
            raise ValueError(f"ScanNetDataset: no frames with a finite pose in {self.root}")
        k_path = self.root / "intrinsic" / "intrinsic_depth.txt"
        probe = self.root / "depth" / f"{kept[0]}.png"  # the export states no image size
        layout = None
        if k_path.is_file() or not self.intrinsics_given:
            K = read_matrix_file(k_path)
            width, height = image_size(probe, "depth")
            try:
                layout = Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height)
            except ValueError as exc:
                raise ValueError(f"{k_path}: {exc}") from None
        native = self._set_camera(layout, SCANNET_DEPTH_SCALE, None, str(k_path), size_from=probe)
        self._setup(len(kept), native)

    def _read(self, position: int) -> RawFrame:
        n = self._ids[position]
        rgb_path, depth_path = self.root / "color" / f"{n}.jpg", self.root / "depth" / f"{n}.png"
        rgb, depth = read_color(rgb_path), read_depth(depth_path, self.depth_scale)
        if rgb.shape[:2] != depth.shape:
            ratio = (rgb.shape[1] / rgb.shape[0]) / (depth.shape[1] / depth.shape[0])
            if abs(ratio - 1.0) > 0.03:
                raise ValueError(f"RGB {rgb_path} is {rgb.shape[1]}x{rgb.shape[0]} and depth {depth_path} is "
                                 f"{depth.shape[1]}x{depth.shape[0]}: aspect ratios differ, cannot resize one to the other")
            # ScanNet colour (1296x968) is larger than depth; intrinsic_depth describes the depth image
            rgb = cv2.resize(rgb, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_LINEAR)
        return RawFrame(rgb, depth, rgb_path, depth_path)

    def _pose(self, position: int) -> np.ndarray | None:
        return self._poses[self._ids[position]]

    def _timestamp(self, position: int) -> float:
        return self._ids[position] / self.fps
