"""The one table from the pipeline's typed errors to HTTP statuses (no web framework).

The service answers a ``RegistrationError`` with ``STATUS[its class]`` (the nearest
class in its MRO) and its own ``code``, ``message`` and ``field``; the in-process
registrar raises the client error of that status, so both drivers report a failure
the same way.

| error | status | code |
|---|---|---|
| ``InvalidOptionError`` | 422 | ``invalid_choice`` |
| ``InvalidGuessError`` | 422 | ``invalid_initial_guess`` (field ``initial_guess``: not a rigid 4x4) |
| ``InvalidPointsError`` | 422 | ``invalid_points`` |
| ``NotEnoughPointsError`` | 422 | ``too_few_points`` |
| ``ProfileMismatchError`` | 422 | ``profile_mismatch`` |
| ``DegenerateGeometryError`` | 422 | ``degenerate_geometry`` |
| ``NoSurfaceError`` | 422 | ``no_surface`` (field ``source`` or ``target``: scattered points that no coarser grid merges) |
| ``AmbiguousPoseError`` | 422 | ``ambiguous`` (two poses fit alike; the message has the numbers) |
| ``GuessMismatchError`` | 422 | ``guess_mismatch`` (the pose is outside the initial guess's gate; no global search asked) |
| ``NoOverlapError`` (``LowFitnessError``) | 422 | ``no_overlap`` (the pose does not verify: fitness, reverse overlap, confidence) |
| ``NoPoseError`` (its other kinds) | 422 | ``registration_failed`` |
| ``DeadlineExceeded`` | 504 | ``deadline_exceeded`` |
| ``RequestCancelled`` | 499 | ``client_closed`` (the client is gone: for logs and metrics) |
"""

from __future__ import annotations

from model.registration.errors import (
    AmbiguousPoseError,
    DeadlineExceeded,
    DegenerateGeometryError,
    GuessMismatchError,
    InvalidGuessError,
    InvalidOptionError,
    InvalidPointsError,
    NoOverlapError,
    NoPoseError,
    NoSurfaceError,
    NotEnoughPointsError,
    ProfileMismatchError,
    RegistrationError,
    RequestCancelled,
)

__all__ = ["STATUS", "status_of"]

STATUS: dict[type[RegistrationError], int] = {
    InvalidOptionError: 422,
    InvalidGuessError: 422,
    GuessMismatchError: 422,
    InvalidPointsError: 422,
    NotEnoughPointsError: 422,
    ProfileMismatchError: 422,
    DegenerateGeometryError: 422,
    NoSurfaceError: 422,
    AmbiguousPoseError: 422,
    NoOverlapError: 422,
    NoPoseError: 422,
    DeadlineExceeded: 504,
    RequestCancelled: 499,
}


def status_of(exc: RegistrationError) -> int:
    """The HTTP status of a pipeline error (500 for a class the table does not know)."""
    for cls in type(exc).__mro__:
        if cls in STATUS:
            return STATUS[cls]
    return 500
