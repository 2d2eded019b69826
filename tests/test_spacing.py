"""evenly_spaced: a few of many, spread from the first to the last."""
from __future__ import annotations

import pytest

from stamics_warp.spacing import evenly_spaced


@pytest.mark.parametrize("n, count, want", [
    (10, 3, [0, 4, 9]),        # round(linspace(0, 9, 3)) = 0, 4.5 -> 4 (half to even), 9
    (20, 3, [0, 10, 19]),      # 9.5 -> 10
    (7, 1, [0]),
    (5, 5, [0, 1, 2, 3, 4]),
    (5, 9, [0, 1, 2, 3, 4]),   # more asked than there are: all, once each
    (0, 3, []),
    (4, 0, []),
])
def test_evenly_spaced_picks_from_first_to_last_in_order(n, count, want):
    items = [f"f{i}" for i in range(n)]
    assert evenly_spaced(items, count) == [f"f{i}" for i in want]
    assert evenly_spaced(range(n), count) == want  # any sequence
