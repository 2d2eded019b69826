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
    SEVEN_SCENES = "7scenes"
    SEMANTIC_NERF = "semantic_nerf"  # Replica with semantic labels, as Semantic-NeRF renders it
    FOLDER = "folder"  # a user's recording: color/, depth/, camera.yaml


def detect_kind(root: str | Path) -> DatasetKind:
    """Tell a folder's layout from the files in it.

    Raises:
        FileNotFoundError: the folder does not exist.
        ValueError: no known layout.
    """
    from stamics_warp.data.semantic_nerf import is_semantic_nerf
    from stamics_warp.data.sevenscenes import is_seven_scenes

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
    if is_semantic_nerf(root):
        return DatasetKind.SEMANTIC_NERF
    if is_seven_scenes(root):
        return DatasetKind.SEVEN_SCENES
    if (root / "color").is_dir() and (root / "depth").is_dir():
        return DatasetKind.FOLDER
    raise ValueError(f"{root}: not a Replica (results/), TUM (rgb.txt), ScanNet (color/, pose/), Semantic-NeRF "
                     "(rgb/, depth/, traj_w_c.txt), 7-Scenes (frame-N.color.png), plain folder (color/, depth/) or "
                     "generated scene folder")


def open_dataset(kind: DatasetKind | str | None, root: str | Path, options: LoadOptions | None = None,
                 **kwargs) -> RGBDDataset:
    """Open a sequence.

    Args:
        kind: the layout; None detects it (:func:`detect_kind`).
        root: the sequence folder. For GENERATED, a missing or incomplete folder is generated
            first (``spec=`` a :class:`~stamics_warp.data.generated.SceneSpec`, default the
            project's default scene).
        options: slicing, resizing and the depth window.
        **kwargs: passed to the loader: every loader takes ``intrinsics=``, ``depth_scale=``,
            ``distortion=`` and ``undistort=`` (:class:`RGBDDataset`); TUM also ``camera=``,
            ``max_dt=``.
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
    if kind is DatasetKind.SEVEN_SCENES:
        from stamics_warp.data.sevenscenes import SevenScenesDataset

        return SevenScenesDataset(root, options, **kwargs)
    if kind is DatasetKind.SEMANTIC_NERF:
        from stamics_warp.data.semantic_nerf import SemanticNeRFDataset

        return SemanticNeRFDataset(root, options, **kwargs)
    if kind is DatasetKind.FOLDER:
        from stamics_warp.data.folder import FolderDataset

        return FolderDataset(root, options, **kwargs)
    from stamics_warp.data.generated import ensure_default_scene
    from stamics_warp.data.replica import ReplicaDataset

    spec = kwargs.pop("spec", None)
    progress = kwargs.pop("progress", False)
    path = ensure_default_scene(root, spec, progress=progress) if spec is not None or not (Path(root) / "scene.json").is_file() \
        else Path(root)
    return ReplicaDataset(path, options, **kwargs)
