"""``RegistrationResponse``: one registration result as the client returns it.

The same type comes from the HTTP client (``service.client``) and the in-process
``service.local.LocalRegistrar``, so code written against one runs with the other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from model.geometry.transforms import matrix_to_quaternion, rotation_angle_deg, transform_points

__all__ = ["RegistrationResponse"]

_KNOWN_FIELDS = {
    "T_target_source",
    "rotation_wxyz",
    "translation",
    "fitness",
    "inlier_rmse",
    "solver",
    "refined",
    "model",
    "timings_ms",
    "profile",
    "request_id",
    "confidence",
    "winner",
    "information",
    "covariance",
    "guess",
}


def _float(v: Any) -> float:
    return float("nan") if v is None else float(v)


def _json_float(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _matrix6(v: Any) -> np.ndarray | None:
    """A 6x6 response matrix as float64, None for null or anything else."""
    if v is None:
        return None
    m = np.asarray(v, dtype=np.float64)
    return m if m.shape == (6, 6) else None


@dataclass(eq=False, repr=False)
class RegistrationResponse:
    """One registration result, as the service (or ``LocalRegistrar``) returns it.

    ``T_target_source`` (4, 4) float64 maps source points into the target frame
    (``y = R x + t``); ``rotation_wxyz`` is its unit quaternion (Hamilton, w >= 0) and
    ``translation`` its t. ``fitness`` is the share of source points with a target point
    within the profile's tau after alignment, ``inlier_rmse`` their RMSE in metres.
    ``confidence`` is the calibrated probability in [0, 1] that the pose is right (NaN
    from a service that does not send it), ``winner`` the candidate it came from
    (``network`` or ``classical``). ``model`` names the network and the execution
    provider; ``timings_ms`` are the service's stage times. ``information`` and
    ``covariance`` (6, 6) are the pose's uncertainty in GTSAM ``Pose3`` local coordinates
    (rotation first, right perturbation; None from a service that does not send them, or
    ``covariance`` None where a direction is unconstrained); ``guess`` says how the pose
    relates to the request's ``initial_guess``. ``extra`` keeps any response field this
    client does not know, so a newer service loses nothing.
    """

    T_target_source: np.ndarray
    rotation_wxyz: np.ndarray
    translation: np.ndarray
    fitness: float
    inlier_rmse: float
    solver: str
    refined: bool
    model: dict[str, Any] = field(default_factory=dict)
    timings_ms: dict[str, float] = field(default_factory=dict)
    request_id: str | None = None
    profile: str | None = None
    attempts: int = 1
    extra: dict[str, Any] = field(default_factory=dict)
    confidence: float = float("nan")
    winner: str = ""
    information: np.ndarray | None = None
    covariance: np.ndarray | None = None
    guess: dict[str, Any] | None = None

    @classmethod
    def from_json(
        cls, body: Mapping[str, Any], request_id: str | None = None, attempts: int = 1
    ) -> RegistrationResponse:
        """Parse a response body; ValueError if it is not a registration result."""
        if not isinstance(body, Mapping) or "T_target_source" not in body:
            raise ValueError("response has no T_target_source")
        T = np.asarray(body["T_target_source"], dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"T_target_source must be a finite 4x4 matrix, got shape {T.shape}")
        q = body.get("rotation_wxyz")
        q = matrix_to_quaternion(T[:3, :3]) if q is None else np.asarray(q, dtype=np.float64)
        t = body.get("translation")
        t = T[:3, 3].copy() if t is None else np.asarray(t, dtype=np.float64)
        return cls(
            T_target_source=T,
            rotation_wxyz=q,
            translation=t,
            fitness=_float(body.get("fitness")),
            # null when no source point had a target point within tau
            inlier_rmse=_float(body.get("inlier_rmse")),
            solver=str(body.get("solver", "")),
            refined=bool(body.get("refined", False)),
            model=dict(body.get("model") or {}),
            timings_ms={str(k): float(v) for k, v in (body.get("timings_ms") or {}).items()},
            request_id=body.get("request_id") or request_id,
            profile=body.get("profile"),
            attempts=attempts,
            extra={k: v for k, v in body.items() if k not in _KNOWN_FIELDS},
            confidence=_float(body.get("confidence")),
            winner=str(body.get("winner") or ""),
            information=_matrix6(body.get("information")),
            covariance=_matrix6(body.get("covariance")),
            guess=dict(body["guess"]) if isinstance(body.get("guess"), Mapping) else None,
        )

    @property
    def rotation_deg(self) -> float:
        """Rotation angle of the transform, degrees."""
        return float(rotation_angle_deg(self.T_target_source[:3, :3]))

    def transform(self, source_points: np.ndarray) -> np.ndarray:
        """Source points mapped into the target frame."""
        return transform_points(self.T_target_source, source_points)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict with the response's field names (what ``--json`` prints)."""
        out: dict[str, Any] = {
            "T_target_source": self.T_target_source.tolist(),
            "rotation_wxyz": np.asarray(self.rotation_wxyz).tolist(),
            "translation": np.asarray(self.translation).tolist(),
            # NaN is not JSON: an unknown value goes out as null, as the service sends it
            "fitness": _json_float(self.fitness),
            "inlier_rmse": _json_float(self.inlier_rmse),
            "solver": self.solver,
            "refined": self.refined,
            "model": self.model,
            "timings_ms": self.timings_ms,
            "request_id": self.request_id,
            "confidence": _json_float(self.confidence),
            "winner": self.winner,
            "information": None if self.information is None else self.information.tolist(),
            "covariance": None if self.covariance is None else self.covariance.tolist(),
            "guess": self.guess,
        }
        if self.profile is not None:
            out["profile"] = self.profile
        out.update(self.extra)
        return out

    def __repr__(self) -> str:
        t = np.asarray(self.translation)
        total = self.timings_ms.get("total", float("nan"))
        model = self.model.get("version") or self.model.get("name") or "?"
        return (
            f"RegistrationResponse(solver={self.solver}{'+icp' if self.refined else ''}, "
            f"fitness={self.fitness:.3f}, confidence={self.confidence:.3f} ({self.winner or '?'}), "
            f"inlier_rmse={self.inlier_rmse:.4f} m, rotation={self.rotation_deg:.2f} deg, translation=[{t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}] m, "
            f"model={model}, total={total:.1f} ms, request_id={self.request_id})"
        )
