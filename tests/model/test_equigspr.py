import io
import math

import numpy as np
import pytest
import torch

from model.geometry.transforms import random_rotation, rotation_angle_deg
from model.network import (
    EquiGSPR,
    NetworkConfig,
    OnnxEncoderWrapper,
    OnnxHeadWrapper,
    OnnxWrapper,
    count_parameters,
    registration_loss,
)
from model.network.rotations import quaternion_to_matrix
from tests.model.equivariance import assert_invariant
from tests.model.test_frames import degenerate_clouds

N = 64


def small_config(**overrides) -> NetworkConfig:
    values = dict(n_points=N, k=8, n_prime=16, rank=8, min_rank=4)
    values.update(overrides)
    return NetworkConfig(**values)


def scene(rng, n=N, scale=1.0):
    """A centred toy scan: points on three planes (floor and two walls) plus noise."""
    m = n // 3
    floor = np.c_[rng.uniform(-1, 1, (m, 2)), np.zeros(m)]
    wall1 = np.c_[rng.uniform(-1, 1, m), np.full(m, 1.0), rng.uniform(0, 1, m)]
    wall2 = np.c_[np.full(n - 2 * m, -1.0), rng.uniform(-1, 1, (n - 2 * m, 2)) * [1, 0.5] + [0, 0.5]]
    pts = np.concatenate([floor, wall1, wall2]) + 0.01 * rng.standard_normal((n, 3))
    pts -= pts.mean(0)
    return torch.from_numpy(pts * scale).unsqueeze(0)


def pair(rng, n=N, scale=1.0, batch=1):
    src = torch.cat([scene(rng, n, scale) for _ in range(batch)])
    R = torch.from_numpy(np.stack([random_rotation(rng) for _ in range(batch)]))
    tgt = src @ R.transpose(1, 2)
    return src, tgt


@pytest.fixture(params=["knn", "ball"])
def model(request):
    torch.manual_seed(0)
    cfg = small_config(graph=request.param, radius=0.45, length_scale=0.15)
    return EquiGSPR(cfg).double().eval()


def test_output_shapes_and_unit_quaternion(model, rng):
    src, tgt = pair(rng, batch=3)
    out = model(src, tgt)
    assert out.quaternion.shape == (3, 4) and out.translation.shape == (3, 3)
    assert out.source_features.shape == (3, N, 32) and out.target_features.shape == (3, N, 32)
    assert out.s_hat.shape == (3, 16, 16) and out.row_mask.shape == (3, 16) and out.l_reg.shape == (3,)
    assert out.row_mask.dtype == torch.bool and (out.row_mask.sum(-1) >= 4).all()
    torch.testing.assert_close(out.quaternion.norm(dim=-1), torch.ones(3, dtype=torch.float64))
    assert (out.quaternion[:, 0] >= 0).all()
    for t in out:
        assert torch.isfinite(t.double()).all()


def test_features_invariant_to_rigid_motion_of_each_input(model, rng):
    src, tgt = pair(rng)

    def features(s, t):
        out = model(s, t)
        return out.source_features, out.target_features

    # each cloud moved (and its points permuted) independently
    err = assert_invariant(features, (src, tgt), rng=rng, per_point=(0, 1), translation_scale=3.0)
    assert err <= 1e-9


def test_report_pose_equivariance_gap(model, rng, capsys):
    """The regressor is learned and need not be exactly equivariant: report the gap."""
    src, tgt = pair(rng)
    out = model(src, tgt)
    R0 = quaternion_to_matrix(out.quaternion.detach())[0].numpy()
    t0 = out.translation[0].detach().numpy()
    gaps = []
    for _ in range(3):
        Rs, Rt = random_rotation(rng), random_rotation(rng)  # rotate both canonical clouds
        moved = model(src @ torch.from_numpy(Rs).T, tgt @ torch.from_numpy(Rt).T)
        R1 = quaternion_to_matrix(moved.quaternion.detach())[0].numpy()
        t1 = moved.translation[0].detach().numpy()
        R_expected, t_expected = Rt @ R0 @ Rs.T, Rt @ t0  # pose of the moved pair
        gaps.append((rotation_angle_deg(R1.T @ R_expected), np.linalg.norm(t1 - t_expected)))
    with capsys.disabled():
        print(
            f"\n[{model.config.graph}] untrained pose gap under rotations of both inputs: "
            + ", ".join(f"RE {re:.2f} deg / TE {te * 100:.2f} cm" for re, te in gaps)
        )


def test_scale_invariance_through_length_scale(rng):
    """Indoor and outdoor scales: a scene 6x larger with 6x larger length, coordinate and
    radius scales gives identical features and the same pose up to the 6x translation."""
    torch.manual_seed(0)
    a = EquiGSPR(small_config(graph="ball", radius=0.45, length_scale=0.15, coord_scale=1.0)).double()
    b = EquiGSPR(small_config(graph="ball", radius=2.7, length_scale=0.9, coord_scale=6.0)).double()
    b.load_state_dict(a.state_dict())
    src, tgt = pair(rng)
    tgt = tgt + torch.tensor([0.2, -0.1, 0.05], dtype=torch.float64)
    oa, ob = a(src, tgt), b(6.0 * src, 6.0 * tgt)
    torch.testing.assert_close(oa.source_features, ob.source_features)
    torch.testing.assert_close(oa.quaternion, ob.quaternion)
    torch.testing.assert_close(6.0 * oa.translation, ob.translation)


def test_backward_gives_finite_gradients_everywhere(rng):
    torch.manual_seed(0)
    model = EquiGSPR(small_config(graph="ball", radius=0.45, length_scale=0.15))
    src, tgt = (t.float() for t in pair(rng, batch=2))
    out = model(src, tgt)
    gt_q = torch.tensor([[1.0, 0, 0, 0]]).repeat(2, 1)
    loss = registration_loss(out.quaternion, out.translation, gt_q, torch.zeros(2, 3), out.l_reg)
    loss["total"].backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
    assert model.lrft.A.grad.abs().max() > 0 and model.lrft.B.grad.abs().max() > 0
    assert model.encoder.descriptor.node_lin[0].weight.grad.abs().max() > 0  # reaches the encoder


@pytest.mark.parametrize("name", ["identical", "duplicates", "collinear", "plane"])
@pytest.mark.parametrize("graph", ["knn", "ball"])
def test_degenerate_clouds_finite_forward_and_backward(name, graph):
    torch.manual_seed(0)
    model = EquiGSPR(small_config(graph=graph, radius=0.45, length_scale=0.15))
    base = torch.tensor(degenerate_clouds()[name], dtype=torch.float32)
    x = base[torch.arange(N) % base.shape[0]].unsqueeze(0).requires_grad_(True)  # N points, duplicated
    out = model(x, x.flip(1))
    for t in out:
        assert torch.isfinite(t.float()).all()
    loss = registration_loss(
        out.quaternion, out.translation, torch.tensor([[1.0, 0, 0, 0]]), torch.zeros(1, 3), out.l_reg
    )
    loss["total"].backward()
    assert torch.isfinite(x.grad).all()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_supplied_descriptors(rng):
    torch.manual_seed(0)
    model = EquiGSPR(small_config(descriptor="supplied", supplied_dim=33))
    src, tgt = (t.float() for t in pair(rng))
    fs, ft = torch.rand(1, N, 33), torch.rand(1, N, 33)
    out = model(src, tgt, fs, ft)
    assert out.source_features.shape == (1, N, 32)
    with pytest.raises(ValueError):
        model(src, tgt)


def test_input_validation(rng):
    model = EquiGSPR(small_config())
    with pytest.raises(ValueError):
        model(torch.zeros(1, N - 1, 3), torch.zeros(1, N - 1, 3))
    with pytest.raises(ValueError):
        model(torch.zeros(2, N, 3), torch.zeros(1, N, 3))
    with pytest.raises(ValueError):
        NetworkConfig(n_points=16, k=16)


def test_profiles_and_full_size_forward():
    indoor, outdoor = NetworkConfig.for_profile("indoor"), NetworkConfig.for_profile("outdoor")
    assert (indoor.graph, indoor.radius, indoor.k, indoor.n_points) == ("ball", 0.3, 16, 1024)
    assert outdoor.graph == "knn" and outdoor.length_scale == pytest.approx(0.6)
    assert (indoor.rank, indoor.n_prime, indoor.min_rank, indoor.layers, indoor.feature_dim) == (35, 128, 16, 4, 32)
    torch.manual_seed(0)
    model = EquiGSPR(indoor).eval()
    rng = np.random.default_rng(0)
    src = scene(rng, 1024, 2.0).float()
    with torch.no_grad():
        out = model(src, src @ torch.from_numpy(random_rotation(rng)).float().T)
    assert out.quaternion.shape == (1, 4) and out.source_features.shape == (1, 1024, 32)
    assert out.s_hat.shape == (1, 128, 128)
    assert all(torch.isfinite(t.float()).all() for t in out)
    assert 100_000 < count_parameters(model) < 200_000


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")
def test_onnx_wrapper_exports_and_matches(rng):
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(0)
    model = EquiGSPR(small_config(graph="ball", radius=0.45, length_scale=0.15)).eval()
    wrapper = OnnxWrapper(model).eval()
    src, tgt = (t.float() for t in pair(rng, batch=2))
    f = io.BytesIO()
    torch.onnx.export(
        wrapper,
        (src, tgt),
        f,
        opset_version=17,
        dynamo=False,
        input_names=["source_points", "target_points"],
        output_names=list(OnnxWrapper.output_names),
        dynamic_axes={k: {0: "batch"} for k in ["source_points", "target_points", *OnnxWrapper.output_names]},
    )
    sess = ort.InferenceSession(f.getvalue(), providers=["CPUExecutionProvider"])
    src3, tgt3 = (t.float() for t in pair(rng, batch=3))  # another batch size
    got = sess.run(None, {"source_points": src3.numpy(), "target_points": tgt3.numpy()})
    with torch.no_grad():
        ref = wrapper(src3, tgt3)
    for g, r in zip(got, ref):
        np.testing.assert_allclose(g, r.numpy(), atol=1e-4, rtol=1e-4)
    assert math.isclose(float(np.linalg.norm(got[0], axis=-1).max()), 1.0, abs_tol=1e-5)


@pytest.mark.parametrize("graph", ["knn", "ball"])
def test_split_export_views_compose_to_the_network(rng, graph):
    """Encoder per cloud + head (the engine's split execution) is the network's function."""
    torch.manual_seed(0)
    model = EquiGSPR(small_config(graph=graph, radius=0.45, length_scale=0.15)).double().eval()
    src, tgt = pair(rng, batch=2)
    with torch.no_grad():
        ref = OnnxWrapper(model)(src, tgt)
        enc = OnnxEncoderWrapper(model)
        fs, hs = enc(src)
        ft, ht = enc(tgt)
        q, t = OnnxHeadWrapper(model)(hs, ht)
    for g, r in zip((q, t, fs, ft), ref):
        torch.testing.assert_close(g, r, atol=1e-10, rtol=1e-10)


@pytest.mark.parametrize("head", ["regression", "procrustes"])
def test_split_views_compose_with_supplied_descriptors_and_either_head(rng, head):
    """A supplied-descriptor model splits too: the encoder takes each cloud's
    descriptors, the head takes H (regression) or points and features (procrustes)."""
    torch.manual_seed(0)
    model = (
        EquiGSPR(small_config(descriptor="supplied", supplied_dim=5, pose_head=head, head_candidates=32, head_seeds=8))
        .double()
        .eval()
    )
    src, tgt = pair(rng, batch=2)
    ds, dt = (torch.from_numpy(rng.random((2, src.shape[1], 5))) for _ in range(2))
    with torch.no_grad():
        ref = OnnxWrapper(model)(src, tgt, ds, dt)
        enc = OnnxEncoderWrapper(model)
        fs, hs = enc(src, ds)
        ft, ht = enc(tgt, dt)
        wrapper = OnnxHeadWrapper(model)
        q, t = wrapper(src, tgt, fs, ft) if head == "procrustes" else wrapper(hs, ht)
    assert len(wrapper.input_names) == (4 if head == "procrustes" else 2)
    for g, r in zip((q, t, fs, ft), ref):
        torch.testing.assert_close(g, r, atol=1e-10, rtol=1e-10)


def test_export_frames_and_scalars_match_eager_formulas():
    """The exported layer's fewer-op frames and invariants (egnn_layer._frames_and_scalars_export)."""
    from model.network.egnn_layer import _edge_scalars, _frames_and_scalars_export
    from model.network.frames import edge_frames_vec, vec_sub

    g = torch.Generator().manual_seed(0)
    k, m = 8, 300
    xv, cen = (tuple(torch.randn(m, generator=g, dtype=torch.float64) for _ in range(3)) for _ in range(2))
    x_nb, c_nb = (tuple(torch.randn(k, m, generator=g, dtype=torch.float64) for _ in range(3)) for _ in range(2))
    x_nb = tuple(torch.where(torch.arange(m) < 10, xv[j], x_nb[j]) for j in range(3))  # coincident edges too
    u, dm = vec_sub(xv, cen), vec_sub(c_nb, cen)
    a, b, c = edge_frames_vec(u, vec_sub(x_nb, cen), 1e-6)
    s = _edge_scalars(u, vec_sub(x_nb, cen), dm, a, b, c, dim=0)
    a2, b2, c2, s2 = _frames_and_scalars_export(xv, x_nb, u, dm, 1e-6)
    for p, q in zip(a + b + c, a2 + b2 + c2):
        torch.testing.assert_close(p, q, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(s, s2, atol=1e-12, rtol=1e-12)
