"""Shared machinery of every RGB-D loader: slicing options, lazy frame access, image IO.

Pose convention of every loader: ``c2w`` camera-to-world 4x4 matrices in the OpenCV camera
convention (x right, y down, z forward), as stated in :mod:`stamics_warp.camera`.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from stamics_warp.camera import Intrinsics, validate_pose
from stamics_warp.data.frame import Frame


@dataclass(frozen=True)
class LoadOptions:
    """How to slice and reshape a sequence.

    ``start``/``end``/``stride`` index the dataset's own frame list (after timestamp association
    or skipped frames), ``end`` exclusive. Frames are first resized to ``resize`` = (width, height)
    (colour bilinear, depth and instance ids nearest; intrinsics rescaled), then ``crop_edge``
    pixels are removed on every side.

    Attributes:
        start: first frame.
        end: one past the last frame; None = to the end.
        stride: take every ``stride``-th frame.
        resize: target (width, height), or None to keep the native size.
        crop_edge: pixels removed on each side after resizing.
        relative_to_first: express ground-truth poses relative to the first selected frame
            (its pose becomes the identity).
    """

    start: int = 0
    end: int | None = None
    stride: int = 1
    resize: tuple[int, int] | None = None
    crop_edge: int = 0
    relative_to_first: bool = False

    def __post_init__(self) -> None:
        if self.start < 0:
            raise ValueError(f"LoadOptions.start must be >= 0, got {self.start}")
        if self.end is not None and self.end < 0:
            raise ValueError(f"LoadOptions.end must be >= 0 or None, got {self.end}")
        if self.stride < 1:
            raise ValueError(f"LoadOptions.stride must be >= 1, got {self.stride}")
        if self.crop_edge < 0:
            raise ValueError(f"LoadOptions.crop_edge must be >= 0, got {self.crop_edge}")
        if self.resize is not None:
            if len(self.resize) != 2 or any(int(v) != v or v <= 0 for v in self.resize):
                raise ValueError(f"LoadOptions.resize must be (width, height) positive integers, got {self.resize}")

    def select(self, num_frames: int) -> list[int]:
        """Positions kept out of ``num_frames``."""
        end = num_frames if self.end is None else min(self.end, num_frames)
        return list(range(self.start, end, self.stride))


@dataclass
class RawFrame:
    """A frame as read from disk, before resizing.

    Attributes:
        rgb: [H, W, 3] float32 in [0, 1].
        depth: [H, W] float32 metres, 0 = no measurement.
        rgb_path: file the colour came from (for error messages).
        depth_path: file the depth came from.
        instance_ids: [H, W] int32 or None.
    """

    rgb: np.ndarray
    depth: np.ndarray
    rgb_path: Path
    depth_path: Path
    instance_ids: np.ndarray | None = None
    instance_classes: dict[int, str] = field(default_factory=dict)


# ----------------------------------------------------------------------------- image IO
def read_color(path: Path) -> np.ndarray:
    """Read an 8-bit colour image.

    Args:
        path: image file (any format OpenCV reads).
    Returns:
        [H, W, 3] float32 RGB in [0, 1].
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"colour image not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: cannot read colour image (corrupt or unsupported format)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


def read_depth(path: Path, depth_scale: float) -> np.ndarray:
    """Read a 16-bit depth PNG.

    Args:
        path: single-channel uint16 image, 0 = no measurement.
        depth_scale: stored units per metre (Replica 6553.5, TUM 5000, ScanNet 1000).
    Returns:
        [H, W] float32 metres.
    """
    return read_uint16(path, "depth").astype(np.float32) / np.float32(depth_scale)


def read_uint16(path: Path, what: str) -> np.ndarray:
    """Read a single-channel 16-bit PNG (depth or instance ids). Returns: [H, W] uint16."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} image not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path}: cannot read {what} image (corrupt or unsupported format)")
    if img.ndim != 2:
        raise ValueError(f"{path}: {what} image must be single-channel, got shape {img.shape}")
    if img.dtype != np.uint16:
        raise ValueError(f"{path}: {what} image must be 16-bit, got {img.dtype}")
    return img


def parse_matrix_rows(values: list[str], path: Path, line_no: int) -> np.ndarray:
    """A rigid 4x4 pose from 16 row-major numbers of one text line.

    Args:
        values: the 16 tokens.
        path, line_no: where they came from (1-based line), for the error message.
    Returns:
        [4, 4] float64.
    """
    if len(values) != 16:
        raise ValueError(f"{path} line {line_no}: expected 16 numbers (a row-major 4x4 matrix), got {len(values)}")
    try:
        pose = np.array([float(v) for v in values], dtype=np.float64).reshape(4, 4)
    except ValueError:
        raise ValueError(f"{path} line {line_no}: not a number in {' '.join(values)!r}") from None
    try:
        validate_pose(pose, name=f"{path} line {line_no} pose")
    except ValueError as exc:
        raise ValueError(str(exc)) from None
    return pose


def relative_poses(c2w: np.ndarray) -> np.ndarray:
    """Poses relative to the first one. Args: c2w [T, 4, 4]. Returns: [T, 4, 4], first = identity."""
    return np.linalg.inv(c2w[0])[None] @ c2w


# ----------------------------------------------------------------------------- the base class
class RGBDDataset(ABC):
    """A lazily loaded RGB-D sequence: ``len()``, indexing (-> :class:`Frame`), iteration.

    Subclasses index their files in ``__init__``, then call :meth:`_setup` with the number of
    available frames and the native intrinsics; images are read only in ``__getitem__``.
    """

    #: Stored depth units per metre.
    depth_scale: float = 1.0

    def __init__(self, root: str | Path, options: LoadOptions | None = None) -> None:
        self.root = Path(root)
        self.options = options if options is not None else LoadOptions()
        if not self.root.is_dir():
            raise FileNotFoundError(f"{type(self).__name__}: dataset folder not found: {self.root}")
        self._positions: list[int] = []
        self._native_intrinsics: Intrinsics | None = None
        self._intrinsics: Intrinsics | None = None

    # --------------------------------------------------------------- for subclasses
    def _setup(self, num_available: int, native: Intrinsics) -> None:
        if num_available == 0:
            raise ValueError(f"{type(self).__name__}: no frames found in {self.root}")
        self._positions = self.options.select(num_available)
        if not self._positions:
            raise ValueError(
                f"{type(self).__name__}: {self.root}: start={self.options.start} end={self.options.end} "
                f"stride={self.options.stride} selects no frame out of {num_available}"
            )
        self._native_intrinsics = native
        intr = native
        if self.options.resize is not None:
            intr = intr.scaled(int(self.options.resize[0]), int(self.options.resize[1]))
        c = self.options.crop_edge
        if c:
            if 2 * c >= min(intr.width, intr.height):
                raise ValueError(f"LoadOptions.crop_edge={c} removes the whole {intr.width}x{intr.height} image")
            intr = intr.cropped(c)
        self._intrinsics = intr

    @abstractmethod
    def _read(self, position: int) -> RawFrame:
        """Read available frame ``position`` at native resolution."""

    @abstractmethod
    def _pose(self, position: int) -> np.ndarray | None:
        """Ground-truth c2w [4, 4] of available frame ``position``, or None."""

    @abstractmethod
    def _timestamp(self, position: int) -> float:
        """Timestamp in seconds of available frame ``position``."""

    # --------------------------------------------------------------- public API
    @property
    def name(self) -> str:
        """Sequence name (the folder name)."""
        return self.root.name

    @property
    def intrinsics(self) -> Intrinsics:
        """Intrinsics of the frames as returned (after resize and crop)."""
        assert self._intrinsics is not None
        return self._intrinsics

    @property
    def native_intrinsics(self) -> Intrinsics:
        """Intrinsics of the files on disk."""
        assert self._native_intrinsics is not None
        return self._native_intrinsics

    @property
    def frame_positions(self) -> list[int]:
        """Positions in the dataset's own frame list of the selected frames."""
        return list(self._positions)

    def __len__(self) -> int:
        return len(self._positions)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def timestamps(self) -> np.ndarray:
        """Timestamps of the selected frames. Returns: [T] float64 seconds."""
        return np.array([self._timestamp(p) for p in self._positions], dtype=np.float64)

    def gt_c2w(self) -> np.ndarray | None:
        """Ground-truth camera-to-world poses of the selected frames.

        Returns:
            [T, 4, 4] float64 (relative to the first frame when ``relative_to_first``), or None
            when the dataset has no ground truth.
        """
        poses = [self._pose(p) for p in self._positions]
        if any(p is None for p in poses):
            return None
        out = np.stack(poses)
        return relative_poses(out) if self.options.relative_to_first else out

    def __getitem__(self, index: int) -> Frame:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"frame index {index} out of range for {n} frames of {self.root}")
        index %= n
        position = self._positions[index]
        raw = self._read(position)
        if raw.rgb.shape[:2] != raw.depth.shape:
            raise ValueError(
                f"RGB {raw.rgb_path} is {raw.rgb.shape[1]}x{raw.rgb.shape[0]} but depth {raw.depth_path} "
                f"is {raw.depth.shape[1]}x{raw.depth.shape[0]}"
            )
        native = self.native_intrinsics
        if raw.depth.shape != (native.height, native.width):
            raise ValueError(
                f"{raw.depth_path}: image is {raw.depth.shape[1]}x{raw.depth.shape[0]} but the intrinsics are "
                f"for {native.width}x{native.height}"
            )
        rgb, depth, inst = raw.rgb, raw.depth, raw.instance_ids
        if self.options.resize is not None:
            size = (int(self.options.resize[0]), int(self.options.resize[1]))
            if size != (native.width, native.height):
                rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_LINEAR)
                # nearest-exact keeps pixel centres aligned with Intrinsics.scaled and never mixes depths
                depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST_EXACT)
                if inst is not None:
                    inst = cv2.resize(inst, size, interpolation=cv2.INTER_NEAREST_EXACT)
        c = self.options.crop_edge
        if c:
            rgb, depth = rgb[c:-c, c:-c], depth[c:-c, c:-c]
            inst = inst[c:-c, c:-c] if inst is not None else None
        pose = self._pose(position)
        if pose is not None and self.options.relative_to_first:
            first = self._pose(self._positions[0])
            pose = np.linalg.inv(first) @ pose
        return Frame(
            index=index,
            timestamp=float(self._timestamp(position)),
            rgb=np.ascontiguousarray(np.clip(rgb, 0.0, 1.0), dtype=np.float32),
            depth=np.ascontiguousarray(depth, dtype=np.float32),
            intrinsics=self.intrinsics,
            c2w=None if pose is None else np.asarray(pose, dtype=np.float64),
            instance_ids=None if inst is None else np.ascontiguousarray(inst, dtype=np.int32),
            instance_classes=dict(raw.instance_classes),
        )

    def __repr__(self) -> str:
        i = self._intrinsics
        size = f"{i.width}x{i.height}" if i is not None else "?"
        return f"{type(self).__name__}({str(self.root)!r}, frames={len(self)}, size={size})"


def check_finite_positive(value: float, what: str) -> float:
    """Raise ValueError unless ``value`` is a finite positive number."""
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{what} must be a finite positive number, got {value}")
    return float(value)
