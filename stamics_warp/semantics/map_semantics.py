"""Semantics in the map: the front end inside the SLAM loop, the frames' semantic targets, and
the instance ids decoded from the map's channels.

Per frame, after tracking (stamics_warp.slam):

1. ``rendered_ids(render, depth)``: the instance ids the map shows at the tracked pose (its
   channels decoded, where the map covers the pixel and its depth agrees with the frame's);
2. ``observe(frame, c2w, map_ids)``: the front end labels the frame's masks with the tracked
   pose (``map_ids`` as the association's prior); its per-frame labels are the frame's target at
   once. When the consistency graph closes a window, S_updated replaces the targets of that
   window's frames (keyframes included), ids merged into others are renamed everywhere
   (targets, and the Gaussians: ``recode_merged``), and the window's frames are handed back for
   the mapper's consistency iterations (``pop_closed``).
3. ``decode_gaussians(gmap)``: each Gaussian's instance and class ids from its own channels.

Targets live as [H, W] int64 id images on the map's device, and only for the frames still held
(keyframes, and the frames of the open window); every frame's final target is also written to
``<out>/semantics/instance%06d.png`` (uint16 S_updated, written once its window has closed; a
later merge is recorded in ``aliases`` rather than by rewriting files).
"""
from __future__ import annotations

import json
import warnings
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import cv2
import numpy as np
import torch

from stamics_warp.atomic import write_image, write_text
from stamics_warp.data.frame import Frame
from stamics_warp.data.labels import SceneLabels
from stamics_warp.run_folder import ALIASES_NAME, INSTANCES_NAME, TARGETS_DIR  # where a run keeps its targets
from stamics_warp.semantics.codes import InstanceCodes
from stamics_warp.semantics.config import SemanticsConfig, downsample_factor
from stamics_warp.semantics.frontend import SemanticFrontEnd
from stamics_warp.semantics.naming import InstanceName, InstanceNamer, build_classifier

#: Depth agreement (relative) a pixel of the map's render needs to vote in the association prior.
PRIOR_DEPTH_TOLERANCE = 0.05
#: Silhouette a pixel of the map's render needs to vote in the association prior.
PRIOR_MIN_SILHOUETTE = 0.9
#: Silhouette below which a pixel of a decoded render shows no instance.
RENDER_MIN_SILHOUETTE = 0.5
#: A predicted instance takes a ground-truth instance's class when it covers it on more than this
#: share of the predicted instance's pixels.
NAME_MAJORITY = 0.5
#: A frame's labels count as changed by the graph when S_updated differs from its per-frame
#: labels on more than this share of its labelled pixels (its consistency iterations then run).
CHANGED_SHARE = 0.005


@dataclass
class SemanticTarget:
    """One frame's semantic target.

    Attributes:
        ids: [H, W] int64 instance id per pixel (0 = no target), on the map's device.
        updated: True once it is the consistency graph's S_updated (the frame's window closed).
    """

    ids: torch.Tensor
    updated: bool = False


@dataclass
class PendingObservation:
    """A frame handed to the front end whose labels are still to be made (``MapSemantics.begin``).

    Attributes:
        frame: the frame; small / factor: what the front end sees of it (``working_frame``).
        w2c: [4, 4] its tracked world-to-camera, on the host (filled by a non-blocking copy on CUDA).
        prior: [h, w] int64 the ids the map shows at the front end's resolution, on the host
            (likewise), or None.
        ready: CUDA event after which ``w2c`` and ``prior`` are filled (None on the CPU).
    """

    frame: Frame
    small: Frame
    factor: int
    w2c: torch.Tensor
    prior: torch.Tensor | None
    ready: "torch.cuda.Event | None" = None


class NameSource(str, Enum):
    """Where an instance's class name comes from."""

    LABELS = "labels"  # the data's ground truth (labels.json), through the instance it covers
    IMAGENET = "imagenet"  # the classifier's aggregated word (semantics.naming)
    NONE = "none"  # nothing: instance_<id>


@dataclass
class InstanceClass:
    """What an instance is called.

    Attributes:
        class_id: the run's class id (the labels table's where it names the instance).
        class_name: its name (``instance_<id>`` where nothing names it).
        source: where the name comes from (NameSource).
        confidence: the name's aggregated probability (1 for LABELS, 0 for NONE).
        name: what the classifier made of it (also where the labels or the threshold won), or None.
    """

    class_id: int
    class_name: str
    source: NameSource
    confidence: float = 0.0
    name: InstanceName | None = None


def encode_id_image(ids: np.ndarray | torch.Tensor) -> torch.Tensor:
    """A [H, W] id image (ids < 65536) as PNG bytes in a uint8 tensor (for checkpoints)."""
    a = ids.cpu().numpy() if isinstance(ids, torch.Tensor) else np.asarray(ids)
    if a.size and (a.min() < 0 or a.max() > 65535):
        raise ValueError(f"instance ids must lie in 0..65535 to be stored, got {a.min()}..{a.max()}")
    ok, buf = cv2.imencode(".png", a.astype(np.uint16))
    if not ok:
        raise RuntimeError("PNG encoding of an id image failed")
    return torch.from_numpy(buf.reshape(-1).copy())


def decode_id_image(data: torch.Tensor, source: str = "checkpoint") -> np.ndarray:
    """Inverse of :func:`encode_id_image`. Returns [H, W] int64."""
    img = cv2.imdecode(data.numpy().astype(np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2:
        raise ValueError(f"{source}: a stored instance image is corrupt")
    return img.astype(np.int64)


def instance_name(i: int, named: InstanceClass | None) -> str:
    """An instance's label: ``<class>_<id>`` where something names its class, else ``instance_<id>``."""
    return f"{named.class_name}_{i}" if named is not None and named.source != NameSource.NONE else f"instance_{i}"


def resolve_alias(i: int, aliases: dict[int, int]) -> int:
    seen = set()
    while i in aliases and i not in seen:
        seen.add(i)
        i = aliases[i]
    return i


def block_pixels(h: int, w: int, factor: int) -> tuple[slice, slice]:
    """The index of the first pixel of each ``factor`` x ``factor`` block of an [h, w]-block image:
    the pixels a frame keeps at the front end's size (:func:`working_frame`)."""
    return slice(0, h * factor, factor), slice(0, w * factor, factor)


def working_frame(frame: Frame, width: int) -> tuple[Frame, int]:
    """The frame the front end sees: downsampled by an integer factor to about ``width`` pixels
    across (colour by area, depth and ground-truth instances by taking each block's first
    pixel, as the RGB-D segmenter does itself). Returns (frame, factor)."""
    H, W = frame.depth.shape
    s = downsample_factor(W, width)
    if s == 1:
        return frame, 1
    h, w = H // s, W // s
    sub = block_pixels(h, w, s)
    return Frame(index=frame.index, timestamp=frame.timestamp,
                 rgb=cv2.resize(frame.rgb, (w, h), interpolation=cv2.INTER_AREA),
                 depth=np.ascontiguousarray(frame.depth[sub]), intrinsics=frame.intrinsics.scaled(w, h), c2w=frame.c2w,
                 instance_ids=None if frame.instance_ids is None else np.ascontiguousarray(frame.instance_ids[sub]),
                 instance_classes=frame.instance_classes), s


def upsample_ids(ids: np.ndarray | torch.Tensor, factor: int, shape: tuple[int, int]) -> np.ndarray | torch.Tensor:
    """[H, W] id image of a frame downsampled by ``factor`` (:func:`working_frame`) at full size
    ``shape``: each block repeated, rows and columns past the last whole block copying their
    neighbours. A numpy array or a tensor (on its device) in, the same kind out."""
    if factor == 1 and tuple(ids.shape) == tuple(shape):
        return ids
    h, w = ids.shape
    if isinstance(ids, torch.Tensor):
        rows = torch.div(torch.arange(shape[0], device=ids.device), factor, rounding_mode="floor").clamp_max(h - 1)
        cols = torch.div(torch.arange(shape[1], device=ids.device), factor, rounding_mode="floor").clamp_max(w - 1)
    else:
        rows = np.minimum(np.arange(shape[0]) // factor, h - 1)
        cols = np.minimum(np.arange(shape[1]) // factor, w - 1)
    return ids[rows[:, None], cols[None, :]]


def write_target(path: Path, small_ids: np.ndarray, factor: int, shape: tuple[int, int]) -> None:
    """Write a frame's final target (uint16 PNG at the frame's size) from the front end's ids."""
    write_image(path, upsample_ids(small_ids, factor, shape).astype(np.uint16))


def block_weights(factor: int, small_shape: tuple[int, int], shape: tuple[int, int]) -> np.ndarray:
    """[h, w] how many full-size pixels each pixel of a downsampled id image stands for
    (:func:`upsample_ids`): factor^2, more along the last row and column."""
    rows = np.full(small_shape[0], factor, np.int64)
    cols = np.full(small_shape[1], factor, np.int64)
    rows[-1] += shape[0] - factor * small_shape[0]
    cols[-1] += shape[1] - factor * small_shape[1]
    return rows[:, None] * cols[None, :]


def compact_ids(ids: np.ndarray) -> np.ndarray:
    """The same ids in the smallest integer type that holds them exactly (uint16, int32 or int64).

    An evaluation holds every frame's id images until its sequence figures are computed: at
    int64 that was 1.6 MB a frame at 600x340, 3.2 GB for each kind of image over 2000 frames.
    """
    ids = np.asarray(ids)
    if ids.size == 0:
        return ids.astype(np.uint16)
    lo, hi = int(ids.min()), int(ids.max())
    for dtype in (np.uint16, np.int32):
        info = np.iinfo(dtype)
        if info.min <= lo and hi <= info.max:
            return ids.astype(dtype, copy=False)
    return ids.astype(np.int64, copy=False)


def read_targets(out_dir: str | Path, frames: list[int]) -> dict[int, np.ndarray]:
    """The final targets a run wrote (``<out>/semantics``), merges applied.

    Returns:
        frame index -> [H, W] ids (compact_ids: uint16 unless merges name larger ids), for the
        requested frames that have a target file.
    """
    folder = Path(out_dir) / TARGETS_DIR
    aliases: dict[int, int] = {}
    alias_file = folder / ALIASES_NAME
    if alias_file.is_file():
        try:
            aliases = {int(k): int(v) for k, v in json.loads(alias_file.read_text()).items()}
        except (ValueError, AttributeError) as exc:
            raise ValueError(f"{alias_file}: not a valid alias table ({exc})") from None
    out = {}
    for i in frames:
        path = folder / f"instance{i:06d}.png"
        if not path.is_file():
            continue
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None or img.ndim != 2:
            raise ValueError(f"{path}: cannot read the instance image")
        ids = img.astype(np.int64)
        if aliases:
            uniq, inv = np.unique(ids, return_inverse=True)
            ids = np.array([resolve_alias(int(u), aliases) for u in uniq], np.int64)[inv].reshape(ids.shape)
        out[i] = compact_ids(ids)
    return out


def decode_render(codes: InstanceCodes, features: torch.Tensor, silhouette: torch.Tensor,
                  min_silhouette: float = RENDER_MIN_SILHOUETTE) -> torch.Tensor:
    """The map's instance render: each pixel's rendered S divided by its silhouette, decoded.

    Args:
        codes: the instances' codes.
        features: [H, W, C] rendered S; silhouette: [H, W].
        min_silhouette: pixels the map covers less than this show no id.
    Returns:
        [H, W] int64 ids on the render's device (0 = none).
    """
    sil = silhouette.detach()
    ids = codes.decode(features.detach() / sil.clamp_min(1e-3).unsqueeze(-1))
    return torch.where(sil >= min_silhouette, ids, torch.zeros_like(ids))


class MapSemantics:
    """The SLAM loop's semantic state (see the module docstring).

    Args:
        cfg: the semantics config (``enabled`` is the caller's business).
        device: the map's device.
        out_dir: the run's output folder (targets are written to ``out_dir/semantics``), or
            None to write nothing.
        labels: the data's instance/class table (labels.json), used to name instances.
        frontend: a ready front end (default: built from ``cfg``).
        background: segment frames in a worker thread (``prefetch``) while the caller tracks
            them: on a GPU the host mostly waits during tracking, and the segmenter needs no pose.
    """

    def __init__(self, cfg: SemanticsConfig, device: torch.device, out_dir: str | Path | None = None,
                 labels: SceneLabels | None = None, frontend: SemanticFrontEnd | None = None,
                 background: bool = False) -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        self.frontend = frontend if frontend is not None else SemanticFrontEnd(cfg)
        if self.frontend.classifier is None:
            self.frontend.classifier = build_classifier(cfg, self.frontend.encoder)
        self.namer = InstanceNamer(cfg.naming) if self.frontend.classifier is not None else None
        self.codes = InstanceCodes(cfg.channels, min_dot=cfg.decode_min_dot)
        self.labels = labels
        self.targets: dict[int, SemanticTarget] = {}
        self.open_window: list[int] = []  # frames labelled but not yet updated
        self.closed: list[int] = []  # frames of windows closed since pop_closed()
        self.changed: list[int] = []  # ... among them those whose labels the graph changed
        self.aliases: dict[int, int] = {}  # src -> dst of every merge
        self.skipped: list[int] = []  # frames skipped for semantics (warned)
        self._votes: dict[tuple[int, int], int] = {}  # (predicted id, gt id) -> pixels, for names
        self._pending_merges: dict[int, int] = {}
        self._gt: dict[int, np.ndarray] = {}  # ground-truth instances of the open window's frames
        self._shape: tuple[int, int] | None = None  # the frames' full size
        self._worker = ThreadPoolExecutor(1, thread_name_prefix="segment") if background else None
        self._segmenting: tuple[int, Future] | None = None
        self._working: tuple[int, Frame, int] | None = None  # (index, small frame, factor) of the prefetched frame
        self._small: dict[int, np.ndarray] = {}  # per-frame labels of the open window at the front end's size
        # targets' PNGs are encoded and written beside the loop (cv2 leaves the GIL); waited for
        # before a checkpoint and at the end
        self._writer = ThreadPoolExecutor(1, thread_name_prefix="write-targets")
        self._writes: list[Future] = []
        self.folder = Path(out_dir) / TARGETS_DIR if out_dir is not None else None
        if self.folder is not None:
            self.folder.mkdir(parents=True, exist_ok=True)

    # ------------------------------------------------------------------ per frame
    def rendered_ids(self, features: torch.Tensor, silhouette: torch.Tensor, depth_render: torch.Tensor | None = None,
                     depth_obs: torch.Tensor | None = None) -> torch.Tensor:
        """The instance ids a render shows.

        Args:
            features: [H, W, C] rendered S; silhouette: [H, W].
            depth_render: [H, W] rendered depth (raw sum) and depth_obs: [H, W] observed; with
                both, only pixels whose depths agree (within 5%) and that the map covers (0.9)
                show an id: the prior for the association. Without, every pixel the map covers
                at least half shows its decoded id: the map's instance render.
        Returns:
            [H, W] int64 ids on the render's device (0 = none).
        """
        if depth_render is None or depth_obs is None:
            return decode_render(self.codes, features, silhouette)
        ids = decode_render(self.codes, features, silhouette, PRIOR_MIN_SILHOUETTE)
        mean_depth = depth_render.detach() / silhouette.detach().clamp_min(1e-3)
        agree = (depth_obs > 0) & ((mean_depth - depth_obs).abs() <= PRIOR_DEPTH_TOLERANCE * depth_obs)
        return torch.where(agree, ids, torch.zeros_like(ids))

    def prefetch(self, frame: Frame) -> None:
        """Start segmenting ``frame`` in the worker thread (with ``background``; else nothing)."""
        if self._worker is not None:
            small, _ = self._working_frame(frame)
            self._segmenting = (frame.index, self._worker.submit(self._segment, small))

    def _working_frame(self, frame: Frame) -> tuple[Frame, int]:
        if self._working is not None and self._working[0] == frame.index:
            return self._working[1], self._working[2]
        small, s = working_frame(frame, self.cfg.frontend_width)
        self._working = (frame.index, small, s)
        return small, s

    def _segment(self, small: Frame) -> tuple[torch.Tensor | None, ValueError | None]:
        # No warnings.catch_warnings here: it swaps process-wide state and is unsafe off the main
        # thread; the segmenter's own warnings are emitted from this thread as they come.
        try:
            return self.frontend.segment(small), None
        except ValueError as exc:
            return None, exc

    def begin(self, frame: Frame, w2c: torch.Tensor, observed=None, depth: torch.Tensor | None = None) -> PendingObservation:
        """Hand a tracked frame to the front end without waiting for the GPU.

        The map's ids at the front end's resolution (the association's prior) and the pose are
        copied to the host by non-blocking copies; :meth:`finish` labels the frame once they
        have arrived, so the GPU may run other work queued in between (the frame's mapping).
        Args:
            frame: the frame; w2c: [4, 4] its tracked pose.
            observed: the map rendered at ``w2c`` (RenderOutput), or None (the first frame).
            depth: [H, W] the frame's observed depth (with ``observed``).
        """
        small, s = self._working_frame(frame)
        prior = None
        with torch.no_grad():
            if observed is not None and depth is not None and self.cfg.map_association:
                sub = block_pixels(*small.depth.shape, s)
                prior = self.rendered_ids(observed.features[sub], observed.silhouette[sub], observed.depth[sub],
                                          depth[sub])
            w2c = w2c.detach()
            ready = None
            if w2c.is_cuda:
                w2c = w2c.to("cpu", non_blocking=True)  # into pinned memory
                prior = prior.to("cpu", non_blocking=True) if prior is not None else None
                ready = torch.cuda.Event()
                ready.record()
        return PendingObservation(frame, small, s, w2c, prior, ready)

    def finish(self, pending: PendingObservation) -> SemanticTarget | None:
        """Label a frame handed over by :meth:`begin` (waits for its copies, not for later GPU work).
        Returns what :meth:`observe` returns."""
        if pending.ready is not None:
            pending.ready.synchronize()
        c2w = np.linalg.inv(pending.w2c.numpy().astype(np.float64))
        prior = pending.prior.numpy() if pending.prior is not None else None
        return self._observe(pending.frame, pending.small, pending.factor, c2w, prior)

    def observe(self, frame: Frame, c2w: np.ndarray, map_ids: torch.Tensor | None = None) -> SemanticTarget | None:
        """Label one frame (per-frame labels) and take in every window the graph closed.

        Args:
            frame: the frame (colour, depth, and ground-truth instances where the data has them).
            c2w: [4, 4] its tracked camera-to-world pose.
            map_ids: [H, W] ids the map shows there (``rendered_ids`` with depths), or None.
        Returns:
            The frame's target, or None when the frame was skipped for semantics (warned).
        """
        small, s = self._working_frame(frame)
        prior = None
        if map_ids is not None and self.cfg.map_association:
            ids = map_ids.cpu().numpy() if isinstance(map_ids, torch.Tensor) else np.asarray(map_ids)
            prior = ids[block_pixels(*small.depth.shape, s)]
        return self._observe(frame, small, s, c2w, prior)

    def _observe(self, frame: Frame, small: Frame, s: int, c2w: np.ndarray, prior: np.ndarray | None) -> SemanticTarget | None:
        full_shape = frame.depth.shape
        self._shape = full_shape
        masks = None
        try:
            if self._segmenting is not None and self._segmenting[0] == frame.index:
                masks, error = self._segmenting[1].result()
                self._segmenting = None
                if error is not None:
                    raise error
            sem = self.frontend.process(small, c2w=c2w, map_ids=prior, masks=masks)
        except ValueError as exc:
            warnings.warn(f"frame {frame.index}: skipped for semantics ({exc})", RuntimeWarning, stacklevel=3)
            self.skipped.append(frame.index)
            target = None
        else:
            self.codes.add(sem.labels.tolist())
            if self.namer is not None and sem.class_probs is not None:
                self.namer.add_views(frame.index, sem.masks, sem.class_probs)
            target = SemanticTarget(self._on_device(sem.instance_map, s, full_shape), updated=False)
            self.targets[frame.index] = target
            self._small[frame.index] = np.array(sem.instance_map, dtype=np.int64)  # a copy: merges rename it in place
            self.open_window.append(frame.index)
            if frame.instance_ids is not None:
                self._gt[frame.index] = frame.instance_ids
        self._take(self.frontend.pop_updated(), self.frontend.pop_merges())
        return target

    def _on_device(self, small_ids: np.ndarray, factor: int, shape: tuple[int, int]) -> torch.Tensor:
        """[H, W] int64 ids on the map's device from the front end's [h, w] ones: copied small
        (non-blocking from pinned memory on CUDA) and upsampled there."""
        ids = torch.from_numpy(np.ascontiguousarray(small_ids, dtype=np.int64))
        if self.device.type == "cuda":
            ids = ids.pin_memory().to(self.device, non_blocking=True)
        else:
            ids = ids.to(self.device)
        return upsample_ids(ids, factor, shape)

    def flush(self) -> None:
        """Close the last (partial) window."""
        self._take(self.frontend.flush(), self.frontend.pop_merges())
        self.wait_writes()

    def wait_writes(self) -> None:
        """Wait until every target PNG handed to the writer is on disk (raises its error, if any)."""
        writes, self._writes = self._writes, []
        for f in writes:
            f.result()

    def _take(self, updated, merges: dict[int, int]) -> None:
        for src, dst in merges.items():
            self.aliases[src] = dst
            for k, v in list(self.aliases.items()):
                if v == src:
                    self.aliases[k] = dst
            self._pending_merges[src] = dst
            self.codes.add([dst])
            self.codes.retire(src)
            for t in self.targets.values():
                t.ids.masked_fill_(t.ids == src, dst)  # no host sync (a boolean index would wait for the GPU)
            for a in self._small.values():
                a[a == src] = dst
        for sem in updated:
            i = sem.frame_index
            self.codes.add(sem.labels.tolist())
            factor = self._factor(sem.instance_map.shape)
            new_small = np.asarray(sem.instance_map, dtype=np.int64)
            before = self._small.pop(i, None)
            changed = False
            if i in self.targets:
                if before is not None and before.shape == new_small.shape:
                    # full-size pixel counts from the front end's labels (no GPU read)
                    weights = block_weights(factor, new_small.shape, self._shape)
                    labelled = int(weights[(before > 0) | (new_small > 0)].sum())
                    changed = int(weights[before != new_small].sum()) > CHANGED_SHARE * max(labelled, 1)
                else:
                    changed = True
                self.targets[i].ids = self._on_device(new_small, factor, self._shape)
                self.targets[i].updated = True
            if i in self.open_window:
                self.open_window.remove(i)
                self.closed.append(i)
                if changed:
                    self.changed.append(i)
            if self.folder is not None:
                self._writes = [f for f in self._writes if not f.done() or f.exception() is not None]
                self._writes.append(self._writer.submit(write_target, self.folder / f"instance{i:06d}.png", new_small.copy(),
                                                        factor, self._shape))
            gt = self._gt.pop(i, None)
            if gt is not None:
                self._vote(upsample_ids(new_small, factor, self._shape), gt)
            if self.namer is not None:
                self.namer.resolve(i, sem.instance_map)
        if merges and self.folder is not None:
            write_text(self.folder / ALIASES_NAME, json.dumps({str(k): v for k, v in sorted(self.aliases.items())}))

    def _factor(self, small_shape: tuple[int, int]) -> int:
        return max(1, self._shape[1] // small_shape[1]) if self._shape is not None else 1

    def pop_merges(self) -> dict[int, int]:
        """Merges (src -> dst) since the last call, for ``recode_merged`` on the map."""
        out, self._pending_merges = self._pending_merges, {}
        return out

    def pop_closed(self) -> tuple[list[int], list[int]]:
        """Frames whose window closed since the last call (their targets are S_updated now), and
        those among them whose labels the graph changed."""
        out, changed, self.closed, self.changed = self.closed, self.changed, [], []
        return out, changed

    def release(self, frame_index: int) -> None:
        """Forget a frame's target (a frame that is no keyframe, once its window is done)."""
        if frame_index not in self.open_window:
            self.targets.pop(frame_index, None)

    def target(self, frame_index: int) -> SemanticTarget | None:
        return self.targets.get(frame_index)

    # ------------------------------------------------------------------ the map
    def initial_features(self, target: SemanticTarget | None, shape: tuple[int, int]) -> torch.Tensor:
        """[H, W, C] the codes new Gaussians at each pixel start with (zeros without a target)."""
        if target is None:
            return torch.zeros(*shape, self.cfg.channels, device=self.device)
        return self.codes.encode(target.ids)

    def label_unlabelled(self, features: torch.Tensor, means: torch.Tensor, w2c: torch.Tensor, intrinsics,
                         target: SemanticTarget, depth: torch.Tensor) -> torch.Tensor:
        """Give Gaussians that carry no instance yet the code of the target pixel they sit on.

        A Gaussian made where no mask covered its pixel starts with zero channels; when a later
        frame labels the surface it lies on, it takes that label's code at once (as a new
        Gaussian takes its pixel's), instead of waiting for the semantic loss to grow it from
        zero. Only Gaussians whose centre projects inside the frame onto a pixel with a target and
        whose depth agrees with the observed one within 5% (visible there, not hidden behind)
        are touched; labelled Gaussians are left to the losses. No host synchronisation.
        Args:
            features: [N, C]; means: [N, 3]; w2c: [4, 4]; intrinsics: the frame's camera;
            target: the frame's target (its ids have codes); depth: [H, W] observed depth.
        Returns:
            [N, C] features (a new tensor).
        """
        if features.shape[0] == 0:
            return features
        K = intrinsics
        with torch.no_grad():
            unlabelled = self.codes.decode(features.detach()) == 0
            p = means.detach() @ w2c[:3, :3].T + w2c[:3, 3]
            z = p[:, 2]
            u = torch.round(K.fx * p[:, 0] / z.clamp_min(1e-6) + K.cx).long()
            v = torch.round(K.fy * p[:, 1] / z.clamp_min(1e-6) + K.cy).long()
            inside = unlabelled & (z > 0) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
            uc, vc = u.clamp(0, K.width - 1), v.clamp(0, K.height - 1)
            d_obs = depth[vc, uc]
            ids = target.ids[vc, uc]
            take = inside & (ids > 0) & (d_obs > 0) & ((z - d_obs).abs() <= PRIOR_DEPTH_TOLERANCE * d_obs)
            lut, table = self.codes.lookup(features.device)
            codes = table[lut[ids.clamp(0, lut.numel() - 1)]]  # [N, C]
            return torch.where(take[:, None], codes, features.detach())

    def recode_merged(self, features: torch.Tensor, merges: dict[int, int]) -> torch.Tensor:
        """Gaussians' channels with every merged id's code moved to the id it merged into.

        A Gaussian decoding to ``src`` has its projection on src's code moved onto dst's code:
        f + <f, e_src> (e_dst - e_src); the others are left alone. No host synchronisation.
        Args:
            features: [N, C].
        Returns:
            [N, C] (a new tensor; the input when there is nothing to do).
        """
        if not merges or features.shape[0] == 0:
            return features
        out = features.detach().clone()
        ids_before = self.codes.decode(out, revive=frozenset(merges))  # against the codes as they were
        for src, dst in merges.items():
            a = self.codes.code(src).to(out.device)
            b = self.codes.code(resolve_alias(dst, self.aliases)).to(out.device)
            moved = out + (out @ a)[:, None] * (b - a)[None]
            out = torch.where((ids_before == src)[:, None], moved, out)
        return out

    def instance_classes(self) -> dict[int, InstanceClass]:
        """Every live instance's class: the data's labels where they name it, else its own.

        A predicted instance is named after the ground-truth instance it covers on more than half
        of its pixels (over every frame with ground truth), whose class the labels table gives;
        other instances get ``instance_<id>`` and class ids after the table's.
        """
        live = [i for i in self.codes.ids if i not in self.codes.retired]
        votes: dict[int, dict[int, int]] = {}
        for (p, g), n in self._votes.items():
            votes.setdefault(resolve_alias(p, self.aliases), {}).setdefault(g, 0)
            votes[resolve_alias(p, self.aliases)][g] += n
        table = self.labels
        next_class = 1 + max(table.class_names, default=0) if table is not None else 1
        word_class: dict[str, int] = {n: c for c, n in table.class_names.items()} if table is not None else {}
        guesses = self.namer.names(self.aliases) if self.namer is not None else {}
        min_conf = self.cfg.naming.min_confidence
        out: dict[int, InstanceClass] = {}
        for i in live:
            named = None
            guess = guesses.get(i)
            v = votes.get(i)
            if v and table is not None:
                total = sum(v.values())
                g, n = max(v.items(), key=lambda kv: kv[1])
                if g != 0 and n > NAME_MAJORITY * total and g in table.instance_classes:
                    named = InstanceClass(int(table.instance_class_ids[g]), table.instance_classes[g], NameSource.LABELS, 1.0, guess)
            if named is None and guess is not None and guess.confidence >= min_conf:
                if guess.word not in word_class:  # one class id per word, shared by its instances
                    word_class[guess.word] = next_class
                    next_class += 1
                named = InstanceClass(word_class[guess.word], guess.word, NameSource.IMAGENET, guess.confidence, guess)
            if named is None:
                named = InstanceClass(next_class, f"instance_{i}", NameSource.NONE, 0.0, guess)
                next_class += 1
            out[i] = named
        return out

    def instance_table(self, instance_ids: torch.Tensor | None = None) -> list[dict]:
        """Every live instance as a JSON-ready row (the run's ``semantics/instances.json``).

        Args:
            instance_ids: [N] each Gaussian's decoded instance (-1: none), for the Gaussian counts.
        Returns:
            rows sorted by id: id, name (``<class>_<id>``), class, class_id, source, confidence,
            views (classified mask views), candidates ([word, probability] x 5), gaussians.
        """
        counts: dict[int, int] = {}
        if instance_ids is not None and instance_ids.numel():
            vals, n = torch.unique(instance_ids[instance_ids > 0].cpu(), return_counts=True)
            counts = dict(zip(vals.tolist(), n.tolist()))
        rows = []
        for i, c in sorted(self.instance_classes().items()):
            rows.append({
                "id": int(i), "name": instance_name(i, c), "class": c.class_name, "class_id": int(c.class_id),
                "source": c.source.value, "confidence": round(float(c.confidence), 4),
                "views": int(c.name.views) if c.name is not None else 0,
                "candidates": [[w, round(p, 4)] for w, p in c.name.top] if c.name is not None else [],
                "gaussians": int(counts.get(int(i), 0)),
            })
        return rows

    def write_instance_table(self, instance_ids: torch.Tensor | None = None) -> Path | None:
        """Write ``semantics/instances.json`` (atomically); returns its path (None without an output folder)."""
        if self.folder is None:
            return None
        path = self.folder / INSTANCES_NAME
        write_text(path, json.dumps({"version": 1, "instances": self.instance_table(instance_ids)}, indent=1))
        return path

    def decode_gaussians(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, dict[int, str], dict[int, str]]:
        """Instance and class ids of Gaussians from their own channels.

        Args:
            features: [N, C].
        Returns:
            instance_ids [N] int64 (-1: none), class_ids [N] int64 (-1: none), class names
            (class id -> name) and instance names (id -> ``<class>_<id>`` where a class is named,
            else ``instance_<id>``) of those present.
        """
        ids = self.codes.decode(features.detach())
        classes = self.instance_classes()
        lut_ids = torch.tensor(sorted(classes), dtype=torch.int64)
        inst = torch.where(ids > 0, ids, torch.full_like(ids, -1))
        cls = torch.full_like(ids, -1)
        if lut_ids.numel():
            dense = torch.full((int(lut_ids.max()) + 1,), -1, dtype=torch.int64)
            dense[lut_ids] = torch.tensor([classes[int(i)].class_id for i in lut_ids], dtype=torch.int64)
            known = (ids > 0) & (ids < dense.numel())
            cls[known] = dense.to(ids.device)[ids[known]]
        present = set(cls[cls >= 0].unique().tolist())
        names = {c.class_id: c.class_name for c in classes.values() if c.class_id in present}
        instances = {int(i): instance_name(int(i), classes.get(int(i))) for i in inst[inst > 0].unique().tolist()}
        return inst, cls, names, instances

    def _vote(self, pred: np.ndarray, gt: np.ndarray) -> None:
        if pred.shape != gt.shape:
            return
        key = pred.astype(np.int64) * 65536 + gt.astype(np.int64)
        uniq, counts = np.unique(key[pred > 0], return_counts=True)
        for k, n in zip(uniq.tolist(), counts.tolist()):
            pk = (k // 65536, k % 65536)
            self._votes[pk] = self._votes.get(pk, 0) + n

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        """Tensors, numbers, strings and lists only (checkpoints load with weights_only=True)."""
        self.wait_writes()  # a checkpoint never gets ahead of the targets on disk
        return {
            "frontend": self.frontend.state_dict(),
            "codes": self.codes.state_dict(),
            "targets": [{"frame": i, "ids": encode_id_image(t.ids), "updated": t.updated} for i, t in self.targets.items()],
            "open_window": list(self.open_window),
            "closed": list(self.closed),
            "changed": list(self.changed),
            "aliases": {"src": torch.tensor(list(self.aliases), dtype=torch.int64),
                        "dst": torch.tensor(list(self.aliases.values()), dtype=torch.int64)},
            "pending_merges": {"src": torch.tensor(list(self._pending_merges), dtype=torch.int64),
                               "dst": torch.tensor(list(self._pending_merges.values()), dtype=torch.int64)},
            "skipped": list(self.skipped),
            "votes": torch.tensor([[p, g, n] for (p, g), n in self._votes.items()], dtype=torch.int64).reshape(-1, 3),
            "gt_pending": [{"frame": i, "ids": encode_id_image(g)} for i, g in self._gt.items()],
            "shape": list(self._shape) if self._shape is not None else None,
            "namer": self.namer.state_dict() if self.namer is not None else None,
        }

    def load_state_dict(self, state: dict, source: str = "checkpoint") -> None:
        self.frontend.load_state_dict(state["frontend"])
        self.codes = InstanceCodes.from_state_dict(state["codes"])
        self.targets = {int(d["frame"]): SemanticTarget(torch.from_numpy(decode_id_image(d["ids"], source)).to(self.device),
                                                        bool(d["updated"])) for d in state["targets"]}
        self.open_window = [int(i) for i in state["open_window"]]
        self.closed = [int(i) for i in state["closed"]]
        self.changed = [int(i) for i in state["changed"]]
        self.aliases = dict(zip(state["aliases"]["src"].tolist(), state["aliases"]["dst"].tolist()))
        self._pending_merges = dict(zip(state["pending_merges"]["src"].tolist(), state["pending_merges"]["dst"].tolist()))
        self.skipped = [int(i) for i in state["skipped"]]
        self._votes = {(int(p), int(g)): int(n) for p, g, n in state["votes"].tolist()}
        self._gt = {int(d["frame"]): decode_id_image(d["ids"], source) for d in state["gt_pending"]}
        self._shape = tuple(state["shape"]) if state["shape"] is not None else None
        self._small = {}
        if self._shape is not None:  # the open window's per-frame labels at the front end's size
            s = self.cfg.frontend_factor(self._shape[1])
            pick = block_pixels(self._shape[0] // s, self._shape[1] // s, s)
            for i in self.open_window:
                if i in self.targets:
                    self._small[i] = self.targets[i].ids[pick].cpu().numpy().astype(np.int64)
        if self.namer is not None and state.get("namer") is not None:
            self.namer.load_state_dict(state["namer"])
