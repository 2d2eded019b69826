"""Shared test fixtures: where the real sequences live, and quiet Warp."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING  # keep kernel-compile chatter out of the test log


def shared_data_root() -> Path:
    """../shared/data next to the repository, or $STAMICS_DATA."""
    env = os.environ.get("STAMICS_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture
def shared_data() -> Path:
    root = shared_data_root()
    if not root.is_dir():
        pytest.skip(f"shared RGB-D data not found at {root} (set STAMICS_DATA)")
    return root

# Warp runs CPU kernels on one thread; torch's OpenMP workers only spin between them, and on a
# loaded 2-core machine that spinning made small tensor ops 50x slower (measured). One thread.
import torch  # noqa: E402

torch.set_num_threads(1)
