"""onnxruntime inference engine (no torch).

``OnnxEngine(path)`` opens the exported model with the requested execution providers
(CUDA first when asked for and available, CPU after it), checks which providers the
session really got (onnxruntime falls back silently when CUDA cannot load), and reads
the model's settings from its ``metadata_props``. Calling it runs one batch:
``engine(source (B, N, 3), target (B, N, 3)) -> EngineOutput``. ``allow_spinning``
sets onnxruntime's intra-op spin-waiting (None: onnxruntime's default, on).

Split execution (CPU, two or more threads). When the export wrote ``NAME.encoder.onnx``
and ``NAME.head.onnx`` beside ``NAME.onnx`` (``export.onnx_export.split_paths``; same
``split_id`` in all three files' metadata), a call runs the source and the target
encoder as two concurrent onnxruntime calls, one on a worker thread and one on the
calling thread (onnxruntime releases the GIL), each with half of the threads, then the
head (LRFT, similarity, pose decoder) on the two results: the same network and the same
outputs, cut after the encoder (97 % of the work). Reason: the two encoders are
independent, but onnxruntime runs one graph's nodes on one thread on CPU
(ORT_PARALLEL, measured with onnxruntime 1.31), so intra-op threads were the only
parallelism, and most of the network's ~1200 kernels are too small to split well
(numbers in docs/latency.md). ``split=None`` (default) uses the split files when they
are there and valid, the session runs on CPU and ``threads`` (default: the CPUs of the process's affinity mask)
is at least 2; ``False`` never; ``True`` warns when it cannot. ``NAME.onnx`` is always
loaded: it is the contract, and what runs otherwise.
"""

from __future__ import annotations

import json
import logging
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from model.geometry.registration import EngineOutput

__all__ = ["ModelInfo", "OnnxEngine", "ProviderError", "resolve_providers"]

log = logging.getLogger("equigspr.engine")
OUTPUT_NAMES = ["quaternion", "translation", "source_features", "target_features"]
ENCODER_OUTPUTS = ["features", "H"]  # the split files' names (export/onnx_export.py)
HEAD_OUTPUTS = ["quaternion", "translation"]


def _cpu_count() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):
        return os.cpu_count() or 1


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
        split: bool | None = None,
    ):
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"model file not found: {path}")
        requested = providers or ["CUDAExecutionProvider", "CPUExecutionProvider"]

        def options(intra: int | None) -> ort.SessionOptions:
            so = ort.SessionOptions()
            so.log_severity_level = 3
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            if intra:
                so.intra_op_num_threads = intra
                so.inter_op_num_threads = 1
            if allow_spinning is not None:
                # spinning worker threads burn the cycles that the service's CPU stages
                # (preprocess, solver, ICP), running next to the session, need
                so.add_session_config_entry("session.intra_op.allow_spinning", "1" if allow_spinning else "0")
            return so

        self.session = ort.InferenceSession(str(path), options(threads), providers=resolve_providers(requested))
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
        self._encoder = self._head = self._pool = None
        n_threads = threads or _cpu_count()
        if split is not False:
            why = self._load_split(path, meta, got, n_threads, options)
            if why is not None and split:
                log.warning("split execution requested for %s but not used: %s", path, why)
        log.info("loaded %s (%s %s) on %s%s", path, self.info.name, self.info.version, list(got),
                 ", split encoders" if self.split else "")

    @staticmethod
    def _split_files(path: Path) -> dict[str, Path]:
        # the names of export.onnx_export.split_paths (no torch import here)
        return {role: path.with_name(f"{path.stem}.{role}.onnx") for role in ("encoder", "head")}

    def _load_split(self, path: Path, meta: dict, got: tuple[str, ...], n_threads: int, options) -> str | None:
        """Open the split files if they can be used; else say why not (module docstring)."""
        if got[0] != "CPUExecutionProvider":
            return f"the session runs on {got[0]} (split execution is for CPU)"
        if n_threads < 2:
            return "one thread"
        sid = meta.get("split_id")
        if not sid:
            return "the model has no split files (no split_id in its metadata)"
        files = self._split_files(path)
        # half of the threads each; the head too (1 ms of work: a spinning pool of its own
        # would only compete with the next call's encoders)
        intra = {"encoder": max(1, n_threads // 2), "head": max(1, n_threads // 2)}
        sessions = {}
        for role, p in files.items():
            if not p.exists():
                return f"{p} is missing"
            try:
                sess = ort.InferenceSession(str(p), options(intra[role]), providers=["CPUExecutionProvider"])
            except Exception as exc:  # noqa: BLE001 - an unreadable file means "not usable"
                return f"{p}: {exc}"
            pm = sess.get_modelmeta().custom_metadata_map
            if pm.get("split_id") != sid or pm.get("split_role") != role:
                return f"{p} belongs to another export (split_id {pm.get('split_id')!r}, expected {sid!r})"
            sessions[role] = sess
        self._encoder, self._head = sessions["encoder"], sessions["head"]
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="equigspr-encoder")
        return None

    @property
    def split(self) -> bool:
        """True when calls run the two encoders concurrently (module docstring)."""
        return self._encoder is not None

    @property
    def network_config(self) -> dict:
        return json.loads(self.info.metadata.get("network_config", "{}"))

    def __call__(self, source_points: np.ndarray, target_points: np.ndarray) -> EngineOutput:
        src = np.ascontiguousarray(source_points, dtype=np.float32)
        tgt = np.ascontiguousarray(target_points, dtype=np.float32)
        if self._encoder is None:
            q, t, fs, ft = self.session.run(OUTPUT_NAMES, {"source_points": src, "target_points": tgt})
            return EngineOutput(q, t, fs, ft)
        if src.ndim != 3 or src.shape != tgt.shape:
            raise ValueError(f"expected two (B, N, 3) batches of the same shape, got {src.shape} and {tgt.shape}")
        target = self._pool.submit(self._encoder.run, ENCODER_OUTPUTS, {"points": tgt})
        fs, hs = self._encoder.run(ENCODER_OUTPUTS, {"points": src})
        ft, ht = target.result()
        q, t = self._head.run(HEAD_OUTPUTS, {"source_H": hs, "target_H": ht})
        return EngineOutput(q, t, fs, ft)
