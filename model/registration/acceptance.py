"""The acceptance and verification rules: when a pose is returned, and which wins.

- ``score``: fitness and inlier RMSE of a pose on the voxelised pair (the definitions
  are ``model.geometry.metrics.fitness_and_rmse``), on at most ``fitness_max_points``
  source voxels.
- ``confirms``: a refined network pose that fits this well is kept without the classical
  candidate (``hybrid``).
- ``ambiguity``: two refined candidates that lie apart (``poses_apart``, at least the
  profile's success thresholds) and fit alike (within ``ambiguity_margin``): neither is
  returned, as the fitness cannot say which, if either, is right.
- ``check_fitness``: the floor (``min_fitness``) below which no pose is returned
  (``no_overlap``); ``check_overlap``: an ambiguity of two candidates under the floor is
  that, not an ambiguity.
- ``nearest_rigid``: the returned rotation is a rotation (projected onto SO(3)).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from model.geometry.metrics import fitness_and_rmse, rotation_error_deg
from model.geometry.preprocess import PreparedPair
from model.geometry.profiles import Profile
from model.geometry.transforms import make_transform

from .config import AcceptanceConfig
from .errors import LowFitnessError

if TYPE_CHECKING:
    from .pair_cache import PairCache

__all__ = [
    "Ambiguity",
    "score",
    "confirms",
    "poses_apart",
    "ambiguity",
    "check_fitness",
    "check_overlap",
    "nearest_rigid",
]


@dataclass(frozen=True)
class Ambiguity:
    """Two refined candidates that fit alike: their fitness and solvers (best first) and
    how far apart they lie (``poses_apart``)."""

    fitness: tuple[float, float]
    solvers: tuple[str, str]
    rotation_apart_deg: float
    translation_apart_m: float

    def message(self) -> str:
        """The explanation a caller gets."""
        return (
            f"ambiguous: two poses {self.rotation_apart_deg:.0f} deg and {self.translation_apart_m:.2f} m apart fit "
            f"about equally well (fitness {self.fitness[0]:.2f} for {self.solvers[0]}, {self.fitness[1]:.2f} for "
            f"{self.solvers[1]}); the scans overlap too little or are too self-similar to tell which is right"
        )


def score(pair: PreparedPair, T: np.ndarray, cache: PairCache, config: AcceptanceConfig) -> tuple[float, float]:
    """(fitness, inlier RMSE) of pose ``T`` (4, 4): the source's voxels thinned to at most
    ``fitness_max_points`` by an even stride (they are in lexicographic order, so spread)."""
    src = pair.source.local_voxels
    if len(src) > config.fitness_max_points:
        src = src[:: int(np.ceil(len(src) / config.fitness_max_points))]
    return fitness_and_rmse(src, pair.target.local_voxels, T, pair.profile.tau, cache.target_index.tree)


def confirms(fitness_refined: float, config: AcceptanceConfig) -> bool:
    """Whether a refined network pose is good enough to skip the classical candidate."""
    return fitness_refined >= config.hybrid_accept_fitness


def poses_apart(Ta: np.ndarray, Tb: np.ndarray, at: np.ndarray) -> tuple[float, float]:
    """How far two poses of one source lie apart: (rotation between them in deg, distance
    in m between where they put the point ``at``, e.g. the source's centroid). Unlike the
    difference of the translations, this does not grow with the distance of the caller's
    frame from the scan."""
    at = np.asarray(at, np.float64)
    moved = Ta[:3, :3] @ at + Ta[:3, 3] - (Tb[:3, :3] @ at + Tb[:3, 3])
    return rotation_error_deg(Ta, Tb), float(np.linalg.norm(moved))


def ambiguity(
    profile: Profile,
    best: tuple[str, np.ndarray, float],
    other: tuple[str, np.ndarray, float],
    at: np.ndarray,
    config: AcceptanceConfig,
) -> Ambiguity | None:
    """The ambiguity of two refined candidates ``(solver, T, fitness)``, best first, or None.

    Ambiguous: they lie at least the profile's RE or TE threshold apart (measured at
    ``at``) and their fitness differs by less than ``ambiguity_margin``.
    """
    re, te = poses_apart(best[1], other[1], at)
    apart = re >= profile.max_re_deg or te >= profile.max_te_m
    if apart and abs(best[2] - other[2]) < config.ambiguity_margin - 1e-9:  # 0.60 vs 0.50 is not within 0.1
        return Ambiguity((best[2], other[2]), (best[0], other[0]), re, te)
    return None


def check_fitness(fitness: float, min_fitness: float, tau: float) -> None:
    """Raise unless ``fitness`` reaches the floor.

    Raises:
        LowFitnessError: fitness below ``min_fitness``; its message starts with
            ``no_overlap:``, the reason a caller acts on.
    """
    if fitness < min_fitness:
        raise LowFitnessError(
            f"no_overlap: only {100 * fitness:.1f} % of the source lies within {tau:g} m of the target after the "
            f"best alignment found (minimum fitness {min_fitness:g}); the scans do not overlap, or overlap too "
            "little to register",
            fitness,
            min_fitness,
        )


def check_overlap(amb: Ambiguity, min_fitness: float, tau: float) -> None:
    """Two candidates that fit alike but both under the floor are scans that do not
    overlap (e.g. LiDAR scans of two places: 0.09 vs 0.03), not an ambiguity between two
    good poses: raise as ``check_fitness`` would for the better one.

    Raises:
        LowFitnessError: the better candidate's fitness is below ``min_fitness``.
    """
    best = max(amb.fitness)
    if best < min_fitness:
        check_fitness(best, min_fitness, tau)


def nearest_rigid(T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation block projected onto SO(3) (removes drift of ICP updates)."""
    T = np.asarray(T, np.float64)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return make_transform(U @ D @ Vt, T[:3, 3])
