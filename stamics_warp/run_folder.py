"""A run's output folder: the names a run writes there, and the rule for running into one again.

The rule (checked before any work starts, so a refused run changes nothing):

- a missing or empty folder: a new run;
- ``resume``: continue the run in it from its checkpoint (nothing is removed);
- ``overwrite``: remove the previous run's own files (the names below, and nothing else), then
  a new run; a folder that holds anything else is refused, so a user's file is never deleted;
- otherwise a folder that is not empty is refused, naming what is in it: rerunning into a
  finished folder would leave a config.yaml that no longer matches its metrics and checkpoint,
  or stale pictures beside new ones.
"""
from __future__ import annotations

import re
import shutil
from contextlib import contextmanager
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

from stamics_warp.atomic import temporary_target

CHECKPOINT_NAME = "checkpoint.pt"
CONFIG_NAME = "config.yaml"
METRICS_NAME = "metrics.json"
TRAJ_EST_NAME = "traj_est.txt"
TRAJ_GT_NAME = "traj_gt.txt"
TRAJECTORY_PICTURE = "trajectory.png"
SEMANTICS_STRIP = "semantics_strip.png"
MAP_USD_NAME = "map.usdc"
MAP_PLY_NAME = "map.ply"
#: scripts/export_usd.py's default output beside its input: ``scene.<usdc|usda|ply>``.
EXPORT_STEM = "scene"
RENDERS_DIR = "renders"
#: The frames' final instance targets (S_updated) of a run with semantics, and their merges.
TARGETS_DIR = "semantics"
ALIASES_NAME = "aliases.json"
#: The run's instance table (names, confidences, candidate words, Gaussian counts), in TARGETS_DIR.
INSTANCES_NAME = "instances.json"
#: scripts/query.py's answers: one subfolder per query, holding QUERY_FILES.
QUERIES_DIR = "queries"
QUERY_FILES = frozenset({"render.png", "matches.usdc", "matches.ply", "matches.json"})
#: Probe file of the writability check (removed at once; listed in case a kill left it).
WRITE_PROBE = ".write_test"

RENDER_GLOB = "frame[0-9][0-9][0-9][0-9][0-9][0-9].png"

_RUN_FILES = frozenset({
    CHECKPOINT_NAME, CONFIG_NAME, METRICS_NAME, TRAJ_EST_NAME, TRAJ_GT_NAME, TRAJECTORY_PICTURE, SEMANTICS_STRIP,
    MAP_USD_NAME, MAP_PLY_NAME, WRITE_PROBE, "checkpoint.tmp",  # earlier versions' temporary checkpoint
    *(f"{EXPORT_STEM}{suffix}" for suffix in (".usd", ".usdc", ".usda", ".ply")),
})
#: What each of the run's subfolders may hold.
_RUN_FOLDERS = {
    RENDERS_DIR: re.compile(r"^frame\d{6}\.png$"),
    TARGETS_DIR: re.compile(rf"^(instance\d{{6}}\.png|{re.escape(ALIASES_NAME)}|{re.escape(INSTANCES_NAME)})$"),
}


def render_name(frame: int) -> str:
    """File name of frame ``frame``'s comparison picture in ``renders/``."""
    return f"frame{frame:06d}.png"


class RunFolderError(ValueError):
    """The output folder cannot be used as asked (a user error: one line, exit code 2)."""


class RunFolderMode(str, Enum):
    """What a run does with its output folder."""

    NEW = "new"  # missing or empty
    RESUME = "resume"  # continue from its checkpoint
    OVERWRITE = "overwrite"  # clear the previous run's files first


@dataclass(frozen=True)
class RunFolderPlan:
    """The checked plan for an output folder (:func:`check_run_folder`).

    Attributes:
        folder: the output folder.
        mode: what the run does with it.
        remove: the previous run's entries that :meth:`apply` removes (OVERWRITE only).
    """

    folder: Path
    mode: RunFolderMode
    remove: tuple[Path, ...] = field(default=())

    def apply(self) -> None:
        """Remove the previous run's files (OVERWRITE); nothing otherwise."""
        for entry in self.remove:
            if entry.is_dir():
                shutil.rmtree(entry)
            else:
                entry.unlink(missing_ok=True)


def _is_run_file(name: str, allowed) -> bool:
    target = temporary_target(name)
    return allowed(name) or (target is not None and allowed(target))


def _foreign_entries(folder: Path) -> list[str]:
    """Entries of ``folder`` that are no run's (``sub/name`` for those inside a run subfolder)."""
    foreign = []
    for entry in sorted(folder.iterdir()):
        pattern = _RUN_FOLDERS.get(entry.name)
        if entry.name == QUERIES_DIR and entry.is_dir() and not entry.is_symlink():
            for answer in sorted(entry.iterdir()):
                if not answer.is_dir() or answer.is_symlink():
                    foreign.append(f"{entry.name}/{answer.name}")
                    continue
                foreign += [f"{entry.name}/{answer.name}/{e.name}" for e in sorted(answer.iterdir())
                            if not (e.is_file() and _is_run_file(e.name, QUERY_FILES.__contains__))]
        elif pattern is not None and entry.is_dir() and not entry.is_symlink():
            foreign += [f"{entry.name}/{e.name}" for e in sorted(entry.iterdir())
                        if not (e.is_file() and _is_run_file(e.name, pattern.match))]
        elif not (entry.is_file() and _is_run_file(entry.name, _RUN_FILES.__contains__)):
            foreign.append(entry.name + ("/" if entry.is_dir() else ""))
    return foreign


def _listing(names: list[str], limit: int = 6) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f", ... ({len(names)} in all)" if len(names) > limit else "")


def check_run_folder(folder: str | Path, *, resume: bool = False, overwrite: bool = False) -> RunFolderPlan:
    """Decide what a run does with ``folder``, before it does anything (see the module docstring).

    Args:
        folder: the run's output folder.
        resume: continue the run in it (``--resume``).
        overwrite: replace the run in it (``--overwrite``).
    Returns:
        The plan; :meth:`RunFolderPlan.apply` carries it out once every other check has passed.
    Raises:
        RunFolderError: both flags, the folder is a file, or a folder that is not empty without
            a flag, or one holding files that are not a run's with ``overwrite``.
    """
    folder = Path(folder)
    if resume and overwrite:
        raise RunFolderError("--resume and --overwrite contradict each other: --resume continues the run in the "
                             "output folder, --overwrite replaces it")
    if folder.exists() and not folder.is_dir():
        raise RunFolderError(f"output folder {folder} is a file")
    entries = sorted(folder.iterdir()) if folder.is_dir() else []
    if resume:
        return RunFolderPlan(folder, RunFolderMode.RESUME)
    if not entries:
        return RunFolderPlan(folder, RunFolderMode.NEW)
    foreign = _foreign_entries(folder)
    if overwrite:
        if foreign:
            raise RunFolderError(f"output folder {folder} holds files that no run wrote ({_listing(foreign)}): "
                                 "--overwrite removes only a run's own files; move them or choose another --out")
        return RunFolderPlan(folder, RunFolderMode.OVERWRITE, tuple(entries))
    names = [e.name + ("/" if e.is_dir() else "") for e in entries]
    if len(foreign) == len(entries):
        raise RunFolderError(f"output folder {folder} is not empty and holds no run ({_listing(names)}): "
                             "choose a new or empty --out")
    raise RunFolderError(f"output folder {folder} already holds a run ({_listing(names)}): --resume continues it, "
                         "--overwrite replaces it, or choose another --out")


@contextmanager
def sigterm_as_interrupt():
    """Within the block, SIGTERM (a batch job's time limit, ``kill``) stops the run as Ctrl-C does:
    a KeyboardInterrupt the command reports with interrupted_message, instead of a silent exit.
    The previous handler comes back after; outside the main thread it is left alone."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def interrupted_message(out: str | Path) -> str:
    """The line a command prints when its run is stopped (Ctrl-C, a job's time limit): what the
    folder keeps and how to go on. A run checkpoints every ``output.checkpoint_every`` frames,
    atomically, so the checkpoint there is whole: the frames after it are what is lost."""
    import torch

    ckpt = Path(out) / CHECKPOINT_NAME
    if not ckpt.is_file():
        return f"interrupted before the first checkpoint: {out} holds nothing to resume"
    try:
        frames = f"{int(torch.load(ckpt, weights_only=True, mmap=True)['frame_index'])} frames"
    except Exception:  # noqa: BLE001 - the message must not fail; --resume reports a bad checkpoint itself
        frames = "the frames of its last checkpoint"
    return f"interrupted: {ckpt} keeps {frames}; add --resume to the same command to continue from there"
