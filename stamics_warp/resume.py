"""What a checkpoint must agree on with the run that continues (or evaluates) it.

A checkpoint records the identity of the data it was written from (:func:`data_identity`): the
dataset kind and folder name, the frame selection and image geometry, the generated scene's
parameters. Resuming, or evaluating, with other data would render the map at poses of other
frames (issue 19 measured PSNR 7.96 dB, passed with a warning on stdout only), so it is refused,
naming what differs (:func:`check_same_data`). The folder's name is compared, not its path, so
a moved or copied dataset still resumes. ``data.end`` and the number of frames are not part of
the identity: resuming with more frames is what resuming is for; with fewer than the checkpoint
holds, :func:`check_frames` refuses.
"""
from __future__ import annotations

from pathlib import Path

from stamics_warp.config import SLAMConfig, config_to_dict
from stamics_warp.data import DatasetKind, RGBDDataset

#: Checkpoint key of the data identity.
DATA_KEY = "data"
#: The generated scene's parameters (data.scene_*): they decide its frames.
_SCENE_KEYS = ("scene_seed", "scene_frames", "scene_width", "scene_height", "scene_noise")


def data_identity(cfg: SLAMConfig, ds: RGBDDataset | None = None) -> dict:
    """What identifies the frames a run reads (plain types, for a checkpoint).

    Args:
        cfg: the run's config (``data`` section; ``data.root`` the folder it reads).
        ds: the opened dataset; None gives what the config alone tells (checked before the
            dataset is opened: opening a generated scene of other parameters regenerates it).
    Returns:
        kind, folder name, start, stride, resize, crop_edge, undistort, for a generated scene its
        parameters, and with ``ds`` the intrinsics (after resize and crop).
    """
    d = cfg.data
    identity = {
        "kind": d.kind.value, "name": Path(d.root).resolve().name, "start": d.start, "stride": d.stride,
        "resize": list(d.resize) if d.resize else None, "crop_edge": d.crop_edge, "undistort": d.undistort,
    }
    if d.kind is DatasetKind.GENERATED:
        identity.update({k: getattr(d, k) for k in _SCENE_KEYS})
    if ds is not None:
        identity["intrinsics"] = ds.intrinsics.as_dict()
    return identity


def _describe(value) -> str:
    if isinstance(value, dict) and {"fx", "fy", "cx", "cy", "width", "height"} <= set(value):
        return (f"{value['width']}x{value['height']} fx={value['fx']:.6g} fy={value['fy']:.6g} "
                f"cx={value['cx']:.6g} cy={value['cy']:.6g}")
    return str(value)


def legacy_identity(payload: dict) -> dict:
    """The identity a checkpoint written before identities were recorded still tells: its
    dataset kind (from its config) and intrinsics."""
    legacy = {}
    kind = (payload.get("config") or {}).get("data", {}).get("kind")
    if kind is not None:
        legacy["kind"] = kind
    if isinstance(payload.get("intrinsics"), dict):
        legacy["intrinsics"] = payload["intrinsics"]
    return legacy


def check_same_data(checkpoint: Path, recorded: dict, current: dict, what: str = "resume") -> None:
    """Refuse a checkpoint written for other data than the run reads.

    Args:
        checkpoint: the checkpoint file (named in the message).
        recorded: its data identity (:func:`data_identity`, or :func:`legacy_identity`).
        current: the identity of the data given now.
        what: "resume" or "evaluate", for the message.
    Raises:
        ValueError: one line naming each differing key, checkpoint's value first.
    """
    differ = [k for k in recorded if k in current and recorded[k] != current[k]]
    if not differ:
        return
    parts = "; ".join(f"{k} {_describe(recorded[k])} (checkpoint) vs {_describe(current[k])} (given)" for k in differ)
    advice = ("give the data and config it was written with (--data, --cfg, --set), or start a new run "
              "(--overwrite)") if what == "resume" else "give the data it was written with (--data)"
    raise ValueError(f"{checkpoint}: written for other data than this {what} reads: {parts}; {advice}")


def check_frames(checkpoint: Path, done: int, n_frames: int, available: int, max_frames: int | None) -> None:
    """Refuse to resume a checkpoint that holds more frames than the run would process.

    Args:
        checkpoint: the checkpoint file.
        done: frames it holds.
        n_frames: frames the run would process (the sequence's, at most ``max_frames``).
        available: frames of the sequence.
        max_frames: ``--frames``, or None.
    Raises:
        ValueError: one line with the checkpoint, its frame count and what to do.
    """
    if done <= n_frames:
        return
    if max_frames is not None and max_frames < done <= available:
        raise ValueError(f"{checkpoint} already holds {done} processed frames, more than --frames {max_frames}: "
                         f"resume with --frames {done} or more (or without --frames), or start a new run (--overwrite)")
    raise ValueError(f"{checkpoint} holds {done} processed frames but the sequence has only {available} "
                     f"(data.start/end/stride select them): resume with the selection it was written with, or "
                     "start a new run (--overwrite)")


def config_changes(saved: dict, cfg: SLAMConfig) -> list[str]:
    """``section.key: old -> new`` for every key outside ``data`` that differs from the saved config."""
    changes: list[str] = []

    def walk(a, b, prefix: str) -> None:
        for key in sorted(set(a) | set(b)):
            name = f"{prefix}{key}"
            va, vb = a.get(key), b.get(key)
            if isinstance(va, dict) and isinstance(vb, dict):
                walk(va, vb, name + ".")
            elif va != vb:
                changes.append(f"{name}: {va!r} -> {vb!r}")

    current = config_to_dict(cfg)
    walk({k: v for k, v in saved.items() if k != "data"}, {k: v for k, v in current.items() if k != "data"}, "")
    return changes
