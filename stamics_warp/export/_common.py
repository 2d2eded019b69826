"""Pieces shared by the USD and PLY writers: format enums, output-path checks, map checks."""
from __future__ import annotations

import os
from enum import Enum
from pathlib import Path

import numpy as np

from stamics_warp.gaussians import GaussianMap

#: Zeroth-order real spherical-harmonic basis value, 1 / (2 sqrt(pi)); 3DGS stores colour as
#: ``c = 0.5 + SH_C0 * f_dc``.
SH_C0 = 0.28209479177387814

_INT32 = np.iinfo(np.int32)


class ExportFormat(str, Enum):
    """What to write.

    ``USD`` is the binary crate encoding (``.usd`` / ``.usdc``), ``USDA`` the text encoding
    (``.usda``, or ``.usd`` written as text), ``PLY`` the 3D Gaussian Splatting PLY layout.
    """

    USD = "usd"
    USDA = "usda"
    PLY = "ply"

    @staticmethod
    def from_path(path: str | Path) -> "ExportFormat":
        """The format a file name implies: ``.usda`` -> USDA, ``.ply`` -> PLY, ``.usd``/``.usdc`` -> USD.

        Raises:
            ValueError: for any other suffix.
        """
        suffix = Path(path).suffix.lower()
        if suffix == ".usda":
            return ExportFormat.USDA
        if suffix in (".usd", ".usdc"):
            return ExportFormat.USD
        if suffix == ".ply":
            return ExportFormat.PLY
        raise ValueError(f"{path}: cannot tell the export format from suffix {suffix!r} (use .usd, .usdc, .usda or .ply)")

    @property
    def default_suffix(self) -> str:
        return {ExportFormat.USD: ".usdc", ExportFormat.USDA: ".usda", ExportFormat.PLY: ".ply"}[self]


class UpAxis(str, Enum):
    """Stage up axis (``UsdGeom.Tokens.y`` / ``.z``)."""

    Y = "Y"
    Z = "Z"


def prepare_output_path(path: str | Path, suffixes: tuple[str, ...]) -> Path:
    """Check that ``path`` can be written before any work is done; create its folder if needed.

    Args:
        path: the file to write.
        suffixes: accepted lower-case suffixes, e.g. ``(".ply",)``.
    Returns:
        ``path`` as an absolute Path.
    Raises:
        ValueError: wrong suffix.
        IsADirectoryError: ``path`` is an existing folder.
        NotADirectoryError / PermissionError: the folder cannot be created or written.
    """
    path = Path(path).expanduser().absolute()
    if path.suffix.lower() not in suffixes:
        raise ValueError(f"{path}: output suffix must be one of {list(suffixes)}")
    if path.is_dir():
        raise IsADirectoryError(f"{path}: output path is a folder, expected a file name")
    parent = path.parent
    for ancestor in (parent, *parent.parents):
        if ancestor.exists():
            if not ancestor.is_dir():
                raise NotADirectoryError(f"{path}: cannot write there, {ancestor} is a file, not a folder")
            break
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PermissionError(f"{path}: cannot create output folder {parent} ({exc.strerror})") from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise PermissionError(f"{path}: output folder {parent} is not writable")
    if path.exists() and not os.access(path, os.W_OK):
        raise PermissionError(f"{path}: existing file is not writable")
    return path


def map_arrays(gmap: GaussianMap, what: str = "export") -> dict[str, np.ndarray]:
    """``gmap.numpy()`` after the checks every writer needs.

    Returns:
        The dict of :meth:`GaussianMap.numpy` plus ``log_radii`` [N] and ``opacity_logits`` [N]
        (float32, the stored parameters, so PLY round trips are exact).
    Raises:
        ValueError: empty map, non-finite values, or ids outside int32.
    """
    n = len(gmap)
    if n == 0:
        raise ValueError(f"cannot {what} an empty Gaussian map (0 Gaussians)")
    arrays = gmap.numpy()
    arrays["log_radii"] = gmap.log_radii.detach().cpu().numpy().astype(np.float32)
    arrays["opacity_logits"] = gmap.opacity_logits.detach().cpu().numpy().astype(np.float32)
    for name in ("means", "log_radii", "opacity_logits", "colors", "features"):
        bad = int(np.count_nonzero(~np.isfinite(arrays[name]).reshape(n, -1).all(axis=1))) if arrays[name].size else 0
        if bad:
            raise ValueError(f"cannot {what} the Gaussian map: {bad} of {n} Gaussians have non-finite {name}")
    for name in ("instance_ids", "class_ids"):
        ids = arrays[name]
        if ids.min() < _INT32.min or ids.max() > _INT32.max:
            raise ValueError(f"cannot {what} the Gaussian map: {name} exceed the int32 range")
    return arrays
