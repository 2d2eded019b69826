"""Picking a few of many, spread evenly: the semantic strip's frames, the budget's keyframe views."""
from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

import numpy as np

T = TypeVar("T")


def evenly_spaced(items: Sequence[T], count: int) -> list[T]:
    """At most ``count`` of ``items``, in their order, spread evenly from the first to the last
    (positions round(linspace(0, n - 1, count)), each at most once); all of them when ``count``
    is ``n`` or more.

    Args:
        items: the candidates (n).
        count: how many to pick (>= 1 for any pick).
    Returns:
        the picked items, the first and (for count >= 2) the last included.
    """
    n = len(items)
    if n == 0 or count < 1:
        return []
    positions = np.unique(np.linspace(0, n - 1, min(count, n)).round().astype(int))
    return [items[int(k)] for k in positions]
