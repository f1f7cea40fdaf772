"""The network's fast paths compute the same function as the straightforward ones:
slot-major gathers and means, the candidate scan order of the neighbour search, the
unordered graph of the exported network, and the geometry reused by layer 0."""

import math

import numpy as np
import pytest
import torch

from model.network import EquiGSPR, NetworkConfig
from model.network.egnn_layer import EquivariantGraphLayer
from model.network.frames import neighbourhood_centre
from model.network.graph import (
    ball_query,
    build_graph,
    gather_neighbours,
    gather_slots,
    gather_slots_cf,
    knn_graph,
    masked_mean,
    mean_weights,
    scan_order,
    slot_centre_cf,
    slot_graph,
    slot_mean,
    slot_mean_cf,
    slot_sum,
)


@pytest.fixture
def cloud():
    return torch.from_numpy(np.random.default_rng(11).standard_normal((2, 50, 3)))


@pytest.mark.parametrize("n", [8, 50, 1024, 1000])
def test_scan_order_is_a_permutation(n):
    order = scan_order(n)
    assert torch.equal(order.sort().values, torch.arange(n))
    assert not torch.equal(order, torch.arange(n))


@pytest.mark.parametrize("radius", [None, 0.9])
def test_slot_gathers_and_means_match_the_node_layout(cloud, radius):
    idx, mask = knn_graph(cloud, 6) if radius is None else ball_query(cloud, radius, 6)
    valid = None if radius is None else mask
    g = slot_graph(idx, valid, cloud.dtype)
    k, m = 6, cloud.shape[0] * cloud.shape[1]
    feats = torch.randn(2, 50, 5, dtype=torch.float64)
    nb = gather_neighbours(feats, idx)  # (B, N, k, C)
    slots = gather_slots(feats.reshape(-1, 5), g).reshape(k, m, 5)
    torch.testing.assert_close(slots, nb.permute(2, 0, 1, 3).reshape(k, m, 5))
    ref = masked_mean(nb, mean_weights(valid, cloud.dtype)).reshape(m, 5)
    torch.testing.assert_close(slot_mean(slots, g, 5), ref)
    x_nb = gather_slots_cf(cloud.reshape(-1, 3).t(), g)  # 3 x (k, M)
    ref_nb = gather_neighbours(cloud, idx)  # (B, N, k, 3)
    for j in range(3):
        torch.testing.assert_close(x_nb[j], ref_nb[..., j].permute(2, 0, 1).reshape(k, m))
    centre = slot_centre_cf(tuple(cloud.reshape(-1, 3).unbind(1)), x_nb, g)
    ref_c = neighbourhood_centre(cloud, ref_nb, valid).reshape(m, 3)
    torch.testing.assert_close(torch.stack(centre, dim=-1), ref_c)
    mean_x = torch.stack(slot_mean_cf(x_nb, g), dim=-1)
    torch.testing.assert_close(mean_x, masked_mean(ref_nb, mean_weights(valid, cloud.dtype)).reshape(m, 3))
    torch.testing.assert_close(slot_sum(x_nb[0], k), x_nb[0].sum(0))


def _sets(idx, mask):
    return [
        sorted(i for i, ok in zip(row.tolist(), mrow.tolist()) if ok)
        for row, mrow in zip(idx.reshape(-1, idx.shape[-1]), mask.reshape(-1, mask.shape[-1]))
    ]


@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.parametrize("kind", ["knn", "ball"])
def test_unordered_export_graph_has_the_same_neighbour_sets(cloud, kind):
    ref_idx, ref_mask = build_graph(cloud, kind, 6, 0.9)
    traced = torch.jit.trace(lambda p: build_graph(p, kind, 6, 0.9, ordered=False), (cloud,))
    idx, mask = traced(cloud)
    assert _sets(idx, mask) == _sets(ref_idx, ref_mask)
    assert int(mask.sum()) == int(ref_mask.sum())
    assert not (idx == torch.arange(cloud.shape[1]).view(1, -1, 1)).any()  # self excluded


def test_layer_with_shared_graph_and_geometry_matches_plain_call(cloud):
    torch.manual_seed(0)
    layer = EquivariantGraphLayer(8, 12, 10).double()
    torch.nn.init.normal_(layer.coord_head.weight, std=0.5)
    idx, mask = ball_query(cloud, 0.9, 6)
    h = torch.randn(2, 50, 8, dtype=torch.float64)
    ref = layer(h, cloud, idx, mask)
    g = slot_graph(idx, mask, cloud.dtype, k=6)
    x_nb = gather_slots_cf(cloud.reshape(-1, 3).t(), g)
    geometry = (x_nb, slot_centre_cf(tuple(cloud.reshape(-1, 3).unbind(1)), x_nb, g))
    out = layer(h, cloud, idx, mask, graph=g, geometry=geometry)
    torch.testing.assert_close(out[0], ref[0])
    torch.testing.assert_close(out[1], ref[1])


@pytest.mark.parametrize("graph", ["knn", "ball"])
def test_network_does_not_depend_on_the_order_of_slots(graph):
    """The encoder builds its graph unordered; any order of a node's slots (and any valid
    index in a padded slot) gives the same outputs, in float64 to 1e-9."""
    torch.manual_seed(0)
    cfg = NetworkConfig(n_points=64, k=8, n_prime=16, rank=8, min_rank=4, graph=graph, radius=0.45, length_scale=0.15)
    net = EquiGSPR(cfg).double().eval()
    rng = np.random.default_rng(2)
    src = torch.from_numpy(rng.uniform(-1, 1, (1, 64, 3)))
    tgt = torch.from_numpy(rng.uniform(-1, 1, (1, 64, 3)))
    with torch.no_grad():
        ref = net(src, tgt)
        builder = net.encoder.graph

        def shuffled(points):
            idx, mask = build_graph(points, builder.kind, builder.k, builder.radius)
            perm = torch.argsort(torch.rand(idx.shape, generator=torch.Generator().manual_seed(5)), dim=-1)
            idx, mask = idx.gather(-1, perm), mask.gather(-1, perm)
            junk = torch.randint(0, points.shape[1], idx.shape, generator=torch.Generator().manual_seed(6))
            return torch.where(mask, idx, junk), mask

        builder.forward = shuffled
        out = net(src, tgt)
    for name in ("quaternion", "translation", "source_features", "target_features"):
        err = (getattr(out, name) - getattr(ref, name)).abs().max().item()
        assert err <= 1e-9, (name, err)
    assert math.isfinite(float(out.l_reg.sum()))
