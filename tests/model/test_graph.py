import numpy as np
import pytest
import torch

from model.network.graph import (
    _nearest_others,
    ball_query,
    gather_neighbours,
    knn_graph,
    masked_mean,
    mean_weights,
    pairwise_sq_distances,
)


def brute_sq_dists(x: np.ndarray) -> np.ndarray:
    d = ((x[:, :, None, :] - x[:, None, :, :]) ** 2).sum(-1)
    n = x.shape[1]
    d[:, np.arange(n), np.arange(n)] = np.inf
    return d


@pytest.fixture
def cloud():
    g = np.random.default_rng(3)
    return torch.from_numpy(g.standard_normal((2, 60, 3)))


def test_pairwise_sq_distances(cloud):
    d = pairwise_sq_distances(cloud).numpy()
    ref = ((cloud[:, :, None] - cloud[:, None]) ** 2).sum(-1).numpy()
    np.testing.assert_allclose(d, ref, atol=1e-12)


def test_knn_matches_brute_force(cloud):
    k = 7
    idx, mask = knn_graph(cloud, k)
    assert idx.shape == (2, 60, k) and idx.dtype == torch.long and mask.dtype == torch.bool
    assert bool(mask.all())
    ref = brute_sq_dists(cloud.numpy())
    ref_idx = np.argsort(ref, axis=-1)[..., :k]
    np.testing.assert_array_equal(idx.numpy(), ref_idx)  # no ties in random data
    assert not (idx == torch.arange(60).view(1, -1, 1)).any()  # self excluded


def test_ball_query_matches_brute_force(cloud):
    k, radius = 6, 0.9
    idx, mask = ball_query(cloud, radius, k)
    ref = brute_sq_dists(cloud.numpy())
    order = np.argsort(ref, axis=-1)
    for b in range(2):
        for i in range(60):
            inside = [j for j in order[b, i] if ref[b, i, j] <= radius**2][:k]
            n_valid = int(mask[b, i].sum())
            assert n_valid == len(inside)
            assert mask[b, i, :n_valid].all() and not mask[b, i, n_valid:].any()  # valid first
            np.testing.assert_array_equal(idx[b, i, :n_valid].numpy(), inside)
            # padded slots point at the nearest neighbour (a valid index)
            assert (idx[b, i, n_valid:] == order[b, i, 0]).all()
    counts = mask.sum(-1)
    assert counts.min() < k and counts.max() == k  # both padded and full rows exercised


def test_ball_query_isolated_node():
    x = torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.0, 0.1, 0], [10.0, 0, 0]]])
    idx, mask = ball_query(x, 0.5, 3)
    assert not mask[0, 4].any()  # no point within 0.5 m of the far point
    assert (idx[0, 4] == 2).all()  # padded with its nearest neighbour
    assert mask[0, 0].all()


def test_duplicates_are_deterministic_and_exclude_self():
    g = np.random.default_rng(5)
    base = g.standard_normal((20, 3))
    x = torch.from_numpy(np.repeat(base, 3, axis=0)[None]).float()  # every point three times
    idx1, _ = knn_graph(x, 8)
    idx2, _ = knn_graph(x.clone(), 8)
    assert torch.equal(idx1, idx2)
    assert not (idx1 == torch.arange(60).view(1, -1, 1)).any()
    # the selected distances are the brute-force ones (which duplicate is taken is free)
    d_sel = ((gather_neighbours(x, idx1) - x.unsqueeze(2)) ** 2).sum(-1).sort(-1).values.numpy()
    ref = np.sort(brute_sq_dists(x.double().numpy()), axis=-1)[..., :8]
    np.testing.assert_allclose(d_sel, ref, atol=1e-5)
    assert (d_sel[..., :2] < 1e-10).all()  # both copies of itself come first
    bidx, bmask = ball_query(x, 0.3, 8)
    assert bool(bmask[..., :2].all())


def test_all_identical_points():
    x = torch.zeros(1, 10, 3)
    idx, mask = knn_graph(x, 4)
    assert not (idx == torch.arange(10).view(1, -1, 1)).any()
    idx, mask = ball_query(x, 0.1, 4)
    assert bool(mask.all())


def test_gather_neighbours_with_batch_offsets():
    t = torch.arange(2 * 5 * 2, dtype=torch.float64).reshape(2, 5, 2)
    idx = torch.tensor([[[1, 2], [0, 0], [4, 3], [2, 2], [1, 0]], [[4, 4], [3, 2], [0, 1], [1, 1], [2, 3]]])
    out = gather_neighbours(t, idx)
    assert out.shape == (2, 5, 2, 2)
    for b in range(2):
        for i in range(5):
            for j in range(2):
                assert torch.equal(out[b, i, j], t[b, idx[b, i, j]])


def test_masked_mean_semantics():
    v = torch.arange(12, dtype=torch.float64).reshape(1, 2, 3, 2)
    mask = torch.tensor([[[True, False, True], [False, False, False]]])
    m = masked_mean(v, mean_weights(mask, v.dtype))
    np.testing.assert_allclose(m[0, 0].numpy(), (v[0, 0, 0] + v[0, 0, 2]).numpy() / 2)
    assert torch.equal(m[0, 1], torch.zeros(2, dtype=torch.float64))  # no valid slot -> 0
    np.testing.assert_allclose(masked_mean(v, None).numpy(), v.mean(2).numpy())


def test_k_must_be_smaller_than_n():
    with pytest.raises(ValueError):
        knn_graph(torch.zeros(1, 4, 3), 4)


@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.parametrize("duplicates", [False, True])
def test_export_path_matches_eager(duplicates):
    """Tracing/export uses TopK k+1 and drops self; eager masks the diagonal: same graph."""
    g = np.random.default_rng(8)
    base = g.standard_normal((1, 40, 3))
    x = torch.from_numpy(np.repeat(base, 2, axis=1) if duplicates else base)
    traced = torch.jit.trace(lambda p: knn_graph(p, 6)[0], (x,))
    traced_ball = torch.jit.trace(lambda p: ball_query(p, 0.8, 6), (x,))
    eager, traced_idx = knn_graph(x, 6)[0], traced(x)
    assert not (traced_idx == torch.arange(x.shape[1]).view(1, -1, 1)).any()
    d = lambda i: ((gather_neighbours(x, i) - x.unsqueeze(2)) ** 2).sum(-1)  # noqa: E731
    torch.testing.assert_close(d(traced_idx), d(eager))  # same distances (ties: either copy)
    if not duplicates:
        assert torch.equal(traced_idx, eager)
    bi, bm = traced_ball(x)
    ei, em = ball_query(x, 0.8, 6)
    assert torch.equal(bm, em)
    torch.testing.assert_close(d(bi), d(ei))


@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.parametrize("n", [63, 100])  # 63: a multiple of k + 1 (no dummy candidates)
@pytest.mark.parametrize("ordered", [True, False])
def test_export_knn_row_ceiling_keeps_the_exact_neighbours(n, ordered):
    """The exported kNN clips each row's distances just above a bound from k + 1 group
    minima before its TopK. Dense clusters with far outliers (bounds from very different
    scales in one cloud) must still give exactly the eager neighbours and distances."""
    g = np.random.default_rng(5)
    clouds = []
    for _ in range(2):  # a batch of two different clouds
        centres = g.uniform(-50.0, 50.0, (4, 3))
        c = centres[g.integers(0, 4, n)] + g.normal(scale=0.05, size=(n, 3))
        c[: n // 10] = g.uniform(-500.0, 500.0, (n // 10, 3))  # isolated outliers
        clouds.append(c)
    x = torch.from_numpy(np.stack(clouds))
    k = 6
    traced = torch.jit.trace(lambda p: _nearest_others(p, k, ordered), (x,))
    ti, td = traced(x)
    ei, ed = _nearest_others(x, k)
    assert int(ti.min()) >= 0 and int(ti.max()) < n
    assert not (ti == torch.arange(n).view(1, -1, 1)).any()
    true = ((gather_neighbours(x, ti) - x.unsqueeze(2)) ** 2).sum(-1)
    ref = ((gather_neighbours(x, ei) - x.unsqueeze(2)) ** 2).sum(-1)
    torch.testing.assert_close(torch.sort(true, -1).values, torch.sort(ref, -1).values)
    assert torch.equal(torch.sort(ti, -1).values, torch.sort(ei, -1).values)  # no ties here
    if ordered:
        assert bool((true[..., 1:] >= true[..., :-1] - 1e-9).all())


@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_export_knn_dummy_candidates_are_never_selected(dtype):
    """The dummies that pad the columns sit at the dtype's largest finite distance: even
    with neighbours 1e15 - 1e18 away (squared distances beyond any fixed sentinel such
    as 1e30), only real points are chosen (review finding: a 1e30 sentinel was chosen)."""
    g = np.random.default_rng(3)
    n, k = 20, 16  # 20 % 17 = 3: 14 dummy candidates, the last group mostly dummies
    for scale in (1e15, 1e18):
        x = torch.from_numpy(g.uniform(-1.0, 1.0, (1, n, 3)) * scale).to(dtype)
        ti, _ = torch.jit.trace(lambda p: _nearest_others(p, k, False), (x,))(x)
        ei, _ = _nearest_others(x, k)
        for i in range(n):  # k = n - 4: every other point but 3; a wrong pick shows up
            assert i not in ti[0, i].tolist()
            assert len(set(ti[0, i].tolist())) == k
        d = lambda idx: torch.sort(((gather_neighbours(x, idx) - x.unsqueeze(2)) ** 2).sum(-1), -1).values  # noqa: E731
        torch.testing.assert_close(d(ti), d(ei))


@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")
def test_graph_arguments_are_checked_while_tracing_too():
    """k >= N and a non-positive radius fail loudly, in eager and in an export alike."""
    x = torch.randn(1, 10, 3)
    for fn in (lambda p: knn_graph(p, 10), lambda p: ball_query(p, 0.5, 12, ordered=False)):
        with pytest.raises(ValueError, match="need more than"):
            fn(x)
        with pytest.raises(ValueError, match="need more than"):
            torch.jit.trace(fn, (x,))
    for radius in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="radius"):
            ball_query(x, radius, 4, ordered=False)
        with pytest.raises(ValueError, match="radius"):
            torch.jit.trace(lambda p: ball_query(p, radius, 4, ordered=False), (x,))


@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_unordered_export_ball_query_keeps_every_neighbour_in_the_ball():
    """The exported unordered ball query clips distances at a ceiling above radius^2
    before its TopK: the neighbours inside the ball must be exactly the eager ones, and
    the padding must still be valid indices of points outside the ball."""
    g = np.random.default_rng(11)
    x = torch.from_numpy(g.uniform(-1.0, 1.0, (2, 300, 3)))  # 0 to ~16 neighbours within 0.25
    radius, k = 0.25, 8
    traced = torch.jit.trace(lambda p: ball_query(p, radius, k, ordered=False), (x,))
    ti, tm = traced(x)
    ei, em = ball_query(x, radius, k, ordered=False)
    counts = em.sum(-1)
    assert counts.min() == 0 and counts.max() == k  # isolated, partly filled and full rows
    assert torch.equal(tm.sum(-1), counts)
    dist2 = ((gather_neighbours(x, ti) - x.unsqueeze(2)) ** 2).sum(-1)
    assert bool((dist2[tm] <= radius**2).all()) and bool((dist2[~tm] > radius**2).all())
    assert int(ti.min()) >= 0 and int(ti.max()) < x.shape[1]
    self_idx = torch.arange(x.shape[1]).view(1, -1, 1)
    assert not (ti == self_idx).any()
    for b in range(x.shape[0]):
        for i in range(x.shape[1]):
            if counts[b, i] < k:  # every point of the ball fits: the same set as eager
                assert set(ti[b, i][tm[b, i]].tolist()) == set(ei[b, i][em[b, i]].tolist())
            else:  # full rows: the k nearest of the ball, the same distances
                got = torch.sort(dist2[b, i][tm[b, i]]).values
                ref = torch.sort(((x[b, ei[b, i]] - x[b, i]) ** 2).sum(-1)).values
                torch.testing.assert_close(got, ref)
