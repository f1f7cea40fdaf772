"""Reusable SE(3) / permutation equivariance checks in float64 (e3nn / egnn-pytorch style).

    g = (R, t, P): R Haar-uniform (normalised Gaussian quaternion, model.geometry.transforms),
                   t Gaussian, P a random permutation of the points (axis 1)

    assert_invariant(fn, x):   fn(g x) == P fn(x)           (per-point outputs are permuted)
    assert_equivariant(fn, x): fn(g x) == P (R fn(x) + t)   (vector outputs, last axis 3)

Errors are relative: |a - b|_max / max(|b|_max, tiny), default tolerance 1e-9, so a
check in float64 fails on a real symmetry bug (errors ~1e-1) and passes on rounding
(~1e-15). ``x`` is one cloud (B, N, 3) or a tuple of clouds; each cloud of a tuple gets
its own independent rigid motion (the registration network must be invariant to a
motion of the source and of the target separately).
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from model.geometry.transforms import random_rotation

__all__ = [
    "RigidMotion",
    "random_motion",
    "apply_motion",
    "relative_error",
    "assert_invariant",
    "assert_equivariant",
]


class RigidMotion:
    """A rotation R (3, 3), translation t (3,) and permutation perm (N,) or None, float64."""

    def __init__(self, R: np.ndarray, t: np.ndarray, perm: np.ndarray | None) -> None:
        self.R = torch.as_tensor(R, dtype=torch.float64)
        self.t = torch.as_tensor(t, dtype=torch.float64)
        self.perm = None if perm is None else torch.as_tensor(perm, dtype=torch.long)

    def points(self, x: Tensor) -> Tensor:
        """g x for x (B, N, 3): rotate, translate, permute the point axis."""
        return self.permute(self.vectors(x) + self.t.to(x.dtype))

    def vectors(self, v: Tensor) -> Tensor:
        """R v over the last axis (no translation, no permutation)."""
        return v @ self.R.to(v.dtype).T

    def permute(self, y: Tensor) -> Tensor:
        """Permute axis 1 (the point axis of (B, N, ...) outputs)."""
        return y if self.perm is None else y[:, self.perm.to(y.device)]


def random_motion(
    rng: np.random.Generator,
    n_points: int | None = None,
    *,
    rotate: bool = True,
    translate: bool = True,
    permute: bool = True,
    translation_scale: float = 1.0,
) -> RigidMotion:
    """A random g: Haar rotation, Gaussian translation, uniform permutation of n_points."""
    R = random_rotation(rng) if rotate else np.eye(3)
    t = rng.standard_normal(3) * translation_scale if translate else np.zeros(3)
    perm = rng.permutation(n_points) if (permute and n_points is not None) else None
    return RigidMotion(R, t, perm)


def apply_motion(x: Tensor, g: RigidMotion) -> Tensor:
    """g x for a cloud x (B, N, 3)."""
    return g.points(x)


def relative_error(a: Tensor, b: Tensor, tiny: float = 1e-300) -> float:
    """max |a - b| / max(max |b|, tiny); inf when shapes differ or values are not finite."""
    a, b = a.detach(), b.detach()
    if a.shape != b.shape:
        return float("inf")
    if not (torch.isfinite(a).all() and torch.isfinite(b).all()):
        return float("inf")
    return float((a - b).abs().max() / max(float(b.abs().max()), tiny))


def _as_tuple(y: Tensor | Sequence[Tensor]) -> tuple[Tensor, ...]:
    return (y,) if isinstance(y, Tensor) else tuple(y)


def _motions(x, rng, permute, translation_scale):
    clouds = _as_tuple(x)
    gs = [random_motion(rng, c.shape[1], permute=permute, translation_scale=translation_scale) for c in clouds]
    moved = tuple(g.points(c) for g, c in zip(gs, clouds))
    return clouds, gs, moved


def _call(fn, clouds):
    return _as_tuple(fn(*clouds))


def assert_invariant(
    fn: Callable[..., Tensor | Sequence[Tensor]],
    x: Tensor | Sequence[Tensor],
    *,
    rng: np.random.Generator | None = None,
    trials: int = 2,
    permute: bool = True,
    per_point: bool | int | Sequence[bool | int] = True,
    translation_scale: float = 1.0,
    tol: float = 1e-9,
) -> float:
    """Check fn(g x) == P fn(x) for random g; returns the worst relative error.

    Args:
        fn: maps the cloud(s) to a tensor or a tuple of tensors.
        x: cloud (B, N, 3) or tuple of clouds (each moved independently), float64.
        permute: also permute the points of every cloud (outputs flagged ``per_point`` are
            permuted accordingly; the others must be permutation invariant).
        per_point: for each output (or one for all): False if it has no point axis, True if
            its dim 1 follows the first cloud's points, an int j if it follows cloud j's.
        tol: maximum relative error.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    worst = 0.0
    for _ in range(trials):
        clouds, gs, moved = _motions(x, rng, permute, translation_scale)
        ref = _call(fn, clouds)
        out = _call(fn, moved)
        flags = [per_point] * len(ref) if isinstance(per_point, (bool, int)) else list(per_point)
        for i, (r, o, pp) in enumerate(zip(ref, out, flags)):
            # True: permuted like the first cloud; an int j: like cloud j; False: not at all
            expected = r if pp is False else gs[0 if pp is True else int(pp)].permute(r)
            err = relative_error(o, expected)
            worst = max(worst, err)
            assert err <= tol, f"output {i} not invariant: relative error {err:.3e} > {tol:.1e}"
    return worst


def assert_equivariant(
    fn: Callable[..., Tensor | Sequence[Tensor]],
    x: Tensor | Sequence[Tensor],
    *,
    rng: np.random.Generator | None = None,
    trials: int = 2,
    permute: bool = True,
    kind: str | Sequence[str] = "point",
    translation_scale: float = 1.0,
    tol: float = 1e-9,
) -> float:
    """Check that fn commutes with g for random g; returns the worst relative error.

    Every output has the point axis at dim 1 and 3 components in its last axis. Its
    ``kind`` says how g acts: "point" (positions: P (R y + t)), "vector" (directions,
    differences, frames: P R y) or "invariant" (P y). One kind or one per output. With a
    tuple of clouds, outputs are compared under the first cloud's motion.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    worst = 0.0
    for _ in range(trials):
        clouds, gs, moved = _motions(x, rng, permute, translation_scale)
        g = gs[0]
        ref = _call(fn, clouds)
        out = _call(fn, moved)
        kinds = [kind] * len(ref) if isinstance(kind, str) else list(kind)
        for i, (r, o, kd) in enumerate(zip(ref, out, kinds)):
            if kd == "point":
                expected = g.points(r)
            elif kd == "vector":
                expected = g.permute(g.vectors(r))
            elif kd == "invariant":
                expected = g.permute(r)
            else:
                raise ValueError(f"unknown kind {kd!r}")
            err = relative_error(o, expected)
            worst = max(worst, err)
            assert err <= tol, f"output {i} ({kd}) not equivariant: relative error {err:.3e} > {tol:.1e}"
    return worst
