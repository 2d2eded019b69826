"""Optional network backends (segment-anything, sam2, open_clip), imported only when chosen."""
from __future__ import annotations

import importlib
from pathlib import Path
from types import ModuleType


def require(module: str, package: str, purpose: str) -> ModuleType:
    """Import an optional dependency or raise ImportError naming the pip package to install.

    Args:
        module: import name ("segment_anything").
        package: pip name ("segment-anything").
        purpose: what needs it, for the message.
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(
            f"{purpose} needs the optional package '{package}' (pip install {package}; it needs "
            f"torchvision, see docs/semantics.md), but importing '{module}' failed: {exc}"
        ) from exc


def require_file(path: str | Path | None, key: str, purpose: str) -> Path:
    """The checkpoint path a backend was configured with, or a clear error."""
    if path is None or str(path) == "":
        raise ValueError(f"{purpose} needs a checkpoint: set semantics.{key} (see docs/semantics.md for where to get one)")
    p = Path(path).expanduser()
    if not p.is_file():
        raise FileNotFoundError(f"{purpose}: checkpoint semantics.{key} = {p} does not exist")
    return p


def load_state_dict_file(path: Path, purpose: str) -> dict:
    """torch.load a checkpoint on the CPU; unwraps {'model': ...} / {'state_dict': ...} containers."""
    import torch

    try:
        obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt file, pickle of arbitrary objects, wrong format
        raise ValueError(f"{purpose}: cannot read checkpoint {path}: {exc}") from exc
    for key in ("model", "state_dict"):
        if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
            obj = obj[key]
    if not isinstance(obj, dict):
        raise ValueError(f"{purpose}: checkpoint {path} holds a {type(obj).__name__}, not a state dict")
    return obj


def load_strict(model, state: dict, path: Path, purpose: str) -> None:
    """load_state_dict with a message that names the file and the first mismatching keys."""
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shape = [k for k in own if k in state and tuple(own[k].shape) != tuple(state[k].shape)]
    if missing or unexpected or shape:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys (e.g. {missing[:3]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys (e.g. {unexpected[:3]})")
        if shape:
            k = shape[0]
            parts.append(f"{len(shape)} shape mismatches (e.g. {k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)})")
        raise ValueError(f"{purpose}: checkpoint {path} does not match the model: " + "; ".join(parts))
    model.load_state_dict(state, strict=True)
