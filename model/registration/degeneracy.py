"""Degenerate geometry: a cloud whose voxels lie on a line or a plane does not fix a pose.

Point-to-point and point-to-plane alignment of such a cloud leave motions free: a line
along ``d`` leaves the translation along ``d`` and the rotation about ``d``; a plane of
normal ``n`` leaves the two in-plane translations and the rotation about ``n``. Any pose
the solvers return for them is one of a continuum, so the pipeline refuses the pair
(``DegenerateGeometryError``, ``degenerate_geometry``), naming the cloud and the free
directions, rather than return a pose (the decision and its reason are in
``docs/decisions.md``).

Test (``check_cloud``): the principal spreads ``s1 >= s2 >= s3`` (square roots of the
eigenvalues of the voxel centroids' covariance, float64) against the profile's voxel
size ``v``: collinear when ``s2 < min_spread_voxels * v``, planar when
``s3 < min_spread_voxels * v``. Voxel centroids of points on a plane lie on that plane,
so a plane's ``s3`` is its surface noise, far below a voxel; a scene with any structure
off its dominant plane (a wall beside a floor, objects on a road) spreads metres.
Fewer than ``MIN_POINTS`` voxels are refused earlier, as ``too_few_points``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.geometry.preprocess import PreparedCloud

from .errors import DegenerateGeometryError

__all__ = ["DegeneracyRule", "Degeneracy", "principal_spreads", "degeneracy", "check_cloud"]


@dataclass(frozen=True)
class DegeneracyRule:
    """The threshold of the test (module docstring)."""

    min_spread_voxels: float = 0.5  #: a principal spread below this many voxels is flat


@dataclass(frozen=True)
class Degeneracy:
    """A degenerate cloud: its kind and its free motions (read-only)."""

    kind: str  #: ``collinear`` or ``planar``
    spreads_m: tuple[float, float, float]  #: principal spreads s1 >= s2 >= s3
    free_directions: list[tuple[str, list[float]]]  #: (``translation`` / ``rotation``, unit axis)

    def message(self, cloud: str) -> str:
        axes = "; ".join(
            f"{k} {'along' if k == 'translation' else 'about'} ({a[0]:+.3f}, {a[1]:+.3f}, {a[2]:+.3f})"
            for k, a in self.free_directions
        )
        shape = "a line" if self.kind == "collinear" else "a plane"
        s = self.spreads_m
        return (
            f"{cloud}: the voxels lie on {shape} (principal spreads {s[0]:.3g}, {s[1]:.3g}, {s[2]:.3g} m), "
            f"so the pose is not determined; unconstrained: {axes}"
        )


def principal_spreads(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(spreads (3,) descending, axes (3, 3) whose columns are the matching unit axes) of
    an (m, 3) cloud, in float64."""
    p = np.asarray(points, np.float64)
    c = p - p.mean(axis=0)
    w, v = np.linalg.eigh(c.T @ c / max(len(p), 1))
    order = np.argsort(w)[::-1]
    return np.sqrt(np.clip(w[order], 0.0, None)), v[:, order]


def _unit(a: np.ndarray) -> list[float]:
    a = a / np.linalg.norm(a)
    k = int(np.argmax(np.abs(a)))  # a sign convention: the largest component positive
    return [float(x) for x in (a if a[k] > 0 else -a)]


def degeneracy(voxels: np.ndarray, voxel_size: float, rule: DegeneracyRule | None = None) -> Degeneracy | None:
    """The degeneracy of a voxelised cloud (m, 3), or None when it fixes a pose."""
    rule = rule or DegeneracyRule()
    s, axes = principal_spreads(voxels)
    flat = rule.min_spread_voxels * voxel_size
    spreads = (float(s[0]), float(s[1]), float(s[2]))
    if s[1] < flat:
        d = _unit(axes[:, 0])
        return Degeneracy("collinear", spreads, [("translation", d), ("rotation", d)])
    if s[2] < flat:
        n = _unit(axes[:, 2])
        return Degeneracy(
            "planar", spreads, [("translation", _unit(axes[:, 0])), ("translation", _unit(axes[:, 1])), ("rotation", n)]
        )
    return None


def check_cloud(
    cloud: PreparedCloud, voxel_size: float, name: str, field: str, rule: DegeneracyRule | None = None
) -> None:
    """Refuse a degenerate prepared cloud.

    Args:
        cloud: the prepared cloud (its voxels; the local frame only translates, so the
            axes hold in the caller's frame).
        name: ``source`` or ``target``; field: the request field named in the error.

    Raises:
        DegenerateGeometryError: the cloud lies on a line or a plane.
    """
    d = degeneracy(cloud.local_voxels, voxel_size, rule)
    if d is not None:
        raise DegenerateGeometryError(d.message(name), field, name, d.free_directions)
