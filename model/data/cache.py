"""On-disk cache of synthetic pairs, so that training can pre-generate them once.

One ``.npz`` file per pair, named by profile, generator version, a digest of the
generator options and the seed: ``<profile>-v<version>-<digest>-<seed>.npz``. A change
of ``GENERATOR_VERSION`` (or of any option) therefore never returns stale pairs; old
files are simply ignored. Files are written to a temporary name and renamed, so a
reader (another data-loader worker) never sees a half-written file, and two workers
making the same pair at once both end with a complete file.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from .synthetic import GENERATOR_VERSION, SyntheticPair, make_pair

__all__ = ["PairCache", "options_digest"]


def options_digest(options: dict[str, Any]) -> str:
    """A short stable digest of generator options ('default' when there are none).
    Non-JSON values (a DepthCamera, a SpinningLidar) enter through their repr, which for
    these frozen dataclasses lists every field."""
    if not options:
        return "default"
    text = json.dumps(options, sort_keys=True, default=repr)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


class PairCache:
    """Pairs stored as ``.npz`` in ``directory``, keyed by (profile, seed, generator
    version, options). ``compress``: zlib-compress the arrays (float32 noise compresses
    little, about 10 %; off by default for speed)."""

    def __init__(self, directory: str | os.PathLike[str], compress: bool = False) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.compress = compress

    def path(self, profile: str, seed: int, **options: Any) -> Path:
        return self.directory / f"{profile}-v{GENERATOR_VERSION}-{options_digest(options)}-{int(seed)}.npz"

    def __contains__(self, key: tuple[str, int]) -> bool:
        profile, seed = key
        return self.path(profile, seed).exists()

    def load(self, profile: str, seed: int, **options: Any) -> SyntheticPair | None:
        """The cached pair, or None when absent."""
        p = self.path(profile, seed, **options)
        if not p.exists():
            return None
        with np.load(p, allow_pickle=False) as z:
            return SyntheticPair(
                source=z["source"], target=z["target"], T_target_source=z["T_target_source"],
                overlap=float(z["overlap"]), profile=str(z["profile"]), seed=int(z["seed"]),
                source_origin=z["source_origin"], target_origin=z["target_origin"],
                info=json.loads(str(z["info"])),
            )

    def save(self, pair: SyntheticPair, **options: Any) -> Path:
        """Store ``pair`` (made with ``options``) atomically; returns its path."""
        p = self.path(pair.profile, pair.seed, **options)
        fd, tmp = tempfile.mkstemp(dir=self.directory, prefix=".tmp-", suffix=".npz")
        try:
            with os.fdopen(fd, "wb") as f:
                (np.savez_compressed if self.compress else np.savez)(
                    f,
                    source=np.ascontiguousarray(pair.source, np.float32),
                    target=np.ascontiguousarray(pair.target, np.float32),
                    T_target_source=np.asarray(pair.T_target_source, np.float64),
                    overlap=np.float64(pair.overlap),
                    profile=np.str_(pair.profile),
                    seed=np.int64(pair.seed),
                    source_origin=np.asarray(pair.source_origin, np.float64),
                    target_origin=np.asarray(pair.target_origin, np.float64),
                    info=np.str_(json.dumps(pair.info, default=repr)),
                    generator_version=np.str_(GENERATOR_VERSION),
                )
            os.replace(tmp, p)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return p

    def get(self, profile: str, seed: int, **options: Any) -> SyntheticPair:
        """The cached pair, generating and storing it first when absent."""
        pair = self.load(profile, seed, **options)
        if pair is None:
            pair = make_pair(profile, seed, **options)
            self.save(pair, **options)
        return pair

    def pregenerate(self, profile: str, seeds: Iterable[int], **options: Any) -> int:
        """Make and store every missing pair; returns how many were generated."""
        made = 0
        for seed in seeds:
            if not self.path(profile, seed, **options).exists():
                self.save(make_pair(profile, seed, **options), **options)
                made += 1
        return made
