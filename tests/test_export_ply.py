"""PLY export: standard 3DGS layout, exact round trip, foreign files, errors, no usd-core needed."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from stamics_warp.export import SH_C0, PlyOptions, export_ply, read_ply
from stamics_warp.gaussians import GaussianMap

REPO = Path(__file__).resolve().parents[1]
STANDARD_FIELDS = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                   "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def make_map(n: int = 500, c: int = 4, seed: int = 0) -> GaussianMap:
    g = torch.Generator().manual_seed(seed)
    gmap = GaussianMap.from_points(
        torch.randn(n, 3, generator=g), torch.rand(n, 3, generator=g), torch.rand(n, generator=g) * 0.05 + 0.001,
        features=torch.randn(n, c, generator=g), num_features=c,
        instance_ids=torch.randint(-1, 50, (n,), generator=g), class_ids=torch.randint(-1, 5, (n,), generator=g),
    )
    gmap.opacity_logits = torch.randn(n, generator=g) * 3.0
    gmap.class_names = {0: "floor", 3: 'sofa "big"\nnew line'}
    return gmap


def header_of(path: Path) -> list[str]:
    blob = path.read_bytes()
    return blob[: blob.index(b"end_header")].decode("ascii").splitlines()


def test_layout_is_standard_3dgs(tmp_path):
    gmap = make_map()
    path = export_ply(gmap, tmp_path / "map.ply")
    header = header_of(path)
    assert header[:2] == ["ply", "format binary_little_endian 1.0"]
    assert f"element vertex {len(gmap)}" in header
    props = [line.split() for line in header if line.startswith("property")]
    names = [p[2] for p in props]
    # the 45 f_rest_* that the original 3DGS loader (graphdeco-inria load_ply) asserts, by default
    default_fields = STANDARD_FIELDS[:9] + [f"f_rest_{i}" for i in range(45)] + STANDARD_FIELDS[9:]
    assert names[: len(default_fields)] == default_fields
    assert len([n for n in names if n.startswith("f_rest_")]) == 3 * (3 + 1) ** 2 - 3
    assert names[len(default_fields):] == ["instance_id", "class_id"] + [f"sem_{i}" for i in range(4)]
    assert all(p[1] == "float" for p in props if p[2] not in ("instance_id", "class_id"))
    # Decode the body independently of read_ply.
    blob = path.read_bytes()
    body = blob[blob.index(b"end_header\n") + len(b"end_header\n"):]
    dtype = np.dtype([(n, "<i4" if n in ("instance_id", "class_id") else "<f4") for n in names])
    v = np.frombuffer(body, dtype=dtype)
    a = gmap.numpy()
    assert len(v) == len(gmap) and len(body) == len(gmap) * dtype.itemsize
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], 1), a["means"])
    np.testing.assert_allclose(np.stack([v[f"f_dc_{k}"] for k in range(3)], 1) * SH_C0 + 0.5, a["colors"], atol=1e-6)
    np.testing.assert_array_equal(v["opacity"], gmap.opacity_logits.numpy())
    for k in range(3):
        np.testing.assert_array_equal(v[f"scale_{k}"], gmap.log_radii.numpy())
    assert np.all(v["rot_0"] == 1) and np.all(v["rot_1"] == 0) and np.all(v["rot_3"] == 0) and np.all(v["nx"] == 0)
    assert all(np.all(v[f"f_rest_{i}"] == 0) for i in range(45))
    np.testing.assert_array_equal(v["class_id"], a["class_ids"])


def test_round_trip_is_exact(tmp_path):
    gmap = make_map()
    back = read_ply(export_ply(gmap, tmp_path / "map.ply"))
    for name in ("means", "log_radii", "opacity_logits", "features", "instance_ids", "class_ids"):
        assert torch.equal(getattr(back, name), getattr(gmap, name)), name
    torch.testing.assert_close(back.colors, gmap.colors, rtol=0, atol=1e-6)
    assert back.class_names == gmap.class_names


def test_options_no_sh_rest_and_no_semantics(tmp_path):
    gmap = make_map(c=0)
    path = export_ply(gmap, tmp_path / "rest.ply", PlyOptions(include_sh_rest=False, include_semantics=False))
    names = [line.split()[2] for line in header_of(path) if line.startswith("property")]
    assert names == STANDARD_FIELDS
    back = read_ply(path)
    assert back.num_features == 0 and torch.all(back.class_ids == -1)
    torch.testing.assert_close(back.means, gmap.means, rtol=0, atol=0)


@pytest.mark.parametrize("order", ["<", ">"])
def test_reads_foreign_anisotropic_file(tmp_path, order):
    # What another 3DGS tool writes: anisotropic scales, rotations, SH rest, extra fields, a
    # face element after the vertices, and the other byte order.
    n = 7
    names = STANDARD_FIELDS[:9] + [f"f_rest_{i}" for i in range(45)] + STANDARD_FIELDS[9:] + ["extra"]
    v = np.zeros(n, np.dtype([(k, order + "f4") for k in names]))
    rng = np.random.default_rng(0)
    for k in names:
        v[k] = rng.normal(size=n)
    header = "\n".join(
        ["ply", f"format {'binary_little_endian' if order == '<' else 'binary_big_endian'} 1.0", "comment foreign",
         f"element vertex {n}", *[f"property float {k}" for k in names],
         "element face 1", "property list uchar int vertex_indices", "end_header"]) + "\n"
    path = tmp_path / "foreign.ply"
    path.write_bytes(header.encode() + v.tobytes() + bytes([3, 0, 0, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0]))
    gmap = read_ply(path)
    assert len(gmap) == n and gmap.num_features == 0 and torch.all(gmap.instance_ids == -1)
    logs = np.stack([v[f"scale_{k}"].astype(np.float64) for k in range(3)], 1).mean(1)
    np.testing.assert_allclose(gmap.log_radii.numpy(), logs, rtol=1e-6)
    np.testing.assert_allclose(gmap.means.numpy()[:, 1], v["y"].astype(np.float32))


def test_errors(tmp_path):
    with pytest.raises(ValueError, match="empty"):
        export_ply(GaussianMap.empty(2), tmp_path / "e.ply")
    with pytest.raises(ValueError, match="suffix"):
        export_ply(make_map(), tmp_path / "e.usdc")
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    with pytest.raises(NotADirectoryError):
        export_ply(make_map(), blocker / "x.ply")
    with pytest.raises(FileNotFoundError, match="nothere.ply"):
        read_ply(tmp_path / "nothere.ply")
    (tmp_path / "text.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n")
    with pytest.raises(ValueError, match="binary only"):
        read_ply(tmp_path / "text.ply")
    (tmp_path / "junk.ply").write_bytes(b"\x89PNG....")
    with pytest.raises(ValueError, match="not a PLY"):
        read_ply(tmp_path / "junk.ply")
    path = export_ply(make_map(), tmp_path / "cut.ply")
    path.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(ValueError, match="truncated"):
        read_ply(path)
    (tmp_path / "pts.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n"
                                       b"property float y\nproperty float z\nend_header\n" + bytes(12))
    with pytest.raises(ValueError, match="f_dc_0"):
        read_ply(tmp_path / "pts.ply")


def test_ply_export_works_without_usd_core(tmp_path):
    # The splat renderer side must not need pxr: block it and export a PLY in a fresh interpreter.
    code = (
        "import sys; sys.modules['pxr'] = None\n"
        "import torch\n"
        "from stamics_warp.gaussians import GaussianMap\n"
        "from stamics_warp.export import export_ply, read_ply\n"
        "g = GaussianMap.from_points(torch.zeros(3, 3), torch.ones(3, 3) * 0.5, torch.ones(3) * 0.1)\n"
        f"print(len(read_ply(export_ply(g, {str(tmp_path / 'x.ply')!r}))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO,
                         env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "3"
