"""Seeded random streams: every random draw of the generator comes from one of these."""

from __future__ import annotations

import numpy as np


def rng_stream(seed: int, *stream: int) -> np.random.Generator:
    """A ``numpy.random.Generator`` for (seed, stream...): independent, reproducible streams."""
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, *stream]))
