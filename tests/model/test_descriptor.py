import math

import numpy as np
import pytest
import torch

from model.network.descriptor import (
    PointNetDescriptor,
    SuppliedDescriptor,
    edge_invariants,
    point_invariants,
)
from model.network.frames import neighbourhood_centre
from model.network.graph import ball_query, gather_neighbours, knn_graph
from tests.model.equivariance import assert_invariant
from tests.model.test_frames import degenerate_clouds


def describe(desc, x, k=8, radius=None):
    if radius is None:
        idx, _ = knn_graph(x, k)
        return desc(x, idx, None)
    idx, mask = ball_query(x, radius, k)
    return desc(x, idx, mask)


@pytest.fixture
def cloud():
    return torch.from_numpy(np.random.default_rng(11).standard_normal((2, 48, 3)))


@pytest.mark.parametrize("radius", [None, 0.9])
def test_descriptor_is_se3_invariant_and_permutation_equivariant(cloud, radius):
    torch.manual_seed(0)
    desc = PointNetDescriptor(out_dim=32, hidden=32, layers=2).double()
    out = describe(desc, cloud, radius=radius)
    assert out.shape == (2, 48, 32)
    assert out.std() > 1e-3  # not trivially constant
    err = assert_invariant(lambda x: describe(desc, x, radius=radius), cloud, translation_scale=10.0)
    assert err < 1e-9


def test_raw_offsets_would_not_be_invariant(cloud):
    """Guards the decision: eq. 1 with the raw x_k - x_i changes under rotation."""
    idx, _ = knn_graph(cloud, 8)
    rel_raw = gather_neighbours(cloud, idx) - cloud.unsqueeze(2)
    R = torch.from_numpy(np.random.default_rng(0).standard_normal((3, 3)))
    R, _ = torch.linalg.qr(R)
    assert (rel_raw @ R.T - rel_raw).abs().max() > 0.1


def test_point_invariants_on_hand_made_patches():
    # a line: anisotropy 1, sphericity 0; a square in a plane: 1/sqrt(2), 0; a cube: 1/sqrt(3), 1
    line = torch.tensor([[[float(i), 0.0, 0.0] for i in range(-3, 4)]], dtype=torch.float64)
    sq = torch.tensor(
        [[[x, y, 0.0] for x in (-1.0, 1.0) for y in (-1.0, 1.0)] + [[0.0, 0.0, 0.0]]], dtype=torch.float64
    )
    cube = torch.tensor(
        [[[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)] + [[0.0, 0.0, 0.0]]],
        dtype=torch.float64,
    )
    for pts, aniso, spher in ((line, 1.0, 0.0), (sq, 1 / math.sqrt(2), 0.0), (cube, 1 / math.sqrt(3), 1.0)):
        n = pts.shape[1]
        centre_idx = n // 2 if pts is line else n - 1  # the middle point sees all others
        idx = torch.tensor([[j for j in range(n) if j != centre_idx]]).unsqueeze(0)  # (1, 1, n-1)
        x = pts[:, centre_idx : centre_idx + 1]
        p_nb = gather_neighbours(pts, idx)
        centre = neighbourhood_centre(x, p_nb, None)
        f = point_invariants(x, p_nb, centre, None, 1e-12)[0, 0]
        assert f[0] == pytest.approx(1.0)  # all slots valid
        assert f[1] == pytest.approx(0.0, abs=1e-5)  # symmetric patch: centre at the point
        assert f[4] == pytest.approx(aniso, rel=1e-6)
        assert f[5] == pytest.approx(spher, abs=1e-6)


def test_edge_invariants_are_distance_projection_and_axis_distance():
    x = torch.tensor([[[0.0, 0.0, 0.0]]], dtype=torch.float64)
    nb = torch.tensor([[[[2.0, 0.0, 0.0], [0.0, 3.0, 0.0]]]], dtype=torch.float64)
    centre = torch.tensor([[[1.0, 0.0, 0.0]]], dtype=torch.float64)  # axis u = +x
    e = edge_invariants(x, nb, centre, 1e-12)[0, 0]
    torch.testing.assert_close(
        e, torch.tensor([[2.0, 2.0, 0.0], [3.0, 0.0, 3.0]], dtype=torch.float64), atol=1e-5, rtol=0
    )


def test_length_scale_makes_descriptor_scale_free(cloud):
    """Indoor and outdoor scans differ in scale: the network divides by length_scale, so a
    cloud 6x larger with a 6x larger length scale gives the same descriptor."""
    torch.manual_seed(0)
    desc = PointNetDescriptor().double()
    a = describe(desc, cloud / 0.1)  # indoor: length_scale 0.1 m
    b = describe(desc, (6.0 * cloud) / 0.6)  # outdoor: 6x the scale, length_scale 0.6 m
    torch.testing.assert_close(a, b)


def test_masked_neighbours_are_ignored(cloud):
    torch.manual_seed(0)
    desc = PointNetDescriptor().double()
    idx, mask = ball_query(cloud, 0.9, 8)
    ref = desc(cloud, idx, mask)
    scrambled = torch.where(mask, idx, torch.randint_like(idx, 0, cloud.shape[1]))
    torch.testing.assert_close(desc(cloud, scrambled, mask), ref)


def test_node_without_neighbours_is_finite():
    x = torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [0.0, 0.1, 0], [0.1, 0.1, 0.05], [9.0, 9, 9]]])
    idx, mask = ball_query(x, 0.5, 3)
    assert not mask[0, 4].any()
    out = PointNetDescriptor()(x, idx, mask)
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("name", list(degenerate_clouds()))
def test_degenerate_clouds_finite_forward_and_backward(name):
    torch.manual_seed(0)
    desc = PointNetDescriptor()
    x = torch.tensor(degenerate_clouds()[name], dtype=torch.float32).unsqueeze(0).requires_grad_(True)
    for radius in (None, 0.5):
        out = describe(desc, x, k=5, radius=radius)
        assert torch.isfinite(out).all()
        out.square().sum().backward()
        assert torch.isfinite(x.grad).all()
        assert all(torch.isfinite(p.grad).all() for p in desc.parameters() if p.grad is not None)


def test_supplied_descriptor_interface():
    torch.manual_seed(0)
    desc = SuppliedDescriptor(33, 32)
    x = torch.randn(2, 20, 3)
    idx, _ = knn_graph(x, 4)
    fpfh = torch.rand(2, 20, 33) * 100
    out = desc(x, idx, None, supplied=fpfh)
    assert out.shape == (2, 20, 32)
    # layer norm: the descriptor's overall scale does not matter
    torch.testing.assert_close(desc(x, idx, None, supplied=fpfh / 100), out, atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError):
        desc(x, idx, None)
    with pytest.raises(ValueError):
        desc(x, idx, None, supplied=fpfh[:, :10])
