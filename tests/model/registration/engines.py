"""Stand-in networks for the pipeline tests (no trained weights).

``OracleEngine`` knows the canonical ground truth of the pair it is given: it answers
with that pose (regression outputs) and with random Fourier features of the
ground-truth-aligned coordinates, which is what a perfect descriptor gives; matching
them checks the preprocessing, solvers, refinement and frame bookkeeping.
``NoNetwork`` gives features that match nothing (random), so only the classical
candidate can register.
"""

from __future__ import annotations

import numpy as np

from model.engine.contract import EngineOutput
from model.geometry.pointio import read_points
from model.geometry.transforms import matrix_to_quaternion
from model.registration import Pipeline


class OracleEngine:
    """Answers ``T_can`` (the canonical ground truth) and oracle features."""

    def __init__(self, T_can: np.ndarray, length_scale: float, rng: np.random.Generator):
        self.T_can = T_can
        self.W = rng.normal(size=(3, 32)) / length_scale

    @classmethod
    def for_pair(cls, source, target, T_gt, profile, rng, length_scale: float | None = None) -> "OracleEngine":
        prepared = Pipeline(profile).prepare(source, target)
        scale = length_scale or 4 * prepared.pair.profile.voxel_size
        return cls(prepared.pair.to_canonical(T_gt), scale, rng)

    def features(self, p: np.ndarray) -> np.ndarray:
        z = p @ self.W
        return np.concatenate([np.sin(z), np.cos(z)], axis=-1).astype(np.float32)

    def __call__(self, src: np.ndarray, tgt: np.ndarray) -> EngineOutput:
        T = self.T_can
        moved = src[0].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        return EngineOutput(
            matrix_to_quaternion(T[:3, :3])[None],
            T[:3, 3][None],
            self.features(moved)[None],
            self.features(tgt[0].astype(np.float64))[None],
        )


class NoNetwork:
    """Random features (they match nothing) and an identity pose."""

    def __call__(self, src: np.ndarray, tgt: np.ndarray) -> EngineOutput:
        B, N = src.shape[:2]
        rng = np.random.default_rng(0)
        f = lambda: rng.normal(size=(B, N, 16)).astype(np.float32)  # noqa: E731
        return EngineOutput(np.tile([1.0, 0, 0, 0], (B, 1)), np.zeros((B, 3)), f(), f())


def load(pair: dict) -> tuple[np.ndarray, np.ndarray]:
    return read_points(pair["source_path"]), read_points(pair["target_path"])


def by_id(real_pairs: list[dict], pair_id: str) -> dict:
    return next(p for p in real_pairs if p["id"] == pair_id)


def shipped_engine(profile: str = "indoor"):
    from pathlib import Path

    from model.engine.onnx_engine import OnnxEngine

    return OnnxEngine(
        Path(__file__).resolve().parents[3] / "service" / "models" / f"{profile}.onnx",
        providers=["CPUExecutionProvider"],
    )
