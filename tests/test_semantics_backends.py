"""SAM, SAM2 and CLIP/OpenCLIP backends on tiny random-weight models the tests build themselves.

The real loading code runs: each model is saved to a checkpoint file and loaded back through the
project's loader, then the real inference path runs on a rendered frame. The packages are
optional (they need torchvision); without them these tests skip. Run them with an environment
that has them, e.g. (docs/semantics.md):

    PYTHONPATH=. /work/venv-extras/bin/python -m pytest -q tests/test_semantics_backends.py
"""
from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch
from test_semantics_toyscene import orbit

from stamics_warp.camera import Intrinsics
from stamics_warp.semantics.config import EncoderKind, SegmenterKind, SemanticsConfig
from stamics_warp.semantics.masks import masks_from_instance_map

INTR = Intrinsics(120, 120, 47.5, 35.5, 96, 72)


@pytest.fixture(scope="module")
def frames():
    return orbit(3, INTR)


# ----------------------------------------------------------------------------- SAM
def _tiny_sam_arch(embed: int = 32):
    from stamics_warp.semantics.backends.sam import SamArchitecture

    return SamArchitecture(embed, 2, 2, (1,), image_size=64, patch_size=16, prompt_embed_dim=32, window_size=2,
                           decoder_mlp_dim=64, decoder_num_heads=2, iou_head_hidden_dim=32)


def test_sam_checkpoint_roundtrip_and_masks(tmp_path, frames):
    pytest.importorskip("segment_anything")
    from stamics_warp.semantics.backends.sam import (
        SamSegmenter,
        build_sam_model,
        load_sam,
    )

    torch.manual_seed(0)
    model = build_sam_model(_tiny_sam_arch())
    ckpt = tmp_path / "sam_tiny.pth"
    torch.save(model.state_dict(), ckpt)
    loaded = load_sam(ckpt, _tiny_sam_arch())
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    seg = SamSegmenter(loaded, points_per_side=4, pred_iou_thresh=0.0, stability_score_thresh=0.0)
    masks = seg.segment(frames[0])
    assert masks.dtype == torch.bool and masks.shape[1:] == (72, 96)
    # the same weights give the same masks (the generator is deterministic)
    assert torch.equal(masks, SamSegmenter(model, points_per_side=4, pred_iou_thresh=0.0,
                                           stability_score_thresh=0.0).segment(frames[0]))


def test_sam_bad_checkpoints(tmp_path):
    pytest.importorskip("segment_anything")
    from stamics_warp.semantics.backends.sam import build_sam_model, load_sam
    from stamics_warp.semantics.segmenters import build_segmenter

    with pytest.raises(ValueError, match="semantics.sam_checkpoint"):
        build_segmenter(SemanticsConfig(segmenter=SegmenterKind.SAM))
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        load_sam(tmp_path / "nope.pth", _tiny_sam_arch())
    ckpt = tmp_path / "sam_tiny.pth"
    torch.save(build_sam_model(_tiny_sam_arch(32)).state_dict(), ckpt)
    with pytest.raises(ValueError, match="sam_tiny.pth does not match the model.*shape mismatches"):
        load_sam(ckpt, _tiny_sam_arch(64))
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot read checkpoint"):
        load_sam(junk, _tiny_sam_arch())
    with pytest.raises(ValueError, match="unknown semantics.sam_model_type"):
        load_sam(ckpt, "vit_x")


# ----------------------------------------------------------------------------- SAM2
SAM2_CONFIG = "configs/sam2.1/sam2.1_hiera_t.yaml"
SAM2_TINY = [
    "model.image_size=128",
    "model.image_encoder.trunk.embed_dim=8",
    "model.image_encoder.trunk.stages=[1,1,2,1]",
    "model.image_encoder.trunk.global_att_blocks=[3]",
    "model.image_encoder.neck.d_model=32",
    "model.image_encoder.neck.backbone_channel_list=[64,32,16,8]",
    "model.image_encoder.neck.position_encoding.num_pos_feats=32",
    "model.memory_attention.d_model=32",
    "model.memory_attention.num_layers=1",
    "model.memory_attention.layer.d_model=32",
    "model.memory_attention.layer.dim_feedforward=64",
    "model.memory_attention.layer.self_attention.embedding_dim=32",
    "model.memory_attention.layer.self_attention.feat_sizes=[8,8]",
    "model.memory_attention.layer.cross_attention.embedding_dim=32",
    "model.memory_attention.layer.cross_attention.feat_sizes=[8,8]",
    "model.memory_attention.layer.cross_attention.kv_in_dim=16",
    "model.memory_encoder.out_dim=16",
    "model.memory_encoder.position_encoding.num_pos_feats=16",
    "model.memory_encoder.mask_downsampler.embed_dim=32",
    "model.memory_encoder.fuser.layer.dim=32",
    "model.memory_encoder.in_dim=32",
]


def test_sam2_checkpoint_roundtrip_and_masks(tmp_path, frames):
    pytest.importorskip("sam2")
    from stamics_warp.semantics.backends.sam import (
        Sam2Segmenter,
        build_sam2_model,
        load_sam2,
    )

    torch.manual_seed(0)
    model = build_sam2_model(SAM2_CONFIG, SAM2_TINY)
    ckpt = tmp_path / "sam2_tiny.pt"
    torch.save({"model": model.state_dict()}, ckpt)  # the official checkpoints' layout
    loaded = load_sam2(ckpt, SAM2_CONFIG, overrides=SAM2_TINY)
    seg = Sam2Segmenter(loaded, points_per_side=4, pred_iou_thresh=0.0, stability_score_thresh=0.0)
    masks = seg.segment(frames[0])
    assert masks.dtype == torch.bool and masks.shape[1:] == (72, 96)
    with pytest.raises(ValueError, match="does not match the model"):
        load_sam2(ckpt, SAM2_CONFIG, overrides=SAM2_TINY[:-1] + ["model.memory_encoder.in_dim=32",
                                                                  "model.memory_encoder.out_dim=8"])
    with pytest.raises(FileNotFoundError, match="sam2_config"):
        load_sam2(ckpt, "configs/none.yaml")



SAFE_SAM2_YAML = """\
# @package _global_
model:
  _target_: sam2.modeling.sam2_base.SAM2Base
  image_encoder:
    _target_: sam2.modeling.backbones.image_encoder.ImageEncoder
    trunk:
      _target_: sam2.modeling.backbones.hieradet.Hiera
      embed_dim: 96
  image_size: 1024
"""


@pytest.fixture
def no_sam2_import(monkeypatch):
    """Fail loudly if the loader gets as far as importing sam2 or hydra."""
    import stamics_warp.semantics.backends.sam as sam

    def forbidden(module, package, purpose):
        raise AssertionError(f"{module} imported before the config was checked")

    monkeypatch.setattr(sam, "require", forbidden)
    return sam


@pytest.mark.parametrize("text, key, target", [
    (SAFE_SAM2_YAML.replace("sam2.modeling.backbones.hieradet.Hiera", "os.system"),
     "model.image_encoder.trunk._target_", "'os.system'"),
    ("model:\n  _target_: sam2.modeling.sam2_base.SAM2Base\n  blocks:\n    - _target_: builtins.eval\n",
     "model.blocks[0]._target_", "'builtins.eval'"),
    ("model:\n  _target_: {nested: 1}\n", "model._target_", "{'nested': 1}"),
    ("_target_: subprocess.run\n", "_target_", "'subprocess.run'"),
])
def test_sam2_config_naming_other_callables_is_refused_before_hydra(tmp_path, no_sam2_import, text, key, target):
    """hydra's instantiate calls any _target_: a user's YAML may name only SAM2's own classes, and
    is refused (file and key named) before sam2 or hydra is imported."""
    path = tmp_path / "evil.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=re.escape(f"{path}: {key} = {target} is not one of SAM2's model classes")):
        no_sam2_import.build_sam2_model(path)
    with pytest.raises(ValueError, match="evil.yaml"):
        no_sam2_import.load_sam2(_dummy_checkpoint(tmp_path), path)


def test_sam2_overrides_naming_other_callables_are_refused(tmp_path, no_sam2_import):
    path = tmp_path / "sam2_small.yaml"
    path.write_text(SAFE_SAM2_YAML)
    for override in ("model._target_=os.system", "+model.image_encoder.neck._target_='posix.system'",
                     "model.image_encoder._target_=sam2.modeling.sam2_base.SAM2Base.__init__"):
        with pytest.raises(ValueError, match=re.escape(f"(override {override!r})") + ".*not one of SAM2's"):
            no_sam2_import.build_sam2_model(path, [override])


def test_sam2_own_targets_pass_the_check(tmp_path):
    from stamics_warp.semantics.backends.sam import SAM2_TARGETS, check_sam2_targets, read_sam2_config

    path = tmp_path / "ok.yaml"
    path.write_text(SAFE_SAM2_YAML)
    assert read_sam2_config(path)["model"]["image_size"] == 1024
    check_sam2_targets({"model": {"_target_": "sam2.sam2_video_predictor.SAM2VideoPredictor",
                                  "layers": [{"_target_": t} for t in sorted(SAM2_TARGETS)]}}, "tree")
    (tmp_path / "bad.yaml").write_text("model: [unclosed\n")
    with pytest.raises(ValueError, match="bad.yaml: not a YAML config"):
        read_sam2_config(tmp_path / "bad.yaml")


def test_sam2_shipped_configs_name_only_known_targets():
    sam2 = pytest.importorskip("sam2")
    from pathlib import Path

    from stamics_warp.semantics.backends.sam import read_sam2_config

    configs = Path(sam2.__path__[0]) / "configs"
    shipped = sorted([*(configs / "sam2").glob("*.yaml"), *(configs / "sam2.1").glob("*.yaml")])  # not training/
    assert shipped
    for path in shipped:
        read_sam2_config(path)


def _dummy_checkpoint(tmp_path):
    path = tmp_path / "sam2_dummy.pt"
    torch.save({"model": {}}, path)
    return path

# ----------------------------------------------------------------------------- CLIP / OpenCLIP
TINY_CLIP = {
    "embed_dim": 32,
    "quick_gelu": True,
    "vision_cfg": {"image_size": 32, "layers": 1, "width": 64, "patch_size": 16},
    # 77 x 49408 is what open_clip's bundled tokenizer produces; width 64 = one head of 64 (OpenAI layout)
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 64, "heads": 1, "layers": 1},
}


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory):
    open_clip = pytest.importorskip("open_clip")
    d = tmp_path_factory.mktemp("clip")
    cfg_path = d / "stamics-tiny-clip.json"
    cfg_path.write_text(json.dumps(TINY_CLIP))
    open_clip.add_model_config(cfg_path)
    torch.manual_seed(0)
    model = open_clip.create_model("stamics-tiny-clip")
    ckpt = d / "tiny_clip.bin"
    torch.save(model.state_dict(), ckpt)
    return model, ckpt


def test_openclip_load_encode_and_text(tiny_clip, frames):
    import open_clip

    from stamics_warp.semantics.backends.clip import ClipEncoder, load_openclip

    model, ckpt = tiny_clip
    loaded = load_openclip("stamics-tiny-clip", ckpt, EncoderKind.OPENCLIP)
    enc = ClipEncoder(loaded, tokenizer=open_clip.get_tokenizer("ViT-B-32"))
    masks, _ = masks_from_instance_map(frames[0].instance_ids, 10)
    f = enc.encode(frames[0], masks)
    assert f.shape == (masks.shape[0], 32)
    assert torch.allclose(f.norm(dim=1), torch.ones(f.shape[0]), atol=1e-5)
    ref = ClipEncoder(model.eval()).encode(frames[0], masks)
    assert torch.allclose(f, ref, atol=1e-5)  # the file really held these weights
    crops = enc.crops(frames[0], masks)
    assert crops.shape == (masks.shape[0], 3, 32, 32)
    t = enc.encode_text(["a red box", "a green ball"])
    assert t.shape == (2, 32)


def test_openai_clip_format_and_errors(tiny_clip, frames, tmp_path):
    from stamics_warp.semantics.backends.clip import ClipEncoder, load_openclip
    from stamics_warp.semantics.features import build_encoder

    model, ckpt = tiny_clip
    masks, _ = masks_from_instance_map(frames[1].instance_ids, 10)
    # OpenAI's state-dict layout is open_clip's CLIP layout: the architecture is read off the weights
    openai = load_openclip("", ckpt, EncoderKind.CLIP)
    f = ClipEncoder(openai).encode(frames[1], masks)
    ref = ClipEncoder(model.eval()).encode(frames[1], masks)
    assert torch.allclose(f, ref, atol=1e-3)
    with pytest.raises(ValueError, match="semantics.clip_checkpoint"):
        build_encoder(SemanticsConfig(encoder=EncoderKind.OPENCLIP))
    with pytest.raises(FileNotFoundError, match="missing.bin"):
        load_openclip("ViT-B-32", tmp_path / "missing.bin")
    with pytest.raises(ValueError, match="cannot load model 'ViT-B-32'"):
        load_openclip("ViT-B-32", ckpt)  # a tiny checkpoint is not a ViT-B-32


def test_front_end_with_network_backends(tiny_clip, frames, tmp_path):
    pytest.importorskip("segment_anything")
    from stamics_warp.semantics.backends.clip import ClipEncoder
    from stamics_warp.semantics.backends.sam import SamSegmenter, build_sam_model
    from stamics_warp.semantics.frontend import SemanticFrontEnd

    torch.manual_seed(0)
    seg = SamSegmenter(build_sam_model(_tiny_sam_arch()), points_per_side=4, pred_iou_thresh=0.0,
                       stability_score_thresh=0.0)
    fe = SemanticFrontEnd(SemanticsConfig(window_size=3, min_mask_area=1), segmenter=seg,
                          encoder=ClipEncoder(tiny_clip[0].eval()))
    per_frame, updated = fe.run(frames)
    assert [u.frame_index for u in updated] == [0, 1, 2]
    for u in updated:
        assert u.instance_map.shape == (72, 96) and u.updated
        assert set(np.unique(u.instance_map)) - {0} <= set(u.labels.tolist())
