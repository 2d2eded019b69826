"""One entry point for every export format, used by scripts/export_usd.py and reconstruct."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from stamics_warp.camera import Intrinsics
from stamics_warp.export._common import ExportFormat, UpAxis
from stamics_warp.export.ply import PlyOptions, export_ply
from stamics_warp.export.usd import UsdLayoutOptions, export_usd
from stamics_warp.gaussians import GaussianMap
from stamics_warp.gravity import UpDirection, upright_transform


def export_scene(
    gmap: GaussianMap,
    path: str | Path,
    fmt: ExportFormat | str | None = None,
    *,
    poses_c2w: np.ndarray | torch.Tensor | None = None,
    intrinsics: Intrinsics | None = None,
    instance_names: dict[int, str] | None = None,
    meters_per_unit: float = 1.0,
    up_axis: UpAxis | str = UpAxis.Y,
    fps: float = 30.0,
    up: UpDirection | None = None,
    usd_options: UsdLayoutOptions = UsdLayoutOptions(),
    ply_options: PlyOptions = PlyOptions(),
) -> Path:
    """Write ``gmap`` to ``path`` in ``fmt``.

    Args:
        gmap: the map.
        path: output file.
        fmt: format; None: from the suffix (``.usda`` text USD, ``.usd``/``.usdc`` binary, ``.ply``).
            ``USDA`` with a ``.usd`` suffix writes text into a ``.usd`` file.
        poses_c2w: [T, 4, 4] camera-to-world for the USD camera (PLY: only its first pose, for ``up``).
        intrinsics: camera intrinsics (USD only; needed with ``poses_c2w``).
        instance_names: instance id -> name (USD only).
        meters_per_unit, up_axis, fps, usd_options: as :func:`export_usd`.
        up: the up direction in the map's frame (:func:`stamics_warp.gravity.export_up`): the export
            is levelled so that it points along ``up_axis``, the first camera's heading kept
            (:func:`stamics_warp.gravity.upright_transform`). USD authors the rotation on /World
            (the data keeps the SLAM frame); PLY, which has no transform, writes levelled
            positions and records the rotation in its header. None: the SLAM frame as it is.
        ply_options: as :func:`export_ply`.
    Returns:
        The absolute path written.
    Raises:
        ValueError: format and suffix disagree, ``up`` with a root or PLY transform of its own,
            or as the writers.
    """
    implied = ExportFormat.from_path(path)
    fmt = implied if fmt is None else ExportFormat(fmt)
    if (fmt is ExportFormat.PLY) != (implied is ExportFormat.PLY) or (fmt is ExportFormat.USD and implied is ExportFormat.USDA):
        raise ValueError(f"{path}: format {fmt.value!r} does not match the file suffix")
    up_axis = UpAxis(up_axis.upper() if isinstance(up_axis, str) else up_axis)
    if up is not None:
        if usd_options.root_transform is not None or ply_options.transform is not None:
            raise ValueError("export_scene: give either up or a root/PLY transform, not both")
        first = None
        if poses_c2w is not None and len(poses_c2w):
            first = poses_c2w[0].detach().cpu().double().numpy() if isinstance(poses_c2w, torch.Tensor) else poses_c2w[0]
        level = upright_transform(up, first, up_axis.value)
        usd_options = dataclasses.replace(usd_options, root_transform=level, up_source=up.source.value)
        ply_options = dataclasses.replace(ply_options, transform=level, up_source=up.source.value)
    if fmt is ExportFormat.PLY:
        return export_ply(gmap, path, ply_options)
    return export_usd(
        gmap, path, trajectory_c2w=poses_c2w, intrinsics=intrinsics, instance_names=instance_names,
        ascii=(fmt is ExportFormat.USDA), meters_per_unit=meters_per_unit, up_axis=up_axis, fps=fps,
        options=usd_options,
    )
