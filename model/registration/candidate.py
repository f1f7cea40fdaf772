"""A solver's answer: one pose hypothesis and what the solver knows about it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .acceptance import Ambiguity

__all__ = ["Candidate", "no_pose"]


@dataclass(frozen=True)
class Candidate:
    """A pose from a solver, in the caller's frames.

    ``T`` (4, 4) maps source points into the target frame (NaN: no pose).
    ``chosen``: the solver whose pose this is (``hybrid`` and ``auto`` pick one of theirs).
    ``T_refined``, ``fitness_refined``, ``rmse_refined``: set where the solver already
    refined and scored the pose (``hybrid`` verifies its candidates after ICP).
    ``refine_ms``: time the solver spent in ICP (booked as refinement, not solving).
    ``ambiguity``: set where two candidates fit alike; ``T`` is then NaN.
    ``second_inliers``: inliers of the solver's best hypothesis apart from ``T`` (its
    runner-up; ``model.geometry.correspondence.PoseEstimate``).
    ``others``: the refined fitness of the candidates that lost (``hybrid``).
    """

    T: np.ndarray
    chosen: str
    n_correspondences: int = 0
    inlier_ratio: float = float("nan")
    T_refined: np.ndarray | None = None
    fitness_refined: float | None = None
    rmse_refined: float | None = None
    refine_ms: float = 0.0
    ambiguity: Ambiguity | None = None
    second_inliers: int = 0
    others: tuple[float, ...] = ()

    @property
    def n_inliers(self) -> int:
        """Correspondences that agree with the pose."""
        ratio = self.inlier_ratio if np.isfinite(self.inlier_ratio) else 0.0
        return int(round(self.n_correspondences * ratio))

    @property
    def has_pose(self) -> bool:
        return bool(np.isfinite(self.T).all())


def no_pose(chosen: str, refine_ms: float = 0.0, ambiguity: Ambiguity | None = None) -> Candidate:
    """A candidate without a pose (NaN), e.g. a refusal for ambiguity."""
    nan = np.full((4, 4), np.nan)
    return Candidate(
        nan, chosen, T_refined=nan if ambiguity is not None else None, refine_ms=refine_ms, ambiguity=ambiguity
    )
