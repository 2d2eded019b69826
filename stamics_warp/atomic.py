"""Atomic file writes: the one way every output of stamics-warp reaches the disk.

A file is written to a temporary name in its own folder, flushed to the disk (``fsync``) and
then renamed over the target (``os.replace``, atomic on POSIX and Windows within one file
system). A full disk, an exception or an interruption while writing therefore leaves the
previous file as it was (or no file), never a truncated one, and the temporary file is removed.
Only a hard kill (SIGKILL, power loss) can leave a temporary file behind; its name,
``.<target name>.<pid>-<hex>.tmp<suffix>``, is recognised by :func:`temporary_target`, so the
run-folder rules (``stamics_warp.run_folder``) treat it as the run's own.

    >>> from stamics_warp.atomic import atomic_path, write_text
    >>> write_text(out / "metrics.json", json.dumps(metrics))
    >>> with atomic_path(out / "map.usdc") as tmp:   # for writers that take a path
    ...     layer.Export(str(tmp))
"""
from __future__ import annotations

import os
import re
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

_TEMPORARY = re.compile(r"^\.(?P<target>.+)\.\d+-[0-9a-f]{8}\.tmp(\.[^.]*)?$")


def temporary_name(path: Path) -> Path:
    """A fresh temporary path beside ``path`` that keeps its suffix (writers such as OpenUSD and
    OpenCV choose the format from it)."""
    return path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp{path.suffix}")


def temporary_target(name: str) -> str | None:
    """The file name a leftover temporary file (:func:`temporary_name`) was written for, else None."""
    m = _TEMPORARY.match(name)
    return m.group("target") if m else None


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)  # the data is on the disk before the rename makes it visible
    finally:
        os.close(fd)


def _fsync_folder(folder: Path) -> None:
    """Make the rename itself durable; best effort (some file systems cannot open folders)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path to write ``path``'s new content to; it replaces ``path`` on success.

    Args:
        path: the file to (re)write; its folder must exist.
    Yields:
        The temporary path (same folder, same suffix). Write the whole file there.
    Raises:
        Whatever the writer raised (the temporary file is removed and ``path`` is untouched),
        or OSError from flushing or renaming.
    """
    path = Path(path)
    tmp = temporary_name(path)
    try:
        yield tmp
        if not tmp.is_file():
            raise OSError(f"{path}: the writer produced no file")
        _fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:  # an interruption (KeyboardInterrupt) cleans up too
        tmp.unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)


def write_bytes(path: str | Path, data: bytes | memoryview) -> Path:
    """Atomically write ``data`` to ``path``. Returns: ``path`` as a Path."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
    return path


def write_text(path: str | Path, text: str) -> Path:
    """Atomically write UTF-8 ``text`` to ``path``. Returns: ``path`` as a Path."""
    return write_bytes(path, text.encode("utf-8"))


def write_image(path: str | Path, image: np.ndarray, params: list[int] | tuple[int, ...] = ()) -> Path:
    """Atomically write an image (format from the suffix, as ``cv2.imwrite``; BGR channel order).

    Args:
        path: ``.png``, ``.jpg``, ...
        image: [H, W] or [H, W, 3] array OpenCV can encode (uint8, or uint16 for PNG).
        params: ``cv2.imencode`` parameters.
    Returns:
        ``path`` as a Path.
    Raises:
        OSError: OpenCV cannot encode the image, or the file cannot be written.
    """
    import cv2

    path = Path(path)
    ok, buf = cv2.imencode(path.suffix, image, list(params))
    if not ok:
        raise OSError(f"{path}: cannot encode the image as {path.suffix}")
    return write_bytes(path, buf.data)
