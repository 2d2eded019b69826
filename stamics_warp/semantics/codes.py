"""Instance codes: what an instance's pixels ask of the map's C semantic channels, and decoding.

Every instance id gets a fixed unit vector of C channels, its *code*; a pixel's semantic target
is its instance's code (the zero vector where no mask covers it: no target there). The codes
are spread as far apart as C dimensions allow: the 2C signed basis vectors first (orthogonal or
opposite), then greedy farthest-point picks from a seeded pool of random unit vectors, so that
any prefix of the codebook is well spread (largest cosine between two of the first 256 codes
at C = 16: 0.53; of the first 512: 0.59). Codes are handed out in order of first appearance,
and an id keeps its code for the whole run.

Decoding (pixels and Gaussians alike): a value s [C] belongs to the instance whose code it
carries the most of, argmax_k <s, e_k>, provided it carries at least ``min_dot`` of it
(<s, e_k> >= 0.5 by default: more than half of that code); else to no instance (0). For a pixel
s is the rendered S divided by the silhouette; for a Gaussian its own channels. Why a nearest-
code rule rather than a learned head (GS3LAM, Gaussian Grouping): the loss asks S to *equal*
the code (the paper's L1 on S), so the code is already the decoder's prototype; a head would
have to be retrained as instances appear and merge, with a cross-entropy over a growing number
of classes.
"""
from __future__ import annotations

import functools

import torch

#: Size of the random pool the farthest-point codes are picked from.
_POOL = 8192
#: Decoding threshold: the least projection on its code a value needs to take that instance.
DEFAULT_MIN_DOT = 0.5


@functools.lru_cache(maxsize=8)
def _codebook(num_codes: int, channels: int, seed: int) -> torch.Tensor:
    basis = torch.cat([torch.eye(channels), -torch.eye(channels)])[:num_codes]  # [<=2C, C]
    if num_codes <= basis.shape[0]:
        return basis.clone()
    g = torch.Generator().manual_seed(seed)
    pool = torch.randn(_POOL, channels, generator=g)
    pool = pool / pool.norm(dim=1, keepdim=True)  # [P, C]
    closest = (pool @ basis.T).max(1).values  # [P] largest cosine to a chosen code
    picked = []
    for _ in range(min(num_codes - basis.shape[0], _POOL)):
        i = int(closest.argmin())
        picked.append(i)
        closest = torch.maximum(closest, pool @ pool[i])
        closest[i] = 2.0
    codes = torch.cat([basis, pool[picked]])
    if codes.shape[0] < num_codes:  # beyond the pool: plain random unit vectors
        extra = torch.randn(num_codes - codes.shape[0], channels, generator=g)
        codes = torch.cat([codes, extra / extra.norm(dim=1, keepdim=True)])
    return codes


def codebook(num_codes: int, channels: int, seed: int = 0) -> torch.Tensor:
    """The first ``num_codes`` codes of width ``channels``.

    Args:
        num_codes: how many (>= 0).
        channels: code width C (>= 1).
        seed: seed of the random pool (the codes beyond the first 2C).
    Returns:
        [num_codes, C] float32 unit rows (a new tensor; prefixes agree across calls).
    """
    if channels < 1:
        raise ValueError(f"codes need at least one channel, got {channels}")
    if num_codes < 0:
        raise ValueError(f"num_codes must be >= 0, got {num_codes}")
    # built in blocks of 256 so that growing the table does not rebuild it every time
    block = 256 * ((num_codes + 255) // 256) if num_codes else 0
    return _codebook(block, channels, seed)[:num_codes].clone()


class InstanceCodes:
    """The code of every instance id of a run.

    Attributes:
        channels: C.
        ids: instance ids in order of first appearance (the code slot of ids[k] is k).
    """

    def __init__(self, channels: int, seed: int = 0, min_dot: float = DEFAULT_MIN_DOT) -> None:
        if channels < 1:
            raise ValueError(f"InstanceCodes needs at least one channel, got {channels}")
        if not 0.0 < min_dot <= 1.0:
            raise ValueError(f"min_dot must be in (0, 1], got {min_dot}")
        self.channels = channels
        self.seed = seed
        self.min_dot = min_dot
        self.ids: list[int] = []
        self._slot: dict[int, int] = {}
        self.retired: set[int] = set()  # ids merged into others: never decoded again
        self._table: torch.Tensor = torch.zeros(0, channels)
        self._cache: dict[str, tuple] = {}

    def __len__(self) -> int:
        return len(self.ids)

    def add(self, ids) -> None:
        """Give a code to every id (> 0) not seen before, in the order given."""
        new = [int(i) for i in ids if int(i) > 0 and int(i) not in self._slot]
        for i in dict.fromkeys(new):
            self._slot[i] = len(self.ids)
            self.ids.append(i)
        if new:
            self._table = codebook(len(self.ids), self.channels, self.seed)
            self._cache.clear()

    def retire(self, instance_id: int) -> None:
        """Stop decoding to ``instance_id`` (it was merged into another id)."""
        if instance_id in self._slot:
            self.retired.add(int(instance_id))
            self._cache.clear()

    def code(self, instance_id: int) -> torch.Tensor:
        """[C] the code of a known id."""
        if instance_id not in self._slot:
            raise KeyError(f"instance {instance_id} has no code")
        return self._table[self._slot[instance_id]].clone()

    def lookup(self, device: torch.device | str) -> tuple[torch.Tensor, torch.Tensor]:
        """Tables for encoding on ``device``.

        Returns:
            lut [max_id + 1] int64: row of each id in ``table`` (0 for ids without a code and for
            id 0); table [1 + K, C] float32: a zero row, then the K codes in slot order.
        """
        key = f"lookup:{device}"
        if key not in self._cache:
            max_id = max(self.ids, default=0)
            lut = torch.zeros(max_id + 1, dtype=torch.int64)
            for slot, i in enumerate(self.ids):
                lut[i] = slot + 1
            table = torch.cat([torch.zeros(1, self.channels), self._table])
            self._cache[key] = (lut.to(device), table.to(device))
        return self._cache[key]

    def encode(self, instance_map: torch.Tensor) -> torch.Tensor:
        """Target codes of an instance map.

        Args:
            instance_map: [...] int ids (0 = no target; ids must have codes, see ``add``).
        Returns:
            [..., C] float32 on the map's device (zeros where the id is 0).
        """
        lut, table = self.lookup(instance_map.device)
        ids = instance_map.long()
        if ids.numel() and (int(ids.max()) >= lut.numel() or int(ids.min()) < 0):
            raise ValueError(f"instance map holds ids outside 0..{lut.numel() - 1} (ids without a code)")
        rows = lut[ids]
        if bool(((rows == 0) & (ids != 0)).any()):
            missing = sorted(set(ids[(rows == 0) & (ids != 0)].unique().tolist()))[:5]
            raise ValueError(f"instance map holds ids without a code: {missing}")
        return table[rows]

    def decode_table(self, device: torch.device | str, revive: frozenset[int] = frozenset()) -> tuple[torch.Tensor, torch.Tensor]:
        """(ids [K'] int64, codes [K', C]) of the ids that decoding may return (not retired, but
        for those in ``revive``)."""
        key = f"decode:{device}:{sorted(revive)}"
        if key not in self._cache:
            keep = [k for k, i in enumerate(self.ids) if i not in self.retired or i in revive]
            ids = torch.tensor([self.ids[k] for k in keep], dtype=torch.int64)
            codes = self._table[keep] if keep else torch.zeros(0, self.channels)
            self._cache[key] = (ids.to(device), codes.to(device))
        return self._cache[key]

    def decode(self, values: torch.Tensor, revive: frozenset[int] = frozenset(), chunk: int = 1 << 16) -> torch.Tensor:
        """Instance id of each value: argmax_k <s, e_k> where that reaches ``min_dot``, else 0.

        Args:
            values: [..., C] semantic values (a render's S / silhouette, or Gaussians' channels).
            revive: retired ids to decode to all the same (to find what still carries them).
        Returns:
            [...] int64 ids (0 = none).
        """
        if values.shape[-1] != self.channels:
            raise ValueError(f"values must have {self.channels} channels, got shape {list(values.shape)}")
        ids, codes = self.decode_table(values.device, frozenset(revive))
        flat = values.reshape(-1, self.channels).float()
        out = torch.zeros(flat.shape[0], dtype=torch.int64, device=values.device)
        if ids.numel() == 0:
            return out.reshape(values.shape[:-1])
        for s in range(0, flat.shape[0], chunk):  # [chunk, K] at a time: bounded memory
            dots = flat[s:s + chunk] @ codes.T
            best, arg = dots.max(1)
            out[s:s + chunk] = torch.where(best >= self.min_dot, ids[arg], torch.zeros_like(arg))
        return out.reshape(values.shape[:-1])

    def state_dict(self) -> dict:
        return {"channels": self.channels, "seed": self.seed, "min_dot": self.min_dot,
                "ids": torch.tensor(self.ids, dtype=torch.int64),
                "retired": torch.tensor(sorted(self.retired), dtype=torch.int64)}

    @staticmethod
    def from_state_dict(state: dict) -> "InstanceCodes":
        codes = InstanceCodes(int(state["channels"]), int(state["seed"]), float(state["min_dot"]))
        codes.add(state["ids"].tolist())
        for i in state["retired"].tolist():
            codes.retire(int(i))
        return codes
