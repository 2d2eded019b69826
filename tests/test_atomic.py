"""Atomic writes: a failure while writing an output keeps the previous file and leaves no temporary."""
from __future__ import annotations

import errno
import json

import numpy as np
import pytest
import torch

import stamics_warp.atomic as atomic
from stamics_warp.atomic import atomic_path, temporary_name, temporary_target, write_image, write_text
from stamics_warp.camera import Intrinsics
from stamics_warp.eval.trajectory import read_tum, write_tum
from stamics_warp.export import export_ply, export_usd, read_ply
from stamics_warp.gaussians import GaussianMap


def small_map(n: int = 50, seed: int = 0) -> GaussianMap:
    g = torch.Generator().manual_seed(seed)
    return GaussianMap.from_points(torch.rand(n, 3, generator=g), torch.rand(n, 3, generator=g),
                                   torch.full((n,), 0.01), num_features=2, features=torch.rand(n, 2, generator=g))


def leftovers(folder) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if temporary_target(p.name) is not None)


def test_a_writer_failing_half_way_keeps_the_previous_file(tmp_path):
    path = tmp_path / "metrics.json"
    write_text(path, '{"good": 1}')
    with pytest.raises(OSError, match="disk full"):
        with atomic_path(path) as tmp:
            tmp.write_text('{"trunc')  # part of the new content is on the disk
            raise OSError(errno.ENOSPC, "disk full")
    assert path.read_text() == '{"good": 1}'
    assert leftovers(tmp_path) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]
    with pytest.raises(KeyboardInterrupt):  # an interruption cleans up too
        with atomic_path(path) as tmp:
            tmp.write_text("x")
            raise KeyboardInterrupt
    assert path.read_text() == '{"good": 1}' and leftovers(tmp_path) == []
    with pytest.raises(OSError, match="produced no file"):
        with atomic_path(path):
            pass
    write_text(path, '{"new": 2}')
    assert json.loads(path.read_text()) == {"new": 2} and leftovers(tmp_path) == []


def test_temporary_names_keep_the_suffix_and_are_recognised(tmp_path):
    tmp = temporary_name(tmp_path / "map.usdc")
    assert tmp.parent == tmp_path and tmp.suffix == ".usdc" and tmp.name.startswith(".map.usdc.")
    assert temporary_target(tmp.name) == "map.usdc"
    assert temporary_target("map.usdc") is None and temporary_target(".hidden") is None


def _full_disk(monkeypatch):
    """The disk fills while the data is flushed: every atomic write fails at its fsync."""
    def fsync(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(atomic.os, "fsync", fsync)


K = Intrinsics(50.0, 50.0, 15.5, 11.5, 32, 24)


def _writers():
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [0.0, 0.1, 0.2]
    return {
        "map.ply": lambda p, seed: export_ply(small_map(seed=seed), p),
        "map.usdc": lambda p, seed: export_usd(small_map(seed=seed), p, trajectory_c2w=poses, intrinsics=K),
        "map.usda": lambda p, seed: export_usd(small_map(seed=seed), p),
        "traj_est.txt": lambda p, seed: write_tum(p, np.arange(3.0) + seed, poses),
        "trajectory.png": lambda p, seed: write_image(p, np.full((8, 8, 3), 40 * seed, np.uint8)),
        "map.pt": lambda p, seed: small_map(seed=seed).save(p),
    }


@pytest.mark.parametrize("name", list(_writers()))
def test_every_output_writer_keeps_the_good_file_on_a_full_disk(tmp_path, monkeypatch, name):
    if name.startswith("map.usd"):
        pytest.importorskip("pxr")
    write = _writers()[name]
    path = tmp_path / name
    write(path, 1)
    good = path.read_bytes()
    with monkeypatch.context() as m:
        _full_disk(m)
        with pytest.raises(OSError, match="No space left"):
            write(path, 2)
    assert path.read_bytes() == good, "the previous file was damaged"
    assert leftovers(tmp_path) == []
    write(path, 2)  # and with space again the new content replaces it
    assert path.read_bytes() != good and leftovers(tmp_path) == []
    if name == "map.ply":
        torch.testing.assert_close(read_ply(path).means, small_map(seed=2).means)
    if name == "traj_est.txt":
        np.testing.assert_allclose(read_tum(path)[0], np.arange(3.0) + 2)


def test_checkpoint_write_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    from stamics_warp.config import SLAMConfig
    from stamics_warp.slam import SLAMState, load_checkpoint, save_checkpoint

    class Sequence:  # what save_checkpoint reads of a dataset
        intrinsics = K

    def state(frames: int) -> SLAMState:
        return SLAMState(gmap=small_map(), w2c=[torch.eye(4)] * frames, keyframe_ids=[0], next_frame=frames,
                         scene_radius=1.0, rng_state=torch.Generator().get_state())

    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, state(2), SLAMConfig(), Sequence())
    with monkeypatch.context() as m:
        _full_disk(m)
        with pytest.raises(OSError):
            save_checkpoint(path, state(3), SLAMConfig(), Sequence())
    loaded, _ = load_checkpoint(path, torch.device("cpu"))
    assert loaded.next_frame == 2 and leftovers(tmp_path) == []
