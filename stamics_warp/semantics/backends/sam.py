"""SAM and SAM2 automatic-mask segmenters (optional: segment-anything, sam2).

Checkpoints are never downloaded: the user gives their paths (docs/semantics.md lists where the
official ones are published). The architectures are built here from their published sizes, so a
wrong or truncated checkpoint fails with a message naming the file and the mismatching keys.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch

from stamics_warp.data.frame import Frame
from stamics_warp.semantics.backends import (
    load_state_dict_file,
    load_strict,
    require,
    require_file,
)
from stamics_warp.semantics.config import SemanticsConfig


@dataclass(frozen=True)
class SamArchitecture:
    """Sizes of a segment-anything model (the published ones are SAM_ARCHITECTURES)."""

    encoder_embed_dim: int
    encoder_depth: int
    encoder_num_heads: int
    encoder_global_attn_indexes: tuple[int, ...]
    image_size: int = 1024
    patch_size: int = 16
    prompt_embed_dim: int = 256
    window_size: int = 14
    decoder_mlp_dim: int = 2048
    decoder_num_heads: int = 8
    iou_head_hidden_dim: int = 256


SAM_ARCHITECTURES: dict[str, SamArchitecture] = {
    "vit_b": SamArchitecture(768, 12, 12, (2, 5, 8, 11)),
    "vit_l": SamArchitecture(1024, 24, 16, (5, 11, 17, 23)),
    "vit_h": SamArchitecture(1280, 32, 16, (7, 15, 23, 31)),
}


def build_sam_model(arch: SamArchitecture):
    """A randomly initialised segment_anything Sam of the given sizes (eval mode)."""
    sa = require("segment_anything.modeling", "segment-anything", "segmenter 'sam'")
    emb = arch.image_size // arch.patch_size
    model = sa.Sam(
        image_encoder=sa.ImageEncoderViT(
            depth=arch.encoder_depth,
            embed_dim=arch.encoder_embed_dim,
            img_size=arch.image_size,
            mlp_ratio=4,
            norm_layer=partial(torch.nn.LayerNorm, eps=1e-6),
            num_heads=arch.encoder_num_heads,
            patch_size=arch.patch_size,
            qkv_bias=True,
            use_rel_pos=True,
            global_attn_indexes=list(arch.encoder_global_attn_indexes),
            window_size=arch.window_size,
            out_chans=arch.prompt_embed_dim,
        ),
        prompt_encoder=sa.PromptEncoder(
            embed_dim=arch.prompt_embed_dim,
            image_embedding_size=(emb, emb),
            input_image_size=(arch.image_size, arch.image_size),
            mask_in_chans=16,
        ),
        mask_decoder=sa.MaskDecoder(
            num_multimask_outputs=3,
            transformer=sa.TwoWayTransformer(
                depth=2, embedding_dim=arch.prompt_embed_dim, mlp_dim=arch.decoder_mlp_dim,
                num_heads=arch.decoder_num_heads,
            ),
            transformer_dim=arch.prompt_embed_dim,
            iou_head_depth=3,
            iou_head_hidden_dim=arch.iou_head_hidden_dim,
        ),
        pixel_mean=[123.675, 116.28, 103.53],
        pixel_std=[58.395, 57.12, 57.375],
    )
    return model.eval()


def load_sam(checkpoint: str | Path | None, model_type: str | SamArchitecture = "vit_b", device: str = "cpu"):
    """Build a SAM model and load its checkpoint.

    Args:
        checkpoint: path of the .pth state dict (e.g. sam_vit_b_01ec64.pth).
        model_type: "vit_b" | "vit_l" | "vit_h", or a SamArchitecture.
        device: torch device.
    Returns:
        segment_anything.modeling.Sam in eval mode.
    """
    purpose = "segmenter 'sam'"
    if isinstance(model_type, str):
        if model_type not in SAM_ARCHITECTURES:
            raise ValueError(f"{purpose}: unknown semantics.sam_model_type {model_type!r}; one of {sorted(SAM_ARCHITECTURES)}")
        arch = SAM_ARCHITECTURES[model_type]
    else:
        arch = model_type
    path = require_file(checkpoint, "sam_checkpoint", purpose)
    model = build_sam_model(arch)
    load_strict(model, load_state_dict_file(path, purpose), path, purpose)
    return model.to(device)


def _masks_from_records(records: list[dict], h: int, w: int) -> torch.Tensor:
    """Stack the generators' 'segmentation' arrays, largest first. Returns [M, H, W] bool."""
    if not records:
        return torch.zeros((0, h, w), dtype=torch.bool)
    records = sorted(records, key=lambda r: -int(r["area"]))
    return torch.from_numpy(np.stack([np.asarray(r["segmentation"], dtype=bool) for r in records]))


def _to_uint8(frame: Frame) -> np.ndarray:
    return (np.clip(frame.rgb, 0, 1) * 255 + 0.5).astype(np.uint8)


class _AutomaticMaskSegmenter:
    """A segment_anything / sam2 automatic mask generator (``self.generator``) as a segmenter."""

    @torch.no_grad()
    def segment(self, frame: Frame) -> torch.Tensor:
        """Args: frame. Returns: [M, H, W] bool masks (may overlap), largest first."""
        h, w = frame.depth.shape
        return _masks_from_records(self.generator.generate(_to_uint8(frame)), h, w)


class SamSegmenter(_AutomaticMaskSegmenter):
    """segment_anything's SamAutomaticMaskGenerator over the frame's colour image.

    Args:
        model: a loaded Sam.
        points_per_side, pred_iou_thresh, stability_score_thresh: generator settings.
        generator_kwargs: further SamAutomaticMaskGenerator arguments.
    """

    def __init__(self, model, points_per_side: int = 32, pred_iou_thresh: float = 0.88,
                 stability_score_thresh: float = 0.95, **generator_kwargs) -> None:
        sa = require("segment_anything", "segment-anything", "segmenter 'sam'")
        self.generator = sa.SamAutomaticMaskGenerator(
            model, points_per_side=points_per_side, pred_iou_thresh=pred_iou_thresh,
            stability_score_thresh=stability_score_thresh, **generator_kwargs,
        )

    @classmethod
    def from_config(cls, cfg: SemanticsConfig) -> "SamSegmenter":
        model = load_sam(cfg.sam_checkpoint, cfg.sam_model_type, cfg.network_device)
        return cls(model, cfg.points_per_side, cfg.pred_iou_thresh, cfg.stability_score_thresh)


#: Every ``_target_`` a SAM2 model config may name: those of SAM2's own configs (sam2/configs/sam2
#: and sam2/configs/sam2.1, all four sizes; facebookresearch/sam2 at 2b90b9f) and the predictor
#: classes sam2.build_sam substitutes for video. hydra's ``instantiate`` calls whatever a
#: ``_target_`` names (``os.system`` included), so a config is data only within this list.
SAM2_TARGETS = frozenset({
    "sam2.modeling.sam2_base.SAM2Base",
    "sam2.modeling.backbones.image_encoder.ImageEncoder",
    "sam2.modeling.backbones.image_encoder.FpnNeck",
    "sam2.modeling.backbones.hieradet.Hiera",
    "sam2.modeling.position_encoding.PositionEmbeddingSine",
    "sam2.modeling.memory_attention.MemoryAttention",
    "sam2.modeling.memory_attention.MemoryAttentionLayer",
    "sam2.modeling.sam.transformer.RoPEAttention",
    "sam2.modeling.memory_encoder.MemoryEncoder",
    "sam2.modeling.memory_encoder.MaskDownSampler",
    "sam2.modeling.memory_encoder.Fuser",
    "sam2.modeling.memory_encoder.CXBlock",
    "sam2.sam2_video_predictor.SAM2VideoPredictor",
    "sam2.sam2_video_predictor.SAM2VideoPredictorVOS",
})
_TARGET_KEY = "_target_"


def check_sam2_targets(tree, source: str, where: str = "") -> None:
    """Refuse a SAM2 config that names a ``_target_`` outside :data:`SAM2_TARGETS`.

    Args:
        tree: the config as plain dicts and lists (``yaml.safe_load``, ``OmegaConf.to_container``).
        source: the file (and overrides) it came from, for the message.
        where: dotted key of ``tree`` inside the whole config.
    Raises:
        ValueError: naming the file, the key and the target.
    """
    if isinstance(tree, dict):
        for key, value in tree.items():
            name = f"{where}.{key}" if where else str(key)
            if key == _TARGET_KEY and not (isinstance(value, str) and value in SAM2_TARGETS):
                raise ValueError(f"segmenter 'sam2': {source}: {name} = {value!r} is not one of SAM2's model classes; "
                                 "refusing to build it (hydra would call whatever a _target_ names)")
            check_sam2_targets(value, source, name)
    elif isinstance(tree, list):
        for i, value in enumerate(tree):
            check_sam2_targets(value, source, f"{where}[{i}]")


def _check_override_targets(overrides: list[str], source: str) -> None:
    """The ``..._target_=value`` overrides, checked before OmegaConf is imported (values parsed
    as YAML, as OmegaConf's dotlists are)."""
    import yaml

    for item in overrides:
        key, _, value = item.partition("=")
        key = key.strip().lstrip("+~")  # hydra's append / delete prefixes
        parent, _, last = key.rpartition(".")
        if last == _TARGET_KEY:
            try:
                parsed = yaml.safe_load(value)
            except yaml.YAMLError:
                parsed = value
            check_sam2_targets({_TARGET_KEY: parsed}, f"{source} (override {item!r})", parent)


def read_sam2_config(path: Path) -> dict:
    """A SAM2 model yaml as plain data, its ``_target_``s checked (:func:`check_sam2_targets`).

    Needs neither sam2 nor hydra: a config is refused before either is imported.

    Raises:
        ValueError: not YAML, not a mapping, or a target outside :data:`SAM2_TARGETS`.
    """
    import yaml

    try:
        tree = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ValueError(f"segmenter 'sam2': {path}: not a YAML config ({type(exc).__name__})") from None
    if not isinstance(tree, dict):
        raise ValueError(f"segmenter 'sam2': {path}: a SAM2 config is a mapping with a 'model' key")
    check_sam2_targets(tree, str(path))
    return tree


def _sam2_config_path(config: str | Path) -> Path:
    """A sam2 model yaml: a file on disk, or a config shipped inside the sam2 package."""
    p = Path(config).expanduser()
    if p.is_file():
        return p
    sam2 = require("sam2", "sam2", "segmenter 'sam2'")
    shipped = Path(sam2.__path__[0]) / str(config)
    if shipped.is_file():
        return shipped
    raise FileNotFoundError(
        f"segmenter 'sam2': semantics.sam2_config {config} is neither a file nor a config shipped with sam2 "
        f"(e.g. configs/sam2.1/sam2.1_hiera_t.yaml)"
    )


def build_sam2_model(config: str | Path, overrides: list[str] | None = None, video: bool = False):
    """Instantiate a (random) SAM2 model from its yaml, as sam2.build_sam does, without hydra's search path.

    The config is data: every ``_target_`` it (or an override) names must be one of SAM2's own
    model classes (:data:`SAM2_TARGETS`), checked on the file before sam2 or hydra is imported
    and again on the merged, resolved config just before hydra instantiates it.

    Args:
        config: yaml path or shipped config name.
        overrides: OmegaConf dotlist overrides ("model.image_size=256").
        video: build the SAM2VideoPredictor class (memory-bank propagation) instead of SAM2Base.
    Raises:
        ValueError: a ``_target_`` outside :data:`SAM2_TARGETS` (file and key named), or not YAML.
        FileNotFoundError / ImportError: no such config, or sam2 missing.
    """
    path = _sam2_config_path(config)
    read_sam2_config(path)
    _check_override_targets(list(overrides or []), str(path))
    require("sam2", "sam2", "segmenter 'sam2'")
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(str(path))
    extra = [
        # the post-processing sam2.build_sam applies for inference
        "model.sam_mask_decoder_extra_args.dynamic_multimask_via_stability=true",
        "model.sam_mask_decoder_extra_args.dynamic_multimask_stability_delta=0.05",
        "model.sam_mask_decoder_extra_args.dynamic_multimask_stability_thresh=0.98",
    ]
    if video:
        extra += [
            "model._target_=sam2.sam2_video_predictor.SAM2VideoPredictor",
            "model.binarize_mask_from_pts_for_mem_enc=true",
            "model.fill_hole_area=8",
        ]
    cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(extra + list(overrides or [])))
    OmegaConf.resolve(cfg)
    # what hydra will call, after overrides and interpolations: the same rule
    check_sam2_targets(OmegaConf.to_container(cfg, resolve=True), f"{path} with overrides {list(overrides or [])}")
    return instantiate(cfg.model, _recursive_=True).eval()


def load_sam2(checkpoint: str | Path | None, config: str | Path, device: str = "cpu",
              overrides: list[str] | None = None, video: bool = False):
    """Build a SAM2 model from its yaml and load the checkpoint ({'model': state_dict} or a bare state dict)."""
    purpose = "segmenter 'sam2'"
    path = require_file(checkpoint, "sam2_checkpoint", purpose)
    model = build_sam2_model(config, overrides, video=video)
    load_strict(model, load_state_dict_file(path, purpose), path, purpose)
    return model.to(device)


class Sam2Segmenter(_AutomaticMaskSegmenter):
    """sam2's SAM2AutomaticMaskGenerator over the frame's colour image (image mode, per frame).

    Across frames, the instance memory bank of the tracker plays the role of SAM2's memory;
    Sam2VideoPropagator runs SAM2's own video memory over a window, for offline use.
    """

    def __init__(self, model, points_per_side: int = 32, pred_iou_thresh: float = 0.8,
                 stability_score_thresh: float = 0.95, **generator_kwargs) -> None:
        require("sam2", "sam2", "segmenter 'sam2'")
        from sam2.automatic_mask_generator import SAM2AutomaticMaskGenerator

        self.generator = SAM2AutomaticMaskGenerator(
            model, points_per_side=points_per_side, pred_iou_thresh=pred_iou_thresh,
            stability_score_thresh=stability_score_thresh, **generator_kwargs,
        )
        # sam2's image predictor assumes a 1024 px model; the feature sizes follow the model's own
        size = int(model.image_size)
        self.generator.predictor._bb_feat_sizes = [(size // 4,) * 2, (size // 8,) * 2, (size // 16,) * 2]

    @classmethod
    def from_config(cls, cfg: SemanticsConfig) -> "Sam2Segmenter":
        model = load_sam2(cfg.sam2_checkpoint, cfg.sam2_config, cfg.network_device)
        return cls(model, cfg.points_per_side, cfg.pred_iou_thresh, cfg.stability_score_thresh)
