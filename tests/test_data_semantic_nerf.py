"""Replica with semantic labels in the Semantic-NeRF layout, on a tiny sequence the generated
scene's renderer writes in that layout: frames, labels table, the semantic metrics of a run, and
bad input."""
from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("open3d")

from layouts import small_scene, write_semantic_nerf  # noqa: E402

from stamics_warp.config import load_config  # noqa: E402
from stamics_warp.data import DatasetKind, detect_kind, open_dataset  # noqa: E402
from stamics_warp.data.base import LoadOptions  # noqa: E402
from stamics_warp.data.semantic_nerf import SemanticNeRFDataset, semantic_nerf_intrinsics  # noqa: E402
from stamics_warp.data.trajectory import write_traj_txt  # noqa: E402
from stamics_warp.semantics.metrics import evaluate_sequence  # noqa: E402


def _raises(exc, *fragments: str):
    return pytest.raises(exc, match=".*".join(re.escape(f) for f in fragments))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return small_scene(tmp_path_factory.mktemp("semnerf"), frames=6)


@pytest.fixture(scope="module")
def sequence(scene, tmp_path_factory) -> Path:
    return write_semantic_nerf(scene, tmp_path_factory.mktemp("replica") / "room_0" / "Sequence_1")


def test_reads_frames_and_labels(sequence: Path, scene) -> None:
    assert detect_kind(sequence) is DatasetKind.SEMANTIC_NERF
    ds = open_dataset(None, sequence, intrinsics=[scene.intrinsics.fx, scene.intrinsics.fy, scene.intrinsics.cx,
                                                   scene.intrinsics.cy])
    assert isinstance(ds, SemanticNeRFDataset) and len(ds) == 6 and ds.depth_scale == 1000.0 and ds.has_instances
    assert ds.intrinsics == scene.intrinsics
    for k in range(6):
        a, b = ds[k], scene[k]
        assert np.array_equal(a.rgb, b.rgb) and np.abs(a.depth - b.depth).max() <= 0.0005 + 1e-6
        assert np.array_equal(a.instance_ids, b.instance_ids) and a.instance_ids.dtype == np.int32
        np.testing.assert_allclose(a.c2w, b.c2w, atol=1e-12)
        assert a.instance_classes == {i: f"class_{c}" for i, c in ds.labels.instance_class_ids.items()}
    # every instance seen gets the class its pixels carry: the generated scene's own table
    seen = {int(i) for k in range(6) for i in np.unique(scene[k].instance_ids) if i}
    assert set(ds.labels.instance_class_ids) == seen
    assert all(ds.labels.instance_class_ids[i] == scene.labels.instance_class_ids[i] for i in seen)
    # ground truth against itself scores 1: the semantic metrics take these frames as they are
    gts = [ds[k].instance_ids for k in range(6)]
    m = evaluate_sequence(gts, gts)
    assert m.miou == 1.0 and m.consistency == 1.0 and m.num_gt_instances == len(seen)


def test_camera_of_the_renders_and_class_names(sequence: Path, scene) -> None:
    ds = SemanticNeRFDataset(sequence, LoadOptions(end=2))
    assert ds.intrinsics == semantic_nerf_intrinsics(128, 96)
    assert ds.intrinsics.fx == pytest.approx(64.0) and ds.intrinsics.cx == 63.5 and ds.intrinsics.cy == 47.5
    # class names from Replica's info_semantic.json, beside the sequence or in the scene folder
    info = sequence.parent / "info_semantic.json"
    info.write_text(json.dumps({"classes": [{"id": c, "name": n} for c, n in scene.labels.class_names.items()]}))
    try:
        named = SemanticNeRFDataset(sequence).labels
        assert named.instance_classes == {i: scene.labels.instance_classes[i] for i in named.instance_classes}
        info.write_text('{"classes": [{"id": 1}]}')
        with _raises(ValueError, str(info), "'classes'"):
            SemanticNeRFDataset(sequence).labels
    finally:
        info.unlink()


def test_semantic_metrics_of_a_run(sequence: Path, scene, tmp_path: Path) -> None:
    """A short run on the sequence reports the map's semantic metrics against its ground truth."""
    from stamics_warp.slam import run_slam

    i = scene.intrinsics
    cfg = load_config("replica_semantic", [
        f"data.root={sequence}", f"data.intrinsics={[i.fx, i.fy, i.cx, i.cy]}", "data.end=4", "data.resize=[64, 48]",
        "device=cpu", "tracking.use_gt_pose=true", "mapping.iters=6", "mapping.first_frame_iters=30",
        "semantics.segmenter=gt", "output.export_usd=false", "output.export_ply=false", "output.image_frames=0",
        "output.splatam_eval_every=0"])
    metrics = run_slam(cfg, tmp_path / "run", progress=False).metrics
    seen = {int(v) for k in range(4) for v in np.unique(SemanticNeRFDataset(sequence, LoadOptions(
        end=4, resize=(64, 48)), intrinsics=[i.fx, i.fy, i.cx, i.cy])[k].instance_ids) if v}
    assert metrics["semantic_gt_instances"] <= len(seen) and metrics["semantic_gt_instances"] >= len(seen) - 3
    # the same run on the scene's own Replica layout: mIoU 0.94 (2-core CPU); here 0.92, depth in mm
    assert 0.8 < metrics["semantic_miou"] <= 1.0 and 0.9 < metrics["semantic_consistency"] <= 1.0
    assert metrics["frontend_miou"] > 0.95  # the gt segmenter's masks are the labels themselves
    # the class-level mIoU the anchors report (SGS-SLAM 92.7, GS3LAM 96.6 on Replica)
    assert metrics["semantic_gt_classes"] >= 2 and 0.7 < metrics["semantic_class_miou"] <= 1.0, metrics


# ----------------------------------------------------------------------------- bad input
def _copy(sequence: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(sequence, dst)
    return dst


def test_missing_and_extra_images(sequence: Path, tmp_path: Path) -> None:
    root = _copy(sequence, tmp_path / "a")
    (root / "depth" / "depth_3.png").unlink()
    with _raises(FileNotFoundError, str(root / "depth" / "depth_3.png"), str(root / "rgb" / "rgb_3.png"), "1 of 6"):
        SemanticNeRFDataset(root)
    root = _copy(sequence, tmp_path / "b")
    (root / "rgb" / "rgb_5.png").unlink()
    with _raises(FileNotFoundError, str(root / "rgb" / "rgb_5.png"), str(root / "depth" / "depth_5.png"), "6 depth images, 5 colour"):
        SemanticNeRFDataset(root)
    root = _copy(sequence, tmp_path / "c")
    (root / "semantic_instance" / "semantic_instance_2.png").unlink()
    with _raises(FileNotFoundError, str(root / "semantic_instance" / "semantic_instance_2.png")):
        SemanticNeRFDataset(root)
    root = _copy(sequence, tmp_path / "d")
    for p in (root / "semantic_class").iterdir():
        p.unlink()
    (root / "semantic_class").rmdir()
    with _raises(FileNotFoundError, str(root / "semantic_instance"), str(root / "semantic_class"), "need both"):
        SemanticNeRFDataset(root)


def test_bad_label_image_and_camera(sequence: Path, tmp_path: Path) -> None:
    root = _copy(sequence, tmp_path / "a")
    bad = root / "semantic_class" / "semantic_class_1.png"
    cv2.imwrite(str(bad), np.zeros((10, 10), np.uint8))
    with _raises(ValueError, str(root / "semantic_instance" / "semantic_instance_1.png"), str(bad)):
        SemanticNeRFDataset(root).labels
    with _raises(ValueError, "intrinsics must be [fx, fy, cx, cy]"):
        SemanticNeRFDataset(sequence, intrinsics=[64.0, 64.0, 63.5])
    with _raises(ValueError, "depth_scale must be a finite positive number, got 0.0"):
        SemanticNeRFDataset(sequence, depth_scale=0)


def test_bad_poses(sequence: Path, scene, tmp_path: Path) -> None:
    root = _copy(sequence, tmp_path / "a")
    poses = scene.gt_c2w()
    poses[4, 2, 0] = np.nan
    write_traj_txt(root / "traj_w_c.txt", poses)
    with _raises(ValueError, str(root / "traj_w_c.txt"), "line 5", "non-finite"):
        SemanticNeRFDataset(root)
    write_traj_txt(root / "traj_w_c.txt", scene.gt_c2w()[:5])
    with _raises(ValueError, str(root / "traj_w_c.txt"), "has 5 poses", "line 6"):
        SemanticNeRFDataset(root)
