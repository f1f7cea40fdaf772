"""One decision from the cues: the calibrated confidence, and no pose under its threshold.

A refused pose says why, by the group of cues that pulls its logit down the most
(each feature's term against the model's mean, ``ProfileModel.logit_terms``):
- the solver's evidence (inlier count and share, the margin over the runner-up
  hypothesis): ``ambiguous``, with the inliers of the pose and of the runner-up;
- everything else (overlap both ways, residuals, normals, free space): ``no_overlap``,
  with those numbers.
"""

from __future__ import annotations

import numpy as np

from ..errors import AmbiguousPoseError, NoOverlapError
from .calibration import ProfileModel
from .cues import FEATURES, Cues

__all__ = ["decide"]

_SOLVER_CUES = {"log_inliers", "inlier_ratio", "hypothesis_margin"}


def decide(cues: Cues, model: ProfileModel, min_confidence: float | None = None) -> float:
    """The pose's confidence in [0, 1], if it reaches the threshold.

    Args:
        cues: the pose's cues (``cues.measure``).
        model: the profile's calibrated model.
        min_confidence: the threshold (None: the model's).

    Raises:
        AmbiguousPoseError, NoOverlapError: the confidence is under the threshold
            (module docstring says which).
    """
    x = cues.features()
    conf = model.confidence(x)
    floor = model.threshold if min_confidence is None else min_confidence
    if conf >= floor:
        return conf
    terms = model.logit_terms(x)
    solver = sum(t for f, t in zip(FEATURES, terms) if f in _SOLVER_CUES)
    rest = float(np.sum(terms)) - solver
    if solver < rest:
        raise AmbiguousPoseError(
            message=(
                f"ambiguous: confidence {conf:.2f} is under {floor:.2f}; the pose rests on {cues.n_inliers} "
                f"matches ({100 * cues.inlier_ratio:.0f} % of them), and a pose apart from it is supported by "
                f"{100 * (1 - cues.hypothesis_margin):.0f} % as many; the scans are too self-similar or overlap "
                "too little to tell which is right"
            ),
            confidence=conf,
        )
    fs = "unknown (no sensor origins)" if not np.isfinite(cues.free_space) else f"{100 * cues.free_space:.0f} %"
    raise NoOverlapError(
        f"no_overlap: confidence {conf:.2f} is under {floor:.2f}; {100 * cues.fitness:.0f} % of the source lies "
        f"within tau of the target, but only {100 * cues.reverse_overlap:.0f} % of the target around it is "
        f"explained by it; residual median {cues.residual_median:.2f} tau, normal agreement "
        f"{cues.normal_agreement:.2f}, points in the other scan's free space {fs}",
        confidence=conf,
    )
