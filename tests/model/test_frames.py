import numpy as np
import pytest
import torch

from model.network.frames import cross, edge_frames, neighbourhood_centre, smooth_normalize
from model.network.graph import ball_query, gather_neighbours, knn_graph
from tests.model.equivariance import assert_equivariant

EPS = 1e-6


def frames_of(x, k=6, radius=None):
    idx, mask = knn_graph(x, k) if radius is None else ball_query(x, radius, k)
    x_nb = gather_neighbours(x, idx)
    centre = neighbourhood_centre(x, x_nb, None if radius is None else mask)
    return edge_frames(x, x_nb, centre, EPS)


@pytest.fixture
def cloud():
    return torch.from_numpy(np.random.default_rng(7).standard_normal((2, 40, 3)))


def test_cross_matches_torch(cloud):
    u, v = cloud, cloud.flip(1)
    torch.testing.assert_close(cross(u, v), torch.linalg.cross(u, v, dim=-1))


def test_frames_are_orthonormal_and_right_handed(cloud):
    a, b, c = frames_of(cloud)
    F = torch.stack([a, b, c], dim=-2)  # (B, N, k, 3, 3), rows a, b, c
    gram = F @ F.transpose(-1, -2)
    # always mutually orthogonal (b is normal to a by construction, c = a x b) ...
    off = gram - torch.diag_embed(torch.diagonal(gram, dim1=-2, dim2=-1))
    assert off.abs().max() < 1e-12
    # ... and unit length wherever the edge is not near-degenerate (|u x v|^2 >> eps)
    idx, _ = knn_graph(cloud, 6)
    x_nb = gather_neighbours(cloud, idx)
    centre = neighbourhood_centre(cloud, x_nb, None)
    uv = cross((cloud - centre).unsqueeze(2), x_nb - centre.unsqueeze(2))
    ok = (uv * uv).sum(-1) > 1e-3
    assert ok.float().mean() > 0.8
    eye = torch.eye(3, dtype=F.dtype).expand_as(F)
    torch.testing.assert_close(gram[ok], eye[ok], atol=1e-3, rtol=0)
    torch.testing.assert_close(torch.linalg.det(F)[ok], torch.ones_like(torch.linalg.det(F)[ok]), atol=2e-3, rtol=0)


def test_a_points_from_neighbour_to_node(cloud):
    idx, _ = knn_graph(cloud, 6)
    x_nb = gather_neighbours(cloud, idx)
    a, _, _ = frames_of(cloud)
    d = cloud.unsqueeze(2) - x_nb
    torch.testing.assert_close(a, d / d.norm(dim=-1, keepdim=True), atol=1e-5, rtol=0)


@pytest.mark.parametrize("radius", [None, 0.8])
def test_frames_rotate_with_the_cloud(cloud, radius):
    # frames are vectors: rotate with R, unchanged by translation, permute with the points
    assert_equivariant(lambda x: frames_of(x, radius=radius), cloud, kind="vector", translation_scale=5.0)


def test_centre_is_the_mean_of_node_and_valid_neighbours():
    x = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [0, 2.0, 0]]])
    idx = torch.tensor([[[1, 2], [0, 2], [0, 1]]])
    mask = torch.tensor([[[True, False], [True, True], [False, False]]])
    m = neighbourhood_centre(x, gather_neighbours(x, idx), mask)
    torch.testing.assert_close(m[0, 0], torch.tensor([0.5, 0, 0]))
    torch.testing.assert_close(m[0, 1], torch.tensor([1 / 3, 2 / 3, 0]))
    torch.testing.assert_close(m[0, 2], x[0, 2])  # no valid neighbour: itself


def degenerate_clouds():
    g = np.random.default_rng(1)
    base = g.standard_normal((10, 3))
    line = np.outer(np.linspace(-1, 1, 30), [1.0, 2.0, -0.5])
    return {
        "identical": np.zeros((30, 3)),
        "duplicates": np.repeat(base, 3, axis=0),
        "collinear": line,
        "coincident_pair": np.concatenate([base, base[:1]], 0),
        "plane": np.concatenate([g.standard_normal((30, 2)), np.zeros((30, 1))], 1),
    }


@pytest.mark.parametrize("name", list(degenerate_clouds()))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_degenerate_edges_are_finite_forward_and_backward(name, dtype):
    x = torch.tensor(degenerate_clouds()[name], dtype=dtype).unsqueeze(0).requires_grad_(True)
    a, b, c = frames_of(x, k=5)
    for t in (a, b, c):
        assert torch.isfinite(t).all()
        assert (t.norm(dim=-1) <= 1 + 1e-6).all()
    (a.sum() + b.square().sum() + (c * torch.randn_like(c)).sum()).backward()
    assert torch.isfinite(x.grad).all()


def test_smooth_normalize_at_zero():
    v = torch.zeros(4, 3, requires_grad=True)
    out = smooth_normalize(v, EPS)
    out.sum().backward()
    assert torch.equal(out, torch.zeros_like(out))
    assert torch.isfinite(v.grad).all()
