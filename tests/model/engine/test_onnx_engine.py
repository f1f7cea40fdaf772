"""OnnxEngine reads from the model's inputs whether it takes descriptors, runs both
kinds (whole graph and split encoder / head alike), and refuses inputs that are not the
contract's."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest

from model.engine.contract import EngineOutput, NetworkInputs, run_engine
from model.engine.onnx_engine import OnnxEngine
from model.geometry.descriptors import DIM
from tests.tiny_onnx import write_model

REPO = Path(__file__).resolve().parents[3]
CPU = ["CPUExecutionProvider"]


def batch(rng: np.random.Generator, b: int = 2) -> NetworkInputs:
    return NetworkInputs(
        rng.normal(size=(b, 1024, 3)).astype(np.float32),
        rng.normal(size=(b, 1024, 3)).astype(np.float32),
        rng.random((b, 1024, DIM)).astype(np.float32),
        rng.random((b, 1024, DIM)).astype(np.float32),
    )


def test_a_descriptor_model_says_so_and_runs_whole_or_split(tmp_path: Path) -> None:
    path = write_model(tmp_path / "m.onnx", descriptors=True, split=True)
    whole = OnnxEngine(path, providers=CPU, threads=2, split=False)
    split = OnnxEngine(path, providers=CPU, threads=2)
    assert whole.needs_descriptors and split.needs_descriptors and whole.info.needs_descriptors
    assert split.split and not whole.split
    x = batch(np.random.default_rng(0))
    a, b = run_engine(whole, x), run_engine(split, x)
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v)
    # the features are the descriptors' map: other descriptors, other features
    other = NetworkInputs(x.source_points, x.target_points, x.target_descriptors, x.source_descriptors)
    assert not np.allclose(run_engine(whole, other).source_features, a.source_features)
    with pytest.raises(ValueError, match="descriptors"):
        whole(x.source_points, x.target_points)
    with pytest.raises(ValueError, match="descriptors"):
        run_engine(split, NetworkInputs(x.source_points, x.target_points))


def test_points_only_models_take_two_inputs_as_before(tmp_path: Path) -> None:
    path = write_model(tmp_path / "p.onnx", descriptors=False, split=True)
    engine = OnnxEngine(path, providers=CPU, threads=2)
    assert not engine.needs_descriptors and engine.split
    x = batch(np.random.default_rng(1))
    out = run_engine(engine, x)  # descriptors given but not needed: not passed
    np.testing.assert_array_equal(out.source_features, engine(x.source_points, x.target_points).source_features)


def test_the_shipped_models_take_descriptors() -> None:
    """The v2 models: points and the dense keypoint descriptors, the split files too."""
    for profile in ("indoor", "outdoor"):
        shipped = OnnxEngine(REPO / "service" / "models" / f"{profile}.onnx", providers=CPU, threads=1)
        assert shipped.needs_descriptors and shipped.info.as_dict()["needs_descriptors"]
        assert (REPO / "service" / "models" / f"{profile}.encoder.onnx").exists()


def test_inputs_outside_the_contract_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="width 16"):
        OnnxEngine(write_model(tmp_path / "w.onnx", descriptor_dim=16), providers=CPU)
    model = onnx.load(write_model(tmp_path / "x.onnx", descriptors=False))
    model.graph.input[0].name = "points"
    for node in model.graph.node:
        node.input[:] = ["points" if i == "source_points" else i for i in node.input]
    onnx.save(model, tmp_path / "x.onnx")
    with pytest.raises(ValueError, match="unexpected inputs"):
        OnnxEngine(tmp_path / "x.onnx", providers=CPU)


def test_a_points_only_encoder_beside_a_descriptor_model_is_not_used(tmp_path: Path) -> None:
    desc = write_model(tmp_path / "d.onnx", descriptors=True, split=True)
    pts = write_model(tmp_path / "p.onnx", descriptors=False, split=True)
    shutil.copy(pts.with_name("p.encoder.onnx"), desc.with_name("d.encoder.onnx"))
    # same split_id, so only the encoder's inputs tell them apart
    enc = onnx.load(desc.with_name("d.encoder.onnx"))
    sid = {m.key: m.value for m in onnx.load(desc).metadata_props}["split_id"]
    for m in enc.metadata_props:
        if m.key == "split_id":
            m.value = sid
    onnx.save(enc, desc.with_name("d.encoder.onnx"))
    engine = OnnxEngine(desc, providers=CPU, threads=2, split=True)
    assert engine.needs_descriptors and not engine.split
    assert isinstance(run_engine(engine, batch(np.random.default_rng(2), 1)), EngineOutput)


def test_batches_stack_alike_pairs_only() -> None:
    rng = np.random.default_rng(3)
    one, two = batch(rng, 1), batch(rng, 1)
    both = NetworkInputs.stack([one, two])
    assert both.source_points.shape == (2, 1024, 3) and both.target_descriptors.shape == (2, 1024, DIM)
    np.testing.assert_array_equal(both.source_descriptors[1], two.source_descriptors[0])
    with pytest.raises(ValueError, match="with and without"):
        NetworkInputs.stack([one, NetworkInputs(one.source_points, one.target_points)])
    with pytest.raises(ValueError, match="both clouds"):
        NetworkInputs(one.source_points, one.target_points, one.source_descriptors, None)
