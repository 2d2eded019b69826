"""RGB-D datasets: one :class:`Frame` type, lazily loaded sequences and a generated scene.

    >>> from stamics_warp.data import DatasetKind, LoadOptions, open_dataset
    >>> ds = open_dataset(DatasetKind.REPLICA, "../shared/data/replica/room0", LoadOptions(stride=2))
    >>> frame = ds[0]            # Frame: rgb [H, W, 3], depth [H, W] metres, intrinsics, c2w

Every loader yields OpenCV-convention camera-to-world poses (x right, y down, z forward).
"""
from __future__ import annotations

from enum import Enum
from pathlib import Path

from stamics_warp.data.base import LoadOptions, RGBDDataset
from stamics_warp.data.frame import Frame

__all__ = ["DatasetKind", "Frame", "LoadOptions", "RGBDDataset", "detect_kind", "open_dataset"]


class DatasetKind(str, Enum):
    """Dataset layouts the loaders understand."""

    REPLICA = "replica"
    TUM = "tum"
    SCANNET = "scannet"
    GENERATED = "generated"


def detect_kind(root: str | Path) -> DatasetKind:
    """Tell a folder's layout from the files in it.

    Raises:
        FileNotFoundError: the folder does not exist.
        ValueError: no known layout.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset folder not found: {root}")
    if (root / "scene.json").is_file() and (root / "results").is_dir():
        return DatasetKind.GENERATED
    if (root / "results").is_dir():
        return DatasetKind.REPLICA
    if (root / "rgb.txt").is_file():
        return DatasetKind.TUM
    if (root / "color").is_dir() and (root / "pose").is_dir():
        return DatasetKind.SCANNET
    raise ValueError(f"{root}: not a Replica (results/), TUM (rgb.txt), ScanNet (color/, pose/) or generated scene folder")


def open_dataset(kind: DatasetKind | str | None, root: str | Path, options: LoadOptions | None = None,
                 **kwargs) -> RGBDDataset:
    """Open a sequence.

    Args:
        kind: the layout; None detects it (:func:`detect_kind`).
        root: the sequence folder. For GENERATED, a missing or incomplete folder is generated
            first (``spec=`` a :class:`~stamics_warp.data.generated.SceneSpec`, default the
            project's default scene).
        options: slicing and resizing.
        **kwargs: passed to the loader (e.g. ``camera=``/``undistort=`` for TUM).
    Returns:
        The dataset.
    """
    kind = detect_kind(root) if kind is None else DatasetKind(kind)
    if kind is DatasetKind.REPLICA:
        from stamics_warp.data.replica import ReplicaDataset

        return ReplicaDataset(root, options, **kwargs)
    if kind is DatasetKind.TUM:
        from stamics_warp.data.tum import TUMDataset

        return TUMDataset(root, options, **kwargs)
    if kind is DatasetKind.SCANNET:
        from stamics_warp.data.scannet import ScanNetDataset

        return ScanNetDataset(root, options, **kwargs)
    from stamics_warp.data.generated import ensure_default_scene
    from stamics_warp.data.replica import ReplicaDataset

    spec = kwargs.pop("spec", None)
    progress = kwargs.pop("progress", False)
    path = ensure_default_scene(root, spec, progress=progress) if spec is not None or not (Path(root) / "scene.json").is_file() \
        else Path(root)
    return ReplicaDataset(path, options, **kwargs)
