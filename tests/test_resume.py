"""What a resumed (or evaluated) checkpoint must agree on with the run (stamics_warp.resume)."""
from __future__ import annotations

from pathlib import Path

import pytest

from stamics_warp.config import config_to_dict, load_config
from stamics_warp.resume import check_frames, check_same_data, config_changes, data_identity, legacy_identity

CKPT = Path("out/checkpoint.pt")


def test_identity_names_the_data_not_its_path():
    a = data_identity(load_config("replica", ["data.root=/data/replica/room0"]))
    b = data_identity(load_config("replica", ["data.root=/mnt/copy/room0"]))
    assert a == b and a["name"] == "room0" and a["kind"] == "replica"
    check_same_data(CKPT, a, b)  # a moved copy resumes
    c = data_identity(load_config("replica", ["data.root=/data/replica/office0", "data.stride=2"]))
    with pytest.raises(ValueError, match=r"^out/checkpoint.pt: written for other data than this resume reads: "
                                         r"name room0 \(checkpoint\) vs office0 \(given\); stride 1 \(checkpoint\) vs 2"):
        check_same_data(CKPT, a, c)


def test_checkpoints_without_an_identity_still_check_kind_and_intrinsics():
    K = {"fx": 600.0, "fy": 600.0, "cx": 599.5, "cy": 339.5, "width": 1200, "height": 680}
    legacy = legacy_identity({"config": {"data": {"kind": "replica"}}, "intrinsics": K})
    assert legacy == {"kind": "replica", "intrinsics": K}
    now = {"kind": "tum", "name": "x", "intrinsics": dict(K, fx=517.3, width=640, height=480)}
    with pytest.raises(ValueError, match=r"kind replica \(checkpoint\) vs tum \(given\); intrinsics 1200x680 fx=600 .* vs "
                                         r"640x480 fx=517.3"):
        check_same_data(CKPT, legacy, now, what="evaluate")


def test_frame_counts():
    check_frames(CKPT, done=6, n_frames=6, available=6, max_frames=None)  # a finished run: outputs again
    check_frames(CKPT, done=3, n_frames=6, available=6, max_frames=None)
    with pytest.raises(ValueError, match=r"already holds 6 processed frames, more than --frames 3: resume with "
                                         r"--frames 6 or more"):
        check_frames(CKPT, done=6, n_frames=3, available=10, max_frames=3)
    with pytest.raises(ValueError, match=r"holds 6 processed frames but the sequence has only 4"):
        check_frames(CKPT, done=6, n_frames=4, available=4, max_frames=None)


def test_other_settings_are_listed():
    saved = config_to_dict(load_config("default"))
    changes = config_changes(saved, load_config("default", ["tracking.iters=20", "data.end=10"]))
    assert changes == ["tracking.iters: 40 -> 20"]  # data keys are the identity's business
