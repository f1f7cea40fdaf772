import numpy as np
import pytest
import torch

from model.network.egnn_layer import EquivariantGraphLayer, masked_softmax
from model.network.graph import ball_query, knn_graph, mean_weights
from tests.model.equivariance import assert_equivariant, assert_invariant
from tests.model.test_frames import degenerate_clouds

C = 16


def node_features(x):
    """Invariant input features: distance to the 4th neighbour (any invariant would do)."""
    idx, _ = knn_graph(x, 4)
    d = (x.unsqueeze(2) - x[torch.arange(x.shape[0])[:, None, None], idx]).norm(dim=-1)  # (B, N, 4)
    return torch.cat([d, d.square(), torch.ones_like(d)] * 2, dim=-1)[..., :C].contiguous()


def run_layers(layers, x, k=6, radius=None):
    if radius is None:
        idx, _ = knn_graph(x, k)
        mask = None
    else:
        idx, mask = ball_query(x, radius, k)
    h = node_features(x)
    for layer in layers:
        h, x = layer(h, x, idx, mask)
    return h, x


@pytest.fixture
def cloud():
    return torch.from_numpy(np.random.default_rng(21).standard_normal((2, 40, 3)))


@pytest.fixture
def layers():
    torch.manual_seed(0)
    ls = [EquivariantGraphLayer(C, 24, 20, max_step=1.0).double() for _ in range(2)]
    for layer in ls:  # larger coordinate steps than at init, so equivariance is really tested
        torch.nn.init.normal_(layer.coord_head.weight, std=0.5)
        torch.nn.init.normal_(layer.coord_head.bias, std=0.5)
    return ls


@pytest.mark.parametrize("radius", [None, 0.9])
def test_h_invariant_x_equivariant(cloud, layers, radius):
    h, x = run_layers(layers, cloud, radius=radius)
    assert h.shape == (2, 40, C) and x.shape == (2, 40, 3)
    assert (x - cloud).abs().max() > 1e-2  # coordinates really move
    fn = lambda pts: run_layers(layers, pts, radius=radius)  # noqa: E731
    assert assert_invariant(lambda pts: fn(pts)[0], cloud, translation_scale=10.0) <= 1e-9
    assert assert_equivariant(lambda pts: fn(pts)[1], cloud, kind="point", translation_scale=10.0) <= 1e-9


def test_padded_slots_are_ignored(cloud, layers):
    idx, mask = ball_query(cloud, 0.9, 6)
    assert (~mask).any()
    h = node_features(cloud)
    ref = layers[0](h, cloud, idx, mask)
    scrambled = torch.where(mask, idx, torch.randint_like(idx, 0, cloud.shape[1]))
    out = layers[0](h, cloud, scrambled, mask, mean_weights(mask, cloud.dtype))
    torch.testing.assert_close(out[0], ref[0])
    torch.testing.assert_close(out[1], ref[1])


def test_node_without_neighbours_keeps_its_position(layers):
    x = torch.tensor([[[0.0, 0, 0], [0.2, 0, 0], [0.0, 0.2, 0], [0.1, 0.1, 0.2], [8.0, 8, 8]]], dtype=torch.float64)
    idx, mask = ball_query(x, 0.5, 3)
    assert not mask[0, 4].any()
    h = torch.randn(1, 5, C, dtype=torch.float64)
    h2, x2 = layers[0](h, x, idx, mask)
    torch.testing.assert_close(x2[0, 4], x[0, 4])
    assert torch.isfinite(h2).all()


def test_masked_softmax():
    logits = torch.tensor([[[1.0, 2.0, 3.0], [5.0, -1.0, 0.0]]])
    mask = torch.tensor([[[True, False, True], [False, False, False]]])
    p = masked_softmax(logits, mask)
    torch.testing.assert_close(
        p[0, 0], torch.softmax(torch.tensor([1.0, 3.0]), 0)[[0, 0, 1]] * torch.tensor([1.0, 0, 1])
    )
    assert torch.equal(p[0, 1], torch.zeros(3))
    torch.testing.assert_close(masked_softmax(logits, None), torch.softmax(logits, -1))


@pytest.mark.parametrize("name", list(degenerate_clouds()))
@pytest.mark.parametrize("radius", [None, 0.5])
def test_degenerate_clouds_finite_forward_and_backward(name, radius):
    torch.manual_seed(0)
    layers = [EquivariantGraphLayer(C, 16, 16) for _ in range(2)]
    x = torch.tensor(degenerate_clouds()[name], dtype=torch.float32).unsqueeze(0).requires_grad_(True)
    h, y = run_layers(layers, x, k=5, radius=radius)
    assert torch.isfinite(h).all() and torch.isfinite(y).all()
    (h.square().sum() + y.square().sum()).backward()
    assert torch.isfinite(x.grad).all()
    for layer in layers:
        for p in layer.parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all()
