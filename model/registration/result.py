"""What the pipeline takes and returns: per-request ``Options``, the prepared inputs of a
pair (``CloudInputs``, ``Prepared``) and the ``RegistrationResult`` (``pipeline``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from model.engine.contract import NetworkInputs
from model.geometry.preprocess import PreparedCloud, PreparedPair
from model.geometry.transforms import matrix_to_quaternion

from .deadline import Deadline
from .guess import GuessCheck, validate_guess
from .verification import Cues

__all__ = ["Options", "CloudInputs", "Prepared", "RegistrationResult"]


@dataclass(frozen=True)
class Options:
    """Per-request options of ``finish``.

    ``solver``: a registered name (None: the profile's default); ``refine``: run ICP;
    ``min_fitness``: the acceptance floor (None: the config's); ``deadline``: the
    request's time budget (default: none). ``initial_guess``: a 4x4 ``T_target_source``
    to start from (``guess``; validated here), ``max_deviation_deg`` / ``max_deviation_m``
    its gate (None: the config's), ``global_search``: return a pose outside the gate.

    Raises:
        InvalidGuessError: an ``initial_guess`` that is not a rigid 4x4 transform.
    """

    solver: str | None = None
    refine: bool = True
    min_fitness: float | None = None
    deadline: Deadline = field(default_factory=Deadline)
    initial_guess: np.ndarray | None = None
    max_deviation_deg: float | None = None
    max_deviation_m: float | None = None
    global_search: bool = False

    def __post_init__(self) -> None:
        if self.initial_guess is not None:
            object.__setattr__(self, "initial_guess", validate_guess(self.initial_guess))


@dataclass(frozen=True)
class CloudInputs:
    """One prepared cloud, its descriptors (N, D) float32 or None, and its sensor origin
    (3,) in its frame where the caller gave one (the free-space cue needs it)."""

    cloud: PreparedCloud
    descriptors: np.ndarray | None
    origin: np.ndarray | None = None


@dataclass(frozen=True)
class Prepared:
    """A prepared pair, its network inputs (a batch of one) and the two sensor origins."""

    pair: PreparedPair
    inputs: NetworkInputs
    origins: tuple[np.ndarray | None, np.ndarray | None] = (None, None)


@dataclass(frozen=True)
class RegistrationResult:
    """What the pipeline returns (read-only)."""

    T_target_source: np.ndarray  #: (4, 4) maps source points into the target frame
    fitness: float  #: share of source voxels with a target voxel within tau after alignment
    inlier_rmse: float  #: m, over those voxels (NaN without any)
    solver: str  #: the solver asked for
    candidate: str  #: the solver whose pose this is (``hybrid`` and ``auto`` choose one)
    refined: bool  #: whether ICP refined the pose
    profile: str  #: the profile's name
    timings_ms: dict[str, float] = field(default_factory=dict)  #: per stage
    n_correspondences: int = 0  #: matches the pose was estimated from
    inlier_ratio: float = float("nan")  #: share of those that agree with it
    confidence: float = float("nan")  #: calibrated probability in [0, 1] that the pose is right
    winner: str = ""  #: which kind of candidate the pose is: ``network`` or ``classical``
    cues: Cues | None = None  #: what the confidence was computed from (``verification.cues``)
    information: np.ndarray | None = None  #: (6, 6) of the pose, GTSAM Pose3 tangent (``information``)
    covariance: np.ndarray | None = None  #: (6, 6) its inverse; None where a direction is unconstrained
    guess: GuessCheck | None = None  #: how the pose relates to ``Options.initial_guess`` (None: none given)

    @property
    def rotation_wxyz(self) -> np.ndarray:
        return matrix_to_quaternion(self.T_target_source[:3, :3])

    @property
    def translation(self) -> np.ndarray:
        return self.T_target_source[:3, 3].copy()

    def __repr__(self) -> str:
        t = self.translation
        angle = np.degrees(2 * np.arccos(np.clip(self.rotation_wxyz[0], -1, 1)))
        return (
            f"RegistrationResult(solver={self.solver}{'+icp' if self.refined else ''}, "
            f"profile={self.profile}, fitness={self.fitness:.3f}, confidence={self.confidence:.3f} ({self.winner}), "
            f"inlier_rmse={self.inlier_rmse:.4f} m, "
            f"rotation={angle:.2f} deg, translation=[{t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}] m, "
            f"total={self.timings_ms.get('total', float('nan')):.1f} ms)"
        )
