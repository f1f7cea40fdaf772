"""Export to ONNX with the parity gate (a small version of `equigspr export`)."""

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

import export.onnx_export as ex
from model.network import EquiGSPR, NetworkConfig, OnnxWrapper

from ..conftest import SHARED_DATA

REQUIRED_META = {
    "model_name",
    "model_version",
    "profile",
    "voxel_size",
    "n_points",
    "k",
    "opset",
    "git_commit",
    "training_data",
    "config_digest",
    "network_config",
}


@pytest.fixture(scope="module", params=["indoor", "outdoor"])
def exported(request, tmp_path_factory):
    torch.manual_seed(0)
    net = EquiGSPR(NetworkConfig.for_profile(request.param)).eval()
    path = tmp_path_factory.mktemp("onnx") / f"{request.param}.onnx"
    pairs = SHARED_DATA / "pairs.json"
    rep = ex.export_network(
        net,
        request.param,
        path,
        n_random=4,
        pairs_json=pairs if pairs.exists() else None,
        metadata={"model_version": "test"},
    )
    return request.param, net, path, rep


def test_parity_and_checker(exported):
    profile, net, path, rep = exported
    assert rep.ok, str(rep)
    n_real = {"indoor": 3, "outdoor": 4}[profile] if (SHARED_DATA / "pairs.json").exists() else 0
    assert rep.cases == 4 + n_real
    assert rep.max_quaternion_abs <= 1e-4 and rep.max_translation_abs <= 1e-4 and rep.max_feature_rel <= 1e-4
    onnx.checker.check_model(onnx.load(path))


def test_contract_names_metadata_and_dynamic_batch(exported):
    profile, net, path, _ = exported
    model = onnx.load(path)
    meta = {p.key: p.value for p in model.metadata_props}
    assert REQUIRED_META <= set(meta)
    assert meta["profile"] == profile and meta["n_points"] == "1024" and meta["k"] == "16"
    assert meta["voxel_size"] == ("0.05" if profile == "indoor" else "0.3")
    assert int(meta["opset"]) >= 17 and meta["model_version"] == "test"
    assert model.opset_import[0].version >= 17
    # only standard operators: every node is in the default ONNX domain
    assert {n.domain for n in model.graph.node} <= {"", "ai.onnx"}
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["source_points", "target_points"]
    assert [o.name for o in sess.get_outputs()] == ["quaternion", "translation", "source_features", "target_features"]
    rng = np.random.default_rng(1)
    for b in (1, 3):
        src = rng.normal(size=(b, 1024, 3)).astype(np.float32)
        tgt = rng.normal(size=(b, 1024, 3)).astype(np.float32)
        q, t, fs, ft = sess.run(None, {"source_points": src, "target_points": tgt})
        assert q.shape == (b, 4) and t.shape == (b, 3) and fs.shape == (b, 1024, 32) and ft.shape == (b, 1024, 32)
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
        assert np.all(q[:, 0] >= 0)
        with torch.no_grad():
            ref = OnnxWrapper(net)(torch.from_numpy(src), torch.from_numpy(tgt))
        np.testing.assert_allclose(q, ref[0].numpy(), atol=1e-4)


@pytest.mark.parametrize("profile, gate", [("indoor", "check_parity"), ("outdoor", "check_split_parity")])
def test_refuses_to_write_when_parity_fails(tmp_path, monkeypatch, profile, gate):
    """A failing parity gate, of the main file or of the split files, writes no file."""
    net = EquiGSPR(NetworkConfig.for_profile(profile)).eval()
    bad = ex.ParityReport(cases=1, failures=["forced"])
    monkeypatch.setattr(ex, gate, lambda *a, **k: bad)
    out = tmp_path / "m.onnx"
    with pytest.raises(RuntimeError, match="refusing to write"):
        ex.export_network(net, profile, out, n_random=1, pairs_json=None)
    assert not out.exists() and not list(tmp_path.glob("*.onnx"))


def test_split_files_metadata_and_parity(exported):
    profile, net, path, rep = exported
    files = ex.split_paths(path)
    assert rep.split is not None and rep.split.ok and rep.split.cases == rep.cases, str(rep)
    main_meta = {p.key: p.value for p in onnx.load(path).metadata_props}
    assert main_meta["split_id"]
    for role, p in files.items():
        model = onnx.load(p)
        onnx.checker.check_model(model)
        meta = {m.key: m.value for m in model.metadata_props}
        assert meta["split_id"] == main_meta["split_id"] and meta["split_role"] == role
        assert {k: v for k, v in meta.items() if k != "split_role"} == main_meta  # same settings as the contract
        assert {n.domain for n in model.graph.node} <= {"", "ai.onnx"}


def test_engine_split_equals_full_model(exported):
    from model.engine.onnx_engine import OnnxEngine

    profile, net, path, _ = exported
    full = OnnxEngine(path, providers=["CPUExecutionProvider"], threads=2, split=False)
    split = OnnxEngine(path, providers=["CPUExecutionProvider"], threads=2)
    one = OnnxEngine(path, providers=["CPUExecutionProvider"], threads=1)
    assert split.split and not full.split and not one.split  # default: split on CPU with >= 2 threads
    assert split.info == full.info
    rng = np.random.default_rng(2)
    for b in (1, 3):
        src = rng.normal(size=(b, 1024, 3)).astype(np.float32)
        tgt = rng.normal(size=(b, 1024, 3)).astype(np.float32)
        a, c = full(src, tgt), split(src, tgt)
        for x, y in zip(a, c):  # same kernels per cloud: the same numbers
            assert x.shape == y.shape
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-6)


def test_engine_ignores_split_files_of_another_export(exported, tmp_path):
    import shutil

    from model.engine.onnx_engine import OnnxEngine

    profile, net, path, _ = exported
    dst = tmp_path / "m.onnx"
    shutil.copy(path, dst)
    for role, p in ex.split_paths(path).items():
        shutil.copy(p, ex.split_paths(dst)[role])
    assert OnnxEngine(dst, providers=["CPUExecutionProvider"], threads=2).split
    # a stale encoder of another export: the contract model alone runs
    other = onnx.load(ex.split_paths(path)["encoder"])
    for m in other.metadata_props:
        if m.key == "split_id":
            m.value = "another-export"
    onnx.save(other, ex.split_paths(dst)["encoder"])
    assert not OnnxEngine(dst, providers=["CPUExecutionProvider"], threads=2).split
    ex.split_paths(dst)["encoder"].unlink()
    assert not OnnxEngine(dst, providers=["CPUExecutionProvider"], threads=2, split=True).split


def test_export_without_split_removes_stale_split_files(tmp_path):
    torch.manual_seed(0)
    net = EquiGSPR(NetworkConfig.for_profile("outdoor")).eval()
    out = tmp_path / "m.onnx"
    ex.export_network(net, "outdoor", out, n_random=1, pairs_json=None)
    assert all(p.exists() for p in ex.split_paths(out).values())
    rep = ex.export_network(net, "outdoor", out, n_random=1, pairs_json=None, split=False)
    assert rep.ok and rep.split is None and out.exists()
    assert not any(p.exists() for p in ex.split_paths(out).values())
    assert "split_id" not in {p.key for p in onnx.load(out).metadata_props}
