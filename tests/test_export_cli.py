"""load_checkpoint_for_export, export_scene and scripts/export_usd.py: inputs, formats, clear errors."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from stamics_warp.camera import Intrinsics
from stamics_warp.export import ExportFormat, export_scene, load_checkpoint_for_export, read_ply
from stamics_warp.gaussians import GaussianMap

REPO = Path(__file__).resolve().parents[1]
K = Intrinsics(fx=320.0, fy=320.0, cx=159.5, cy=119.5, width=320, height=240)


def make_map(n: int = 200, c: int = 3) -> GaussianMap:
    g = torch.Generator().manual_seed(3)
    gmap = GaussianMap.from_points(
        torch.rand(n, 3, generator=g), torch.rand(n, 3, generator=g), torch.full((n,), 0.01),
        features=torch.randn(n, c, generator=g), num_features=c,
        instance_ids=torch.randint(0, 4, (n,), generator=g), class_ids=torch.randint(0, 2, (n,), generator=g),
    )
    gmap.class_names = {0: "wall", 1: "door"}
    return gmap


def write_checkpoint(folder: Path, gmap: GaussianMap, poses=None, intrinsics=K) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    if poses is None:
        poses = torch.eye(4, dtype=torch.float64).repeat(5, 1, 1)
        poses[:, 2, 3] = torch.arange(5) * 0.1
    state = {"map": gmap.state_dict(), "poses_c2w": poses, "frame_index": 4,
             "intrinsics": intrinsics.as_dict() if isinstance(intrinsics, Intrinsics) else intrinsics}
    torch.save(state, folder / "checkpoint.pt")
    return folder / "checkpoint.pt"


@pytest.fixture(scope="module")
def cli():
    spec = importlib.util.spec_from_file_location("export_usd_script", REPO / "scripts" / "export_usd.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_load_folder_checkpoint_and_plain_map(tmp_path):
    gmap = make_map()
    ckpt = write_checkpoint(tmp_path / "run", gmap)
    for source in (tmp_path / "run", ckpt):
        loaded, poses, intr, _ = load_checkpoint_for_export(source)
        assert torch.equal(loaded.means, gmap.means) and loaded.class_names == gmap.class_names
        assert poses.shape == (5, 4, 4) and poses.dtype == np.float64 and poses[3, 2, 3] == pytest.approx(0.3)
        assert intr == K
    gmap.save(tmp_path / "map.pt")
    loaded, poses, intr, up = load_checkpoint_for_export(tmp_path / "map.pt")
    assert len(loaded) == len(gmap) and poses is None and intr is None and up is None
    # a pickled numpy array is not data torch.load(weights_only=True) reads: refused by name
    write_checkpoint(tmp_path / "np", gmap, poses=np.tile(np.eye(4), (2, 1, 1)))
    with pytest.raises(ValueError, match="np/checkpoint.pt: cannot read checkpoint"):
        load_checkpoint_for_export(tmp_path / "np")


class _Payload:
    """A pickle that runs code when unpickled (it would create a file)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_checkpoint_that_runs_code_is_refused(tmp_path):
    """Every loader of user files reads data only: a pickle with code is refused, and its code never runs."""
    from stamics_warp.slam import load_checkpoint

    marker = tmp_path / "pwned"
    evil = tmp_path / "run" / "checkpoint.pt"
    evil.parent.mkdir()
    torch.save({"format": 2, "map": _Payload(marker)}, evil)
    with pytest.raises(ValueError, match="cannot read checkpoint"):
        load_checkpoint_for_export(evil)
    with pytest.raises(ValueError, match="cannot read"):
        GaussianMap.load(evil)
    with pytest.raises(ValueError, match="cannot read checkpoint"):
        load_checkpoint(evil, torch.device("cpu"))
    assert not marker.exists()


def test_load_errors(tmp_path):
    (tmp_path / "emptydir").mkdir()
    with pytest.raises(FileNotFoundError, match="no checkpoint.pt"):
        load_checkpoint_for_export(tmp_path / "emptydir")
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_checkpoint_for_export(tmp_path / "nope.pt")
    (tmp_path / "corrupt.pt").write_bytes(b"\x80\x04garbage" * 20)
    with pytest.raises(ValueError, match="corrupt.pt: cannot read checkpoint"):
        load_checkpoint_for_export(tmp_path / "corrupt.pt")
    torch.save([1, 2, 3], tmp_path / "list.pt")
    with pytest.raises(ValueError, match="not a stamics-warp checkpoint"):
        load_checkpoint_for_export(tmp_path / "list.pt")
    write_checkpoint(tmp_path / "empty", GaussianMap.empty(3))
    with pytest.raises(ValueError, match="empty"):
        load_checkpoint_for_export(tmp_path / "empty")
    write_checkpoint(tmp_path / "badposes", make_map(), poses=torch.zeros(3, 3))
    with pytest.raises(ValueError, match=r"\[T, 4, 4\]"):
        load_checkpoint_for_export(tmp_path / "badposes")
    write_checkpoint(tmp_path / "badk", make_map(), intrinsics={"fx": 1.0})
    with pytest.raises(ValueError, match="intrinsics lack"):
        load_checkpoint_for_export(tmp_path / "badk")


def test_export_scene_dispatches_and_checks_format(tmp_path):
    gmap = make_map()
    assert export_scene(gmap, tmp_path / "a.ply").suffix == ".ply"
    text = export_scene(gmap, tmp_path / "a.usd", ExportFormat.USDA)
    assert text.read_bytes().startswith(b"#usda")
    with pytest.raises(ValueError, match="does not match"):
        export_scene(gmap, tmp_path / "a.usdc", "ply")
    with pytest.raises(ValueError, match="does not match"):
        export_scene(gmap, tmp_path / "a.usda", ExportFormat.USD)
    with pytest.raises(ValueError, match="suffix"):
        export_scene(gmap, tmp_path / "a.obj")


def test_script_writes_usd_and_ply(tmp_path, cli, capsys):
    pytest.importorskip("pxr")
    from stamics_warp.export import read_usd_scene

    gmap = make_map()
    write_checkpoint(tmp_path / "run", gmap)
    names = tmp_path / "names.json"
    names.write_text(json.dumps({"0": "left wall", "2": "front door"}))
    assert cli.main([str(tmp_path / "run"), "--check", "--instance-names", str(names)]) == 0
    out = capsys.readouterr().out
    assert "validation: no errors" in out and "camera with 5 frames" in out
    scene = read_usd_scene(tmp_path / "run" / "scene.usdc")
    assert len(scene.gmap) == len(gmap) and scene.poses_c2w.shape == (5, 4, 4) and scene.intrinsics == K
    assert scene.instance_names == {0: "left wall", 2: "front door"}

    assert cli.main([str(tmp_path / "run" / "checkpoint.pt"), "--out", str(tmp_path / "o" / "m.ply")]) == 0
    assert torch.equal(read_ply(tmp_path / "o" / "m.ply").means, gmap.means)
    assert cli.main([str(tmp_path / "run"), "--format", "usda", "--up-axis", "Z", "--meters-per-unit", "0.01"]) == 0
    assert (tmp_path / "run" / "scene.usda").read_bytes().startswith(b"#usda")


def test_script_reports_user_errors(tmp_path, cli, capsys):
    assert cli.main([str(tmp_path / "missing")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    write_checkpoint(tmp_path / "empty", GaussianMap.empty(0))
    assert cli.main([str(tmp_path / "empty"), "--format", "ply"]) == 2
    assert "empty" in capsys.readouterr().err
    write_checkpoint(tmp_path / "run", make_map())
    (tmp_path / "afile").write_text("")
    assert cli.main([str(tmp_path / "run"), "--out", str(tmp_path / "afile" / "scene.usdc")]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    assert cli.main([str(tmp_path / "run"), "--out", str(tmp_path / "x.ply"), "--format", "usd"]) == 2
    assert "does not match" in capsys.readouterr().err


def test_script_levels_by_the_recorded_gravity_unless_no_upright(tmp_path, cli, capsys):
    """export_usd.py levels the map by the up direction the run recorded (here: tilted 30 degrees
    about x from the first camera's -y); --no-upright writes the SLAM frame."""
    from stamics_warp.export.ply import _parse_header
    from stamics_warp.gravity import UpDirection, UpSource

    a = np.radians(30.0)
    up = UpDirection(np.array([0.0, -np.cos(a), np.sin(a)]), UpSource.GENERATED_SCENE)
    ckpt = write_checkpoint(tmp_path / "run", make_map())
    state = torch.load(ckpt, weights_only=True)
    state["up"] = up.to_dict()
    torch.save(state, ckpt)
    assert cli.main([str(tmp_path / "run"), "--format", "ply"]) == 0
    assert "levelled by the generated scene (world z up)" in capsys.readouterr().out
    ply = tmp_path / "run" / "scene.ply"
    comments = _parse_header(ply, ply.read_bytes()).comments
    level = np.array(json.loads(next(c for c in comments if c.startswith("stamics_world_to_file ")).split(" ", 1)[1]))
    np.testing.assert_allclose(level[:3, :3] @ up.vector, [0.0, 1.0, 0.0], atol=1e-12)
    assert cli.main([str(tmp_path / "run"), "--format", "ply", "--no-upright", "--out", str(tmp_path / "raw.ply")]) == 0
    raw = tmp_path / "raw.ply"
    assert not any(c.startswith("stamics_world_to_file") for c in _parse_header(raw, raw.read_bytes()).comments)
    assert torch.equal(read_ply(raw).means, make_map().means)
