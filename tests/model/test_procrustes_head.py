"""The Procrustes pose head: exact on clean matches, robust to outliers, equivariant,
and the same function in ONNX."""

import io

import numpy as np
import pytest
import torch

from model.network.procrustes_head import ProcrustesHead, horn_quaternion, weighted_procrustes
from model.network.rotations import quaternion_to_matrix


def _random_pose(g: torch.Generator, B: int) -> tuple[torch.Tensor, torch.Tensor]:
    q = torch.nn.functional.normalize(torch.randn(B, 4, generator=g), dim=-1)
    return quaternion_to_matrix(q), 2.0 * torch.randn(B, 3, generator=g)


def _scene(g: torch.Generator, B: int = 3, N: int = 400, outliers: float = 0.85):
    """Source points, a permuted moved copy with noise, and features whose matches are
    right for (1 - outliers) of the points only."""
    x = 3.0 * torch.rand(B, N, 3, generator=g)
    R, t = _random_pose(g, B)
    perm = torch.randperm(N, generator=g)
    y = (torch.einsum("bij,bnj->bni", R, x) + t[:, None] + 0.005 * torch.randn(B, N, 3, generator=g))[:, perm]
    f = torch.randn(B, N, 32, generator=g)
    ft = f[:, perm] + 0.3 * torch.randn(B, N, 32, generator=g)
    bad = torch.rand(B, N, generator=g) < outliers
    ft = torch.where(bad[..., None], torch.randn(B, N, 32, generator=g), ft)
    return x, y, f, ft, R, t


def _angle_deg(Ra: torch.Tensor, Rb: torch.Tensor) -> torch.Tensor:
    c = (torch.einsum("bij,bij->b", Ra, Rb) - 1) / 2
    return torch.rad2deg(torch.arccos(c.clamp(-1, 1)))


def test_weighted_procrustes_is_exact_on_clean_points():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(4, 50, 3, generator=g, dtype=torch.float64)
    R, t = _random_pose(g, 4)
    R, t = R.double(), t.double()
    y = torch.einsum("bij,bnj->bni", R, x) + t[:, None]
    w = torch.rand(4, 2, 50, generator=g, dtype=torch.float64)
    _, Rh, th = weighted_procrustes(x, y, w)
    torch.testing.assert_close(Rh, R[:, None].expand_as(Rh), atol=1e-6, rtol=0)
    torch.testing.assert_close(th, t[:, None].expand_as(th), atol=1e-6, rtol=0)


def test_horn_handles_half_turns_and_planar_covariances():
    """Rotations by 180 degrees (w = 0) and a rank-2 cross-covariance (planar points)
    still give the right rotation: the power method needs no eigen-gap heuristics."""
    g = torch.Generator().manual_seed(2)
    x = torch.randn(1, 40, 3, generator=g, dtype=torch.float64)
    x[..., 2] = 0.0  # planar
    for axis in (torch.tensor([1.0, 0, 0]), torch.tensor([0.3, -0.5, 0.8])):
        axis = axis.double() / axis.norm()
        q = torch.cat([torch.zeros(1, dtype=torch.float64), axis])[None]  # half turn
        R = quaternion_to_matrix(q)
        y = torch.einsum("bij,bnj->bni", R, x)
        xc, yc = x - x.mean(1, keepdim=True), y - y.mean(1, keepdim=True)
        Rh = quaternion_to_matrix(horn_quaternion(torch.einsum("bni,bnj->bij", xc, yc)))
        # planar points leave a reflection through their plane undetermined only for
        # improper maps; the proper rotation is unique
        assert float(_angle_deg(Rh, R)[0]) < 1e-4


def test_head_registers_through_85_percent_outliers():
    g = torch.Generator().manual_seed(3)
    x, y, f, ft, R, t = _scene(g)
    q, th = ProcrustesHead(min_spacing=0.01)(x, y, f, ft)
    assert torch.all(_angle_deg(quaternion_to_matrix(q), R) < 1.0)
    assert torch.all((th - t).norm(dim=-1) < 0.05)
    assert torch.all(q[:, 0] >= 0) and torch.allclose(q.norm(dim=-1), torch.ones(3))


def test_head_is_equivariant_to_separate_motions_of_both_clouds():
    g = torch.Generator().manual_seed(4)
    x, y, f, ft, _, _ = _scene(g, B=2, outliers=0.6)
    head = ProcrustesHead(min_spacing=0.01)
    q, t = head(x, y, f, ft)
    T = torch.eye(4).repeat(2, 1, 1)
    T[:, :3, :3], T[:, :3, 3] = quaternion_to_matrix(q), t
    R1, t1 = _random_pose(g, 2)
    R2, t2 = _random_pose(g, 2)
    x2 = torch.einsum("bij,bnj->bni", R1, x) + t1[:, None]
    y2 = torch.einsum("bij,bnj->bni", R2, y) + t2[:, None]
    q2, tt2 = head(x2, y2, f, ft)
    G1, G2 = torch.eye(4).repeat(2, 1, 1), torch.eye(4).repeat(2, 1, 1)
    G1[:, :3, :3], G1[:, :3, 3] = R1, t1
    G2[:, :3, :3], G2[:, :3, 3] = R2, t2
    expected = G2 @ T @ torch.linalg.inv(G1)
    assert torch.all(_angle_deg(quaternion_to_matrix(q2), expected[:, :3, :3]) < 0.05)
    torch.testing.assert_close(tt2, expected[:, :3, 3], atol=2e-3, rtol=0)


def test_head_exports_to_onnx_with_the_same_pose():
    ort = pytest.importorskip("onnxruntime")
    g = torch.Generator().manual_seed(5)
    x, y, f, ft, _, _ = _scene(g, B=2, N=300)
    head = ProcrustesHead(candidates=128, seeds=16, min_spacing=0.01).eval()

    class Wrap(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.head = head

        def forward(self, a, b, c, d):
            return self.head(a, b, c, d)

    buf = io.BytesIO()
    torch.onnx.export(
        Wrap(),
        (x, y, f, ft),
        buf,
        input_names=["x", "y", "fs", "ft"],
        output_names=["q", "t"],
        dynamic_axes={k: {0: "B"} for k in ("x", "y", "fs", "ft")},
        opset_version=17,
        dynamo=False,
    )
    sess = ort.InferenceSession(buf.getvalue(), providers=["CPUExecutionProvider"])
    qo, to = sess.run(None, {"x": x.numpy(), "y": y.numpy(), "fs": f.numpy(), "ft": ft.numpy()})
    qt, tt = head(x, y, f, ft)
    np.testing.assert_allclose(qo, qt.numpy(), atol=1e-4)
    np.testing.assert_allclose(to, tt.numpy(), atol=1e-3)
