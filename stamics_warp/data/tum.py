"""TUM RGB-D benchmark sequences.

Layout: ``rgb.txt`` and ``depth.txt`` ("timestamp filename" lines), ``groundtruth.txt``
("timestamp tx ty tz qx qy qz qw" lines; optional), images under rgb/ and depth/ (uint16 PNG,
5000 per metre). Ground-truth poses are those of the colour camera's optical frame (OpenCV
axes: x right, y down, z forward) in the motion-capture world frame.

Association: each RGB frame is paired with its nearest depth frame (one-to-one, greedily by
time gap, as TUM's associate.py does) and with the nearest ground-truth pose; frames without a
partner within ``max_dt`` seconds are dropped, with a warning saying how many.

A recording of another camera in this layout gets its camera from ``intrinsics=`` (and
``depth_scale=``, ``distortion=``): the fr1/fr2/fr3 tables are then not consulted.
"""
from __future__ import annotations

import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np
import torch

from stamics_warp.camera import Intrinsics, quat_to_rotmat
from stamics_warp.data.base import IntrinsicsArg, LoadOptions, RawFrame, RGBDDataset, check_finite_positive, read_color, \
    read_depth

TUM_DEPTH_SCALE = 5000.0
TUM_WIDTH, TUM_HEIGHT = 640, 480


class TUMCamera(str, Enum):
    """The three Kinect sensors of the TUM benchmark."""

    FR1 = "fr1"
    FR2 = "fr2"
    FR3 = "fr3"


# Published TUM calibrations: (fx, fy, cx, cy) and OpenCV distortion (k1, k2, p1, p2, k3).
# fr1 coefficients at full precision as in ORB-SLAM3's TUM1.yaml; fr2 from the TUM web page;
# fr3 images are already undistorted by the recording pipeline.
TUM_INTRINSICS: dict[TUMCamera, tuple[float, float, float, float]] = {
    TUMCamera.FR1: (517.3, 516.5, 318.6, 255.3),
    TUMCamera.FR2: (520.9, 521.0, 325.1, 249.7),
    TUMCamera.FR3: (535.4, 539.2, 320.1, 247.6),
}
TUM_DISTORTION: dict[TUMCamera, tuple[float, float, float, float, float]] = {
    TUMCamera.FR1: (0.262383, -0.953104, -0.005358, 0.002628, 1.163314),
    TUMCamera.FR2: (0.2312, -0.7849, -0.0033, -0.0001, 0.9172),
    TUMCamera.FR3: (0.0, 0.0, 0.0, 0.0, 0.0),
}

_CAMERA_RE = re.compile(r"(?:freiburg|fr)([123])(?![0-9])", re.IGNORECASE)


def tum_intrinsics(camera: TUMCamera | str) -> Intrinsics:
    """Published 640x480 intrinsics of a TUM camera ("fr1", "fr2" or "fr3")."""
    fx, fy, cx, cy = TUM_INTRINSICS[TUMCamera(camera)]
    return Intrinsics(fx, fy, cx, cy, TUM_WIDTH, TUM_HEIGHT)


def infer_tum_camera(root: Path) -> TUMCamera | None:
    """The camera named by the folder name ('freiburg1', 'fr1', ...) or the rgb.txt header."""
    if m := _CAMERA_RE.search(root.name):
        return TUMCamera(f"fr{m.group(1)}")
    rgb_txt = root / "rgb.txt"
    if rgb_txt.is_file():
        with rgb_txt.open() as fh:
            for line in fh:
                if not line.startswith("#"):
                    break
                if m := _CAMERA_RE.search(line):
                    return TUMCamera(f"fr{m.group(1)}")
    return None


@dataclass(frozen=True)
class TimedEntry:
    """One line of a TUM list file."""

    timestamp: float
    value: str | np.ndarray
    line_no: int


def read_file_list(path: Path) -> list[TimedEntry]:
    """Read rgb.txt / depth.txt: "timestamp filename" per line, '#' comments."""
    if not path.is_file():
        raise FileNotFoundError(f"TUM list file not found: {path}")
    out = []
    for line_no, line in enumerate(path.read_text().splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        parts = text.split()
        if len(parts) != 2:
            raise ValueError(f"{path} line {line_no}: expected 'timestamp filename', got {text!r}")
        try:
            ts = float(parts[0])
        except ValueError:
            raise ValueError(f"{path} line {line_no}: bad timestamp {parts[0]!r}") from None
        out.append(TimedEntry(ts, parts[1], line_no))
    return out


def read_groundtruth(path: Path) -> list[TimedEntry]:
    """Read groundtruth.txt: "timestamp tx ty tz qx qy qz qw" -> entries holding c2w [4, 4].

    A file with no pose line warns (naming it) and gives an empty list.
    """
    if not path.is_file():
        raise FileNotFoundError(f"TUM ground-truth file not found: {path}")
    stamps, rows, lines = [], [], []
    for line_no, line in enumerate(path.read_text().splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        parts = text.split()
        if len(parts) != 8:
            raise ValueError(f"{path} line {line_no}: expected 8 numbers 'timestamp tx ty tz qx qy qz qw', got {len(parts)}")
        try:
            values = [float(v) for v in parts]
        except ValueError:
            raise ValueError(f"{path} line {line_no}: not a number in {text!r}") from None
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{path} line {line_no}: non-finite value in {text!r}")
        q = np.array(values[4:8])
        if abs(np.linalg.norm(q) - 1.0) > 1e-2:
            raise ValueError(f"{path} line {line_no}: quaternion norm {np.linalg.norm(q):.4f} is not 1")
        stamps.append(values[0])
        rows.append(values[1:])
        lines.append(line_no)
    if not rows:
        warnings.warn(f"{path} holds no poses (only comments or blank lines): no ground truth, so the run's ATE "
                      "cannot be computed", stacklevel=2)
        return []
    arr = np.array(rows, dtype=np.float64)
    quat_wxyz = torch.from_numpy(arr[:, [6, 3, 4, 5]])  # file order is qx qy qz qw
    rot = quat_to_rotmat(quat_wxyz).numpy()
    poses = np.tile(np.eye(4), (len(arr), 1, 1))
    poses[:, :3, :3] = rot
    poses[:, :3, 3] = arr[:, :3]
    return [TimedEntry(t, p, n) for t, p, n in zip(stamps, poses, lines)]


def associate(a: np.ndarray, b: np.ndarray, max_dt: float, unique: bool) -> np.ndarray:
    """Match timestamps ``a`` [N] to ``b`` [M] by nearest time.

    Args:
        a, b: sorted or unsorted timestamps (seconds).
        max_dt: largest accepted gap.
        unique: each ``b`` used at most once (greedy by gap), as for RGB-depth pairs.
    Returns:
        [N] int64 index into ``b`` per ``a``, -1 where no partner.
    """
    out = np.full(len(a), -1, dtype=np.int64)
    if len(a) == 0 or len(b) == 0:
        return out
    order = np.argsort(b)
    bs = b[order]
    pos = np.searchsorted(bs, a)
    cand_i, cand_j, cand_d = [], [], []
    for offset in (-1, 0, 1) if unique else (-1, 0):
        j = np.clip(pos + offset, 0, len(bs) - 1)
        d = np.abs(bs[j] - a)
        cand_i.append(np.arange(len(a)))
        cand_j.append(j)
        cand_d.append(d)
    ci, cj, cd = (np.concatenate(x) for x in (cand_i, cand_j, cand_d))
    keep = cd <= max_dt
    ci, cj, cd = ci[keep], cj[keep], cd[keep]
    if not unique:
        best = np.full(len(a), np.inf)
        for i, j, d in zip(ci, cj, cd):
            if d < best[i]:
                best[i], out[i] = d, order[j]
        return out
    used = np.zeros(len(bs), dtype=bool)
    for k in np.argsort(cd, kind="stable"):
        i, j = ci[k], cj[k]
        if out[i] < 0 and not used[j]:
            out[i], used[j] = order[j], True
    return out


class TUMDataset(RGBDDataset):
    """A TUM RGB-D sequence.

    Args:
        root: the sequence folder (rgb.txt, depth.txt, groundtruth.txt, rgb/, depth/).
        options: slicing, resizing and the depth window.
        camera: "fr1", "fr2" or "fr3"; None infers it from the folder name ("freiburg1",
            "fr1", ...) or the rgb.txt header. Not needed when ``intrinsics`` are given.
        max_dt: largest RGB-depth and RGB-ground-truth time gap accepted (seconds).
        undistort: remove the lens distortion (the published one of fr1, fr2, or ``distortion``)
            from the frames.
        undistort_depth: with ``undistort``, also resample the depth with the same map: TUM
            depth is registered to the (distorted) colour image, so this keeps them aligned.
        require_groundtruth: drop RGB frames without a ground-truth pose within ``max_dt``
            (when groundtruth.txt exists).
        intrinsics: [fx, fy, cx, cy] of another camera (the image size is read from the first
            colour image); None = the published ones of ``camera``.
        depth_scale: stored depth units per metre (None: 5000).
        distortion: [k1, k2, p1, p2, k3]; None = the published one, with the published intrinsics only.
    """

    depth_scale = TUM_DEPTH_SCALE

    def __init__(
        self,
        root: str | Path,
        options: LoadOptions | None = None,
        camera: TUMCamera | str | None = None,
        max_dt: float = 0.08,
        undistort: bool = False,
        undistort_depth: bool = True,
        require_groundtruth: bool = True,
        intrinsics: IntrinsicsArg = None,
        depth_scale: float | None = None,
        distortion: Sequence[float] | None = None,
    ) -> None:
        super().__init__(root, options, intrinsics=intrinsics, depth_scale=depth_scale, distortion=distortion,
                         undistort=undistort, undistort_depth=undistort_depth)
        self.max_dt = check_finite_positive(max_dt, "max_dt")
        if camera is None:
            camera = infer_tum_camera(self.root)
            if camera is None and not self.intrinsics_given:
                raise ValueError(f"TUMDataset: cannot tell the camera (fr1/fr2/fr3) from {self.root}; pass camera= "
                                 "(data.tum_camera) or the intrinsics (data.intrinsics)")
        self.camera = None if camera is None else TUMCamera(camera)

        rgb = read_file_list(self.root / "rgb.txt")
        depth = read_file_list(self.root / "depth.txt")
        gt_path = self.root / "groundtruth.txt"
        gt = read_groundtruth(gt_path) if gt_path.is_file() else []
        rgb_t = np.array([e.timestamp for e in rgb])
        d_idx = associate(rgb_t, np.array([e.timestamp for e in depth]), self.max_dt, unique=True)
        g_idx = associate(rgb_t, np.array([e.timestamp for e in gt]), self.max_dt, unique=False) if gt else None
        keep = d_idx >= 0
        if g_idx is not None and require_groundtruth:
            keep &= g_idx >= 0
        self.num_rgb = len(rgb)
        self.num_dropped = int(len(rgb) - keep.sum())
        if self.num_dropped:
            warnings.warn(
                f"TUMDataset {self.root}: dropped {self.num_dropped} of {len(rgb)} RGB frames without a depth"
                f"{' or ground-truth' if g_idx is not None else ''} partner within {self.max_dt} s",
                stacklevel=2,
            )
        kept = np.nonzero(keep)[0]
        self._rgb = [rgb[i] for i in kept]
        self._depth = [depth[d_idx[i]] for i in kept]
        self._gt = None if g_idx is None else [gt[g_idx[i]].value if g_idx[i] >= 0 else None for i in kept]
        use_table = self.camera is not None and not self.intrinsics_given
        native = self._set_camera(
            tum_intrinsics(self.camera) if use_table else None, TUM_DEPTH_SCALE,
            TUM_DISTORTION[self.camera] if self.camera is not None else None,  # with given intrinsics: not used
            f"the published {self.camera.value} calibration" if self.camera is not None else "the TUM layout",
            # a recording of another camera may have another size: its first colour image says
            size_from=self.root / self._rgb[0].value if self._rgb else None,
        )
        self._setup(len(self._rgb), native)

    def _read(self, position: int) -> RawFrame:
        r, d = self._rgb[position], self._depth[position]
        rgb_path, depth_path = self.root / r.value, self.root / d.value
        if not rgb_path.is_file():
            raise FileNotFoundError(f"colour image {rgb_path} (listed in {self.root / 'rgb.txt'} line {r.line_no}) not found")
        if not depth_path.is_file():
            raise FileNotFoundError(f"depth image {depth_path} (listed in {self.root / 'depth.txt'} line {d.line_no}) not found")
        return RawFrame(read_color(rgb_path), read_depth(depth_path, self.depth_scale), rgb_path, depth_path)

    def _pose(self, position: int) -> np.ndarray | None:
        return None if self._gt is None else self._gt[position]

    def _timestamp(self, position: int) -> float:
        return self._rgb[position].timestamp
