import numpy as np
import pytest

from model.geometry.correspondence import batched_kabsch, consistent_pose, mutual_matches, weighted_kabsch
from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.transforms import random_transform, transform_points


def test_kabsch_exact(rng):
    T = random_transform(rng, 3.0)
    x = rng.normal(size=(50, 3))
    np.testing.assert_allclose(weighted_kabsch(x, transform_points(T, x)), T, atol=1e-10)


def test_kabsch_weights_ignore_outliers(rng):
    T = random_transform(rng, 3.0)
    x = rng.normal(size=(50, 3))
    y = transform_points(T, x)
    y[:10] += rng.normal(size=(10, 3)) * 5
    w = np.ones(50)
    w[:10] = 0
    np.testing.assert_allclose(weighted_kabsch(x, y, w), T, atol=1e-10)


def test_kabsch_never_reflects(rng):
    # a planar configuration admits a reflection with the same residual; we want det +1
    x = np.c_[rng.normal(size=(20, 2)), np.zeros(20)]
    T = batched_kabsch(x[None], x[None] * [1, 1, -1])[0]
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)


def test_mutual_matches_identity_features(rng):
    f = rng.normal(size=(100, 16))
    perm = rng.permutation(100)
    i, j, s = mutual_matches(f, f[perm])
    np.testing.assert_array_equal(perm[j], i)
    assert np.allclose(s, 1.0, atol=1e-5)


def test_mutual_matches_tops_up_when_few_are_mutual():
    # every source row prefers target 0: one mutual match only
    fs = np.tile([1.0, 0.0], (10, 1)) + np.linspace(0, 0.1, 10)[:, None] * [0, 1]
    ft = np.array([[1.0, 0.0], [0.0, 1.0]])
    i, j, _ = mutual_matches(fs, ft, min_matches=5)
    assert len(i) == 5 and len(np.unique(i)) == 5


_EXACT_PATH = ("duplicated rows and columns", "a NaN column and a tied column")


@pytest.mark.parametrize("case", ["random", "few mutual", "fewer target rows", "more target rows", *_EXACT_PATH])
def test_one_product_mutual_test_equals_two_argmaxes(rng, monkeypatch, case):
    """The one-product path (column maxima) gives exactly the two-argmax answer, and
    hands ties (padded clouds repeat points, hence features) and NaN to the exact path."""
    import model.geometry.correspondence as corr

    fs, ft = rng.normal(size=(1024, 32)), rng.normal(size=(1024, 32))
    if case == "duplicated rows and columns":
        fs[500:600], ft[700:800] = fs[400:500], ft[300:400]
    elif case == "few mutual":
        ft = ft * 0.05 + fs[:1]  # most rows prefer the same few columns
    elif case == "fewer target rows":
        ft = ft[:700]
    elif case == "more target rows":
        ft = rng.normal(size=(1900, 32))
    elif case == "a NaN column and a tied column":
        # the NaN column counts 0 column maxima, the tied one 2: a total of m all the same
        ft[7] = np.nan
        S = fs @ ft.T
        fs = np.concatenate([fs, fs[np.nanargmax(S[:, 0])][None]])
    calls = []
    real = corr._mutual_in_one_product
    monkeypatch.setattr(corr, "_mutual_in_one_product", lambda a, b: calls.append(r := real(a, b)) or r)
    with np.errstate(invalid="ignore"):
        fast = mutual_matches(fs, ft)
    assert len(calls) == 1 and (calls[0] is None) == (case in _EXACT_PATH)
    monkeypatch.setattr(corr, "_ONE_PRODUCT_ELEMS", 0)
    with np.errstate(invalid="ignore"):
        exact = mutual_matches(fs, ft)
    assert len(calls) == 1  # not asked again
    for got, want in zip(fast, exact):
        np.testing.assert_array_equal(got, want)


def test_mutual_matches_of_empty_clouds_are_empty():
    i, j, s = mutual_matches(np.zeros((0, 8)), np.zeros((0, 8)))
    assert len(i) == len(j) == len(s) == 0


@pytest.mark.parametrize("inlier_share", [0.5, 0.2, 0.1])
def test_consistent_pose_with_outliers(rng, inlier_share):
    T = random_transform(rng, 5.0)
    K = 400
    x = rng.uniform(-5, 5, size=(K, 3))
    y = transform_points(T, x) + rng.normal(scale=0.02, size=(K, 3))
    n_out = int(K * (1 - inlier_share))
    y[:n_out] = rng.uniform(-5, 5, size=(n_out, 3))  # wrong matches
    est = consistent_pose(x, y, inlier_threshold=0.1)
    assert rotation_error_deg(est.T, T) < 0.5
    assert translation_error_m(est.T, T) < 0.05
    assert est.inliers[n_out:].mean() > 0.9 and est.inliers[:n_out].mean() < 0.05


def test_consistent_pose_degenerate_inputs():
    est = consistent_pose(np.zeros((2, 3)), np.zeros((2, 3)), 0.1)
    assert np.allclose(est.T, np.eye(4)) and est.n_correspondences == 2
    # all points identical: finite, no crash
    est = consistent_pose(np.ones((10, 3)), np.ones((10, 3)) * 2, 0.1)
    assert np.all(np.isfinite(est.T))
