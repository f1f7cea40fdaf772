"""onnxruntime engine of an exported Equi-GSPR model (torch-free).

``OnnxEngine(path)`` opens ``NAME.onnx`` with the requested execution providers (CUDA
first when asked for and available, CPU after it), checks which providers the session
really got (onnxruntime falls back silently when CUDA cannot load), and reads the
model's settings from its ``metadata_props`` (``ModelInfo``). A call runs one batch
(``model.engine.contract``).

Descriptor models: a model whose inputs include ``source_descriptors`` and
``target_descriptors`` (B, N, D) reports ``needs_descriptors``; the pipeline then
computes the descriptors and passes them. Points-only models take two inputs.

Split execution (CPU, two or more threads): when the export wrote ``NAME.encoder.onnx``
(inputs ``points``, plus ``descriptors`` for a descriptor model) and ``NAME.head.onnx``
(``source_H``, ``target_H``) beside ``NAME.onnx`` with the same ``split_id``, a call runs
the source and the target encoder as two concurrent onnxruntime calls (one on a worker
thread, one on the calling thread; onnxruntime releases the GIL), each with half of the
threads, then the head. Same network, same outputs, cut after the encoder. Why:
onnxruntime runs one graph's nodes on one thread on CPU, so the two independent encoders
would otherwise run one after the other (``docs/decisions.md``). ``split=None`` uses the
split files when they are there and valid, the session runs on CPU and ``threads``
(default: the CPUs of the process's affinity mask) is at least 2; ``False`` never;
``True`` warns when it cannot. ``NAME.onnx`` is always loaded: it is the contract.
"""

from __future__ import annotations

import json
import logging
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable

import numpy as np
import onnxruntime as ort

from model.geometry.descriptors import DIM as DESCRIPTOR_DIM

from .contract import DESCRIPTOR_INPUTS, OUTPUT_NAMES, POINT_INPUTS, EngineOutput, ModelInfo

__all__ = ["ModelInfo", "OnnxEngine", "ProviderError", "resolve_providers", "split_files", "DESCRIPTOR_DIM"]

log = logging.getLogger("equigspr.engine")
ENCODER_OUTPUTS = ["features", "H"]  # the split files' names (export/onnx_export.py)
HEAD_OUTPUTS = ["quaternion", "translation"]
CPU = "CPUExecutionProvider"


def _cpu_count() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):
        return os.cpu_count() or 1


class ProviderError(RuntimeError):
    """The execution providers required by the settings are not available."""


def resolve_providers(requested: list[str]) -> list[str]:
    """The requested providers that this onnxruntime build offers, in order; CPU is
    always appended as the last resort."""
    available = set(ort.get_available_providers())
    out = [p for p in requested if p in available]
    if CPU not in out:
        out.append(CPU)
    return out


def split_files(path: Path) -> dict[str, Path]:
    """The split files of ``NAME.onnx`` (the names of ``export.onnx_export.split_paths``)."""
    return {role: path.with_name(f"{path.stem}.{role}.onnx") for role in ("encoder", "head")}


def _input_shapes(session: ort.InferenceSession) -> dict[str, list]:
    return {i.name: list(i.shape) for i in session.get_inputs()}


def _check_inputs(path: Path, inputs: dict[str, list]) -> bool:
    """Whether the model takes descriptors; ValueError for any other input set."""
    names = set(inputs)
    if names == set(POINT_INPUTS):
        return False
    if names == set(POINT_INPUTS) | set(DESCRIPTOR_INPUTS):
        for name in DESCRIPTOR_INPUTS:
            d = inputs[name][-1] if inputs[name] else None
            if isinstance(d, int) and d != DESCRIPTOR_DIM:
                raise ValueError(f"{path}: input {name} has width {d}, the descriptors have {DESCRIPTOR_DIM}")
        return True
    raise ValueError(
        f"{path}: unexpected inputs {sorted(names)}; expected {list(POINT_INPUTS)} "
        f"(optionally with {list(DESCRIPTOR_INPUTS)})"
    )


class OnnxEngine:
    """One ONNX Runtime session of an exported Equi-GSPR model (module docstring).

    Args:
        path: ``NAME.onnx``.
        providers: execution providers in order of preference (default CUDA, then CPU).
        threads: intra-op threads (None: onnxruntime's default).
        require: a provider the session must get (else ``ProviderError``).
        allow_spinning: onnxruntime's intra-op spin-waiting (None: its default, on).
        split: use the split encoder / head files (None: when usable).

    Raises:
        FileNotFoundError: no model at ``path``.
        ValueError: the model's inputs are not the contract's.
        ProviderError: ``require`` was not granted.
    """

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
        requested = providers or ["CUDAExecutionProvider", CPU]

        def options(intra: int | None) -> ort.SessionOptions:
            so = ort.SessionOptions()
            so.log_severity_level = 3
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            if intra:
                so.intra_op_num_threads = intra
                so.inter_op_num_threads = 1
            if allow_spinning is not None:
                # spinning threads burn the cycles the CPU stages beside the session need
                so.add_session_config_entry("session.intra_op.allow_spinning", "1" if allow_spinning else "0")
            return so

        self.session = ort.InferenceSession(str(path), options(threads), providers=resolve_providers(requested))
        got = tuple(self.session.get_providers())
        if require and require not in got:
            raise ProviderError(
                f"{require} was required but the session got {list(got)} "
                f"(requested {requested}, available {ort.get_available_providers()})"
            )
        if requested and requested[0] not in got:
            log.warning("execution provider %s requested but not active; running on %s", requested[0], got[0])
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        inputs = _input_shapes(self.session)
        self.needs_descriptors = _check_inputs(path, inputs)
        n_points = int(meta.get("n_points", inputs["source_points"][1]))
        self.info = ModelInfo(
            path=str(path),
            name=meta.get("model_name", path.stem),
            version=meta.get("model_version", "unknown"),
            profile=meta.get("profile", "unknown"),
            voxel_size=float(meta.get("voxel_size", "nan")),
            n_points=n_points,
            k=int(meta.get("k", 0)),
            opset=int(meta.get("opset", 0)),
            metadata=meta,
            providers=got,
            needs_descriptors=self.needs_descriptors,
        )
        self._encoder: ort.InferenceSession | None = None
        self._head: ort.InferenceSession | None = None
        self._head_inputs: tuple[str, ...] = ()
        self._pool: ThreadPoolExecutor | None = None
        if split is not False:
            why = self._load_split(path, meta, got, threads or _cpu_count(), options)
            if why is not None and split:
                log.warning("split execution requested for %s but not used: %s", path, why)
        log.info(
            "loaded %s (%s %s) on %s%s%s",
            path,
            self.info.name,
            self.info.version,
            list(got),
            ", split encoders" if self.split else "",
            ", with descriptors" if self.needs_descriptors else "",
        )

    def _load_split(
        self, path: Path, meta: dict, got: tuple[str, ...], n_threads: int, options: Callable[[int], Any]
    ) -> str | None:
        """Open the split files if they can be used; else say why not (module docstring)."""
        if got[0] != CPU:
            return f"the session runs on {got[0]} (split execution is for CPU)"
        if n_threads < 2:
            return "one thread"
        sid = meta.get("split_id")
        if not sid:
            return "the model has no split files (no split_id in its metadata)"
        # half of the threads each; the head too (a pool of its own would compete with
        # the next call's encoders)
        intra = max(1, n_threads // 2)
        sessions = {}
        for role, p in split_files(path).items():
            if not p.exists():
                return f"{p} is missing"
            try:
                sess = ort.InferenceSession(str(p), options(intra), providers=[CPU])
            except Exception as exc:  # noqa: BLE001 - an unreadable file means "not usable"
                return f"{p}: {exc}"
            pm = sess.get_modelmeta().custom_metadata_map
            if pm.get("split_id") != sid or pm.get("split_role") != role:
                return f"{p} belongs to another export (split_id {pm.get('split_id')!r}, expected {sid!r})"
            sessions[role] = sess
        want = {"points", "descriptors"} if self.needs_descriptors else {"points"}
        have = set(_input_shapes(sessions["encoder"]))
        if have != want:
            return f"the encoder file takes {sorted(have)}, this model needs {sorted(want)}"
        head_inputs = tuple(i.name for i in sessions["head"].get_inputs())
        known = ({"source_H", "target_H"}, {"source_points", "target_points", "source_features", "target_features"})
        if set(head_inputs) not in known:
            return f"the head file takes {sorted(head_inputs)}, neither the decoder's nor the Procrustes head's inputs"
        self._encoder, self._head, self._head_inputs = sessions["encoder"], sessions["head"], head_inputs
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="equigspr-encoder")
        return None

    @property
    def split(self) -> bool:
        """True when calls run the two encoders concurrently (module docstring)."""
        return self._encoder is not None

    @property
    def network_config(self) -> dict:
        return json.loads(self.info.metadata.get("network_config", "{}"))

    def __call__(
        self,
        source_points: np.ndarray,
        target_points: np.ndarray,
        source_descriptors: np.ndarray | None = None,
        target_descriptors: np.ndarray | None = None,
    ) -> EngineOutput:
        """One batch: (B, N, 3) canonical clouds (and (B, N, D) descriptors) -> outputs.

        Raises:
            ValueError: descriptors missing for a descriptor model, or shapes that differ.
        """
        src = np.ascontiguousarray(source_points, dtype=np.float32)
        tgt = np.ascontiguousarray(target_points, dtype=np.float32)
        feeds = {"source_points": src, "target_points": tgt}
        if self.needs_descriptors:
            if source_descriptors is None or target_descriptors is None:
                raise ValueError(f"{self.info.path} takes {list(DESCRIPTOR_INPUTS)}; none were given")
            feeds["source_descriptors"] = np.ascontiguousarray(source_descriptors, dtype=np.float32)
            feeds["target_descriptors"] = np.ascontiguousarray(target_descriptors, dtype=np.float32)
        if self._encoder is None:
            q, t, fs, ft = self.session.run(list(OUTPUT_NAMES), feeds)
            return EngineOutput(q, t, fs, ft)
        if src.ndim != 3 or src.shape != tgt.shape:
            raise ValueError(f"expected two (B, N, 3) batches of the same shape, got {src.shape} and {tgt.shape}")
        enc_src, enc_tgt = {"points": src}, {"points": tgt}
        if self.needs_descriptors:
            enc_src["descriptors"] = feeds["source_descriptors"]
            enc_tgt["descriptors"] = feeds["target_descriptors"]
        assert self._pool is not None and self._head is not None
        target = self._pool.submit(self._encoder.run, ENCODER_OUTPUTS, enc_tgt)
        fs, hs = self._encoder.run(ENCODER_OUTPUTS, enc_src)
        ft, ht = target.result()
        # the head file's inputs say which head it is: the decoder takes H, the
        # Procrustes head the points and features (export/onnx_export.py)
        available = {
            "source_H": hs,
            "target_H": ht,
            "source_points": src,
            "target_points": tgt,
            "source_features": fs,
            "target_features": ft,
        }
        q, t = self._head.run(HEAD_OUTPUTS, {name: available[name] for name in self._head_inputs})
        return EngineOutput(q, t, fs, ft)
