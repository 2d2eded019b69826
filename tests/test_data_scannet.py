"""ScanNet export layout, on a small folder written from a generated scene."""
from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("open3d")

from stamics_warp.data import DatasetKind, detect_kind, open_dataset  # noqa: E402
from stamics_warp.data.base import LoadOptions  # noqa: E402
from stamics_warp.data.consistency import relative_pose, warp_residual  # noqa: E402
from stamics_warp.data.generated import SceneSpec, generate_scene  # noqa: E402
from stamics_warp.data.replica import ReplicaDataset  # noqa: E402
from stamics_warp.data.scannet import ScanNetDataset  # noqa: E402


@pytest.fixture(scope="module")
def scannet_dir(tmp_path_factory) -> tuple[Path, ReplicaDataset]:
    """Frames 0..5 of a generated scene in ScanNet form; colour at twice the depth size; pose 2 is -inf."""
    base = tmp_path_factory.mktemp("scannet")
    src = ReplicaDataset(generate_scene(base / "src", SceneSpec(seed=8, num_frames=6, width=128, height=96,
                                                                max_step_m=0.02, max_step_deg=2.0)))
    root = base / "scene0000_00"
    for sub in ("color", "depth", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True)
    for n in range(len(src)):
        f = src[n]
        big = cv2.resize(f.rgb, (2 * f.rgb.shape[1], 2 * f.rgb.shape[0]), interpolation=cv2.INTER_LINEAR)
        cv2.imwrite(str(root / "color" / f"{n}.jpg"), cv2.cvtColor((big * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, 98])
        cv2.imwrite(str(root / "depth" / f"{n}.png"), np.round(f.depth * 1000).astype(np.uint16))
        pose = np.full((4, 4), -np.inf) if n == 2 else f.c2w
        np.savetxt(root / "pose" / f"{n}.txt", pose)
    K = np.eye(4)
    K[:3, :3] = src.intrinsics.matrix()
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", K)
    return root, src


def test_scannet_loader(scannet_dir) -> None:
    root, src = scannet_dir
    assert detect_kind(root) is DatasetKind.SCANNET
    with pytest.warns(UserWarning, match="skipped 1 of 6 frames with non-finite poses"):
        ds = ScanNetDataset(root)
    assert len(ds) == 5 and ds.skipped_frames == [2] and ds.depth_scale == 1000.0
    assert ds.intrinsics == src.intrinsics
    kept = [0, 1, 3, 4, 5]
    for k, n in enumerate(kept):
        f, ref = ds[k], src[n]
        assert f.rgb.shape == ref.rgb.shape  # colour resized to the depth resolution
        assert np.abs(f.depth - ref.depth).max() <= 0.5e-3 + 1e-6  # millimetre storage
        assert np.isfinite(f.c2w).all()
        np.testing.assert_allclose(f.c2w, ref.c2w, atol=1e-12)
        assert np.abs(f.rgb - ref.rgb).mean() < 0.03
    a, b = ds[0], ds[3]
    gt = warp_residual(a, b, relative_pose(a.c2w, b.c2w))
    still = warp_residual(a, b, np.eye(4))
    assert gt.depth_median < 0.5 * still.depth_median and gt.photometric_mean < 0.2 * still.photometric_mean


def test_scannet_slicing_and_factory(scannet_dir) -> None:
    root, _ = scannet_dir
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = open_dataset(DatasetKind.SCANNET, root, LoadOptions(start=1, stride=2, resize=(64, 48), relative_to_first=True))
    assert len(ds) == 2 and ds.frame_positions == [1, 3]
    assert ds[1].rgb.shape == (48, 64, 3) and ds.intrinsics.width == 64
    np.testing.assert_allclose(ds[0].c2w, np.eye(4), atol=1e-12)
