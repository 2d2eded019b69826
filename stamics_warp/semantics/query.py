"""Queries on a finished run's semantic map: by text, by CLIP relevancy, by example pixel.

A run (stamics_warp.slam) leaves ``checkpoint.pt`` (the map, each Gaussian's decoded instance,
the estimated poses) and ``semantics/instances.json`` (every instance's class, name, confidence and
candidate words, semantics.naming). Queries rank instances:

- text: a term means indoor words (naming.Vocabulary: the word, its synonyms, ImageNet's names);
  an instance's score is the largest of 1.0 when the data's labels name it so, and the
  probability its views give those words (its candidates). Instances whose class name contains
  the term as a word also match (1.0 for labels, the confidence for a classifier's name).
- CLIP relevancy (runs made with ``encoder: clip|openclip``): LERF's relevancy of the text
  embedding against each instance's mean CLIP feature, with the canonical phrases "object",
  "things", "stuff", "texture" as negatives.
- pixel: the instance the map renders at a pixel of a frame (the frame's estimated pose).
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from stamics_warp.run_folder import INSTANCES_NAME, TARGETS_DIR
from stamics_warp.semantics.vocabulary import Vocabulary, normalise_term

if TYPE_CHECKING:  # torch and the map load only where a query needs them: a text query runs without
    import torch

    from stamics_warp.camera import Intrinsics
    from stamics_warp.gaussians import GaussianMap
    from stamics_warp.gravity import UpDirection
    from stamics_warp.semantics.codes import InstanceCodes

#: Where a run keeps its instance table.
INSTANCE_TABLE = Path(TARGETS_DIR) / INSTANCES_NAME

#: LERF's canonical negatives (Kerr et al. 2023) and its softmax temperature.
CANONICAL_PHRASES = ("object", "things", "stuff", "texture")
RELEVANCY_TEMPERATURE = 10.0


@dataclass
class InstanceRow:
    """One row of ``semantics/instances.json``."""

    id: int
    name: str
    class_name: str
    source: str
    confidence: float
    candidates: list[tuple[str, float]]
    gaussians: int
    views: int = 0


@dataclass
class Match:
    """A ranked answer.

    Attributes:
        instance: the instance's row.
        score: in [0, 1], higher is better.
        reason: why it matched ("labels: ball", "candidate keyboard 0.41", "CLIP relevancy").
    """

    instance: InstanceRow
    score: float
    reason: str


@dataclass
class RunMap:
    """What a query needs of a finished run.

    Attributes:
        folder: the run's output folder.
        gmap: the Gaussian map (CPU) with decoded ``instance_ids``.
        poses_c2w: [T, 4, 4] estimated camera-to-world poses.
        intrinsics: the camera.
        instances: id -> row of the instance table.
        codes: the run's instance codes (decode the map's rendered channels).
        clip_features: id -> [D] unit mean CLIP feature (runs with a CLIP encoder), else empty.
        encoder: the run's semantics.encoder.
        known_up: the up direction the run's dataset knew (exports are levelled with it), or None.
    """

    folder: Path
    gmap: GaussianMap
    poses_c2w: np.ndarray
    intrinsics: Intrinsics
    instances: dict[int, InstanceRow]
    codes: InstanceCodes
    clip_features: dict[int, torch.Tensor] = field(default_factory=dict)
    encoder: str = "handcrafted"
    known_up: UpDirection | None = None

    def gaussians_of(self, ids: list[int]) -> torch.Tensor:
        """[N] bool: the Gaussians decoded as any of ``ids``."""
        import torch

        return torch.isin(self.gmap.instance_ids, torch.tensor(ids, dtype=torch.int64))

    def known_names(self) -> list[str]:
        return sorted({r.class_name for r in self.instances.values()})


def load_instance_table(folder: str | Path) -> dict[int, InstanceRow]:
    """A run's ``semantics/instances.json`` (no torch needed).

    Raises:
        FileNotFoundError / ValueError: naming the missing folder or file, or the malformed file.
    """
    folder = Path(folder).expanduser()
    if not folder.is_dir():
        raise FileNotFoundError(f"run folder not found: {folder}")
    path = folder / INSTANCE_TABLE
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: the run has no instance table (a run without semantics, "
                                "or one made before instance tables existed: rerun it)")
    try:
        rows = json.loads(path.read_text())["instances"]
        return {int(r["id"]): InstanceRow(int(r["id"]), str(r["name"]), str(r["class"]), str(r["source"]),
                                          float(r["confidence"]), [(str(w), float(p)) for w, p in r["candidates"]],
                                          int(r["gaussians"]), int(r.get("views", 0))) for r in rows}
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not an instance table ({type(exc).__name__}: {exc})") from None


def load_run(folder: str | Path, instances: dict[int, InstanceRow] | None = None) -> RunMap:
    """Load a finished run for queries that need the map (render, export, pixel, CLIP).

    Args:
        folder: a SLAM output folder with checkpoint.pt and semantics/instances.json.
        instances: the instance table when already read.
    Raises:
        FileNotFoundError / ValueError: naming the missing or malformed file.
    """
    import torch

    from stamics_warp.export.checkpoint import CHECKPOINT_NAME, load_checkpoint_for_export
    from stamics_warp.semantics.codes import InstanceCodes

    folder = Path(folder).expanduser()
    instances = load_instance_table(folder) if instances is None else instances
    gmap, poses, intrinsics, known_up = load_checkpoint_for_export(folder)
    if poses is None or intrinsics is None:
        raise ValueError(f"{folder / CHECKPOINT_NAME}: no trajectory or camera; queries need a SLAM run's checkpoint")
    payload = torch.load(str(folder / CHECKPOINT_NAME), map_location="cpu", weights_only=True)
    if not payload.get("semantics"):
        raise ValueError(f"{folder / CHECKPOINT_NAME}: a run without semantics (semantics.enabled was false)")
    codes = InstanceCodes.from_state_dict(payload["semantics"]["codes"])
    encoder = str(payload.get("config", {}).get("semantics", {}).get("encoder", "handcrafted"))
    clip = instance_mean_features(payload["semantics"]) if encoder in ("clip", "openclip") else {}
    return RunMap(folder, gmap, poses, intrinsics, instances, codes, clip, encoder, known_up)


def instance_mean_features(semantics_state: dict | None) -> dict[int, torch.Tensor]:
    """Each instance's unit mean feature over the tracker's memory bank (checkpoint semantics)."""
    if not semantics_state:
        return {}
    memory = semantics_state["frontend"]["tracker"]["memory"]
    feats, owners = memory["features"].float(), memory["owners"].long()
    out = {}
    for i in owners.unique().tolist():
        f = feats[owners == i].mean(0)
        out[int(i)] = f / f.norm().clamp(min=1e-12)
    return out


def text_query(instances: dict[int, InstanceRow], query: str, vocabulary: Vocabulary | None = None,
               min_score: float = 0.05) -> list[Match]:
    """Instances matching a text query, best first (see the module docstring).

    Args:
        instances: the run's instance table.
        query: free text ("keyboard", "the Sofa").
        vocabulary: the words (default: ImageNet folded into indoor words).
        min_score: matches scoring less are left out.
    Raises:
        ValueError: an empty query.
    """
    vocabulary = vocabulary or Vocabulary()
    term = re.sub(r"^(the|a|an)\s+", "", normalise_term(query))
    if not term:
        raise ValueError("empty query: give a word such as 'keyboard', or --pixel FRAME U V")
    words = set(vocabulary.words_for(term))
    pattern = re.compile(rf"\b{re.escape(term)}\b")
    out = []
    for row in instances.values():
        best, reason = 0.0, ""
        cls = normalise_term(row.class_name)
        if row.source != "none" and (pattern.search(cls) or cls in {normalise_term(w) for w in words}):
            best = 1.0 if row.source == "labels" else row.confidence
            reason = f"{row.source}: {row.class_name}"
        cand = sum(p for w, p in row.candidates if w in words)
        if cand > best:
            best, reason = cand, "candidates " + ", ".join(f"{w} {p:.2f}" for w, p in row.candidates if w in words)
        if best >= min_score:
            out.append(Match(row, float(best), reason))
    return sorted(out, key=lambda m: (-m.score, -m.instance.gaussians, m.instance.id))


def clip_relevancy(text: torch.Tensor, instance_features: torch.Tensor, canonical: torch.Tensor,
                   temperature: float = RELEVANCY_TEMPERATURE) -> torch.Tensor:
    """LERF's relevancy: min over canonical phrases of the pairwise softmax of query vs phrase.

    Args:
        text: [D] unit text embedding of the query.
        instance_features: [K, D] unit image features.
        canonical: [P, D] unit text embeddings of the canonical phrases.
    Returns:
        [K] relevancy in (0, 1); above 0.5 the query beats every canonical phrase.
    """
    import torch

    if text.ndim != 1 or instance_features.ndim != 2 or canonical.ndim != 2:
        raise ValueError(f"clip_relevancy: expected [D], [K, D], [P, D]; got {tuple(text.shape)}, "
                         f"{tuple(instance_features.shape)}, {tuple(canonical.shape)}")
    if not (text.shape[0] == instance_features.shape[1] == canonical.shape[1]):
        raise ValueError(f"clip_relevancy: feature widths differ ({text.shape[0]}, {instance_features.shape[1]}, "
                         f"{canonical.shape[1]}): the CLIP model is not the run's")
    q = instance_features @ text  # [K]
    c = instance_features @ canonical.T  # [K, P]
    pair = torch.sigmoid(temperature * (q[:, None] - c))  # = exp(q) / (exp(q) + exp(c))
    return pair.min(dim=1).values


def clip_query(run: RunMap, query: str, encoder, min_score: float = 0.5) -> list[Match]:
    """Rank instances by CLIP relevancy (``encoder``: a ClipEncoder with a tokenizer)."""
    import torch

    if not run.clip_features:
        raise ValueError(f"{run.folder}: the run was made with encoder {run.encoder!r}; CLIP relevancy needs a run "
                         "with semantics.encoder clip or openclip")
    ids = sorted(run.clip_features)
    feats = torch.stack([run.clip_features[i] for i in ids])
    emb = encoder.encode_text([query, *CANONICAL_PHRASES])
    rel = clip_relevancy(emb[0], feats, emb[1:])
    out = [Match(run.instances[i], float(r), "CLIP relevancy") for i, r in zip(ids, rel.tolist())
           if i in run.instances and r >= min_score]
    return sorted(out, key=lambda m: -m.score)


def pixel_query(run: RunMap, frame: int, u: int, v: int, device: str = "cpu") -> Match | None:
    """The instance the map renders at pixel (u, v) of a frame.

    Args:
        run: the run.
        frame: index into the run's trajectory.
        u, v: column and row in the run's image size.
    Returns:
        the match (score = the decoded projection on its code), or None when the pixel shows no instance.
    Raises:
        ValueError: a frame or pixel outside the run.
    """
    n = len(run.poses_c2w)
    if not 0 <= frame < n:
        raise ValueError(f"frame {frame} is outside the run's trajectory (0..{n - 1})")
    w, h = run.intrinsics.width, run.intrinsics.height
    if not (0 <= u < w and 0 <= v < h):
        raise ValueError(f"pixel ({u}, {v}) is outside the {w}x{h} image (u in 0..{w - 1}, v in 0..{h - 1})")
    ids, _ = render_instances(run, frame, device)
    i = int(ids[v, u])
    if i <= 0:
        return None
    row = run.instances.get(i)
    if row is None:
        row = InstanceRow(i, f"instance_{i}", f"instance_{i}", "none", 0.0, [], int((run.gmap.instance_ids == i).sum()))
    return Match(row, 1.0, f"pixel ({u}, {v}) of frame {frame}")


def render_instances(run: RunMap, frame: int, device: str = "cpu", width: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Render the map at a frame's estimated pose and decode its semantic channels.

    Args:
        run: the run; frame: index into its trajectory; device: torch device.
        width: render this many pixels across (the run's camera scaled; None: the run's size).
    Returns:
        ids [H, W] int64 (0 = none; map_semantics.decode_render) and colour [H, W, 3] float32 in [0, 1].
    """
    import torch

    from stamics_warp.render import RenderSettings, render
    from stamics_warp.semantics.map_semantics import decode_render

    g = run.gmap
    dev = torch.device(device)
    k = run.intrinsics
    if width is not None and width != k.width:
        k = k.scaled(width, int(round(k.height * width / k.width)))
    w2c = torch.linalg.inv(torch.as_tensor(run.poses_c2w[frame], dtype=torch.float64)).float().to(dev)
    with torch.no_grad():
        out = render(g.means.to(dev), g.log_radii.to(dev), g.opacity_logits.to(dev), g.colors.to(dev),
                     g.features.to(dev), w2c, k, RenderSettings())
        ids = decode_render(run.codes, out.features, out.silhouette)
    return ids.cpu().numpy().astype(np.int64), out.color.clamp(0, 1).cpu().numpy()


def best_view(run: RunMap, ids: list[int]) -> int:
    """The frame whose camera sees the most of these instances' Gaussians (centres in the image, in front)."""
    import torch

    sel = run.gaussians_of(ids)
    pts = run.gmap.means[sel].double()
    if pts.shape[0] == 0:
        return 0
    if pts.shape[0] > 20000:  # a sample is enough to choose a view
        pts = pts[torch.randperm(pts.shape[0], generator=torch.Generator().manual_seed(0))[:20000]]
    k = run.intrinsics
    w2c = torch.linalg.inv(torch.as_tensor(run.poses_c2w, dtype=torch.float64))  # [T, 4, 4]
    cam = torch.einsum("tij,nj->tni", w2c[:, :3, :3], pts) + w2c[:, None, :3, 3]  # [T, N, 3]
    z = cam[..., 2]
    u = k.fx * cam[..., 0] / z.clamp(min=1e-6) + k.cx
    v = k.fy * cam[..., 1] / z.clamp(min=1e-6) + k.cy
    inside = (z > 0.05) & (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
    # prefer views that see the instance whole and near the image centre
    centred = inside.double() * (1.0 - 0.5 * ((u - k.cx).abs() / k.width + (v - k.cy).abs() / k.height))
    return int(centred.sum(1).argmax())


def highlight(colour: np.ndarray, ids: np.ndarray, matches: list[Match]) -> np.ndarray:
    """A picture of the render with the matches tinted, outlined and labelled, the rest greyed.

    Args:
        colour: [H, W, 3] float in [0, 1]; ids: [H, W] rendered instances.
    Returns:
        [H, W, 3] uint8 RGB.
    """
    import cv2

    from stamics_warp.semantics.visualize import colourise

    shown = np.where(np.isin(ids, [m.instance.id for m in matches]), ids, 0)
    grey = np.repeat(colour.mean(axis=2, keepdims=True), 3, axis=2) * 0.6
    base = np.where(shown[..., None] > 0, colour, grey)
    img = colourise(shown, base, alpha=0.5, labels={m.instance.id: f"{m.instance.name} {m.score:.2f}" for m in matches})
    for m in matches:
        sel = (shown == m.instance.id).astype(np.uint8)
        contours, _ = cv2.findContours(sel, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, contours, -1, (255, 255, 255), 1)
    return img
