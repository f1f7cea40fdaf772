"""The initial guess: its validation, its gate, and how far a pose lies from it.

A caller that already knows roughly where the source sits (odometry, a loop-closure
candidate from place recognition, scan-to-map tracking) sends ``initial_guess``
(``T_target_source``, 4x4) and a gate (``max_deviation_deg``, ``max_deviation_m``;
defaults in ``GuessConfig``). The pipeline then:

1. ``Pipeline.finish_from_guess``: ICP from the guess alone (no network, no solver). A
   result inside the gate with at least ``accept_fitness`` is returned (the fast path,
   ``GuessCheck.verified`` true).
2. Otherwise the whole pipeline runs, and its pose is checked against the gate
   (``check_gate``): outside it the answer is ``guess_mismatch`` (422), unless the
   request asked for a global search (``global_search``), which returns the pose.

Deviation (``deviation``): the rotation angle between the pose and the guess (deg),
and the distance (m) between where each puts the source's centroid, which, unlike a
difference of translations, does not grow with the distance of the caller's frame from
the scan (``acceptance.poses_apart``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .acceptance import nearest_rigid, poses_apart
from .errors import GuessMismatchError, InvalidGuessError

__all__ = ["GuessCheck", "validate_guess", "deviation", "check_gate", "RIGID_ATOL"]

#: how far from orthonormal (|R R^T - I|, |det R - 1|, last row) a guess may be: JSON
#: written with 6 decimals is about 1e-6 off; a scaled or sheared matrix is far more
RIGID_ATOL = 1e-4


@dataclass(frozen=True)
class GuessCheck:
    """How the returned pose relates to the initial guess (read-only)."""

    rotation_deg: float  #: rotation between the pose and the guess
    translation_m: float  #: distance between where they put the source's centroid
    verified: bool  #: the guess verified: the fast ICP-only path returned the pose

    def as_dict(self) -> dict:
        return {
            "verified": self.verified,
            "rotation_deviation_deg": self.rotation_deg,
            "translation_deviation_m": self.translation_m,
        }


def validate_guess(T: object, field: str = "initial_guess") -> np.ndarray:
    """The guess as a float64 (4, 4) rigid transform, its rotation re-orthonormalised.

    Raises:
        InvalidGuessError: not a finite 4x4, a last row other than (0, 0, 0, 1), or a
            block that is not a rotation (scaled, sheared, reflected).
    """
    try:
        G = np.asarray(T, np.float64)
    except (TypeError, ValueError):
        raise InvalidGuessError(f"{field}: must be a 4x4 array of numbers", field) from None
    if G.shape != (4, 4):
        raise InvalidGuessError(
            f"{field}: must be a 4x4 matrix (row-major T_target_source), got shape {list(G.shape)}", field
        )
    if not np.isfinite(G).all():
        raise InvalidGuessError(f"{field}: must be finite (no NaN or Inf)", field)
    if not np.allclose(G[3], [0, 0, 0, 1], atol=RIGID_ATOL):
        raise InvalidGuessError(f"{field}: the last row must be [0, 0, 0, 1], got {G[3].tolist()}", field)
    R = G[:3, :3]
    ortho = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if ortho > RIGID_ATOL or abs(det - 1.0) > RIGID_ATOL:
        raise InvalidGuessError(
            f"{field}: the upper-left 3x3 block is not a rotation (|R R^T - I| = {ortho:.3g}, det R = {det:.4g}); "
            "a rigid transform has no scale, shear or reflection",
            field,
        )
    return nearest_rigid(G)


def deviation(T: np.ndarray, guess: np.ndarray, at: np.ndarray) -> tuple[float, float]:
    """(rotation in deg, distance in m at the point ``at``) between pose ``T`` and ``guess``."""
    return poses_apart(np.asarray(T, np.float64), np.asarray(guess, np.float64), at)


def check_gate(rotation_deg: float, translation_m: float, max_deg: float, max_m: float) -> None:
    """Refuse a pose outside the guess's gate.

    Raises:
        GuessMismatchError: ``rotation_deg > max_deg`` or ``translation_m > max_m``.
    """
    if rotation_deg > max_deg or translation_m > max_m:
        raise GuessMismatchError(
            f"the registered pose is {rotation_deg:.2f} deg and {translation_m:.2f} m from the initial guess, "
            f"outside its gate ({max_deg:g} deg, {max_m:g} m); send global_search: true to accept a pose "
            "anywhere, or a wider max_deviation_deg / max_deviation_m",
            rotation_deg,
            translation_m,
        )
