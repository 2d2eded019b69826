"""Shared machinery of every RGB-D loader: slicing options, the camera, lazy frame access, image IO.

Pose convention of every loader: ``c2w`` camera-to-world 4x4 matrices in the OpenCV camera
convention (x right, y down, z forward), as stated in :mod:`stamics_warp.camera`.

Camera: every loader takes ``intrinsics=`` ([fx, fy, cx, cy] of the images on disk, or a full
:class:`Intrinsics`), ``depth_scale=``, ``distortion=`` ([k1, k2, p1, p2, k3]) and ``undistort=``;
what is given takes precedence over what the layout's files say (:meth:`RGBDDataset._set_camera`).
"""
from __future__ import annotations

import math
import os
from abc import ABC, abstractmethod
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from stamics_warp.camera import Intrinsics
from stamics_warp.data.frame import Frame
from stamics_warp.eval.trajectory import ROTATION_TOLERANCE, rotation_errors

#: The largest value of a 16-bit depth image: a frame holding nothing else is saturated or
#: invalid (7-Scenes writes it where the Kinect measured nothing), never a surface 13 m away.
DEPTH_SATURATED = 65535


@dataclass(frozen=True)
class LoadOptions:
    """How to slice and reshape a sequence.

    ``start``/``end``/``stride`` index the dataset's own frame list (after timestamp association
    or skipped frames), ``end`` exclusive. Frames are first resized to ``resize`` = (width, height)
    (colour bilinear, depth and instance ids nearest; intrinsics rescaled), then ``crop_edge``
    pixels are removed on every side. Depth outside [``depth_min``, ``depth_max``] becomes 0 (no
    measurement) as the frame is read, so tracking, mapping and densification all ignore it.

    Attributes:
        start: first frame.
        end: one past the last frame; None = to the end.
        stride: take every ``stride``-th frame.
        resize: target (width, height), or None to keep the native size.
        crop_edge: pixels removed on each side after resizing.
        relative_to_first: express ground-truth poses relative to the first selected frame
            (its pose becomes the identity).
        depth_min: depths below this many metres are treated as no measurement.
        depth_max: depths above this many metres are treated as no measurement; None = no limit.
    """

    start: int = 0
    end: int | None = None
    stride: int = 1
    resize: tuple[int, int] | None = None
    crop_edge: int = 0
    relative_to_first: bool = False
    depth_min: float = 0.0
    depth_max: float | None = None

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
        check_depth_window(self.depth_min, self.depth_max, "LoadOptions.")

    @property
    def has_depth_window(self) -> bool:
        """True when some positive depth may fall outside the window."""
        return self.depth_min > 0 or self.depth_max is not None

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


# ----------------------------------------------------------------------------- value checks
def check_finite_positive(value: float, what: str) -> float:
    """Raise ValueError unless ``value`` is a finite positive number."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a finite positive number, got {value!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{what} must be a finite positive number, got {value}")
    return value


def check_intrinsics_values(values: Sequence[float], what: str) -> tuple[float, float, float, float]:
    """[fx, fy, cx, cy] as four floats: finite, focal lengths positive.

    The principal point is checked against the image size once that is known
    (:meth:`RGBDDataset._setup`).
    """
    if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or len(values) != 4:
        raise ValueError(f"{what} must be [fx, fy, cx, cy] (4 numbers), got {values!r}")
    try:
        fx, fy, cx, cy = (float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be [fx, fy, cx, cy] (4 numbers), got {values!r}") from None
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)):
        raise ValueError(f"{what} must be finite, got {list(values)}")
    if fx <= 0 or fy <= 0:
        raise ValueError(f"{what}: focal lengths fx, fy must be positive, got fx={fx}, fy={fy}")
    return fx, fy, cx, cy


def check_distortion_values(values: Sequence[float], what: str) -> tuple[float, float, float, float, float]:
    """[k1, k2, p1, p2, k3] (OpenCV's radial-tangential model) as five finite floats."""
    if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or len(values) != 5:
        raise ValueError(f"{what} must be [k1, k2, p1, p2, k3] (5 numbers), got {values!r}")
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be [k1, k2, p1, p2, k3] (5 numbers), got {values!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{what} must be finite, got {list(values)}")
    return out  # type: ignore[return-value]


def check_depth_window(depth_min: float, depth_max: float | None, prefix: str = "") -> None:
    """Raise ValueError unless 0 <= depth_min < depth_max (metres; depth_max None = no limit)."""
    if not (math.isfinite(depth_min) and depth_min >= 0):
        raise ValueError(f"{prefix}depth_min must be a finite number >= 0 (metres), got {depth_min}")
    if depth_max is not None and not (math.isfinite(depth_max) and depth_max > depth_min):
        raise ValueError(f"{prefix}depth_max must be a finite number > depth_min = {depth_min} (metres), got {depth_max}")


def check_pose(pose: np.ndarray, where: str) -> np.ndarray:
    """A ground-truth pose as read from a file, checked to be rigid.

    Finite, last row [0, 0, 0, 1], rotation block orthonormal with det +1, both within
    ``ROTATION_TOLERANCE``: the bound the trajectory writer applies at the end of a run, so a pose
    that loads here never fails there.

    Args:
        pose: [4, 4] camera-to-world.
        where: the file (and line) it came from, for the message.
    Returns:
        [4, 4] float64.
    """
    P = np.asarray(pose, dtype=np.float64)
    if P.shape != (4, 4):
        raise ValueError(f"{where}: a pose must be a 4x4 matrix, got shape {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError(f"{where}: the pose holds non-finite values (NaN or inf)")
    if np.abs(P[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-6:
        raise ValueError(f"{where}: the pose's last row must be [0, 0, 0, 1], got {P[3].tolist()}")
    ortho, det = (float(e[0]) for e in rotation_errors(P[None]))
    if ortho > ROTATION_TOLERANCE or det > ROTATION_TOLERANCE:
        raise ValueError(
            f"{where}: the pose is not rigid: its rotation block is off a rotation by |R^T R - I| = {ortho:.3g}, "
            f"|det R - 1| = {det:.3g} (tolerance {ROTATION_TOLERANCE:g})"
        )
    return P


# ----------------------------------------------------------------------------- image IO
_JPEG_SOI, _JPEG_SOS, _JPEG_EOI = b"\xff\xd8", b"\xff\xda", b"\xff\xd9"


def check_jpeg_complete(path: Path) -> None:
    """Raise ValueError when ``path`` is a JPEG cut short (any other file passes).

    libjpeg decodes a truncated JPEG with only a "Premature end of JPEG file" message on stderr
    and fills the missing rows grey, so OpenCV returns an image. A complete file has the
    end-of-image marker after its last start-of-scan marker; inside entropy-coded data every 0xFF
    byte is stuffed (followed by 0x00 or a restart marker), so neither marker can occur there by
    chance. Trailing bytes after the marker (some cameras pad files) are allowed.
    """
    with Path(path).open("rb") as fh:
        if fh.read(2) != _JPEG_SOI:
            return  # not a JPEG: the content decides, not the name
        fh.seek(0, os.SEEK_END)
        if fh.tell() >= 4:
            fh.seek(-2, os.SEEK_END)
            if fh.read(2) == _JPEG_EOI:  # the usual case, without reading the whole file
                return
        fh.seek(0)
        data = fh.read()
    sos = data.rfind(_JPEG_SOS)
    if sos < 0 or data.find(_JPEG_EOI, sos + 2) < 0:
        raise ValueError(f"{path}: truncated JPEG (no end-of-image marker after its last scan): the file is incomplete")


def read_color(path: Path) -> np.ndarray:
    """Read an 8-bit colour image.

    Args:
        path: image file (any format OpenCV reads); a truncated JPEG is an error.
    Returns:
        [H, W, 3] float32 RGB in [0, 1].
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"colour image not found: {path}")
    check_jpeg_complete(path)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: cannot read colour image (corrupt or unsupported format)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


def read_depth(path: Path, depth_scale: float, invalid: Sequence[int] = ()) -> np.ndarray:
    """Read a 16-bit depth PNG.

    Args:
        path: single-channel uint16 image, 0 = no measurement.
        depth_scale: stored units per metre (Replica 6553.5, TUM 5000, ScanNet 1000).
        invalid: further stored values that mean no measurement (7-Scenes: 65535).
    Returns:
        [H, W] float32 metres, 0 = no measurement.
    Raises:
        ValueError: naming the file, when every pixel is 65535 (a saturated frame).
    """
    return depth_from_uint16(read_uint16(path, "depth"), depth_scale, path, invalid)


def depth_from_uint16(raw: np.ndarray, depth_scale: float, path: Path, invalid: Sequence[int] = ()) -> np.ndarray:
    """Metric depth [H, W] float32 of a stored uint16 image [H, W] (see :func:`read_depth`)."""
    if raw.size and bool((raw == DEPTH_SATURATED).all()):
        raise ValueError(f"{path}: every pixel is {DEPTH_SATURATED}, the 16-bit maximum: a saturated or invalid depth "
                         "frame, with no depth in it")
    depth = raw.astype(np.float32) / np.float32(depth_scale)
    for value in invalid:
        depth[raw == value] = 0.0
    return depth


def read_uint16(path: Path, what: str) -> np.ndarray:
    """Read a single-channel 16-bit PNG (depth or instance ids). Returns: [H, W] uint16."""
    return read_single_channel(path, what, (np.uint16,))


def read_single_channel(path: Path, what: str, dtypes: tuple[type, ...] = (np.uint8, np.uint16)) -> np.ndarray:
    """Read a single-channel integer image (label images may be 8- or 16-bit). Returns: [H, W]."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} image not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path}: cannot read {what} image (corrupt or unsupported format)")
    if img.ndim != 2:
        raise ValueError(f"{path}: {what} image must be single-channel, got shape {img.shape}")
    if img.dtype not in dtypes:
        names = " or ".join(f"{np.dtype(d).itemsize * 8}-bit" for d in dtypes)
        raise ValueError(f"{path}: {what} image must be {names}, got {img.dtype}")
    return img


def image_size(path: Path, what: str) -> tuple[int, int]:
    """(width, height) of an image file, for intrinsics given without a size."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} image not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path}: cannot read {what} image (corrupt or unsupported format)")
    return int(img.shape[1]), int(img.shape[0])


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
    return check_pose(pose, f"{path} line {line_no}")


def relative_poses(c2w: np.ndarray) -> np.ndarray:
    """Poses relative to the first one. Args: c2w [T, 4, 4]. Returns: [T, 4, 4], first = identity."""
    return np.linalg.inv(c2w[0])[None] @ c2w


# ----------------------------------------------------------------------------- the base class
IntrinsicsArg = Intrinsics | Sequence[float] | None


class RGBDDataset(ABC):
    """A lazily loaded RGB-D sequence: ``len()``, indexing (-> :class:`Frame`), iteration.

    Subclasses index their files in ``__init__``, decide the camera with :meth:`_set_camera`,
    then call :meth:`_setup` with the number of available frames and the native intrinsics;
    images are read only in ``__getitem__``.

    Args:
        root: the sequence folder.
        options: slicing, resizing and the depth window.
        intrinsics: [fx, fy, cx, cy] of the images on disk (the size comes from the layout or
            the images), or a full :class:`Intrinsics`; None = the layout's.
        depth_scale: stored depth units per metre; None = the layout's.
        distortion: [k1, k2, p1, p2, k3]; None = the layout's, which is used only with the
            layout's own intrinsics (a published distortion belongs to its calibration).
        undistort: remove the distortion from the frames (into the same pinhole K).
        undistort_depth: with ``undistort``, resample the depth (and instance ids) with the
            same map: depth registered to the distorted colour image stays aligned with it.
    """

    #: Stored depth units per metre.
    depth_scale: float = 1.0

    def __init__(
        self,
        root: str | Path,
        options: LoadOptions | None = None,
        *,
        intrinsics: IntrinsicsArg = None,
        depth_scale: float | None = None,
        distortion: Sequence[float] | None = None,
        undistort: bool = False,
        undistort_depth: bool = True,
    ) -> None:
        self.root = Path(root)
        self.options = options if options is not None else LoadOptions()
        if not self.root.is_dir():
            raise FileNotFoundError(f"{type(self).__name__}: dataset folder not found: {self.root}")
        if intrinsics is not None and not isinstance(intrinsics, Intrinsics):
            intrinsics = check_intrinsics_values(intrinsics, "intrinsics")
        self._given_intrinsics = intrinsics
        self._given_depth_scale = None if depth_scale is None else check_finite_positive(depth_scale, "depth_scale")
        self._given_distortion = None if distortion is None else check_distortion_values(distortion, "distortion")
        self.undistort = bool(undistort)
        self.undistort_depth = bool(undistort_depth)
        #: OpenCV distortion (k1, k2, p1, p2, k3) of the files on disk, [5]; None where unknown.
        self.distortion: np.ndarray | None = None
        self._camera_source = "the layout"
        self._maps: tuple[np.ndarray, np.ndarray] | None = None
        self._positions: list[int] = []
        self._native_intrinsics: Intrinsics | None = None
        self._intrinsics: Intrinsics | None = None

    # --------------------------------------------------------------- for subclasses
    @property
    def intrinsics_given(self) -> bool:
        """True when intrinsics were given (the layout's camera file is then optional)."""
        return self._given_intrinsics is not None

    def _set_camera(
        self,
        layout: Intrinsics | None,
        layout_depth_scale: float | None,
        layout_distortion: Sequence[float] | None,
        source: str,
        size_from: Path | tuple[int, int] | None = None,
    ) -> Intrinsics:
        """Decide the camera of the files on disk: what was given takes precedence over the layout.

        Sets ``depth_scale`` and ``distortion``.

        Args:
            layout: the intrinsics the layout's files state; None where they state none.
            layout_depth_scale: the layout's depth units per metre; None where it has none.
            layout_distortion: (k1, k2, p1, p2, k3) of the layout's camera, None where unknown.
            source: where the layout's camera comes from (its file), for messages.
            size_from: (width, height), or an image whose size, completes given [fx, fy, cx, cy]
                when ``layout`` is None.
        Returns:
            The native intrinsics (of the images on disk).
        """
        given = self._given_intrinsics
        if layout is None and size_from is None and not isinstance(given, Intrinsics):
            raise ValueError(f"{type(self).__name__}: no frames found in {self.root}")  # nothing to size a camera by
        if isinstance(given, Intrinsics):
            native, self._camera_source = given, "the given intrinsics"
        elif given is not None:
            if layout is not None:
                width, height = layout.width, layout.height
            elif isinstance(size_from, tuple):
                width, height = size_from
            else:
                width, height = image_size(size_from, "first")
            native = Intrinsics(*given, width, height)
            self._camera_source = "the given intrinsics (data.intrinsics)"
        elif layout is not None:
            native, self._camera_source = layout, source
        else:
            raise FileNotFoundError(f"{type(self).__name__}: no camera for {self.root}: {source} not found and no "
                                    "intrinsics given (data.intrinsics: [fx, fy, cx, cy])")
        scale = self._given_depth_scale if self._given_depth_scale is not None else layout_depth_scale
        if scale is None:
            raise ValueError(f"{type(self).__name__}: no depth scale for {self.root}: {source} states none and none "
                             "was given (data.depth_scale: stored units per metre)")
        self.depth_scale = check_finite_positive(scale, f"depth scale of {self.root}")
        if self._given_distortion is not None:
            dist = self._given_distortion
        else:
            dist = layout_distortion if given is None else None
        self.distortion = None if dist is None else np.asarray(dist, dtype=np.float64)
        if self.undistort and self.distortion is None:
            why = "the layout's distortion belongs to its own intrinsics, not the given ones" if given is not None \
                and layout_distortion is not None else "the layout states none"
            raise ValueError(f"{type(self).__name__}: undistort is set but the lens distortion of {self.root} is unknown "
                             f"({why}): give data.distortion: [k1, k2, p1, p2, k3] or set data.undistort: false")
        return native

    def _setup(self, num_available: int, native: Intrinsics) -> None:
        if num_available == 0:
            raise ValueError(f"{type(self).__name__}: no frames found in {self.root}")
        # pixel centres at integer coordinates: the image spans [-0.5, W - 0.5] x [-0.5, H - 0.5]
        if not (-0.5 <= native.cx <= native.width - 0.5 and -0.5 <= native.cy <= native.height - 0.5):
            raise ValueError(f"{type(self).__name__}: {self._camera_source}: principal point (cx, cy) = "
                             f"({native.cx}, {native.cy}) lies outside the {native.width}x{native.height} image of {self.root}")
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

    def _undistort_maps(self) -> tuple[np.ndarray, np.ndarray]:
        if self._maps is None:
            i = self.native_intrinsics
            K = i.matrix()
            # the undistorted image keeps the same K, so the intrinsics stay valid
            self._maps = cv2.initUndistortRectifyMap(K, self.distortion, None, K, (i.width, i.height), cv2.CV_32FC1)
        return self._maps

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
        if self.undistort and self.distortion is not None and np.any(self.distortion != 0):
            mx, my = self._undistort_maps()
            rgb = cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            if self.undistort_depth:
                depth = cv2.remap(depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            if inst is not None:  # labels are drawn on the colour image: they move with it (ids exact in float32)
                inst = cv2.remap(inst.astype(np.float32), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                                 borderValue=0).astype(np.int32)
        o = self.options
        if o.has_depth_window:
            high = np.inf if o.depth_max is None else o.depth_max
            depth = np.where((depth >= o.depth_min) & (depth <= high), depth, np.float32(0.0)).astype(np.float32)
        if not bool((depth > 0).any()):
            # every consumer (tracking, mapping, densification) needs some depth: garbage otherwise
            reason = (f"none within the depth window [{o.depth_min}, {o.depth_max}] m (data.depth_min/depth_max)"
                      if o.has_depth_window and bool((raw.depth > 0).any()) else "every pixel is 0 or invalid")
            raise ValueError(f"{raw.depth_path}: frame {index} has no valid depth pixel ({reason})")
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
