"""CLIP / OpenCLIP encoders of masked, cropped regions (optional: open-clip-torch).

The paper's latent feature: each mask's bounding box (plus ``crop_padding``), the pixels outside
the mask set to the model's mean colour (so the background does not leak into the feature),
padded to a square, resized to the model's input size and encoded by the image tower.

- EncoderKind.CLIP: an OpenAI CLIP checkpoint file (a TorchScript archive or its state dict);
  the architecture is read off the weights by open_clip.load_openai_model.
- EncoderKind.OPENCLIP: an open_clip model name (built-in, e.g. "ViT-B-32", or
  "local-dir:/path" with open_clip_config.json) plus a weights file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from stamics_warp.data.frame import Frame
from stamics_warp.semantics.backends import require, require_file
from stamics_warp.semantics.backends.crops import masked_square_crops
from stamics_warp.semantics.config import EncoderKind, SemanticsConfig

_OPENAI_MEAN = (0.48145466, 0.4578275, 0.40821073)
_OPENAI_STD = (0.26862954, 0.26130258, 0.27577711)


def load_openclip(model_name: str, checkpoint: str | Path | None, kind: EncoderKind = EncoderKind.OPENCLIP,
                  device: str = "cpu"):
    """Load an image-text model from a local checkpoint.

    Args:
        model_name: open_clip model name (ignored for CLIP, whose architecture comes from the weights).
        checkpoint: weights file; for "local-dir:" names it may be None (the folder holds it).
        kind: CLIP (OpenAI file) or OPENCLIP.
        device: torch device.
    Returns:
        the model in eval mode.
    """
    open_clip = require("open_clip", "open-clip-torch", f"encoder '{EncoderKind(kind).value}'")
    purpose = f"encoder '{EncoderKind(kind).value}'"
    if EncoderKind(kind) == EncoderKind.CLIP:
        path = require_file(checkpoint, "clip_checkpoint", purpose)
        try:
            model = open_clip.load_openai_model(str(path), precision="fp32", device=device)
        except Exception as exc:
            raise ValueError(f"{purpose}: {path} is not an OpenAI CLIP checkpoint: {exc}") from exc
        return model.eval()
    if model_name.startswith("local-dir:"):
        pretrained = None
    else:
        pretrained = str(require_file(checkpoint, "clip_checkpoint", purpose))
    try:
        model = open_clip.create_model(model_name, pretrained=pretrained, device=device)
    except (RuntimeError, AssertionError, KeyError, ValueError) as exc:  # open_clip: strict load, size checks, names
        raise ValueError(f"{purpose}: cannot load model {model_name!r} from {pretrained}: {exc}") from exc
    return model.eval()


class ClipEncoder:
    """Masked-crop image features from a CLIP-style model (see the module docstring).

    Args:
        model: an open_clip model (has ``encode_image``, ``visual.image_size``).
        crop_padding: fraction of the box size added on each side.
        batch_size: crops per forward pass.
        tokenizer: open_clip tokenizer for :meth:`encode_text` (optional).
    """

    def __init__(self, model, crop_padding: float = 0.1, batch_size: int = 32, tokenizer=None) -> None:
        self.model = model
        self.crop_padding = crop_padding
        self.batch_size = batch_size
        self.tokenizer = tokenizer
        size = getattr(model.visual, "image_size", 224)
        self.size = int(size[0] if isinstance(size, (tuple, list)) else size)
        mean = getattr(model.visual, "image_mean", None) or _OPENAI_MEAN
        std = getattr(model.visual, "image_std", None) or _OPENAI_STD
        self.mean = torch.tensor(mean, dtype=torch.float32).view(3, 1, 1)
        self.std = torch.tensor(std, dtype=torch.float32).view(3, 1, 1)

    @classmethod
    def from_config(cls, cfg: SemanticsConfig) -> "ClipEncoder":
        model = load_openclip(cfg.clip_model, cfg.clip_checkpoint, cfg.encoder, cfg.network_device)
        tokenizer = None
        try:
            import open_clip

            tokenizer = open_clip.get_tokenizer(cfg.clip_model if cfg.encoder == EncoderKind.OPENCLIP else "ViT-B-32")
        except Exception:  # text queries are optional; images work without a tokenizer
            tokenizer = None
        return cls(model, cfg.crop_padding, tokenizer=tokenizer)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def crops(self, frame: Frame, masks: torch.Tensor) -> torch.Tensor:
        """Masked, padded square crops of every mask.

        Args:
            frame: the frame; masks: [M, H, W] bool.
        Returns:
            [M, 3, S, S] float32 normalised model inputs.
        """
        x = masked_square_crops(frame.rgb, masks, self.size, self.mean.view(3), self.crop_padding)
        return (x - self.mean) / self.std

    @torch.no_grad()
    def encode(self, frame: Frame, masks: torch.Tensor, c2w: np.ndarray | None = None) -> torch.Tensor:
        """Args: frame; masks [M, H, W] bool; c2w unused. Returns: [M, D] unit features."""
        if masks.shape[0] == 0:
            return torch.zeros((0, int(getattr(self.model, "embed_dim", 0) or self._embed_dim())))
        x = self.crops(frame, masks)
        feats = []
        for i in range(0, x.shape[0], self.batch_size):
            feats.append(self.model.encode_image(x[i:i + self.batch_size].to(self.device)).float().cpu())
        f = torch.cat(feats)
        return f / f.norm(dim=1, keepdim=True).clamp(min=1e-12)

    @torch.no_grad()
    def encode_text(self, prompts: list[str]) -> torch.Tensor:
        """Unit text features, for open-vocabulary queries. Args: prompts. Returns: [P, D]."""
        if self.tokenizer is None:
            raise ValueError("this encoder has no tokenizer; text queries need open_clip's tokenizer for the model")
        t = self.model.encode_text(self.tokenizer(prompts).to(self.device)).float().cpu()
        return t / t.norm(dim=1, keepdim=True).clamp(min=1e-12)

    def _embed_dim(self) -> int:
        with torch.no_grad():
            z = torch.zeros((1, 3, self.size, self.size), device=self.device)
            return int(self.model.encode_image(z).shape[-1])
