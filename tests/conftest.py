"""Shared fixtures: the real registration pairs of ../shared/data (read in place)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def load_pairs() -> list[dict]:
    """pairs.json with absolute paths and numpy ground truth."""
    pairs = json.loads((SHARED_DATA / "pairs.json").read_text())
    for p in pairs:
        p["source_path"] = SHARED_DATA / p["source"]
        p["target_path"] = SHARED_DATA / p["target"]
        p["T"] = np.asarray(p["T_target_source"], dtype=np.float64)
    return pairs


@pytest.fixture(scope="session")
def real_pairs() -> list[dict]:
    if not (SHARED_DATA / "pairs.json").exists():
        pytest.skip(f"real data not found at {SHARED_DATA}")
    return load_pairs()


@pytest.fixture(scope="session")
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
