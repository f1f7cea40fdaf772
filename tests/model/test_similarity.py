import io
import math

import numpy as np
import pytest
import torch

from model.network.lrft import LowRankFeatureTransform
from model.network.similarity import (
    SimilarityMatcher,
    rank_regulariser,
    row_softmax,
    similarity_matrix,
    submatrix_check,
    window_determinants,
)

# --- LRFT ---------------------------------------------------------------------------


def test_lrft_shapes_and_nonzero_unit_scale_init():
    torch.manual_seed(0)
    lrft = LowRankFeatureTransform(1024, 35, 128)
    assert lrft.A.shape == (1024, 35) and lrft.B.shape == (35, 128)
    assert lrft.B.abs().min() > 0 and lrft.B.std() > 0.05  # B does not start at zero
    H = torch.randn(3, 1024, 35) + 0.5
    out = lrft(H)
    assert out.shape == (3, 128, 35)
    ratio = float(out.detach().pow(2).mean().sqrt() / H.pow(2).mean().sqrt())
    assert 0.5 < ratio < 2.0  # unit-scale outputs
    # output rows are distinct (not rank one, as a constant B would give)
    assert torch.linalg.matrix_rank(out[0]) == 35
    out.sum().backward()
    assert lrft.A.grad.abs().max() > 0 and lrft.B.grad.abs().max() > 0


def test_lrft_equals_explicit_product():
    torch.manual_seed(1)
    lrft = LowRankFeatureTransform(64, 8, 16).double()
    H = torch.randn(2, 64, 5, dtype=torch.float64)
    torch.testing.assert_close(lrft(H), (lrft.A @ lrft.B).T @ H)
    with pytest.raises(ValueError):
        lrft(torch.randn(2, 63, 5, dtype=torch.float64))


# --- similarity and regulariser -----------------------------------------------------


def test_similarity_is_cosine_and_rows_sum_to_one():
    torch.manual_seed(0)
    hs, ht = torch.randn(2, 16, 5), torch.randn(2, 16, 5)
    s = similarity_matrix(hs, ht)
    ref = torch.nn.functional.normalize(hs, dim=-1) @ torch.nn.functional.normalize(ht, dim=-1).transpose(1, 2)
    torch.testing.assert_close(s, ref)
    s_hat = row_softmax(s, 0.1)
    torch.testing.assert_close(s_hat.sum(-1), torch.ones(2, 16))


def test_regulariser_values_on_hand_made_matrices():
    n, r = 128, 35
    one_hot_r = torch.zeros(1, n, n)
    one_hot_r[0, torch.arange(r), torch.randperm(n)[:r]] = 1.0  # r distinct one-hot rows, rest zero
    assert rank_regulariser(one_hot_r, r).item() == pytest.approx(0.0, abs=1e-5)
    perm = torch.eye(n)[torch.randperm(n)].unsqueeze(0)  # all rows one-hot
    assert rank_regulariser(perm, r).item() == pytest.approx(math.sqrt(n) - math.sqrt(r), abs=1e-5)
    uniform = torch.full((1, n, n), 1.0 / n)  # most diffuse row-stochastic matrix
    assert rank_regulariser(uniform, r).item() == pytest.approx(math.sqrt(r) - 1.0, abs=1e-5)
    # the paper's target |sqrt(trace) - r| could never be below r - sqrt(n) > 23 here
    assert math.sqrt(n) < r


def test_regulariser_minimum_is_reachable_by_a_row_stochastic_matrix():
    """||S||_F^2 = 35 with every row a softmax row: mix a one-hot and a uniform row."""
    n, r = 128, 35
    # sum_j p_j^2 = r / n per row with p = lam e + (1 - lam) / n: lam^2 (1 - 1/n) + 1/n = r/n
    lam = math.sqrt((r / n - 1 / n) / (1 - 1 / n))
    row = torch.full((n,), (1 - lam) / n)
    row[0] += lam
    s_hat = row.expand(1, n, n).clone()
    torch.testing.assert_close(s_hat.sum(-1), torch.ones(1, n))
    assert rank_regulariser(s_hat, r).item() == pytest.approx(0.0, abs=1e-5)
    # and gradient descent on softmax logits gets there from a random start
    torch.manual_seed(0)
    logits = torch.randn(1, n, n, requires_grad=True)
    opt = torch.optim.Adam([logits], lr=0.05)
    for _ in range(200):
        loss = rank_regulariser(torch.softmax(logits, -1), r).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert rank_regulariser(torch.softmax(logits, -1), r).item() < 0.05


# --- submatrix determinant check ----------------------------------------------------


def soft(m, temperature=0.05):
    """Row softmax of a 0/1 pattern: sharp, but never exactly zero (as in the network)."""
    return torch.softmax(m / temperature, dim=-1)


def test_locally_consistent_permutation_passes():
    n = 32
    for pattern in (torch.eye(n), torch.eye(n).flip(1)):  # identity and reversed order
        absdet, border = window_determinants(soft(pattern).unsqueeze(0))
        assert (absdet > 0.99).all()
        mask, _ = submatrix_check(soft(pattern).unsqueeze(0), 1e-3, 16)
        assert mask.all()
    _, border = window_determinants(soft(torch.eye(n)).unsqueeze(0))
    expected = torch.zeros(n, dtype=torch.bool)
    expected[:3] = expected[-3:] = True  # 5 x 5 windows within 3 of the border
    assert torch.equal(border[0], expected)


def test_rank_deficient_rows_are_masked():
    n = 32
    pattern = torch.eye(n)
    pattern[16:] = 0
    pattern[16:, 5] = 1.0  # rows 16..31 all match column 5: ambiguous, rank one
    s_hat = soft(pattern).unsqueeze(0)
    absdet, _ = window_determinants(s_hat)
    mask, _ = submatrix_check(s_hat, 1e-3, 4)
    assert mask[0, :12].all()  # windows inside the consistent block pass
    assert not mask[0, 16:].any()  # the ambiguous rows are zeroed
    assert (absdet[0, 16:] < 1e-6).all()
    assert (absdet <= 1 + 1e-6).all()


def test_unrelated_matches_fail_the_check():
    """A random permutation: every row is one-hot, but neighbouring rows match far-away
    columns, so no window holds a consistent block."""
    n = 64
    torch.manual_seed(0)
    s_hat = soft(torch.eye(n)[torch.randperm(n)]).unsqueeze(0)
    absdet, _ = window_determinants(s_hat)
    assert (absdet < 1e-3).float().mean() > 0.9


def test_min_rank_fallback_keeps_all_rows():
    n = 32
    pattern = torch.zeros(n, n)
    pattern[:, 7] = 1.0  # every row matches the same column: nothing passes
    mask, absdet = submatrix_check(soft(pattern).unsqueeze(0), 1e-3, 16)
    assert (absdet < 1e-3).all()
    assert mask.all()  # fewer than min_rank rows passed: keep all (supplement)


def test_matcher_zeroes_failed_rows_and_reports_reg():
    torch.manual_seed(0)
    matcher = SimilarityMatcher(temperature=0.05, rank=8, det_threshold=1e-3, min_rank=4)
    hs = torch.randn(2, 16, 6)
    out = matcher(hs, hs + 0.01 * torch.randn_like(hs))
    assert out.s_hat.shape == (2, 16, 16) and out.row_mask.shape == (2, 16) and out.l_reg.shape == (2,)
    torch.testing.assert_close(out.s_checked, out.s_hat * out.row_mask.unsqueeze(-1))
    torch.testing.assert_close(out.l_reg, rank_regulariser(out.s_checked, 8))


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_check_exports_to_onnx_with_det():
    ort = pytest.importorskip("onnxruntime")

    class Check(torch.nn.Module):
        def forward(self, s_hat):
            absdet, _ = window_determinants(s_hat)
            mask, _ = submatrix_check(s_hat, 1e-3, 4)
            return absdet, mask

    torch.manual_seed(0)
    s_hat = soft(torch.eye(16) + 0.3 * torch.rand(16, 16)).unsqueeze(0).repeat(2, 1, 1)
    s_hat[1] = soft(torch.rand(16, 16))
    f = io.BytesIO()
    torch.onnx.export(
        Check(),
        (s_hat,),
        f,
        opset_version=17,
        dynamo=False,
        input_names=["s_hat"],
        output_names=["absdet", "mask"],
        dynamic_axes={"s_hat": {0: "batch"}},
    )
    assert b"Det" in f.getvalue()
    sess = ort.InferenceSession(f.getvalue(), providers=["CPUExecutionProvider"])
    absdet, mask = sess.run(None, {"s_hat": s_hat.numpy()})
    ref_det, ref_mask = Check()(s_hat)
    np.testing.assert_allclose(absdet, ref_det.numpy(), atol=1e-6, rtol=1e-4)
    np.testing.assert_array_equal(mask, ref_mask.numpy())
