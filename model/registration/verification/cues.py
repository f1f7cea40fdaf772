"""Every cue of one pose, measured once: what the calibration weighs.

``measure`` runs the cue modules on the final (refined) pose:
- ``overlap``: fitness, the reverse (local) overlap, the inlier residuals;
- ``normals``: normal agreement of the matched voxels;
- ``freespace``: the share of each scan lying in the other's observed free space (both
  ways where both origins are known, the worse of the two; NaN without origins);
- the solver's own evidence (``Candidate``): its inlier count, their share, and the
  margin of its best hypothesis over the runner-up that lies apart from it
  (``hypothesis_margin`` = 1 - runner-up inliers / inliers);
- ``hybrid``'s candidates: how much better the winner fits than the loser
  (``candidate_margin``; NaN where only one was computed).

``Cues.features()`` is the vector the calibration's logistic model reads, in
``FEATURES`` order; undefined cues get a neutral value and an indicator.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from model.geometry.icp import TargetIndex
from model.geometry.preprocess import PreparedPair
from model.geometry.transforms import invert_transform, transform_points

from ..candidate import Candidate
from .freespace import free_space_violation
from .normals import normal_agreement
from .overlap import overlap, thin

__all__ = ["Cues", "FEATURES", "FEATURE_SIGNS", "measure", "winner_of"]

#: the logistic model's inputs, in order
FEATURES: tuple[str, ...] = (
    "fitness",
    "reverse_overlap",
    "residual_median",
    "tight_share",
    "normal_agreement",
    "free_space",
    "free_space_known",
    "log_inliers",
    "inlier_ratio",
    "hypothesis_margin",
    "classical",
)

#: the direction in which each cue speaks for a right pose (+1: more is better, -1: less
#: is better, 0: no prior); the fit keeps each weight's sign (``fit_logistic``)
FEATURE_SIGNS: dict[str, int] = {
    "fitness": 1,
    "reverse_overlap": 1,
    "residual_median": -1,
    "tight_share": 1,
    "normal_agreement": 1,
    "free_space": -1,
    "free_space_known": 0,
    "log_inliers": 1,
    "inlier_ratio": 1,
    "hypothesis_margin": 1,
    "classical": 0,
}

_NETWORK = {"correspondence", "regression", "auto"}


def winner_of(candidate: str) -> str:
    """``network`` or ``classical``: which kind of candidate a solver's pose is."""
    return "network" if candidate in _NETWORK else "classical"


@dataclass(frozen=True)
class Cues:
    """The cues of one pose (module docstring); NaN where a cue is not defined."""

    fitness: float
    reverse_overlap: float
    residual_median: float
    tight_share: float
    normal_agreement: float
    free_space: float
    n_inliers: int
    inlier_ratio: float
    hypothesis_margin: float
    candidate_margin: float
    winner: str
    n_correspondences: int = -1  #: matches the solver had (0: a solver without any, e.g. ``regression``)

    def features(self, free_space: bool = True) -> np.ndarray:
        """(len(FEATURES),) float64; ``free_space`` False drops the free-space cue (as
        without origins). A solver without correspondences (``regression``) has no
        solver cues: NaN, which the model reads as neutral (``ProfileModel.logit_terms``)."""
        fs_known = free_space and np.isfinite(self.free_space)
        solver = self.n_correspondences != 0
        return np.array(
            [
                self.fitness,
                self.reverse_overlap,
                self.residual_median if np.isfinite(self.residual_median) else 1.0,
                self.tight_share,
                self.normal_agreement,
                self.free_space if fs_known else 0.0,
                float(fs_known),
                np.log1p(self.n_inliers) if solver else np.nan,
                (self.inlier_ratio if np.isfinite(self.inlier_ratio) else 0.0) if solver else np.nan,
                self.hypothesis_margin if solver else np.nan,
                float(self.winner == "classical"),
            ],
            np.float64,
        )

    def as_dict(self) -> dict:
        return asdict(self)


def measure(
    pair: PreparedPair,
    T: np.ndarray,
    candidate: Candidate,
    target_index: TargetIndex,
    origins: tuple[np.ndarray | None, np.ndarray | None] = (None, None),
    max_points: int = 3000,
) -> Cues:
    """The cues of pose ``T`` (4, 4, source -> target) of ``candidate`` on ``pair``.

    Args:
        target_index: the target voxels' index (its tree and normals are reused).
        origins: the source's and the target's sensor origins in their own frames.
        max_points: voxels asked per direction (an even stride).
    """
    tau = pair.profile.tau
    src, tgt = pair.source.local_voxels.astype(np.float64), target_index.points
    source_index = TargetIndex(src)
    ov = overlap(src, tgt, T, tau, target_index.tree, source_index.tree, max_points)
    normals = normal_agreement(T, source_index, target_index, ov.source_rows, ov.target_rows)
    free = _free_space(src, tgt, T, origins, 2.0 * tau, max_points)
    n_in = candidate.n_inliers
    margin = 1.0 - candidate.second_inliers / n_in if n_in > 0 else 0.0
    others = [f for f in candidate.others if np.isfinite(f)]
    return Cues(
        fitness=ov.fitness,
        reverse_overlap=ov.reverse,
        residual_median=ov.residual_median,
        tight_share=ov.tight_share,
        normal_agreement=normals,
        free_space=free,
        n_inliers=n_in,
        inlier_ratio=float(candidate.inlier_ratio),
        hypothesis_margin=float(np.clip(margin, -1.0, 1.0)),
        candidate_margin=ov.fitness - max(others) if others else float("nan"),
        winner=winner_of(candidate.chosen),
        n_correspondences=int(candidate.n_correspondences),
    )


def _free_space(
    src: np.ndarray,
    tgt: np.ndarray,
    T: np.ndarray,
    origins: tuple[np.ndarray | None, np.ndarray | None],
    margin: float,
    max_points: int,
) -> float:
    """The worse of the two free-space violations that the origins allow (NaN: none)."""
    o_src, o_tgt = origins
    shares = []
    if o_tgt is not None:  # source points in the target's free space
        shares.append(free_space_violation(tgt, o_tgt, transform_points(T, src[thin(len(src), max_points)]), margin))
    if o_src is not None:  # target points in the source's free space
        back = transform_points(invert_transform(T), tgt[thin(len(tgt), max_points)])
        shares.append(free_space_violation(src, o_src, back, margin))
    return max(shares) if shares else float("nan")
