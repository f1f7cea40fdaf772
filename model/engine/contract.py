"""What an engine takes and gives (DESIGN.md's ONNX contract), numpy only.

An engine is any callable ``engine(source_points, target_points)`` or, for a model that
takes per-point descriptors, ``engine(source_points, target_points, source_descriptors,
target_descriptors)``, returning an ``EngineOutput``. Which of the two it is, it says
with ``needs_descriptors`` (an attribute; absent means False), so points-only fakes and
old models keep working unchanged. ``run_engine`` calls either kind with a
``NetworkInputs`` batch.

Shapes: points (B, N, 3) float32 in the canonical frame; descriptors (B, N, D) float32,
D = ``model.geometry.descriptors.DIM``; features (B, N, C).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol, Sequence

import numpy as np

__all__ = [
    "POINT_INPUTS",
    "DESCRIPTOR_INPUTS",
    "OUTPUT_NAMES",
    "EngineOutput",
    "NetworkInputs",
    "ModelInfo",
    "Engine",
    "needs_descriptors",
    "run_engine",
]

#: the ONNX input names of every model, and the two extra ones of a descriptor model
POINT_INPUTS = ("source_points", "target_points")
DESCRIPTOR_INPUTS = ("source_descriptors", "target_descriptors")
OUTPUT_NAMES = ("quaternion", "translation", "source_features", "target_features")


class EngineOutput(NamedTuple):
    """Network outputs for a batch, canonical frame (ONNX contract names)."""

    quaternion: np.ndarray  # (B, 4) w x y z
    translation: np.ndarray  # (B, 3)
    source_features: np.ndarray  # (B, N, C)
    target_features: np.ndarray  # (B, N, C)

    def pair(self, i: int) -> EngineOutput:
        """Pair ``i`` of the batch, keeping a batch axis of length 1."""
        return EngineOutput(*(np.asarray(a)[i : i + 1] for a in self))


@dataclass(frozen=True)
class NetworkInputs:
    """One batch of network inputs: points, and descriptors where the model takes them.

    Shapes: ``source_points``, ``target_points`` (B, N, 3) float32; ``source_descriptors``,
    ``target_descriptors`` (B, N, D) float32 or both None.
    """

    source_points: np.ndarray
    target_points: np.ndarray
    source_descriptors: np.ndarray | None = None
    target_descriptors: np.ndarray | None = None

    @property
    def has_descriptors(self) -> bool:
        return self.source_descriptors is not None

    def __post_init__(self) -> None:
        if (self.source_descriptors is None) != (self.target_descriptors is None):
            raise ValueError("give descriptors for both clouds or for neither")

    @staticmethod
    def stack(items: Sequence[NetworkInputs]) -> NetworkInputs:
        """One batch from pairs of batch 1 (or unbatched (N, 3) pairs), in order.

        Raises:
            ValueError: some pairs have descriptors and others not.
        """
        with_desc = {it.has_descriptors for it in items}
        if len(with_desc) > 1:
            raise ValueError("cannot batch pairs with and without descriptors")

        def cat(arrays: list[np.ndarray]) -> np.ndarray:
            arrays = [a if a.ndim == 3 else a[None] for a in arrays]
            return np.ascontiguousarray(np.concatenate(arrays), dtype=np.float32)

        if not items:
            raise ValueError("no pairs to batch")
        desc = with_desc.pop()
        return NetworkInputs(
            cat([it.source_points for it in items]),
            cat([it.target_points for it in items]),
            cat([it.source_descriptors for it in items]) if desc else None,  # type: ignore[misc]
            cat([it.target_descriptors for it in items]) if desc else None,  # type: ignore[misc]
        )


@dataclass(frozen=True)
class ModelInfo:
    """A served model's identity and preprocessing settings (from its metadata).

    ``providers``: the execution providers the session really got, best first.
    ``needs_descriptors``: the model takes per-point descriptors as inputs.
    """

    path: str
    name: str
    version: str
    profile: str
    voxel_size: float
    n_points: int
    k: int
    opset: int
    metadata: dict
    providers: tuple[str, ...]
    needs_descriptors: bool = False

    @property
    def provider(self) -> str:
        """The execution provider that runs the graph (the first the session got)."""
        return self.providers[0] if self.providers else "none"

    def as_dict(self) -> dict:
        return {
            "path": self.path,
            "name": self.name,
            "version": self.version,
            "profile": self.profile,
            "voxel_size": self.voxel_size,
            "n_points": self.n_points,
            "k": self.k,
            "opset": self.opset,
            "providers": list(self.providers),
            "execution_provider": self.provider,
            "needs_descriptors": self.needs_descriptors,
            "metadata": self.metadata,
        }


class Engine(Protocol):
    """The network: canonical point batches (and descriptors) -> ``EngineOutput``."""

    def __call__(
        self,
        source_points: np.ndarray,
        target_points: np.ndarray,
        source_descriptors: np.ndarray | None = None,
        target_descriptors: np.ndarray | None = None,
    ) -> EngineOutput: ...


def needs_descriptors(engine: object) -> bool:
    """Whether ``engine``'s model takes per-point descriptors (its ``needs_descriptors``)."""
    return bool(getattr(engine, "needs_descriptors", False))


def run_engine(engine: Engine, inputs: NetworkInputs) -> EngineOutput:
    """``engine`` on one batch: with descriptors exactly when the engine needs them.

    Raises:
        ValueError: the engine needs descriptors and ``inputs`` has none.
    """
    if needs_descriptors(engine):
        if not inputs.has_descriptors:
            raise ValueError("this model takes per-point descriptors; the inputs have none")
        out = engine(inputs.source_points, inputs.target_points, inputs.source_descriptors, inputs.target_descriptors)
    else:
        out = engine(inputs.source_points, inputs.target_points)
    return EngineOutput(*(np.asarray(a) for a in out))
