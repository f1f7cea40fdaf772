"""Export of a network with supplied keypoint descriptors and the Procrustes pose head:
the contract's extra inputs, metadata, parity of the main and split files."""

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

import export.onnx_export as ex
from model.geometry.descriptors import DIM
from model.network import EquiGSPR, NetworkConfig


@pytest.fixture(scope="module", params=["regression", "procrustes"])
def exported(request, tmp_path_factory):
    torch.manual_seed(0)
    cfg = NetworkConfig.for_profile("outdoor", descriptor="supplied", supplied_dim=DIM, pose_head=request.param)
    net = EquiGSPR(cfg).eval()
    path = tmp_path_factory.mktemp("onnx") / "outdoor.onnx"
    rep = ex.export_network(net, "outdoor", path, n_random=2, pairs_json=None, metadata={"model_version": "test"})
    return request.param, net, path, rep


def test_descriptor_inputs_and_metadata(exported):
    head, net, path, rep = exported
    assert rep.ok and rep.split is not None and rep.split.ok, str(rep)
    model = onnx.load(path)
    assert [i.name for i in model.graph.input] == [
        "source_points",
        "target_points",
        "source_descriptors",
        "target_descriptors",
    ]
    assert [o.name for o in model.graph.output] == ex.OUTPUT_NAMES
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["descriptor"] == "keypoint-v1" and meta["descriptor_dim"] == str(DIM) and meta["pose_head"] == head
    enc = onnx.load(ex.split_paths(path)["encoder"])
    assert [i.name for i in enc.graph.input] == ["points", "descriptors"]
    hd = onnx.load(ex.split_paths(path)["head"])
    expected = (
        ["source_points", "target_points", "source_features", "target_features"]
        if head == "procrustes"
        else ["source_H", "target_H"]
    )
    assert [i.name for i in hd.graph.input] == expected


def test_the_exported_pose_is_the_chosen_heads(exported):
    """The ONNX pose equals the named head's pose in PyTorch on a batch of two."""
    head, net, path, _ = exported
    inputs = ex.parity_inputs("outdoor", net.config.n_points, 2, None, seed=7)
    src = np.concatenate([x[1] for x in inputs])
    tgt = np.concatenate([x[2] for x in inputs])
    ds = np.concatenate([x[3] for x in inputs])
    dt = np.concatenate([x[4] for x in inputs])
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    q, t, fs, ft = sess.run(
        None, {"source_points": src, "target_points": tgt, "source_descriptors": ds, "target_descriptors": dt}
    )
    with torch.no_grad():
        args = [torch.from_numpy(a) for a in (src, tgt, ds, dt)]
        out = net(*args)
        if head == "procrustes":
            q_ref, t_ref = net.procrustes(args[0], args[1], out.source_features, out.target_features)
        else:
            q_ref, t_ref = out.quaternion, out.translation
    np.testing.assert_allclose(q, q_ref.numpy(), atol=1e-4)
    np.testing.assert_allclose(t, t_ref.numpy(), atol=1e-3)
    np.testing.assert_allclose(fs, out.source_features.numpy(), atol=1e-4)


def test_the_engine_runs_the_split_files_of_either_head(exported):
    """model.engine's split execution (two encoders, then the head by its input names)
    gives the main file's outputs for a descriptor model with either head."""
    from model.engine.onnx_engine import OnnxEngine

    head, net, path, _ = exported
    _, src, tgt, ds, dt = ex.parity_inputs("outdoor", net.config.n_points, 1, None, seed=11)[0]
    split = OnnxEngine(path, providers=["CPUExecutionProvider"], threads=2)
    main = OnnxEngine(path, providers=["CPUExecutionProvider"], threads=2, split=False)
    assert split.split and not main.split and split.needs_descriptors
    for a, b in zip(split(src, tgt, ds, dt), main(src, tgt, ds, dt)):
        np.testing.assert_allclose(a, b, atol=1e-5)
