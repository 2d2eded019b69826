"""A plain folder of RGB-D images: the layout for a user's own recordings.

Layout::

    <root>/color/*.png|jpg|jpeg     colour images
    <root>/depth/*.png              uint16 depth PNGs (or *.raw: uint16 little-endian, the size
                                    given by the camera file's width and height)
    <root>/camera.yaml              the camera (or camera.yml / camera.json), see below
    <root>/poses.txt                optional ground truth, for evaluation: TUM trajectory lines
                                    ("timestamp tx ty tz qx qy qz qw") or one row-major 4x4
                                    camera-to-world per line

``camera.yaml`` (the keys of ``data.*`` that describe a camera, which take precedence)::

    intrinsics: [fx, fy, cx, cy]      # pixels, of the images as stored
    depth_scale: 1000.0               # stored depth units per metre (RealSense: 1000)
    distortion: [k1, k2, p1, p2, k3]  # optional, OpenCV's model; removed with data.undistort
    width: 640                        # optional; needed for .raw depth
    height: 480

Pairing colour with depth (:class:`Pairing`), decided from the names:

* NAME: the two folders share file stems (``000012.jpg`` and ``000012.png``): each colour image
  takes the depth image of its stem; one without a partner is an error.
* NUMBER: otherwise, when every name carries a number (its last one: ``rgb_12.png``,
  rs-convert's ``frame_Color_1699999999123.456.png``): one to one by nearest number, within half
  the median step between colour numbers, so milliseconds and seconds alike work. Colour images
  without a partner are dropped with a warning (as the TUM loader does).
* ORDER: otherwise, by natural sort order of the names; the counts must agree.

Timestamps are the numbers in the colour names, in the names' own unit (NAME and NUMBER, when
every colour name has one), else the position / ``fps``. TUM-format poses are matched to those
numbers like depth is (frames without a pose within half a step are dropped with a warning);
4x4 lines go one per colour image in sorted order, and their count must match. Nothing is ever
written into the folder.
"""
from __future__ import annotations

import json
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np
import yaml

from stamics_warp.camera import Intrinsics
from stamics_warp.data.base import IntrinsicsArg, LoadOptions, RawFrame, RGBDDataset, check_distortion_values, \
    check_finite_positive, check_intrinsics_values, depth_from_uint16, image_size, read_color, read_depth
from stamics_warp.data.trajectory import read_traj_txt
from stamics_warp.data.tum import associate, read_groundtruth

COLOR_DIR, DEPTH_DIR = "color", "depth"
CAMERA_FILES = ("camera.yaml", "camera.yml", "camera.json")
POSES_NAME = "poses.txt"
COLOR_SUFFIXES = (".png", ".jpg", ".jpeg")
DEPTH_SUFFIXES = (".png", ".raw")
_NUMBER_RE = re.compile(r"\d+(?:\.\d+)?")
_DIGITS_RE = re.compile(r"(\d+)")


class Pairing(str, Enum):
    """How colour images were paired with depth images."""

    NAME = "name"  # equal file stems
    NUMBER = "number"  # nearest number in the names (timestamps or frame numbers)
    ORDER = "order"  # natural sort order


@dataclass(frozen=True)
class CameraFile:
    """The contents of ``camera.yaml``; None where the file does not say.

    Attributes:
        path: the file.
        intrinsics: (fx, fy, cx, cy).
        depth_scale: stored depth units per metre.
        distortion: (k1, k2, p1, p2, k3).
        width, height: image size in pixels.
    """

    path: Path
    intrinsics: tuple[float, float, float, float] | None = None
    depth_scale: float | None = None
    distortion: tuple[float, float, float, float, float] | None = None
    width: int | None = None
    height: int | None = None


def read_camera_file(path: str | Path) -> CameraFile:
    """Read ``camera.yaml`` / ``camera.json``: data, never code (YAML safe load).

    Raises:
        ValueError: naming the file (and key) for malformed content, unknown keys or bad values.
    """
    path = Path(path)
    text = path.read_text(encoding="utf-8", errors="replace")
    try:
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} line {exc.lineno}: invalid JSON ({exc.msg})") from None
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not valid YAML ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of camera keys, got {type(data).__name__}")
    valid = ("intrinsics", "depth_scale", "distortion", "width", "height")
    unknown = [k for k in data if k not in valid]
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {unknown}; valid keys: {list(valid)}")
    out: dict = {}
    if data.get("intrinsics") is not None:
        out["intrinsics"] = check_intrinsics_values(data["intrinsics"], f"{path}: intrinsics")
    if data.get("depth_scale") is not None:
        out["depth_scale"] = check_finite_positive(data["depth_scale"], f"{path}: depth_scale")
    if data.get("distortion") is not None:
        out["distortion"] = check_distortion_values(data["distortion"], f"{path}: distortion")
    for key in ("width", "height"):
        value = data.get(key)
        if value is not None:
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"{path}: {key} must be a positive integer (pixels), got {value!r}")
            out[key] = value
    if ("width" in out) != ("height" in out):
        raise ValueError(f"{path}: give both width and height, or neither")
    return CameraFile(path, **out)


def _natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t for t in _DIGITS_RE.split(name)]


def _number(path: Path) -> float | None:
    found = _NUMBER_RE.findall(path.stem)
    return float(found[-1]) if found else None


def _files(folder: Path, suffixes: Sequence[str]) -> list[Path]:
    if not folder.is_dir():
        raise FileNotFoundError(f"FolderDataset: folder {folder} not found")
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes]  # rs-convert's metadata .txt aside
    return sorted(files, key=lambda p: _natural_key(p.name))


def _half_step(numbers: np.ndarray, files: list[Path]) -> float:
    """Half the median step between sorted numbers (inf for one frame); duplicates are an error."""
    if len(numbers) < 2:
        return float("inf")
    order = np.argsort(numbers, kind="stable")
    steps = np.diff(numbers[order])
    if np.any(steps == 0):
        k = int(np.nonzero(steps == 0)[0][0])
        raise ValueError(f"FolderDataset: {files[order[k]]} and {files[order[k + 1]]} carry the same number "
                         f"{numbers[order[k]]:g}: cannot tell their order")
    return 0.5 * float(np.median(steps))


class FolderDataset(RGBDDataset):
    """A folder with color/, depth/, camera.yaml and an optional poses.txt (see the module).

    Args:
        root: the recording folder.
        options: slicing, resizing and the depth window.
        intrinsics, depth_scale, distortion: take precedence over camera.yaml (which is then
            optional).
        undistort: remove the distortion (camera.yaml's or ``distortion``) from the frames.
        fps: frame rate for timestamps when the names carry no numbers.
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
        colour = _files(self.root / COLOR_DIR, COLOR_SUFFIXES)
        depth = _files(self.root / DEPTH_DIR, DEPTH_SUFFIXES)
        self.camera_file = self._camera_file()
        self._colour_files = colour
        self._pair(colour, depth)
        poses_path = self.root / POSES_NAME
        self._poses: list[np.ndarray] | None = self._read_poses(poses_path) if poses_path.is_file() else None

        cam = self.camera_file
        if not self.intrinsics_given and (cam is None or cam.intrinsics is None):
            where = (f"{cam.path} has no 'intrinsics'" if cam is not None
                     else f"no camera file ({' / '.join(str(self.root / n) for n in CAMERA_FILES)}) found")
            raise FileNotFoundError(f"FolderDataset: no camera for {self.root}: {where}, and no intrinsics were given "
                                    "(data.intrinsics: [fx, fy, cx, cy])")
        if any(d.suffix.lower() == ".raw" for _, d in self._pairs) and (cam is None or cam.width is None):
            raise ValueError(f"FolderDataset: {self.root / DEPTH_DIR} holds .raw depth, whose size only the camera file "
                             f"can give: set width and height in {cam.path if cam else self.root / CAMERA_FILES[0]}")
        # the size: the camera file's, else the first colour image's
        size: tuple[int, int] | Path | None = (cam.width, cam.height) if cam is not None and cam.width is not None \
            else (self._pairs[0][0] if self._pairs else None)
        layout = None
        if cam is not None and cam.intrinsics is not None and size is not None:
            width, height = size if isinstance(size, tuple) else image_size(size, "colour")
            try:
                layout = Intrinsics(*cam.intrinsics, width, height)
            except ValueError as exc:
                raise ValueError(f"{cam.path}: {exc}") from None
        native = self._set_camera(layout, cam.depth_scale if cam is not None else None,
                                  cam.distortion if cam is not None else None,
                                  str(cam.path) if cam is not None else f"no camera file in {self.root}", size_from=size)
        self._setup(len(self._pairs), native)

    # --------------------------------------------------------------- indexing
    def _camera_file(self) -> CameraFile | None:
        found = [self.root / n for n in CAMERA_FILES if (self.root / n).is_file()]
        if len(found) > 1:
            raise ValueError(f"FolderDataset: {found[0]} and {found[1]} both describe the camera: keep one")
        return read_camera_file(found[0]) if found else None

    def _pair(self, colour: list[Path], depth: list[Path]) -> None:
        """Set ``_pairs`` [(colour, depth)], ``_colour_index`` (position -> colour list index),
        ``_times`` (position -> timestamp or None) and ``pairing``."""
        stems = {p.stem: p for p in depth}
        c_num = [_number(p) for p in colour]
        d_num = [_number(p) for p in depth]
        if len(stems) < len(depth):
            raise ValueError(f"FolderDataset: {self.root / DEPTH_DIR} holds two depth images of one name "
                             "(a .png and a .raw?): keep one")
        if any(p.stem in stems for p in colour):
            self.pairing = Pairing.NAME
            missing = [p for p in colour if p.stem not in stems]
            if missing:
                raise FileNotFoundError(f"FolderDataset: no depth image {self.root / DEPTH_DIR / missing[0].stem}.png for "
                                        f"{missing[0]} ({len(missing)} colour image(s) without depth: {len(colour)} "
                                        f"colour, {len(depth)} depth)")
            names = {p.stem for p in colour}
            extra = [p for p in depth if p.stem not in names]
            if extra:
                raise FileNotFoundError(f"FolderDataset: no colour image for {extra[0]} ({len(extra)} depth image(s) "
                                        f"without colour: {len(colour)} colour, {len(depth)} depth)")
            self._pairs = [(p, stems[p.stem]) for p in colour]
            self._colour_index = list(range(len(colour)))
            times = c_num if all(n is not None for n in c_num) else None
        elif colour and depth and all(n is not None for n in c_num + d_num):
            self.pairing = Pairing.NUMBER
            a, b = np.array(c_num), np.array(d_num)
            _half_step(b, depth)  # duplicate depth numbers are an error too
            match = associate(a, b, _half_step(a, colour), unique=True)
            dropped = int((match < 0).sum())
            if dropped:
                warnings.warn(f"FolderDataset {self.root}: dropped {dropped} of {len(colour)} colour images without a "
                              "depth image of a near number (within half the median step between colour numbers)",
                              stacklevel=3)
            kept = [i for i in range(len(colour)) if match[i] >= 0]
            kept.sort(key=lambda i: c_num[i])
            self._pairs = [(colour[i], depth[match[i]]) for i in kept]
            self._colour_index = kept
            times = c_num
        else:
            self.pairing = Pairing.ORDER
            if len(colour) != len(depth):
                longer = (self.root / COLOR_DIR) if len(colour) > len(depth) else (self.root / DEPTH_DIR)
                first_unpaired = (colour if len(colour) > len(depth) else depth)[min(len(colour), len(depth))]
                raise ValueError(f"FolderDataset: {self.root / COLOR_DIR} holds {len(colour)} images and "
                                 f"{self.root / DEPTH_DIR} {len(depth)}; their names carry no common stem or number, so "
                                 f"they pair only by order, which needs equal counts ({longer} has extra, first "
                                 f"unpaired: {first_unpaired})")
            self._pairs = list(zip(colour, depth))
            self._colour_index = list(range(len(colour)))
            times = None
        self._times = None if times is None else [float(times[i]) for i in self._colour_index]
        self._colour_numbers = None if times is None else np.array(c_num, dtype=np.float64)

    def _read_poses(self, path: Path) -> list[np.ndarray] | None:
        """Ground truth per kept pair (drops pairs without a TUM pose, with a warning)."""
        first = next((ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")),
                     None)
        if first is not None and len(first) == 16:
            poses = read_traj_txt(path)
            if len(poses) != len(self._colour_files):
                raise ValueError(f"{path}: has {len(poses)} poses (one 4x4 per line) but {self.root / COLOR_DIR} holds "
                                 f"{len(self._colour_files)} colour images: one pose per colour image, in name order")
            return [poses[i] for i in self._colour_index]
        if first is not None and len(first) != 8:
            raise ValueError(f"{path}: the first pose line has {len(first)} numbers: expected 8 (TUM: 'timestamp tx ty "
                             "tz qx qy qz qw') or 16 (a row-major 4x4 camera-to-world)")
        entries = read_groundtruth(path)  # warns, naming the file, when it holds no pose
        if not entries:
            return None
        if self._times is None:
            raise ValueError(f"{path}: TUM-format poses are matched by timestamp, but the image names in "
                             f"{self.root / COLOR_DIR} carry no numbers: use one 4x4 per line instead")
        times = np.array(self._times)
        g = associate(times, np.array([e.timestamp for e in entries]), _half_step(self._colour_numbers, self._colour_files),
                      unique=False)
        keep = g >= 0
        if not keep.all():
            warnings.warn(f"FolderDataset {self.root}: dropped {int((~keep).sum())} of {len(keep)} frames without a pose "
                          f"in {path} within half the median step between colour numbers", stacklevel=4)
            idx = np.nonzero(keep)[0]
            self._pairs = [self._pairs[i] for i in idx]
            self._colour_index = [self._colour_index[i] for i in idx]
            self._times = [self._times[i] for i in idx]
        return [entries[j].value for j in g[keep]]

    # --------------------------------------------------------------- frames
    def _read(self, position: int) -> RawFrame:
        rgb_path, depth_path = self._pairs[position]
        if depth_path.suffix.lower() == ".raw":
            depth = self._read_raw(depth_path)
        else:
            depth = read_depth(depth_path, self.depth_scale)
        return RawFrame(read_color(rgb_path), depth, rgb_path, depth_path)

    def _read_raw(self, path: Path) -> np.ndarray:
        i = self.native_intrinsics
        data = path.read_bytes()
        if len(data) != 2 * i.width * i.height:
            raise ValueError(f"{path}: {len(data)} bytes, but a {i.width}x{i.height} uint16 depth image takes "
                             f"{2 * i.width * i.height} (width and height of {self.camera_file.path})")
        raw = np.frombuffer(data, dtype="<u2").reshape(i.height, i.width)
        return depth_from_uint16(raw, self.depth_scale, path)

    def _pose(self, position: int) -> np.ndarray | None:
        return None if self._poses is None else self._poses[position]

    def _timestamp(self, position: int) -> float:
        return self._times[position] if self._times is not None else position / self.fps
