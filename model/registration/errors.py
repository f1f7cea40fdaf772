"""The pipeline's typed errors: every refusal it raises on purpose.

Each carries a stable ``code`` (the HTTP error body's) and the request ``field`` it is
about (None when it is about the pair as a whole). Drivers map them, not messages:
the service with one table (``service.error_table``) to HTTP statuses, the in-process
registrar to the client's error types with the same codes.

    RegistrationError
    +-- InvalidOptionError     unknown solver or profile            (invalid_choice)
    |   +-- InvalidGuessError  an initial guess that is not rigid    (invalid_initial_guess)
    +-- InvalidPointsError     a cloud that is not an (n, 3) array  (invalid_points)
    +-- NotEnoughPointsError   too few valid voxels in a cloud      (too_few_points)
    +-- ProfileMismatchError   the profile does not fit the clouds  (profile_mismatch)
    +-- DegenerateGeometryError  a line, a plane: pose not determined (degenerate_geometry)
    +-- NoSurfaceError         scattered points, no surface to match  (no_surface)
    +-- NoPoseError            no trustworthy pose                  (registration_failed)
    |   +-- NonFiniteOutputError, SolverFailedError
    |   +-- AmbiguousPoseError two poses fit alike                  (ambiguous)
    |   +-- GuessMismatchError the pose is far from the initial guess (guess_mismatch)
    |   +-- NoOverlapError     the pose does not verify             (no_overlap)
    |       +-- LowFitnessError  under the fitness floor
    +-- DeadlineExceeded       the request's time budget ran out    (deadline_exceeded)
    +-- RequestCancelled       the caller went away                 (client_closed)
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .acceptance import Ambiguity

__all__ = [
    "RegistrationError",
    "InvalidOptionError",
    "InvalidGuessError",
    "InvalidPointsError",
    "NotEnoughPointsError",
    "ProfileMismatchError",
    "DegenerateGeometryError",
    "NoSurfaceError",
    "NoPoseError",
    "NonFiniteOutputError",
    "SolverFailedError",
    "AmbiguousPoseError",
    "NoOverlapError",
    "GuessMismatchError",
    "LowFitnessError",
    "DeadlineExceeded",
    "RequestCancelled",
]


class RegistrationError(Exception):
    """Base of the pipeline's refusals: ``code`` (stable), ``message``, ``field``."""

    code = "registration_error"

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.message = message
        self.field = field


class InvalidOptionError(RegistrationError, ValueError):
    """An option outside its choices (``field`` names it: ``solver``, ``profile``)."""

    code = "invalid_choice"


class InvalidGuessError(InvalidOptionError):
    """An ``initial_guess`` that is not a finite rigid 4x4 transform (``field`` names it)."""

    code = "invalid_initial_guess"


class InvalidPointsError(RegistrationError, ValueError):
    """A cloud that is not a numeric (n, 3) array."""

    code = "invalid_points"


class NotEnoughPointsError(RegistrationError, ValueError):
    """A cloud with fewer valid voxels than preprocessing needs."""

    code = "too_few_points"


class ProfileMismatchError(RegistrationError, ValueError):
    """The named profile clearly does not fit the clouds, or the two clouds are clearly
    of different kinds (``model.registration.profile_inference``)."""

    code = "profile_mismatch"


class DegenerateGeometryError(RegistrationError, ValueError):
    """A cloud whose voxels lie on a line or a plane: the pose is not determined
    (``model.registration.degeneracy``).

    ``cloud``: ``source`` or ``target``; ``free_directions``: the unconstrained motions,
    each (kind ``translation`` / ``rotation``, unit axis (3,) in the caller's frame).
    """

    code = "degenerate_geometry"

    def __init__(self, message: str, field: str, cloud: str, free_directions: list[tuple[str, list[float]]]):
        super().__init__(message, field)
        self.cloud = cloud
        self.free_directions = free_directions


class NoSurfaceError(RegistrationError, ValueError):
    """A cloud whose voxels do not merge on coarser grids: scattered points, not a scanned
    surface, so no descriptor can match them (``model.registration.fpfh_solver.
    check_surface``). ``field``: ``source`` or ``target``; the message has the counts."""

    code = "no_surface"


class NoPoseError(RegistrationError):
    """The pipeline found no pose it can return; the message says why."""

    code = "registration_failed"


class NonFiniteOutputError(NoPoseError):
    """The network gave NaN or Inf where the solver needs its outputs."""


class SolverFailedError(NoPoseError):
    """The solver failed numerically or found no finite pose."""


class AmbiguousPoseError(NoPoseError):
    """Two distinct poses fit about equally well; neither is returned.

    ``ambiguity``: ``hybrid``'s two candidates, how far apart and how well each fits;
    or (``ambiguity`` None) the verification's: the solver's best hypothesis barely
    beats a runner-up apart from it (the message has the numbers, ``confidence`` its
    calibrated confidence).
    """

    code = "ambiguous"

    def __init__(
        self, ambiguity: Ambiguity | None = None, *, message: str | None = None, confidence: float | None = None
    ):
        super().__init__(message if message is not None else ambiguity.message())  # type: ignore[union-attr]
        self.ambiguity = ambiguity
        self.confidence = confidence


class GuessMismatchError(NoPoseError):
    """The registered pose lies outside the initial guess's gate and the request did not
    ask for a global search; ``rotation_deg`` and ``translation_m`` say how far."""

    code = "guess_mismatch"

    def __init__(self, message: str, rotation_deg: float, translation_m: float):
        super().__init__(message, "initial_guess")
        self.rotation_deg = rotation_deg
        self.translation_m = translation_m


class NoOverlapError(NoPoseError):
    """The pose does not verify as an overlap of the two scans (the verification's
    calibrated ``confidence`` is under its threshold); the message has the cues."""

    code = "no_overlap"

    def __init__(self, message: str, confidence: float | None = None):
        super().__init__(message)
        self.confidence = confidence


class LowFitnessError(NoOverlapError):
    """The best pose's fitness is below the acceptance floor (``min_fitness``)."""

    def __init__(self, message: str, fitness: float, min_fitness: float):
        super().__init__(message)
        self.fitness = fitness
        self.min_fitness = min_fitness


class DeadlineExceeded(RegistrationError):
    """The request's deadline passed; ``stage`` is where the pipeline stopped."""

    code = "deadline_exceeded"

    def __init__(self, stage: str, budget_s: float):
        super().__init__(
            f"the registration did not finish within its deadline of {budget_s:g} s (stopped in {stage}); "
            "the clouds may be far larger or more scattered than a scan"
        )
        self.stage = stage
        self.budget_s = budget_s


class RequestCancelled(RegistrationError):
    """The caller went away; the pipeline stopped working for it."""

    code = "client_closed"

    def __init__(self, stage: str):
        super().__init__(f"the request was cancelled (stopped in {stage})")
        self.stage = stage
