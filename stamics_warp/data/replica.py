"""Replica in the NICE-SLAM / SplaTAM layout (also what the generated scenes write).

Layout::

    <scene>/results/frame%06d.jpg      colour (frame%06d.png also accepted)
    <scene>/results/depth%06d.png      uint16 depth, ``depth_scale`` units per metre (6553.5)
    <scene>/traj.txt                   one row-major 4x4 camera-to-world per line (frame order)
    <scene>/../cam_params.json         {"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}}
    <scene>/results/instance%06d.png   optional uint16 instance ids (generated scenes)
    <scene>/labels.json                optional instance id -> class table (generated scenes)

``cam_params.json`` is looked up in the scene folder first, then beside it (its parent). The
traj.txt matrices are used as-is as OpenCV camera-to-world (x right, y down, z forward), as
SplaTAM does; NICE-SLAM instead flips the y and z axes after loading.
"""
from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from stamics_warp.camera import Intrinsics
from stamics_warp.data.base import IntrinsicsArg, LoadOptions, RawFrame, RGBDDataset, check_finite_positive, read_color, \
    read_depth, read_uint16
from stamics_warp.data.labels import SceneLabels
from stamics_warp.data.trajectory import read_traj_txt

REPLICA_DEPTH_SCALE = 6553.5
CAM_PARAMS_NAME = "cam_params.json"
LABELS_NAME = "labels.json"
_FRAME_RE = re.compile(r"^frame(\d+)\.(jpg|jpeg|png)$")
_DEPTH_RE = re.compile(r"^depth(\d+)\.png$")
_INSTANCE_RE = re.compile(r"^instance(\d+)\.png$")


def read_cam_params(path: str | Path) -> tuple[Intrinsics, float | None]:
    """Read a Replica ``cam_params.json``.

    Returns:
        (intrinsics, depth scale or None when the file has no "scale").
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} line {exc.lineno}: invalid JSON ({exc.msg})") from None
    cam = data.get("camera", data) if isinstance(data, dict) else None
    if not isinstance(cam, dict):
        raise ValueError(f"{path}: expected a JSON object with a 'camera' entry")
    missing = [k for k in ("w", "h", "fx", "fy", "cx", "cy") if k not in cam]
    if missing:
        raise ValueError(f"{path}: camera entry lacks {missing}")
    try:
        intr = Intrinsics(float(cam["fx"]), float(cam["fy"]), float(cam["cx"]), float(cam["cy"]), int(cam["w"]), int(cam["h"]))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: bad camera parameters ({exc})") from None
    scale = cam.get("scale")
    return intr, None if scale is None else check_finite_positive(float(scale), f"{path}: camera 'scale'")


def write_cam_params(path: str | Path, intrinsics: Intrinsics, depth_scale: float) -> None:
    """Write ``cam_params.json`` in the Replica form."""
    i = intrinsics
    cam = {"w": i.width, "h": i.height, "fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy, "scale": depth_scale}
    Path(path).write_text(json.dumps({"camera": cam}, indent=4) + "\n")


class ReplicaDataset(RGBDDataset):
    """A Replica-layout sequence (real Replica renders or a generated scene).

    Args:
        root: the scene folder (holding results/ and traj.txt).
        options: slicing, resizing and the depth window.
        intrinsics: [fx, fy, cx, cy] or an :class:`Intrinsics`; None reads cam_params.json (scene
            folder, then its parent), which is optional when intrinsics are given.
        depth_scale: depth units per metre; None takes cam_params.json's "scale", else 6553.5.
        distortion, undistort: see :class:`RGBDDataset` (Replica renders are pinhole: none).
        fps: frame rate used for timestamps (Replica has none).
    """

    def __init__(
        self,
        root: str | Path,
        options: LoadOptions | None = None,
        intrinsics: IntrinsicsArg = None,
        depth_scale: float | None = None,
        fps: float = 30.0,
        distortion: Sequence[float] | None = None,
        undistort: bool = False,
    ) -> None:
        super().__init__(root, options, intrinsics=intrinsics, depth_scale=depth_scale, distortion=distortion,
                         undistort=undistort)
        self.fps = check_finite_positive(fps, "fps")
        results = self.root / "results"
        if not results.is_dir():
            raise FileNotFoundError(f"ReplicaDataset: folder {results} not found (expected results/frame%06d.jpg ...)")
        colour: dict[int, Path] = {}
        depth: set[int] = set()
        instance: set[int] = set()
        for entry in results.iterdir():
            if m := _FRAME_RE.match(entry.name):
                colour[int(m.group(1))] = entry
            elif m := _DEPTH_RE.match(entry.name):
                depth.add(int(m.group(1)))
            elif m := _INSTANCE_RE.match(entry.name):
                instance.add(int(m.group(1)))
        self._frame_ids = sorted(colour)
        self._colour = colour
        for fid in self._frame_ids:
            if fid not in depth:
                raise FileNotFoundError(f"ReplicaDataset: depth image {results / f'depth{fid:06d}.png'} not found for {colour[fid]}")

        candidates = [self.root / CAM_PARAMS_NAME, self.root.parent / CAM_PARAMS_NAME]
        found = next((c for c in candidates if c.is_file()), None)
        layout, scale_from_file = read_cam_params(found) if found is not None else (None, None)
        first = colour[self._frame_ids[0]] if self._frame_ids else None
        native = self._set_camera(layout, scale_from_file if scale_from_file is not None else REPLICA_DEPTH_SCALE,
                                  (0.0,) * 5,  # renders of a pinhole camera
                                  str(found) if found is not None else f"{CAM_PARAMS_NAME} at {candidates[0]} or {candidates[1]}",
                                  size_from=first)

        traj_path = self.root / "traj.txt"
        self._poses: np.ndarray | None = None
        if traj_path.is_file():
            self._poses = read_traj_txt(traj_path)
            if self._frame_ids and self._frame_ids[-1] >= len(self._poses):
                raise ValueError(
                    f"{traj_path}: has {len(self._poses)} poses but {colour[self._frame_ids[-1]]} needs pose "
                    f"{self._frame_ids[-1]} (line {self._frame_ids[-1] + 1})"
                )

        self.labels: SceneLabels | None = None
        labels_path = self.root / LABELS_NAME
        if labels_path.is_file():
            self.labels = SceneLabels.load(labels_path)
            for fid in self._frame_ids:
                if fid not in instance:
                    raise FileNotFoundError(
                        f"ReplicaDataset: {labels_path} present but {results / f'instance{fid:06d}.png'} not found"
                    )
        self._setup(len(self._frame_ids), native)

    @property
    def has_instances(self) -> bool:
        """True when the scene carries instance-id images and a labels table."""
        return self.labels is not None

    def _read(self, position: int) -> RawFrame:
        fid = self._frame_ids[position]
        rgb_path = self._colour[fid]
        depth_path = self.root / "results" / f"depth{fid:06d}.png"
        raw = RawFrame(read_color(rgb_path), read_depth(depth_path, self.depth_scale), rgb_path, depth_path)
        if self.labels is not None:
            inst_path = self.root / "results" / f"instance{fid:06d}.png"
            inst = read_uint16(inst_path, "instance")
            if inst.shape != raw.depth.shape:
                raise ValueError(f"{inst_path}: instance image is {inst.shape[1]}x{inst.shape[0]}, depth {depth_path} is "
                                 f"{raw.depth.shape[1]}x{raw.depth.shape[0]}")
            raw.instance_ids = inst.astype(np.int32)
            unknown = [int(v) for v in np.unique(inst) if v != 0 and int(v) not in self.labels.instance_classes]
            if unknown:
                raise ValueError(f"{inst_path}: instance ids {unknown[:5]} are not in {self.root / LABELS_NAME}")
            raw.instance_classes = dict(self.labels.instance_classes)  # the whole table: ids are sequence-wide
        return raw

    def _pose(self, position: int) -> np.ndarray | None:
        return None if self._poses is None else self._poses[self._frame_ids[position]]

    def _timestamp(self, position: int) -> float:
        return self._frame_ids[position] / self.fps
