"""Training data: a cached pool of preprocessed pairs plus on-the-fly rigid augmentation.

Each raw pair (synthetic or real) goes through the shared preprocessing
(``model.geometry.preprocess.prepare_pair``), exactly as in serving, with a few sampling
seeds. The pool stores only what the network sees: the canonical (N, 3) clouds, the
canonical ground truth and the ground-truth partner of each source point (for the
optional feature-matching loss). Augmentation then rotates each canonical cloud about
its centroid, which is the origin of the canonical frame:

    src' = src Ra^T,  tgt' = tgt Rb^T,  T' = [Rb, 0] T [Ra, 0]^-1,

leaving the sampled points, their order and the partner labels unchanged. Indoors Ra
and Rb are uniform on SO(3); outdoors they are a yaw over the full circle with a tilt
of at most ``max_tilt_deg``.
"""

from __future__ import annotations

import hashlib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
from scipy.spatial import cKDTree

from model.geometry.preprocess import N_POINTS, TooFewPointsError, prepare_pair
from model.geometry.profiles import get_profile
from model.geometry.registration import sample_spacing
from model.geometry.transforms import make_transform, quaternion_to_matrix, random_rotation, yaw_rotation

__all__ = ["PairPool", "build_pool", "partner_labels", "augment_batch", "RawPair"]

#: part of the cache key of built pools: 2 since the voxel grid's row order changed
#: (lexicographic coordinates; the synthetic generator samples voxel rows)
POOL_VERSION = 2


@dataclass
class RawPair:
    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    source_origin: np.ndarray | None = None
    target_origin: np.ndarray | None = None


@dataclass
class PairPool:
    """Preprocessed pairs as stacked arrays (P = number of entries)."""

    source: np.ndarray  # (P, N, 3) float32, canonical
    target: np.ndarray  # (P, N, 3) float32, canonical
    T: np.ndarray  # (P, 4, 4) float64, canonical T_target_source
    labels: np.ndarray  # (P, N) int16, partner index in target or -1

    def __len__(self) -> int:
        return len(self.source)

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, source=self.source, target=self.target, T=self.T, labels=self.labels)
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> "PairPool":
        z = np.load(path)
        return cls(z["source"], z["target"], z["T"], z["labels"])


def partner_labels(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, radius: float) -> np.ndarray:
    """For each source point, the index of its nearest target point under T if within
    ``radius``, else -1 (int16)."""
    moved = src.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    d, j = cKDTree(tgt).query(moved, distance_upper_bound=radius)
    return np.where(np.isfinite(d), j, -1).astype(np.int16)


def _prepare_entries(raw: RawPair, profile: str, seeds: Iterable[int], radius_factor: float) -> list[tuple]:
    prof = get_profile(profile)
    out = []
    for s in seeds:
        try:
            pair = prepare_pair(raw.source, raw.target, prof, N_POINTS, raw.source_origin, raw.target_origin, seed=s)
        except TooFewPointsError:
            continue
        Tc = pair.to_canonical(raw.T_target_source)
        radius = radius_factor * max(prof.voxel_size, sample_spacing(pair.source.points))
        out.append((pair.source.points, pair.target.points, Tc,
                    partner_labels(pair.source.points, pair.target.points, Tc, radius)))
    return out


def _synthetic_job(args: tuple) -> list[tuple]:
    profile, seed, n_samples, radius_factor = args
    from model.data.synthetic import make_pair

    p = make_pair(profile, seed)
    raw = RawPair(p.source, p.target, p.T_target_source, p.source_origin, p.target_origin)
    return _prepare_entries(raw, profile, range(n_samples), radius_factor)


def build_pool(
    profile: str,
    seeds: list[int],
    samples_per_pair: int,
    radius_factor: float,
    cache_dir: Path,
    workers: int = 1,
    loader: Callable[[int], RawPair] | None = None,
    tag: str = "synthetic",
    progress: bool = True,
) -> PairPool:
    """Pool of preprocessed pairs for ``seeds`` (synthetic seeds, or indices given to
    ``loader`` for real data), cached in ``cache_dir`` by content key."""
    key = hashlib.sha256(
        f"{POOL_VERSION}|{tag}|{profile}|{seeds[0]}|{seeds[-1]}|{len(seeds)}|{samples_per_pair}|{radius_factor}".encode()
    ).hexdigest()[:12]
    path = Path(cache_dir) / f"{tag}-{profile}-{len(seeds)}-{key}.npz"
    if path.exists():
        return PairPool.load(path)
    entries: list[tuple] = []
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    if loader is None:
        jobs = [(profile, s, samples_per_pair, radius_factor) for s in seeds]
        if workers > 1:
            with ProcessPoolExecutor(workers) as ex:
                it = ex.map(_synthetic_job, jobs, chunksize=4)
                it = tqdm(it, total=len(jobs), desc=f"pool {profile}", disable=not progress) if tqdm else it
                for e in it:
                    entries.extend(e)
        else:
            it = tqdm(jobs, desc=f"pool {profile}", disable=not progress) if tqdm else jobs
            for j in it:
                entries.extend(_synthetic_job(j))
    else:
        it = tqdm(seeds, desc=f"pool {profile}", disable=not progress) if tqdm else seeds
        for s in it:
            entries.extend(_prepare_entries(loader(s), profile, range(samples_per_pair), radius_factor))
    if not entries:
        raise RuntimeError("no usable pairs for the pool")
    pool = PairPool(
        np.stack([e[0] for e in entries]), np.stack([e[1] for e in entries]),
        np.stack([e[2] for e in entries]), np.stack([e[3] for e in entries]),
    )
    pool.save(path)
    return pool


def _rotations(rng: np.random.Generator, n: int, mode: str, max_tilt_deg: float) -> np.ndarray:
    if mode == "full":
        return random_rotation(rng, n)
    yaw = yaw_rotation(rng.uniform(-np.pi, np.pi, n))
    axis = rng.normal(size=(n, 3))
    axis[:, 2] = 0
    axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)
    tilt = np.radians(rng.uniform(0, max_tilt_deg, n))
    q = np.concatenate([np.cos(tilt / 2)[:, None], np.sin(tilt / 2)[:, None] * axis], axis=1)
    return quaternion_to_matrix(q) @ yaw


def augment_batch(
    pool: PairPool, idx: np.ndarray, rng: np.random.Generator, mode: str,
    max_tilt_deg: float = 5.0, jitter_m: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(source (B,N,3), target (B,N,3), T (B,4,4), labels (B,N)) with random rotations."""
    B = len(idx)
    Ra = _rotations(rng, B, mode, max_tilt_deg)
    Rb = _rotations(rng, B, mode, max_tilt_deg)
    src = np.einsum("bnj,bij->bni", pool.source[idx].astype(np.float64), Ra)
    tgt = np.einsum("bnj,bij->bni", pool.target[idx].astype(np.float64), Rb)
    Ta = make_transform(np.swapaxes(Ra, 1, 2), np.zeros((B, 3)))  # [Ra, 0]^-1
    Tb = make_transform(Rb, np.zeros((B, 3)))
    T = Tb @ pool.T[idx] @ Ta
    if jitter_m > 0:
        src = src + rng.normal(scale=jitter_m, size=src.shape)
        tgt = tgt + rng.normal(scale=jitter_m, size=tgt.shape)
    # re-centre (jitter moves the centroid slightly); keeps the canonical convention
    cs, ct = src.mean(axis=1, keepdims=True), tgt.mean(axis=1, keepdims=True)
    src, tgt = src - cs, tgt - ct
    T[:, :3, 3] += np.einsum("bij,bj->bi", T[:, :3, :3], cs[:, 0]) - ct[:, 0]
    return src.astype(np.float32), tgt.astype(np.float32), T, pool.labels[idx]
