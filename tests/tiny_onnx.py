"""Tiny ONNX models with the contract's inputs and outputs, built with onnx.helper (no
torch, no training), for tests of the engine and of every pipeline driver.

``write_model(path, descriptors=True)`` writes ``NAME.onnx`` whose per-point features
are a fixed linear map of the per-point descriptors (``source_descriptors``,
``target_descriptors``, (B, N, D)), so the correspondence solver on them registers a pair
exactly when the descriptors reached the model; with ``descriptors=False`` the features
are the same map of random Fourier features of the canonical points (points-only
inputs, as today's shipped models). The regression head answers the identity rotation
and the difference of the two clouds' centroids. ``split=True`` also writes the split
encoder (``points`` [+ ``descriptors``] -> ``features``, ``H``) and head
(``source_H``, ``target_H`` -> ``quaternion``, ``translation``) with a shared
``split_id``, as ``export.onnx_export`` does.
"""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from model.geometry.descriptors import DIM
from model.geometry.profiles import PROFILES

FEATURES = 32


def _const(name: str, value: np.ndarray) -> onnx.NodeProto:
    return helper.make_node("Constant", [], [name], value=numpy_helper.from_array(value, name))


def _pose_nodes(src: str, tgt: str, prefix: str) -> list[onnx.NodeProto]:
    """quaternion (B, 4) = identity, translation (B, 3) = mean(tgt) - mean(src)."""
    return [
        _const(f"{prefix}zero", np.zeros((), np.float32)),
        _const(f"{prefix}pads", np.array([0, 1, 0, 0], np.int64)),
        _const(f"{prefix}one", np.ones((), np.float32)),
        helper.make_node("ReduceMean", [src], [f"{prefix}ms"], axes=[1], keepdims=0),
        helper.make_node("ReduceMean", [tgt], [f"{prefix}mt"], axes=[1], keepdims=0),
        helper.make_node("Sub", [f"{prefix}mt", f"{prefix}ms"], ["translation"]),
        helper.make_node("Mul", [f"{prefix}ms", f"{prefix}zero"], [f"{prefix}z3"]),
        helper.make_node("Pad", [f"{prefix}z3", f"{prefix}pads", f"{prefix}one"], ["quaternion"], mode="constant"),
    ]


def _feature_nodes(
    points: str, descriptors: str | None, out: str, prefix: str, W: np.ndarray, F: np.ndarray
) -> list[onnx.NodeProto]:
    """out (B, N, FEATURES): descriptors @ W, or [sin, cos](points @ F) @ W."""
    if descriptors is not None:
        return [_const(f"{prefix}W", W), helper.make_node("MatMul", [descriptors, f"{prefix}W"], [out])]
    return [
        _const(f"{prefix}F", F),
        _const(f"{prefix}W", W),
        helper.make_node("MatMul", [points, f"{prefix}F"], [f"{prefix}z"]),
        helper.make_node("Sin", [f"{prefix}z"], [f"{prefix}s"]),
        helper.make_node("Cos", [f"{prefix}z"], [f"{prefix}c"]),
        helper.make_node("Concat", [f"{prefix}s", f"{prefix}c"], [f"{prefix}sc"], axis=-1),
        helper.make_node("MatMul", [f"{prefix}sc", f"{prefix}W"], [out]),
    ]


def _io(name: str, width: int | str) -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, ["batch", 1024, width])


def _save(graph: onnx.GraphProto, path: Path, meta: dict[str, str]) -> None:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    for k, v in meta.items():
        model.metadata_props.add(key=k, value=v)
    onnx.save(model, str(path))


def write_model(
    path: Path,
    profile: str = "indoor",
    descriptors: bool = True,
    split: bool = False,
    descriptor_dim: int = DIM,
    seed: int = 0,
) -> Path:
    """Write the tiny model (module docstring) to ``path``; returns ``path``."""
    path = Path(path)
    rng = np.random.default_rng(seed)
    width = descriptor_dim if descriptors else 2 * 16
    W = rng.normal(size=(width, FEATURES)).astype(np.float32)
    F = (rng.normal(size=(3, 16)) / (4 * PROFILES[profile].voxel_size)).astype(np.float32)
    meta = {
        "model_name": "tiny",
        "model_version": f"tiny-{'desc' if descriptors else 'points'}",
        "profile": profile,
        "voxel_size": str(PROFILES[profile].voxel_size),
        "n_points": "1024",
        "k": "16",
        "opset": "17",
    }
    if split:
        meta["split_id"] = uuid.uuid4().hex
    inputs = [_io("source_points", 3), _io("target_points", 3)]
    if descriptors:
        inputs += [_io("source_descriptors", descriptor_dim), _io("target_descriptors", descriptor_dim)]
    outputs = [
        helper.make_tensor_value_info("quaternion", TensorProto.FLOAT, ["batch", 4]),
        helper.make_tensor_value_info("translation", TensorProto.FLOAT, ["batch", 3]),
        _io("source_features", FEATURES),
        _io("target_features", FEATURES),
    ]
    nodes = (
        _pose_nodes("source_points", "target_points", "p_")
        + _feature_nodes("source_points", "source_descriptors" if descriptors else None, "source_features", "s_", W, F)
        + _feature_nodes("target_points", "target_descriptors" if descriptors else None, "target_features", "t_", W, F)
    )
    _save(helper.make_graph(nodes, "tiny", inputs, outputs), path, meta)
    if split:
        enc_in = [_io("points", 3)] + ([_io("descriptors", descriptor_dim)] if descriptors else [])
        enc_nodes = _feature_nodes("points", "descriptors" if descriptors else None, "features", "e_", W, F) + [
            helper.make_node("Concat", ["features", "points"], ["H"], axis=-1)
        ]
        _save(
            helper.make_graph(enc_nodes, "tiny-encoder", enc_in, [_io("features", FEATURES), _io("H", FEATURES + 3)]),
            path.with_name(f"{path.stem}.encoder.onnx"),
            {**meta, "split_role": "encoder"},
        )
        starts, ends, axes = (np.array([v], np.int64) for v in (FEATURES, FEATURES + 3, 2))
        head_nodes = [
            _const("st", starts),
            _const("en", ends),
            _const("ax", axes),
            helper.make_node("Slice", ["source_H", "st", "en", "ax"], ["sp"]),
            helper.make_node("Slice", ["target_H", "st", "en", "ax"], ["tp"]),
        ] + _pose_nodes("sp", "tp", "h_")
        _save(
            helper.make_graph(
                head_nodes, "tiny-head", [_io("source_H", FEATURES + 3), _io("target_H", FEATURES + 3)], outputs[:2]
            ),
            path.with_name(f"{path.stem}.head.onnx"),
            {**meta, "split_role": "head"},
        )
    return path
