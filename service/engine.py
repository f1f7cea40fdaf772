"""onnxruntime inference engine (no torch).

``OnnxEngine(path)`` opens the exported model with the requested execution providers
(CUDA first when asked for and available, CPU after it), checks which providers the
session really got (onnxruntime falls back silently when CUDA cannot load), and reads
the model's settings from its ``metadata_props``. Calling it runs one batch:
``engine(source (B, N, 3), target (B, N, 3)) -> EngineOutput``. ``allow_spinning``
sets onnxruntime's intra-op spin-waiting (None: onnxruntime's default, on).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from model.geometry.registration import EngineOutput

__all__ = ["ModelInfo", "OnnxEngine", "ProviderError", "resolve_providers"]

log = logging.getLogger("equigspr.engine")
OUTPUT_NAMES = ["quaternion", "translation", "source_features", "target_features"]


class ProviderError(RuntimeError):
    """The execution providers required by the settings are not available."""


@dataclass(frozen=True)
class ModelInfo:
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

    @property
    def provider(self) -> str:
        """The execution provider that runs the graph (the first the session got)."""
        return self.providers[0] if self.providers else "none"

    def as_dict(self) -> dict:
        return {
            "path": self.path, "name": self.name, "version": self.version, "profile": self.profile,
            "voxel_size": self.voxel_size, "n_points": self.n_points, "k": self.k, "opset": self.opset,
            "providers": list(self.providers), "execution_provider": self.provider,
            "metadata": self.metadata,
        }


def resolve_providers(requested: list[str]) -> list[str]:
    """The requested providers that this onnxruntime build offers, in order; CPU is
    always appended as the last resort."""
    available = set(ort.get_available_providers())
    out = [p for p in requested if p in available]
    if "CPUExecutionProvider" not in out:
        out.append("CPUExecutionProvider")
    return out


class OnnxEngine:
    """One ONNX Runtime session of an exported Equi-GSPR model."""

    def __init__(
        self,
        path: str | Path,
        providers: list[str] | None = None,
        threads: int | None = None,
        require: str | None = None,
        allow_spinning: bool | None = None,
    ):
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"model file not found: {path}")
        requested = providers or ["CUDAExecutionProvider", "CPUExecutionProvider"]
        so = ort.SessionOptions()
        so.log_severity_level = 3
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if threads:
            so.intra_op_num_threads = threads
            so.inter_op_num_threads = 1
        if allow_spinning is not None:
            # spinning worker threads burn the cycles that the service's CPU stages
            # (preprocess, solver, ICP), running next to the session, need
            so.add_session_config_entry("session.intra_op.allow_spinning", "1" if allow_spinning else "0")
        self.session = ort.InferenceSession(str(path), so, providers=resolve_providers(requested))
        got = tuple(self.session.get_providers())
        if require and require not in got:
            raise ProviderError(f"{require} was required but the session got {list(got)} "
                                f"(requested {requested}, available {ort.get_available_providers()})")
        if requested and requested[0] not in got:
            log.warning("execution provider %s requested but not active; running on %s", requested[0], got[0])
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        inputs = {i.name: i.shape for i in self.session.get_inputs()}
        if set(inputs) != {"source_points", "target_points"}:
            raise ValueError(f"{path}: unexpected inputs {sorted(inputs)}")
        n_points = int(meta.get("n_points", inputs["source_points"][1]))
        self.info = ModelInfo(
            path=str(path), name=meta.get("model_name", path.stem), version=meta.get("model_version", "unknown"),
            profile=meta.get("profile", "unknown"), voxel_size=float(meta.get("voxel_size", "nan")),
            n_points=n_points, k=int(meta.get("k", 0)), opset=int(meta.get("opset", 0)),
            metadata=meta, providers=got,
        )
        log.info("loaded %s (%s %s) on %s", path, self.info.name, self.info.version, list(got))

    @property
    def network_config(self) -> dict:
        return json.loads(self.info.metadata.get("network_config", "{}"))

    def __call__(self, source_points: np.ndarray, target_points: np.ndarray) -> EngineOutput:
        q, t, fs, ft = self.session.run(OUTPUT_NAMES, {
            "source_points": np.ascontiguousarray(source_points, dtype=np.float32),
            "target_points": np.ascontiguousarray(target_points, dtype=np.float32),
        })
        return EngineOutput(q, t, fs, ft)
