"""The training pool: preprocessed pairs cached on disk as shards, grown in the background.

Each raw pair (synthetic or real) goes through the shared preprocessing
(``model.geometry.preprocess.prepare_pair``) exactly as in serving, with a few sampling
seeds. An entry keeps only what training needs:

- the canonical (N, 3) clouds and the canonical ground truth T_target_source;
- each source point's nearest ground-truth partner in the target (or -1) and the
  positive radius that defines partners (``match_radius_factor`` x the larger of the
  profile voxel and the source's sample spacing);
- the dense keypoint descriptors (``model.geometry.descriptors``), float16.

Shards are files ``<tag>-<profile>-v<version>-s<first>-n<count>-<key>.npz`` in one
directory; the version hashes the pool layout and the descriptor (a changed descriptor
never mixes with old shards), the key the shard's whole recipe including the generator
version. ``grow_pool`` writes shards one at a time
(a killed run keeps what it finished) and can run beside training, which rereads the
directory (``load_pool``) every so often. Command line::

    python -m model.training.pool --profile indoor outdoor --first 100000 --count 4000 --shard 100 --dir runs/pool
"""

from __future__ import annotations

import argparse
import hashlib
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np
from scipy.spatial import cKDTree

from model.geometry import descriptors
from model.geometry.preprocess import N_POINTS, TooFewPointsError, prepare_pair
from model.geometry.profiles import get_profile

__all__ = [
    "POOL_VERSION",
    "RawPair",
    "PairPool",
    "partner_labels",
    "sample_spacing",
    "prepare_entries",
    "build_pool",
    "grow_pool",
    "load_pool",
    "shard_key",
    "version_key",
]

#: part of every shard key: 3 since entries carry descriptors and the positive radius
POOL_VERSION = 3


@dataclass
class RawPair:
    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    source_origin: np.ndarray | None = None
    target_origin: np.ndarray | None = None


@dataclass
class PairPool:
    """Preprocessed pairs as stacked arrays (P entries, N points, D descriptor width)."""

    source: np.ndarray  # (P, N, 3) float32, canonical
    target: np.ndarray  # (P, N, 3) float32, canonical
    T: np.ndarray  # (P, 4, 4) float64, canonical T_target_source
    labels: np.ndarray  # (P, N) int16, nearest partner in target within radius, or -1
    radius: np.ndarray  # (P,) float32, positive radius in metres
    source_desc: np.ndarray  # (P, N, D) float16
    target_desc: np.ndarray  # (P, N, D) float16

    def __len__(self) -> int:
        return len(self.source)

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
        np.savez(tmp, **{f.name: getattr(self, f.name) for f in fields(self)})
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> "PairPool":
        z = np.load(path)
        return cls(**{f.name: z[f.name] for f in fields(cls)})

    @classmethod
    def concat(cls, pools: list["PairPool"]) -> "PairPool":
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in pools]) for f in fields(cls)})


def sample_spacing(points: np.ndarray) -> float:
    """Median nearest-neighbour distance of the sampled network points (m)."""
    d, _ = cKDTree(points).query(points, k=2)
    pos = d[:, 1][d[:, 1] > 0]
    return float(np.median(pos)) if len(pos) else 0.0


def partner_labels(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, radius: float) -> np.ndarray:
    """For each source point, the index of its nearest target point under T if within
    ``radius``, else -1 (int16)."""
    moved = src.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    d, j = cKDTree(tgt).query(moved, distance_upper_bound=radius)
    return np.where(np.isfinite(d), j, -1).astype(np.int16)


def prepare_entries(raw: RawPair, profile: str, seeds: Iterable[int], radius_factor: float) -> list[tuple]:
    """Pool entries of one raw pair, one per sampling seed (seeds whose clouds are too
    small are skipped)."""
    prof = get_profile(profile)
    out = []
    for s in seeds:
        try:
            pair = prepare_pair(raw.source, raw.target, prof, N_POINTS, raw.source_origin, raw.target_origin, seed=s)
        except TooFewPointsError:
            continue
        Tc = pair.to_canonical(raw.T_target_source)
        radius = radius_factor * max(prof.voxel_size, sample_spacing(pair.source.points))
        ds = descriptors.keypoint_descriptors(pair.source.caller_points, pair.source.voxels, prof.voxel_size)
        dt = descriptors.keypoint_descriptors(pair.target.caller_points, pair.target.voxels, prof.voxel_size)
        out.append(
            (
                pair.source.points,
                pair.target.points,
                Tc,
                partner_labels(pair.source.points, pair.target.points, Tc, radius),
                np.float32(radius),
                ds.astype(np.float16),
                dt.astype(np.float16),
            )
        )
    return out


def _stack(entries: list[tuple]) -> PairPool:
    return PairPool(*(np.stack([e[k] for e in entries]) for k in range(7)))


def _synthetic_job(args: tuple) -> list[tuple]:
    profile, seed, n_samples, radius_factor, options = args
    from model.data.synthetic import make_pair

    try:
        p = make_pair(profile, seed, **options)
    except RuntimeError:  # the generator found no pair for this seed within its limits
        return []
    raw = RawPair(p.source, p.target, p.T_target_source, p.source_origin, p.target_origin)
    return prepare_entries(raw, profile, range(n_samples), radius_factor)


def version_key() -> str:
    """Hash of what an entry's layout and descriptor depend on. Shards of another
    version are ignored; shards of another generator version are kept (their pairs are
    still right, only drawn from an older distribution)."""
    d = descriptors
    recipe = f"{POOL_VERSION}|{d.DIM}|{d.SUPPORT_GRID}|{d.RADIUS}|{d.NEIGHBOURS}|{d.NORMAL_NEIGHBOURS}"
    return hashlib.sha256(recipe.encode()).hexdigest()[:8]


def shard_key(
    tag: str, profile: str, first: int, count: int, samples: int, radius_factor: float, options: dict | None = None
) -> str:
    """Content key of a shard: the version key, the generator version and the recipe."""
    try:
        from model.data.synthetic import GENERATOR_VERSION
    except ImportError:  # pragma: no cover
        GENERATOR_VERSION = "?"
    recipe = (
        f"{version_key()}|{GENERATOR_VERSION}|{tag}|{profile}|{first}|{count}|{samples}|{radius_factor}|"
        f"{sorted((options or {}).items())}"
    )
    return hashlib.sha256(recipe.encode()).hexdigest()[:10]


def _shard_path(directory: Path, tag: str, profile: str, first: int, count: int, key: str) -> Path:
    return Path(directory) / f"{tag}-{profile}-v{version_key()}-s{first}-n{count}-{key}.npz"


def _entries(seeds: list[int], jobs: Callable[[int], list[tuple]], workers: int) -> Iterator[list[tuple]]:
    if workers > 1:
        with ProcessPoolExecutor(workers) as ex:
            yield from ex.map(jobs, seeds, chunksize=2)
    else:
        for s in seeds:
            yield jobs(s)


def build_pool(
    profile: str,
    seeds: list[int],
    samples_per_pair: int,
    radius_factor: float,
    cache_dir: Path,
    workers: int = 1,
    loader: Callable[[int], RawPair] | None = None,
    tag: str = "synthetic",
    options: dict | None = None,
) -> PairPool:
    """One pool for ``seeds`` (synthetic seeds, or indices given to ``loader`` for real
    data), cached as a single shard in ``cache_dir``."""
    key = shard_key(tag, profile, seeds[0], len(seeds), samples_per_pair, radius_factor, options)
    path = _shard_path(cache_dir, tag, profile, seeds[0], len(seeds), key)
    if path.exists():
        return PairPool.load(path)
    if loader is None:
        job = _SyntheticJob(profile, samples_per_pair, radius_factor, options or {})
    else:

        def job(s: int) -> list[tuple]:
            return prepare_entries(loader(s), profile, range(samples_per_pair), radius_factor)

    entries = [e for batch in _entries(seeds, job, workers if loader is None else 1) for e in batch]
    if not entries:
        raise RuntimeError("no usable pairs for the pool")
    pool = _stack(entries)
    pool.save(path)
    return pool


@dataclass
class _SyntheticJob:
    """A picklable ``seed -> entries`` for worker processes."""

    profile: str
    samples: int
    radius_factor: float
    options: dict

    def __call__(self, seed: int) -> list[tuple]:
        return _synthetic_job((self.profile, seed, self.samples, self.radius_factor, self.options))


def grow_pool(
    directory: Path,
    profile: str,
    first: int,
    count: int,
    shard: int = 200,
    samples_per_pair: int = 2,
    radius_factor: float = 1.5,
    workers: int = 1,
    tag: str = "train",
    options: dict | None = None,
    log: Callable[[str], None] = print,
) -> list[Path]:
    """Write synthetic shards for seeds [first, first + count), ``shard`` seeds each;
    shards already on disk are kept. Returns every shard path of the range."""
    paths = []
    for start in range(first, first + count, shard):
        n = min(shard, first + count - start)
        key = shard_key(tag, profile, start, n, samples_per_pair, radius_factor, options)
        path = _shard_path(directory, tag, profile, start, n, key)
        paths.append(path)
        if path.exists():
            continue
        t0 = time.time()
        job = _SyntheticJob(profile, samples_per_pair, radius_factor, options or {})
        entries = [e for batch in _entries(list(range(start, start + n)), job, workers) for e in batch]
        if entries:
            _stack(entries).save(path)
        log(f"shard {path.name}: {len(entries)} entries in {time.time() - t0:.0f} s")
    return paths


def load_pool(directory: Path, profile: str, tag: str = "train") -> PairPool | None:
    """Every shard of ``tag`` and ``profile`` of the current version in ``directory``,
    concatenated (None if there is none)."""
    paths = sorted(Path(directory).glob(f"{tag}-{profile}-v{version_key()}-s*-n*-*.npz"))
    return PairPool.concat([PairPool.load(p) for p in paths]) if paths else None


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        description="Grow the synthetic training pool (shards on disk). With several "
        "profiles, shards are written alternately, one of each in turn."
    )
    ap.add_argument("--profile", nargs="+", choices=["indoor", "outdoor"], required=True, help="sensor profile(s)")
    ap.add_argument("--first", type=int, default=0, help="first generator seed")
    ap.add_argument("--count", type=int, required=True, help="number of seeds (pairs) per profile")
    ap.add_argument("--shard", type=int, default=200, help="seeds per shard file")
    ap.add_argument("--samples", type=int, default=2, help="sampling seeds per pair (pool entries per pair)")
    ap.add_argument("--workers", type=int, default=1, help="generator processes")
    ap.add_argument("--dir", type=Path, default=Path("runs/pool"), help="shard directory")
    args = ap.parse_args(argv)
    for start in range(args.first, args.first + args.count, args.shard):
        n = min(args.shard, args.first + args.count - start)
        for profile in args.profile:
            grow_pool(
                args.dir, profile, start, n, n, args.samples, workers=args.workers, log=lambda m: print(m, flush=True)
            )


if __name__ == "__main__":
    main()
