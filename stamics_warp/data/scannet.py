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
from pathlib import Path

import cv2
import numpy as np

from stamics_warp.camera import Intrinsics, validate_pose
from stamics_warp.data.base import LoadOptions, RawFrame, RGBDDataset, check_finite_positive, read_color, read_depth, read_uint16

SCANNET_DEPTH_SCALE = 1000.0


def read_matrix_file(path: Path, allow_nonfinite: bool = False) -> np.ndarray:
    """Read a whitespace-separated 4x4 (or 3x3) matrix text file. Returns: [R, C] float64."""
    if not path.is_file():
        raise FileNotFoundError(f"matrix file not found: {path}")
    rows = []
    for line_no, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rows.append([float(v) for v in line.split()])
        except ValueError:
            raise ValueError(f"{path} line {line_no}: not a number in {line.strip()!r}") from None
        if len(rows[-1]) != len(rows[0]):
            raise ValueError(f"{path} line {line_no}: expected {len(rows[0])} numbers, got {len(rows[-1])}")
    m = np.array(rows, dtype=np.float64)
    if m.shape not in ((4, 4), (3, 3)):
        raise ValueError(f"{path}: expected a 4x4 or 3x3 matrix, got shape {m.shape}")
    if not allow_nonfinite and not np.all(np.isfinite(m)):
        raise ValueError(f"{path}: non-finite values")
    return m


class ScanNetDataset(RGBDDataset):
    """A ScanNet scene in the export layout.

    Args:
        root: the scene folder (color/, depth/, pose/, intrinsic/).
        options: slicing and resizing.
        depth_scale: depth units per metre (1000).
        fps: frame rate used for timestamps (the export has none; ScanNet records at 30 Hz).
    """

    def __init__(
        self,
        root: str | Path,
        options: LoadOptions | None = None,
        depth_scale: float = SCANNET_DEPTH_SCALE,
        fps: float = 30.0,
    ) -> None:
        super().__init__(root, options)
        self.depth_scale = check_finite_positive(depth_scale, "depth_scale")
        self.fps = check_finite_positive(fps, "fps")
        for sub in ("color", "depth", "pose", "intrinsic"):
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
            validate_pose(pose, name=str(pose_path))
            self._poses[n] = pose
            kept.append(n)
        if skipped:
            warnings.warn(
                f"ScanNetDataset {self.root}: skipped {len(skipped)} of {len(ids)} frames with non-finite poses "
                f"(first: {skipped[:5]})",
                stacklevel=2,
            )
        self.skipped_frames = skipped
        self._ids = kept
        k_path = self.root / "intrinsic" / "intrinsic_depth.txt"
        K = read_matrix_file(k_path)
        if not kept:
            raise ValueError(f"ScanNetDataset: no frames with a finite pose in {self.root}")
        probe = read_uint16(self.root / "depth" / f"{kept[0]}.png", "depth")  # the export states no image size
        try:
            native = Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], probe.shape[1], probe.shape[0])
        except ValueError as exc:
            raise ValueError(f"{k_path}: {exc}") from None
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
