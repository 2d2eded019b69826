"""Typed configuration: YAML files with inheritance, loaded into dataclasses.

A YAML file may name the file it extends (``extends: base.yaml``, resolved beside it); its keys
override the parent's, section by section. Unknown keys and values of the wrong type are errors
that name the file and list the valid keys. Command-line overrides use dotted keys:
``--set tracking.iters=20``.
"""
from __future__ import annotations

import dataclasses
import enum
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from stamics_warp.data import DatasetKind
from stamics_warp.semantics.config import SemanticsConfig

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"


class ConfigError(ValueError):
    """A configuration file or override is invalid."""


@dataclass
class DataConfig:
    """Which sequence to read and how.

    Attributes:
        kind: dataset layout; GENERATED makes the scene on first use when ``root`` is missing.
        root: sequence folder (relative paths are relative to the working directory).
        start, end, stride: frame slice.
        resize: [width, height] to resize frames to (intrinsics follow), or null.
        crop_edge: pixels removed on every side after resizing.
        tum_camera: fr1 / fr2 / fr3 intrinsics for TUM (null: inferred from the folder name).
        tum_max_dt: largest RGB/depth/ground-truth timestamp gap accepted (seconds).
        intrinsics: [fx, fy, cx, cy] in pixels of the images as stored (before ``resize``), for
            any layout; null = the layout's (its camera file, or published values). Given, it
            takes precedence, and the layout's camera file becomes optional.
        depth_scale: stored depth units per metre (null: the layout's).
        distortion: [k1, k2, p1, p2, k3] (OpenCV's radial-tangential model); null = the layout's,
            which counts only with the layout's own intrinsics (TUM's published fr1/fr2 values).
        undistort: remove the lens distortion from colour and depth (into the same pinhole K);
            an error where none is known.
        depth_min, depth_max: depth outside [depth_min, depth_max] metres is treated as no
            measurement by tracking, mapping and densification alike (it is removed as frames
            are read); depth_max null = no limit.
        scene_frames, scene_width, scene_height, scene_seed, scene_noise: the generated scene.

    A run writes the camera it assumed (intrinsics, depth_scale, distortion as resolved) into its
    config.yaml.
    """

    kind: DatasetKind = DatasetKind.GENERATED
    root: str = "outputs/scenes/default"
    start: int = 0
    end: int | None = None
    stride: int = 1
    resize: list[int] | None = None
    crop_edge: int = 0
    tum_camera: str | None = None
    tum_max_dt: float = 0.08
    intrinsics: list[float] | None = None
    depth_scale: float | None = None
    distortion: list[float] | None = None
    undistort: bool = False
    depth_min: float = 0.0
    depth_max: float | None = None
    scene_frames: int = 40
    scene_width: int = 320
    scene_height: int = 240
    scene_seed: int = 0
    scene_noise: bool = False

    def __post_init__(self):
        from stamics_warp.data.base import (  # noqa: PLC0415  (config stays import-light)
            check_depth_window, check_distortion_values, check_finite_positive, check_intrinsics_values)

        if self.intrinsics is not None:
            check_intrinsics_values(self.intrinsics, "intrinsics")
        if self.depth_scale is not None:
            check_finite_positive(self.depth_scale, "depth_scale")
        if self.distortion is not None:
            check_distortion_values(self.distortion, "distortion")
        check_depth_window(self.depth_min, self.depth_max)


@dataclass
class InitConfig:
    """The map made from the first frame.

    Attributes:
        pixel_stride: one Gaussian every ``pixel_stride`` pixels in each direction.
        opacity: initial opacity of new Gaussians.
        radius_scale: radius = radius_scale * depth / mean focal length (1 = one pixel std, as
            SplaTAM).
    """

    pixel_stride: int = 1
    opacity: float = 0.5
    radius_scale: float = 1.0


@dataclass
class TrackingConfig:
    """Camera tracking with the map fixed.

    Attributes:
        iters: largest number of iterations per frame.
        lr_rotation, lr_translation: Adam learning rates of the quaternion and translation.
        depth_weight, color_weight: loss weights (L1, summed over pixels).
        depth_noise_exponent: depth residuals are weighted by (median depth / depth)^this, the
            inverse of a sensor noise that grows with distance to this power (structured light: 2);
            0 weights all alike.
        silhouette_threshold: only pixels this well covered by the map enter the loss (depth and
            colour are compared after dividing by the silhouette, so 0.9 suffices; SplaTAM
            compares raw sums at 0.99).
        outlier_factor: pixels whose depth error exceeds this times the median are ignored
            (0 disables).
        early_stop_patience: stop when the loss has not improved for this many iterations
            (0 disables early stopping).
        early_stop_rel: an improvement below this fraction of the loss does not count.
        check_every: iterations between reads of the losses on the host, where early stopping is
            decided; results do not depend on it (the iterations run past the stopping point are
            discarded), speed does: each read waits for the GPU.
        coarse_iters: largest number of iterations of a coarse stage run before the full-resolution
            one, on the frame downsampled by ``coarse_factor`` (0: no coarse stage). Its wider
            basin of convergence is for fast motion, where the initial pose is far off.
        coarse_factor: downsampling factor of the coarse stage (area average of colour; depth
            averaged over blocks whose pixels all have depth).
        coarse_dilation: screen-space variance (coarse pixels^2) added to every Gaussian in the
            coarse stage: the observed image is an average over factor x factor pixels, and
            Gaussians narrower than a coarse pixel would otherwise fall between pixel centres.
        exposure: estimate the frame's affine exposure (log gain, bias; stamics_warp.exposure) with
            the pose, from the previous frame's bias and the gain that matches the frame's
            brightness to the render's, and bring its colours to the map's exposure before
            densification and mapping (for auto-exposure cameras).
        lr_exposure: Adam learning rate of the log gain and the bias (0.01 unsettled the pose:
            ATE 0.27 against 0.16 cm on a generated scene without exposure changes).
        use_gt_pose: skip tracking and use ground truth (mapping-only runs).
        constant_velocity: initialise from the last two poses.
        max_step_m: a tracked camera moving further than this in one frame counts as diverged.
    """

    iters: int = 40
    lr_rotation: float = 4e-4
    lr_translation: float = 2e-3
    depth_weight: float = 1.0
    color_weight: float = 0.5
    depth_noise_exponent: float = 0.0
    silhouette_threshold: float = 0.9
    outlier_factor: float = 0.0
    early_stop_patience: int = 20
    early_stop_rel: float = 1e-4
    check_every: int = 5
    coarse_iters: int = 0
    coarse_factor: int = 2
    coarse_dilation: float = 0.25
    exposure: bool = False
    lr_exposure: float = 0.001
    use_gt_pose: bool = False
    constant_velocity: bool = True
    max_step_m: float = 0.5

    def __post_init__(self):
        if self.iters < 1:
            raise ValueError(f"iters must be >= 1, got {self.iters}")
        if self.check_every < 1:
            raise ValueError(f"check_every must be >= 1, got {self.check_every}")
        if self.depth_noise_exponent < 0:
            raise ValueError(f"depth_noise_exponent must be >= 0, got {self.depth_noise_exponent}")
        if self.coarse_iters < 0:
            raise ValueError(f"coarse_iters must be >= 0, got {self.coarse_iters}")
        if self.coarse_factor < 2:
            raise ValueError(f"coarse_factor must be >= 2, got {self.coarse_factor}")
        if not self.coarse_dilation >= 0:
            raise ValueError(f"coarse_dilation must be >= 0, got {self.coarse_dilation}")
        if not self.lr_exposure > 0:
            raise ValueError(f"lr_exposure must be > 0, got {self.lr_exposure}")


@dataclass
class MappingConfig:
    """Map optimisation with poses fixed.

    Attributes:
        iters: iterations per mapped frame.
        first_frame_iters: iterations on the first frame, whose map must become opaque before
            anything can be tracked against it.
        every: map every this many frames.
        keyframe_every: add a keyframe every this many frames.
        window: frames optimised together: the current one plus the best-overlapping keyframes.
        max_keyframes: keyframes held at most (0: every one). A new keyframe beyond it evicts
            the held keyframe whose view another keyframe covers best (the most redundant view,
            judged by overlap_samples of its points; the oldest among equals, never the new
            one): this bounds the keyframes' memory on long sequences (images and semantic
            targets on the map's device) and the overlap test's work, at max_keyframes x
            (16 + 8 with semantics) bytes per pixel.
        overlap_samples: pixels sampled for keyframe overlap.
        lr_means, lr_colors, lr_opacity, lr_log_radii, lr_features: Adam learning rates
            (lr_features, of the semantic channels, is high because a relabelled Gaussian must
            cross from one unit code to another within a window's consistency iterations: 0.005
            left them where they were, docs/semantics.md).
        depth_weight, color_weight, ssim_weight: depth L1 + color_weight * ((1 - s) L1 + s (1 - SSIM)).
            Depth is the silhouette-normalised rendered depth.
        silhouette_weight: weight of mean(1 - silhouette) over valid-depth pixels, which keeps
            observed surfaces opaque (the normalised depth alone does not ask for opacity).
        prune_opacity: Gaussians below this opacity are removed after mapping a frame.
        prune_radius_factor: Gaussians larger than this times the scene radius are removed.
        scene_radius_divisor: scene radius = max first-frame depth / this.
        max_gaussians: the map's budget (0: none). When pruning leaves more, the map keeps the
            budget_fill x max_gaussians Gaussians that contribute most to the views of every
            keyframe so far (evicted ones included) and of the current frame
            (``mapping.budget_views``, ``mapping.map_budget``): this bounds the map's memory and
            its per-frame work on long sequences (replica_long.yaml).
        budget_fill: the fraction of max_gaussians kept when the budget is enforced: the room
            left is the next frames' densification, so the contribution renders (one forward
            and backward per keyframe pose) run every few frames rather than every frame.
        budget_max_views: at most this many keyframe poses scored (0: all), spread evenly over
            the keyframes so far, so an enforcement's cost stops growing with the sequence.
    """

    iters: int = 60
    first_frame_iters: int = 100
    every: int = 1
    keyframe_every: int = 5
    window: int = 24
    max_keyframes: int = 0
    overlap_samples: int = 1600
    lr_means: float = 1e-4
    lr_colors: float = 2.5e-3
    lr_opacity: float = 0.05
    lr_log_radii: float = 1e-3
    lr_features: float = 0.1
    depth_weight: float = 1.0
    color_weight: float = 0.5
    ssim_weight: float = 0.2
    silhouette_weight: float = 1.0
    prune_opacity: float = 0.005
    prune_radius_factor: float = 0.1
    scene_radius_divisor: float = 3.0
    max_gaussians: int = 0
    budget_fill: float = 0.9
    budget_max_views: int = 200

    def __post_init__(self):
        for name in ("iters", "first_frame_iters", "window", "max_keyframes", "max_gaussians",
                     "budget_max_views"):
            _check_at_least(name, getattr(self, name), 0)
        if self.max_keyframes == 1:
            raise ValueError("max_keyframes must be 0 (every keyframe) or at least 2 (the latest and one other), got 1")
        for name in ("every", "keyframe_every", "overlap_samples"):
            _check_at_least(name, getattr(self, name), 1)
        for name in ("lr_means", "lr_colors", "lr_opacity", "lr_log_radii", "lr_features",  # 0 freezes a parameter
                     "depth_weight", "color_weight", "silhouette_weight", "prune_opacity"):
            _check_finite_nonnegative(name, getattr(self, name))
        if not 0.0 <= self.ssim_weight <= 1.0:
            raise ValueError(f"ssim_weight must be in [0, 1], got {self.ssim_weight}")
        if not 0.0 < self.budget_fill <= 1.0:
            raise ValueError(f"budget_fill must be in (0, 1], got {self.budget_fill}")
        for name in ("prune_radius_factor", "scene_radius_divisor"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {getattr(self, name)}")


@dataclass
class DensifyConfig:
    """Where new Gaussians are added before mapping a frame.

    Attributes:
        silhouette_threshold: pixels the map covers less than this get Gaussians.
        depth_error_factor: or where observed depth is in front of the map by more than this
            times the median depth error.
        pixel_stride: sample new Gaussians every this many pixels.
    """

    silhouette_threshold: float = 0.5
    depth_error_factor: float = 50.0
    pixel_stride: int = 1


@dataclass
class RenderConfig:
    """Rasterizer settings of the SLAM loop (the compositing constants are RenderSettings').

    Attributes:
        tile_size: tile edge in pixels; null picks the device default (16 on CUDA, 4 on the
            CPU). On CUDA a tile must fill whole warps: 8, 16, 24 or 32.
        screen_dilation: px^2 added to every screen-space variance (RenderSettings; 0.3 in
            SplaTAM's rasterizer, 0 draws the Gaussians as they are).
        staged: composite through shared memory (RenderSettings.staged); null picks it on CUDA
            and the per-pixel kernels on the CPU. false on CUDA is the per-pixel path, for
            comparisons.
        cuda_graphs: replay the tracking and mapping iterations as CUDA graphs on CUDA
            (RenderSettings.cuda_graphs: one launch per iteration instead of some fifty from the
            host); false launches each operation from Python, for comparisons.
        cpu_threads: threads compositing each render on the CPU (RenderSettings.cpu_threads);
            null: one per core this process may use. A CPU run's figures differ in the last
            digits between thread counts and repeat exactly for one count.
        direct_lanes: a tuning constant of mapping's backward on CUDA (RenderSettings.direct_lanes:
            a Gaussian used by at most this many of a warp's 32 pixels skips the warp's sum).
    """

    tile_size: int | None = None
    screen_dilation: float = 0.0
    staged: bool | None = None
    cuda_graphs: bool = True
    cpu_threads: int | None = None
    direct_lanes: int = 8

    def __post_init__(self):
        self.settings()  # RenderSettings checks the values

    def settings(self, check_inputs: bool = False):
        """The RenderSettings these describe (inputs unchecked by default: the loops check once)."""
        from stamics_warp.render import RenderSettings  # noqa: PLC0415  (config stays import-light)

        return RenderSettings(check_inputs=check_inputs, tile_size=self.tile_size, screen_dilation=self.screen_dilation,
                              staged=self.staged, cuda_graphs=self.cuda_graphs, cpu_threads=self.cpu_threads,
                              direct_lanes=self.direct_lanes)


@dataclass
class OutputConfig:
    """What a run writes.

    Attributes:
        checkpoint_every: write checkpoint.pt every this many frames (and at the end).
        eval_every: evaluate rendering on every this-many-th frame at the end.
        splatam_eval_every: also compute the ``splatam_*`` metrics as SplaTAM's evaluation does,
            on every this-many-th frame (its eval_every: 5 on Replica, 500 on TUM and ScanNet,
            i.e. the first frame only; 0 skips them).
        image_frames: how many rendered-vs-observed pictures to save.
        export_usd, export_ply: export the final map.
    """

    checkpoint_every: int = 5
    eval_every: int = 1
    splatam_eval_every: int = 0
    image_frames: int = 3
    export_usd: bool = True
    export_ply: bool = True

    def __post_init__(self):
        _check_at_least("checkpoint_every", self.checkpoint_every, 1)
        _check_at_least("eval_every", self.eval_every, 1)
        _check_at_least("splatam_eval_every", self.splatam_eval_every, 0)
        _check_at_least("image_frames", self.image_frames, 0)


@dataclass
class SLAMConfig:
    """A whole run."""

    name: str = "stamics"
    device: str = "auto"
    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    init: InitConfig = field(default_factory=InitConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    densify: DensifyConfig = field(default_factory=DensifyConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    semantics: SemanticsConfig = field(default_factory=SemanticsConfig)
    output: OutputConfig = field(default_factory=OutputConfig)

    def __post_init__(self):
        if not DEVICE_PATTERN.fullmatch(str(self.device)):
            raise ValueError(f"device must be cpu, cuda, cuda:<index> or auto, got {self.device!r}")


DEVICE_PATTERN = re.compile(r"auto|cpu|cuda(:\d+)?")


def _check_at_least(name: str, value: int, low: int) -> None:
    if value < low:
        raise ValueError(f"{name} must be >= {low}, got {value}")


def _check_finite_nonnegative(name: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value}")


# ------------------------------------------------------------------------------------ loading
def resolve_config_path(name: str | Path) -> Path:
    """A path as given, or a bare name (``replica`` / ``replica.yaml``) inside configs/."""
    p = Path(name)
    if p.is_file():
        return p
    for candidate in (CONFIG_DIR / p, CONFIG_DIR / f"{p}.yaml"):
        if candidate.is_file():
            return candidate
    available = sorted(q.name for q in CONFIG_DIR.glob("*.yaml"))
    raise FileNotFoundError(f"config not found: {name} (looked there and in {CONFIG_DIR}: {available})")


def _read_yaml_chain(path: Path, seen: tuple[Path, ...] = ()) -> list[tuple[Path, dict]]:
    path = path.resolve()
    if path in seen:
        raise ConfigError(f"{path}: circular 'extends' chain: {' -> '.join(str(s) for s in seen + (path,))}")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text (UTF-8) YAML file") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    parent = data.pop("extends", None)
    chain: list[tuple[Path, dict]] = []
    if parent is not None:
        parent_path = (path.parent / parent) if not Path(parent).is_absolute() else Path(parent)
        if not parent_path.is_file():
            raise ConfigError(f"{path}: extends '{parent}', which does not exist ({parent_path})")
        chain = _read_yaml_chain(parent_path, seen + (path,))
    return chain + [(path, data)]


def _merge(base: dict, update: dict) -> dict:
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check/convert ``value`` to the annotated type ``tp``."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: invalid value {value!r}")
    if origin is list:
        (item_tp,) = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return [_coerce(v, item_tp, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value.lower() if isinstance(value, str) else value)
        except ValueError:
            raise ConfigError(f"{where}: {value!r} is not one of {[m.value for m in tp]}") from None
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        return build_dataclass(tp, value, where)
    return value


def build_dataclass(cls, values: Any, where: str = "config"):
    """Instantiate dataclass ``cls`` from a (nested) mapping, strictly."""
    if isinstance(values, cls):
        return values
    if not isinstance(values, dict):
        raise ConfigError(f"{where}: expected a mapping of {cls.__name__} keys, got {values!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in values if k not in fields]
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; valid keys: {sorted(fields)}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in values.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def parse_override(text: str) -> tuple[list[str], Any]:
    """``a.b=value`` -> (["a", "b"], parsed YAML value)."""
    if "=" not in text:
        raise ConfigError(f"override '{text}' must look like section.key=value")
    key, raw = text.split("=", 1)
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError as exc:
        raise ConfigError(f"override '{text}': value is not valid YAML ({exc})") from None
    return key.strip().split("."), value


def load_config(name: str | Path | None = None, overrides: list[str] | None = None) -> SLAMConfig:
    """Load a config file (with its ``extends`` chain) and apply dotted overrides.

    Args:
        name: file path or bare name in configs/; None gives the built-in defaults.
        overrides: e.g. ["tracking.iters=20", "data.root=/data/room0"].
    """
    merged: dict = {}
    where = "defaults"
    if name is not None:
        path = resolve_config_path(name)
        where = str(path)
        for _, data in _read_yaml_chain(path):
            merged = _merge(merged, data)
    cfg = build_dataclass(SLAMConfig, merged, where)  # an error in the files names the file
    for text in overrides or []:
        keys, value = parse_override(text)
        node = merged
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override '{text}': '{k}' is not a section")
        node[keys[-1]] = value
        cfg = build_dataclass(SLAMConfig, merged, f"override '{text}': config")  # ...and in an override, the override
    return cfg


def config_to_dict(cfg) -> dict:
    """Plain-YAML-serialisable dict of a config (enums as their values)."""

    def convert(v):
        if dataclasses.is_dataclass(v):
            return {f.name: convert(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, enum.Enum):
            return v.value
        if isinstance(v, (list, tuple)):
            return [convert(x) for x in v]
        return v

    return convert(cfg)
