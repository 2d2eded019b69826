"""Replica with semantic labels, in the Semantic-NeRF layout (Zhi et al., ICCV 2021).

The sequences semantic SLAM papers (SGS-SLAM, GS3LAM, ...) evaluate their Replica semantics on.

Layout::

    <seq>/rgb/rgb_N.png                                colour
    <seq>/depth/depth_N.png                            uint16 depth in millimetres
    <seq>/semantic_class/semantic_class_N.png          class id per pixel (8 or 16 bit), 0 = void
    <seq>/semantic_instance/semantic_instance_N.png    instance id per pixel (8 or 16 bit), 0 = none
    <seq>/traj_w_c.txt                                 one row-major 4x4 camera-to-world per line;
                                                       line N + 1 is frame N
    <seq>/info_semantic.json                           optional (or in its parent): Replica's class
                                                       table, {"classes": [{"id", "name"}, ...]}

The label folders are optional, but come together. Camera: Semantic-NeRF renders Replica
through a pinhole of 90 degrees horizontal field of view and states no other calibration, so
its trainer's values are the layout's: fx = fy = W / 2 / tan(45 deg), cx = (W - 1) / 2,
cy = (H - 1) / 2 (320, 320, 319.5, 239.5 at 640x480). The poses are used as they are, in the
OpenCV camera convention (the trainer's "opencv" setting for Replica).

Labels for the semantic metrics: each frame carries the instance ids (``Frame.instance_ids``);
the instance -> class table (:attr:`SemanticNeRFDataset.labels`) gives each instance the class
most of its pixels have over the selected frames. It is read once, when first used (the SLAM run
uses it from its start), from every selected frame's two label images.
"""
from __future__ import annotations

import json
import math
import re
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from stamics_warp.camera import Intrinsics
from stamics_warp.data.base import IntrinsicsArg, LoadOptions, RawFrame, RGBDDataset, check_finite_positive, image_size, \
    read_color, read_depth, read_single_channel
from stamics_warp.data.labels import SceneLabels
from stamics_warp.data.trajectory import read_traj_txt

SEMANTIC_NERF_DEPTH_SCALE = 1000.0
SEMANTIC_NERF_HFOV_DEG = 90.0
TRAJ_NAME = "traj_w_c.txt"
CLASS_INFO_NAME = "info_semantic.json"
_RGB_RE = re.compile(r"^rgb_(\d+)\.png$")
#: (folder, file prefix) of each per-frame image kind.
_KINDS = {"depth": ("depth", "depth_"), "class": ("semantic_class", "semantic_class_"),
          "instance": ("semantic_instance", "semantic_instance_")}


def is_semantic_nerf(root: Path) -> bool:
    """True when ``root`` looks like a Semantic-NeRF sequence (rgb/ and depth/, plus traj_w_c.txt or labels)."""
    return (root / "rgb").is_dir() and (root / "depth").is_dir() and \
        ((root / TRAJ_NAME).is_file() or (root / "semantic_class").is_dir())


def semantic_nerf_intrinsics(width: int, height: int) -> Intrinsics:
    """The 90-degree pinhole Semantic-NeRF renders Replica with, at ``width`` x ``height``."""
    f = width / 2.0 / math.tan(math.radians(SEMANTIC_NERF_HFOV_DEG / 2.0))
    return Intrinsics(f, f, (width - 1.0) / 2.0, (height - 1.0) / 2.0, width, height)


def read_class_info(path: Path) -> dict[int, str]:
    """Class id -> name from Replica's ``info_semantic.json``."""
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} line {exc.lineno}: invalid JSON ({exc.msg})") from None
    try:
        return {int(c["id"]): str(c["name"]) for c in data["classes"]}
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: expected {{'classes': [{{'id': ..., 'name': ...}}, ...]}} ({type(exc).__name__}: {exc})") \
            from None


class SemanticNeRFDataset(RGBDDataset):
    """A Replica sequence in the Semantic-NeRF layout, with ground-truth instance and class labels.

    Args:
        root: the sequence folder (rgb/, depth/, semantic_class/, semantic_instance/, traj_w_c.txt).
        options: slicing, resizing and the depth window.
        intrinsics: [fx, fy, cx, cy]; None = the 90-degree pinhole of the renders.
        depth_scale: depth units per metre (None: 1000, millimetres).
        distortion, undistort: see :class:`RGBDDataset` (renders: no distortion).
        fps: frame rate used for timestamps (the layout has none).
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
        rgb_dir = self.root / "rgb"
        if not rgb_dir.is_dir():
            raise FileNotFoundError(f"SemanticNeRFDataset: folder {rgb_dir} not found (expected rgb/rgb_N.png ...)")
        self._ids = sorted(int(m.group(1)) for p in rgb_dir.iterdir() if (m := _RGB_RE.match(p.name)))
        label_dirs = [self.root / _KINDS[k][0] for k in ("class", "instance")]
        present = [d.is_dir() for d in label_dirs]
        if any(present) and not all(present):
            raise FileNotFoundError(f"SemanticNeRFDataset: {label_dirs[present.index(True)]} present but "
                                    f"{label_dirs[present.index(False)]} not found: the labels need both")
        self._has_labels = all(present)
        kinds = ("depth", "class", "instance") if self._has_labels else ("depth",)
        for kind in kinds:
            folder = self.root / _KINDS[kind][0]
            if not folder.is_dir():
                raise FileNotFoundError(f"SemanticNeRFDataset: folder {folder} not found")
            prefix = _KINDS[kind][1]
            pattern = re.compile(rf"^{prefix}(\d+)\.png$")
            have = {int(m.group(1)) for p in folder.iterdir() if (m := pattern.match(p.name))}
            missing = [n for n in self._ids if n not in have]
            if missing:
                raise FileNotFoundError(f"SemanticNeRFDataset: {self._path(kind, missing[0])} not found for "
                                        f"{rgb_dir / f'rgb_{missing[0]}.png'} ({len(missing)} of {len(self._ids)} frames "
                                        f"lack one)")
            extra = sorted(have - set(self._ids))
            if extra:
                raise FileNotFoundError(f"SemanticNeRFDataset: colour image {rgb_dir / f'rgb_{extra[0]}.png'} not found "
                                        f"for {self._path(kind, extra[0])} ({len(have)} {kind} images, {len(self._ids)} "
                                        "colour)")
        traj = self.root / TRAJ_NAME
        self._poses: np.ndarray | None = None
        if traj.is_file():
            self._poses = read_traj_txt(traj)
            if self._ids and self._ids[-1] >= len(self._poses):
                raise ValueError(f"{traj}: has {len(self._poses)} poses but {rgb_dir / f'rgb_{self._ids[-1]}.png'} needs "
                                 f"pose {self._ids[-1]} (line {self._ids[-1] + 1})")
        layout = None
        if self._ids:
            layout = semantic_nerf_intrinsics(*image_size(rgb_dir / f"rgb_{self._ids[0]}.png", "colour"))
        native = self._set_camera(layout, SEMANTIC_NERF_DEPTH_SCALE, (0.0,) * 5,
                                  f"the 90-degree pinhole of Semantic-NeRF's Replica renders ({rgb_dir})")
        self._labels: SceneLabels | None = None
        self._setup(len(self._ids), native)

    def _path(self, kind: str, n: int) -> Path:
        folder, prefix = _KINDS[kind]
        return self.root / folder / f"{prefix}{n}.png"

    # --------------------------------------------------------------- labels
    @property
    def has_instances(self) -> bool:
        """True when the sequence carries instance and class label images."""
        return self._has_labels

    @property
    def labels(self) -> SceneLabels | None:
        """Instance id -> class (majority over the selected frames) and class names; None without labels."""
        if self._has_labels and self._labels is None:
            self._labels = self._scan_labels()
        return self._labels

    def _label_images(self, n: int, shape: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        inst_path, cls_path = self._path("instance", n), self._path("class", n)
        inst, cls = read_single_channel(inst_path, "instance"), read_single_channel(cls_path, "class")
        if inst.shape != cls.shape:
            raise ValueError(f"{inst_path} is {inst.shape[1]}x{inst.shape[0]} but {cls_path} is {cls.shape[1]}x{cls.shape[0]}")
        if shape is not None and inst.shape != shape:
            raise ValueError(f"{inst_path}: label image is {inst.shape[1]}x{inst.shape[0]}, the depth "
                             f"{self._path('depth', n)} is {shape[1]}x{shape[0]}")
        return inst, cls

    def _scan_labels(self) -> SceneLabels:
        votes: Counter[tuple[int, int]] = Counter()
        for position in self._positions:
            inst, cls = self._label_images(self._ids[position])
            has = inst > 0
            keys, counts = np.unique(inst[has].astype(np.int64) * 65536 + cls[has], return_counts=True)
            votes.update({(int(k) >> 16, int(k) & 0xFFFF): int(c) for k, c in zip(keys, counts)})
        best: dict[int, tuple[int, int]] = {}  # instance -> (pixels, class)
        for (i, c), n in sorted(votes.items()):
            if n > best.get(i, (0, -1))[0]:
                best[i] = (n, c)
        names = self._class_names()
        labels = SceneLabels()
        for i, (_, c) in sorted(best.items()):
            name = names.get(c, "void" if c == 0 else f"class_{c}")
            labels.instance_classes[i], labels.instance_class_ids[i] = name, c
            labels.class_names[c] = name
        for c, name in names.items():
            labels.class_names.setdefault(c, name)
        return labels

    def _class_names(self) -> dict[int, str]:
        for path in (self.root / CLASS_INFO_NAME, self.root.parent / CLASS_INFO_NAME):
            if path.is_file():
                return read_class_info(path)
        return {}

    # --------------------------------------------------------------- frames
    def _read(self, position: int) -> RawFrame:
        n = self._ids[position]
        rgb_path, depth_path = self.root / "rgb" / f"rgb_{n}.png", self._path("depth", n)
        raw = RawFrame(read_color(rgb_path), read_depth(depth_path, self.depth_scale), rgb_path, depth_path)
        if self._has_labels:
            inst, _ = self._label_images(n, raw.depth.shape)
            raw.instance_ids = inst.astype(np.int32)
            raw.instance_classes = dict(self.labels.instance_classes)  # the whole table: ids are sequence-wide
        return raw

    def _pose(self, position: int) -> np.ndarray | None:
        return None if self._poses is None else self._poses[self._ids[position]]

    def _timestamp(self, position: int) -> float:
        return self._ids[position] / self.fps
