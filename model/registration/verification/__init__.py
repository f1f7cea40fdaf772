"""The verification stage: is the final pose right? A calibrated confidence, or no pose.

One module per cue (``overlap``: both directions and the residuals; ``normals``;
``freespace``), ``cues.measure`` to measure them all once, ``calibration`` for the
logistic model fitted offline (``calibration.json``), and ``decision.decide`` for the
one decision and the refusal's reason. ``verify`` is the stage as the pipeline runs it.
docs/verification.md has the measurements behind it.
"""

from __future__ import annotations

import numpy as np

from model.geometry.icp import TargetIndex
from model.geometry.preprocess import PreparedPair

from ..candidate import Candidate
from ..config import VerificationConfig
from .calibration import CALIBRATION_PATH, SIGNS, Calibration, ProfileModel, fit_logistic, load_calibration
from .cues import FEATURES, Cues, measure, winner_of
from .decision import decide

__all__ = [
    "verify",
    "Cues",
    "FEATURES",
    "measure",
    "winner_of",
    "decide",
    "Calibration",
    "ProfileModel",
    "load_calibration",
    "fit_logistic",
    "CALIBRATION_PATH",
    "SIGNS",
]


def verify(
    pair: PreparedPair,
    T: np.ndarray,
    candidate: Candidate,
    target_index: TargetIndex,
    origins: tuple[np.ndarray | None, np.ndarray | None],
    config: VerificationConfig,
) -> tuple[float, Cues]:
    """(confidence, cues) of the final pose ``T``.

    Raises:
        AmbiguousPoseError, NoOverlapError: the confidence is under the threshold (and
            ``config.refuse``).
    """
    cues = measure(pair, T, candidate, target_index, origins, config.max_points)
    model = load_calibration(config.calibration or None).model(pair.profile.name)
    if not config.refuse:
        return model.confidence(cues.features()), cues
    return decide(cues, model, config.min_confidence), cues
