"""The calibrated confidence: a logistic model over the cues, one per profile.

confidence = sigmoid(b + sum_i w_i (clip(x_i, lo_i, hi_i) - mean_i) / scale_i), with
x = ``Cues.features()`` and [lo, hi] the range of each cue in the calibration data: a
pose whose cues lie beyond anything calibrated (a noise-free test scene) is judged as at
the edge of that range, not by extrapolating the line.

Each weight keeps the sign its cue speaks with (``cues.FEATURE_SIGNS``: more overlap is
never evidence against a pose); a weight that the data would flip is held at 0. With a
few hundred calibration rows, this is what keeps a spurious correlation out of the model.

The coefficients live in ``calibration.json`` beside this module (versioned; it names
the command that fitted it and on what), fitted offline by
``benchmarks/verification_calibrate.py`` on synthetic pairs with known right and wrong
poses; the dev pairs are held out as its test. ``threshold`` is the confidence below
which the pipeline returns no pose (the calibration picks it: docs/verification.md).

``fit_logistic`` is the fitter (numpy Newton steps on the L2-penalised log-likelihood),
so that serving needs no learning library.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from .cues import FEATURE_SIGNS, FEATURES

__all__ = ["ProfileModel", "Calibration", "load_calibration", "fit_logistic", "CALIBRATION_PATH", "SIGNS"]

#: ``cues.FEATURE_SIGNS`` in ``FEATURES`` order
SIGNS = np.array([FEATURE_SIGNS[f] for f in FEATURES], np.float64)

CALIBRATION_PATH = Path(__file__).with_name("calibration.json")


def _sigmoid(z: np.ndarray | float) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(z, -60.0, 60.0)))


@dataclass(frozen=True)
class ProfileModel:
    """One profile's logistic model (``features`` in order, standardised by mean/scale)."""

    features: tuple[str, ...]
    mean: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    intercept: float
    threshold: float
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None

    def logit_terms(self, x: np.ndarray) -> np.ndarray:
        """(len(features),) each feature's term of the logit; a NaN feature (a cue not
        defined for this pose) is neutral: its term is 0."""
        x = np.asarray(x, np.float64)
        if self.lo is not None and self.hi is not None:
            x = np.clip(x, self.lo, self.hi)
        return np.where(np.isfinite(x), self.coef * (x - self.mean) / self.scale, 0.0)

    def confidence(self, x: np.ndarray) -> float:
        """The calibrated probability that the pose of features ``x`` is right."""
        return float(_sigmoid(self.intercept + self.logit_terms(x).sum()))

    def to_json(self) -> dict:
        out = {
            "features": list(self.features),
            "mean": self.mean.tolist(),
            "scale": self.scale.tolist(),
            "coef": self.coef.tolist(),
            "intercept": self.intercept,
            "threshold": self.threshold,
        }
        if self.lo is not None and self.hi is not None:
            out.update(lo=self.lo.tolist(), hi=self.hi.tolist())
        return out

    @classmethod
    def from_json(cls, d: dict) -> ProfileModel:
        rng = {k: np.asarray(d[k], np.float64) for k in ("lo", "hi") if k in d}
        return cls(
            tuple(d["features"]),
            np.asarray(d["mean"], np.float64),
            np.asarray(d["scale"], np.float64),
            np.asarray(d["coef"], np.float64),
            float(d["intercept"]),
            float(d["threshold"]),
            rng.get("lo"),
            rng.get("hi"),
        )


@dataclass(frozen=True)
class Calibration:
    """The table: its ``version``, how it was made (``provenance``) and a model per profile."""

    version: int
    provenance: dict
    profiles: dict[str, ProfileModel]

    def model(self, profile: str) -> ProfileModel:
        """The model of ``profile``.

        Raises:
            KeyError: the table has no model for it.
        """
        return self.profiles[profile]

    def save(self, path: Path = CALIBRATION_PATH) -> None:
        body = {
            "version": self.version,
            "provenance": self.provenance,
            "profiles": {k: m.to_json() for k, m in self.profiles.items()},
        }
        path.write_text(json.dumps(body, indent=1) + "\n")


@lru_cache(maxsize=4)
def load_calibration(path: str | None = None) -> Calibration:
    """The calibration table at ``path`` (default: the shipped one).

    Raises:
        ValueError: its features are not this code's ``FEATURES``.
    """
    body = json.loads(Path(path or CALIBRATION_PATH).read_text())
    profiles = {k: ProfileModel.from_json(v) for k, v in body["profiles"].items()}
    for name, m in profiles.items():
        if m.features != FEATURES:
            raise ValueError(
                f"calibration {path or CALIBRATION_PATH} ({name}) has features {m.features}, "
                f"this code measures {FEATURES}: refit it (benchmarks/verification_calibrate.py)"
            )
    return Calibration(int(body["version"]), body.get("provenance", {}), profiles)


def fit_logistic(
    X: np.ndarray,
    y: np.ndarray,
    l2: float = 1.0,
    weights: np.ndarray | None = None,
    iterations: int = 50,
    signs: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Fit P(y = 1 | x) = sigmoid(b + w . (x - mean) / scale) by Newton's method.

    Args:
        X: (n, d) features; y: (n,) 0 / 1 labels.
        l2: penalty on w (standardised units; b is not penalised).
        weights: (n,) per-row weights (default 1).
        signs: (d,) +1 / -1: the sign w_i must keep (0: free). A weight of the wrong sign
            is held at 0 and the rest refitted, until none is (an active set).

    Returns:
        (mean (d,), scale (d,), w (d,), b).
    """
    X = np.asarray(X, np.float64)
    free = np.ones(X.shape[1], bool)
    signs = np.zeros(X.shape[1]) if signs is None else np.asarray(signs, np.float64)
    while True:
        mean, scale, w, b = _newton(X, np.asarray(y, np.float64), l2, weights, iterations, free)
        wrong = free & (signs * w < 0)
        if not wrong.any():
            return mean, scale, w, b
        free &= ~wrong


def _newton(
    X: np.ndarray, y: np.ndarray, l2: float, weights: np.ndarray | None, iterations: int, free: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """``fit_logistic`` with the weights outside ``free`` held at 0."""
    sw = np.ones(len(y)) if weights is None else np.asarray(weights, np.float64)
    mean = X.mean(axis=0)
    scale = X.std(axis=0)
    scale[scale < 1e-9] = 1.0
    Z = np.hstack([np.ones((len(X), 1)), (X - mean) / scale * free])
    beta = np.zeros(Z.shape[1])
    pen = np.full(Z.shape[1], l2)
    pen[0] = 0.0
    for _ in range(iterations):
        p = _sigmoid(Z @ beta)
        grad = Z.T @ (sw * (p - y)) + pen * beta
        H = (Z * (sw * p * (1 - p))[:, None]).T @ Z + np.diag(pen + 1e-9)
        step = np.linalg.solve(H, grad)
        beta -= step
        if np.max(np.abs(step)) < 1e-8:
            break
    return mean, scale, beta[1:] * np.r_[free], float(beta[0])
