"""Training batches: pool entries under on-the-fly rigid augmentation.

Augmentation rotates each canonical cloud about its centroid, which is the origin of
the canonical frame:

    src' = src Ra^T,  tgt' = tgt Rb^T,  T' = [Rb, 0] T [Ra, 0]^-1,

leaving the sampled points, their order, the partner labels and the (rotation
invariant) descriptors unchanged. Indoors Ra and Rb are uniform on SO(3); outdoors they
are a yaw over the full circle with a tilt of at most ``max_tilt_deg``. The pool itself
(caching, shards, descriptors) is ``model.training.pool``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from model.geometry.transforms import make_transform, quaternion_to_matrix, random_rotation, yaw_rotation

from .pool import PairPool, RawPair, build_pool, partner_labels

__all__ = ["Batch", "PairPool", "RawPair", "build_pool", "partner_labels", "augment_batch"]


class Batch(NamedTuple):
    """One training batch (B pairs, N points, D descriptor width)."""

    source: np.ndarray  # (B, N, 3) float32, canonical, rotated
    target: np.ndarray  # (B, N, 3) float32
    T: np.ndarray  # (B, 4, 4) float64, T_target_source of the rotated clouds
    labels: np.ndarray  # (B, N) int16, nearest partner or -1
    radius: np.ndarray  # (B,) float32, positive radius (m)
    source_desc: np.ndarray  # (B, N, D) float32
    target_desc: np.ndarray  # (B, N, D) float32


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
    pool: PairPool,
    idx: np.ndarray,
    rng: np.random.Generator,
    mode: str,
    max_tilt_deg: float = 5.0,
    jitter_m: float = 0.0,
) -> Batch:
    """The entries ``idx`` of ``pool``, each cloud rotated at random (see module doc)."""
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
    return Batch(
        src.astype(np.float32),
        tgt.astype(np.float32),
        T,
        pool.labels[idx],
        pool.radius[idx],
        pool.source_desc[idx].astype(np.float32),
        pool.target_desc[idx].astype(np.float32),
    )
