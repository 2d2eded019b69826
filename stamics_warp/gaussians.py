"""The Gaussian map: isotropic 3D Gaussians with colour and semantic channels.

Parameters are stored unconstrained, as the optimisers see them:
``radius = exp(log_radii)``, ``opacity = sigmoid(opacity_logits)``; colours are linear RGB
in [0, 1] (not clamped while optimising).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from stamics_warp.atomic import atomic_path

CHECKPOINT_VERSION = 1

PARAM_NAMES = ("means", "log_radii", "opacity_logits", "colors", "features")
# The parameters of an empty slot, a row past a map's Gaussians in the loops' kept buffers
# (mapping.MappingGraphs, tracking.TrackingGraphs): an opacity of sigmoid(-40) = 4e-18, under any
# min_alpha, so the projection culls it, no pixel sees it and all its gradients are zero.
EMPTY_SLOT = {"means": 0.0, "log_radii": 0.0, "opacity_logits": -40.0, "colors": 0.0, "features": 0.0}


def fill_slots(slots: dict[str, torch.Tensor], gmap: "GaussianMap") -> None:
    """Copy ``gmap``'s parameters into the first rows of ``slots`` (name -> [S, ...] tensor, S >=
    len(gmap)) and ``EMPTY_SLOT`` into the rest, in place (no autograd)."""
    n = len(gmap)
    with torch.no_grad():
        for name in PARAM_NAMES:
            if n > slots[name].shape[0]:
                raise ValueError(f"a map of {n:,} Gaussians does not fit {slots[name].shape[0]:,} slots")
            slots[name][:n].copy_(getattr(gmap, name))
            slots[name][n:].fill_(EMPTY_SLOT[name])


@dataclass
class GaussianMap:
    """N isotropic Gaussians.

    Attributes:
        means: [N, 3] world-space centres in metres.
        log_radii: [N] log of the isotropic standard deviation in metres.
        opacity_logits: [N] logit of the peak opacity.
        colors: [N, 3] RGB in [0, 1].
        features: [N, C] semantic channels (C may be 0).
        instance_ids: [N] int64 instance id per Gaussian, -1 where unknown.
        class_ids: [N] int64 class id per Gaussian, -1 where unknown.
        class_names: class id -> name.
        instance_names: instance id -> name (the USD export's instance labels).
    """

    means: torch.Tensor
    log_radii: torch.Tensor
    opacity_logits: torch.Tensor
    colors: torch.Tensor
    features: torch.Tensor
    instance_ids: torch.Tensor
    class_ids: torch.Tensor
    class_names: dict[int, str] = field(default_factory=dict)
    instance_names: dict[int, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate()

    # ----------------------------------------------------------------- construction
    @staticmethod
    def empty(num_features: int = 0, device: str | torch.device = "cpu") -> "GaussianMap":
        f = dict(dtype=torch.float32, device=device)
        return GaussianMap(
            means=torch.zeros(0, 3, **f), log_radii=torch.zeros(0, **f), opacity_logits=torch.zeros(0, **f),
            colors=torch.zeros(0, 3, **f), features=torch.zeros(0, num_features, **f),
            instance_ids=torch.zeros(0, dtype=torch.int64, device=device),
            class_ids=torch.zeros(0, dtype=torch.int64, device=device),
        )

    @staticmethod
    def from_points(
        points: torch.Tensor,
        colors: torch.Tensor,
        radii: torch.Tensor,
        opacity: float = 0.5,
        features: torch.Tensor | None = None,
        instance_ids: torch.Tensor | None = None,
        class_ids: torch.Tensor | None = None,
        num_features: int = 0,
    ) -> "GaussianMap":
        """Gaussians at ``points`` [N, 3] with ``colors`` [N, 3], ``radii`` [N] (metres)."""
        n, device = points.shape[0], points.device
        if features is None:
            features = torch.zeros(n, num_features, device=device)
        logit = float(np.log(opacity / (1.0 - opacity)))
        return GaussianMap(
            means=points.float().contiguous(),
            log_radii=torch.log(radii.float().clamp_min(1e-8)).contiguous(),
            opacity_logits=torch.full((n,), logit, device=device),
            colors=colors.float().contiguous(),
            features=features.float().contiguous(),
            instance_ids=(instance_ids if instance_ids is not None else torch.full((n,), -1, device=device)).long(),
            class_ids=(class_ids if class_ids is not None else torch.full((n,), -1, device=device)).long(),
        )

    # ----------------------------------------------------------------- properties
    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def num_features(self) -> int:
        return int(self.features.shape[1])

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def radii(self) -> torch.Tensor:
        return torch.exp(self.log_radii)

    @property
    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.opacity_logits)

    def validate(self) -> None:
        """Raise ValueError when shapes disagree."""
        n = self.means.shape[0]
        expected = {
            "means": (n, 3), "log_radii": (n,), "opacity_logits": (n,), "colors": (n, 3),
            "instance_ids": (n,), "class_ids": (n,),
        }
        if self.means.ndim != 2 or self.means.shape[1] != 3:
            raise ValueError(f"GaussianMap.means must be [N, 3], got {tuple(self.means.shape)}")
        for name, shape in expected.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ValueError(f"GaussianMap.{name} must have shape {list(shape)}, got {list(got)}")
        if self.features.ndim != 2 or self.features.shape[0] != n:
            raise ValueError(f"GaussianMap.features must be [N, C] with N={n}, got {tuple(self.features.shape)}")

    # ----------------------------------------------------------------- editing
    def select(self, keep: torch.Tensor) -> "GaussianMap":
        """A new map with the Gaussians where ``keep`` [N] bool is true (or the given indices)."""
        return GaussianMap(
            **{name: getattr(self, name)[keep].detach().clone() for name in PARAM_NAMES},
            instance_ids=self.instance_ids[keep].clone(), class_ids=self.class_ids[keep].clone(),
            class_names=dict(self.class_names), instance_names=dict(self.instance_names),
        )

    def concat(self, other: "GaussianMap") -> "GaussianMap":
        if other.num_features != self.num_features:
            raise ValueError(f"cannot join maps with {self.num_features} and {other.num_features} feature channels")
        names = {**self.class_names, **other.class_names}
        return GaussianMap(
            **{n: torch.cat([getattr(self, n).detach(), getattr(other, n).detach().to(self.device)]) for n in PARAM_NAMES},
            instance_ids=torch.cat([self.instance_ids, other.instance_ids.to(self.device)]),
            class_ids=torch.cat([self.class_ids, other.class_ids.to(self.device)]),
            class_names=names, instance_names={**self.instance_names, **other.instance_names},
        )

    def to(self, device: str | torch.device) -> "GaussianMap":
        return GaussianMap(
            **{n: getattr(self, n).detach().to(device) for n in PARAM_NAMES},
            instance_ids=self.instance_ids.to(device), class_ids=self.class_ids.to(device),
            class_names=dict(self.class_names), instance_names=dict(self.instance_names),
        )

    # ----------------------------------------------------------------- numpy / io
    def numpy(self) -> dict[str, np.ndarray]:
        """Plain numpy arrays: means, radii, opacities, opacity_logits, colors, features,
        instance_ids, class_ids."""
        return {
            "means": self.means.detach().cpu().numpy().astype(np.float32),
            "radii": self.radii.detach().cpu().numpy().astype(np.float32),
            "opacities": self.opacities.detach().cpu().numpy().astype(np.float32),
            "opacity_logits": self.opacity_logits.detach().cpu().numpy().astype(np.float32),
            "colors": self.colors.detach().cpu().numpy().astype(np.float32),
            "features": self.features.detach().cpu().numpy().astype(np.float32),
            "instance_ids": self.instance_ids.cpu().numpy().astype(np.int64),
            "class_ids": self.class_ids.cpu().numpy().astype(np.int64),
        }

    def state_dict(self) -> dict:
        return {
            "version": CHECKPOINT_VERSION,
            **{n: getattr(self, n).detach().cpu() for n in PARAM_NAMES},
            "instance_ids": self.instance_ids.cpu(), "class_ids": self.class_ids.cpu(),
            "class_names": dict(self.class_names),
            "instance_names": dict(self.instance_names),
        }

    @staticmethod
    def from_state_dict(state: dict, device: str | torch.device = "cpu", source: str = "state") -> "GaussianMap":
        if not isinstance(state, dict):
            raise ValueError(f"{source}: not a Gaussian map checkpoint (got {type(state).__name__})")
        missing = [k for k in (*PARAM_NAMES, "instance_ids", "class_ids") if k not in state]
        if missing:
            raise ValueError(f"{source}: Gaussian map checkpoint lacks {missing}")
        try:
            return GaussianMap(
                **{n: torch.as_tensor(state[n]).float().to(device) for n in PARAM_NAMES},
                instance_ids=torch.as_tensor(state["instance_ids"]).long().to(device),
                class_ids=torch.as_tensor(state["class_ids"]).long().to(device),
                class_names={int(k): str(v) for k, v in state.get("class_names", {}).items()},
                instance_names={int(k): str(v) for k, v in state.get("instance_names", {}).items()},
            )
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from None

    def save(self, path: str | Path) -> None:
        """Write :meth:`state_dict` to ``path`` (atomically: a failed write keeps the previous file)."""
        with atomic_path(path) as tmp:
            torch.save(self.state_dict(), str(tmp))

    @staticmethod
    def load(path: str | Path, device: str | torch.device = "cpu") -> "GaussianMap":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"Gaussian map checkpoint not found: {path}")
        try:
            state = torch.load(str(path), map_location="cpu", weights_only=True)  # data, never code
        except Exception as exc:  # torch raises several types for corrupt files
            raise ValueError(f"{path}: cannot read Gaussian map checkpoint ({type(exc).__name__}: {exc})") from None
        if isinstance(state, dict) and "map" in state:  # a SLAM checkpoint holds the map under "map"
            state = state["map"]
        return GaussianMap.from_state_dict(state, device=device, source=str(path))
