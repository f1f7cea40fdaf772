"""Similarity of the LRFT features, rank regulariser and submatrix determinant check
(paper eqs. 8-9 and the outlier check of section Similarity Calculation).

    h_hat_i = h_i / |h_i|                          (rows of H_hat_src, H_hat_tar)
    S_ij    = <h_hat_src_i, h_hat_tar_j>           (B, N', N'), cosines in [-1, 1]
    S_hat   = softmax_j(S_ij / temperature)        (row normalisation)
    L_reg   = | sqrt(trace(S_hat^T S_hat)) - sqrt(r) |

Decision (row normalisation): a softmax with a temperature. Reason: the paper only says
"normalised along each row"; cosines can be negative, so dividing by the row sum is
ill-defined, and a softmax gives the row-stochastic "assignment" the match rule needs,
with the temperature setting how peaked a confident row is.

Decision (regulariser target): sqrt(r) instead of r. Reason: trace(S_hat^T S_hat) =
||S_hat||_F^2 = sum_i |S_hat_i|^2, and a row-stochastic row has 1/N' <= |S_hat_i|^2 <= 1,
so sqrt(trace) lies in [1, sqrt(N')] = [1, 11.3] for N' = 128 and the paper's target 35
cannot be reached. ||S||_F^2 equals the rank for a matrix with r orthonormal rows (r
distinct one-hot rows, the rest zero), so the reachable reading of "rank close to r" is
||S_hat||_F = sqrt(r). The regulariser is applied to the checked matrix (rows that
failed the check zeroed), which is the matrix the decoder uses.

Decision (determinant check): for each row i, j = argmax_j S_hat_ij; the 7 x 7 window of
S_hat centred at (i, j), or the 5 x 5 one where (i, j) lies within 3 of the border
(i or j < 3 or > N' - 4), both clamped inside the matrix. Each window row is divided by
the L2 norm of the *full* row of S_hat, so |det| <= 1 (Hadamard's inequality), with
|det| = 1 exactly when the window rows hold all of their rows' mass and are
orthogonal: distinct, locally consistent matches. Rows with |det| < det_threshold are
zeroed; if fewer than min_rank rows pass, all rows are kept (the supplement's minimum
rank 16). Reason: dividing by the window row's own norm would blow up rows whose mass
lies outside the window (softmax tails of 1e-9) into arbitrary unit vectors, so a
matrix of unrelated matches could pass. The check uses the fixed-shape windows of both
sizes for every row and selects per row, so it exports with TopK-free Gathers, ArgMax
and Det. It is a hard mask: no gradient flows through it.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor, nn

__all__ = [
    "normalize_rows",
    "similarity_matrix",
    "row_softmax",
    "rank_regulariser",
    "window_determinants",
    "submatrix_check",
    "SimilarityOutput",
    "SimilarityMatcher",
]


def normalize_rows(h: Tensor, eps: float = 1e-12) -> Tensor:
    """Rows scaled to unit L2 norm (smoothly: h / sqrt(|h|^2 + eps)). (..., C) -> (..., C)."""
    return h * torch.rsqrt((h * h).sum(-1, keepdim=True) + eps)


def similarity_matrix(hs: Tensor, ht: Tensor, eps: float = 1e-12) -> Tensor:
    """Cosine similarity S (B, N', M') of row features hs (B, N', C), ht (B, M', C)."""
    return torch.matmul(normalize_rows(hs, eps), normalize_rows(ht, eps).transpose(-1, -2))


def row_softmax(s: Tensor, temperature: float) -> Tensor:
    """S_hat = softmax over each row of S / temperature."""
    return torch.softmax(s / temperature, dim=-1)


def rank_regulariser(s_hat: Tensor, rank: int, eps: float = 1e-12) -> Tensor:
    """L_reg = | ||S_hat||_F - sqrt(rank) | per batch element: (B, N', N') -> (B,).

    ||S_hat||_F^2 = trace(S_hat^T S_hat). Zero for r distinct one-hot rows (others zero).
    """
    fro = torch.sqrt((s_hat * s_hat).sum(dim=(-1, -2)) + eps)
    return (fro - math.sqrt(rank)).abs()


def _windows(s: Tensor, rows: Tensor, cols: Tensor, size: int) -> Tensor:
    """Windows s[b, r0+u, c0+v] for u, v < size, with r0, c0 (B, n) clamped start
    indices of row i's window. -> (B, n, size, size)."""
    n_rows, n_cols = s.shape[-2], s.shape[-1]
    ar = torch.arange(size, device=s.device)
    r = (rows.unsqueeze(-1) + ar).unsqueeze(-1)  # (B, n, size, 1)
    c = (cols.unsqueeze(-1) + ar).unsqueeze(-2)  # (B, n, 1, size)
    flat = (r * n_cols + c).flatten(1)  # (B, n*size*size)
    win = torch.gather(s.flatten(1), 1, flat)  # (B, n*size*size)
    return win.reshape(-1, n_rows, size, size)


def window_determinants(s_hat: Tensor, eps: float = 1e-24) -> tuple[Tensor, Tensor]:
    """|det| of each row's check window (see module docstring) and the border flags.

    Args:
        s_hat: (B, n, n) row-normalised similarity, n >= 7.

    Returns:
        absdet (B, n) in [0, 1]; border (B, n) bool (True where the 5 x 5 window is used).
    """
    n = s_hat.shape[-1]
    if not torch.jit.is_tracing() and (s_hat.shape[-2] != n or n < 7):
        raise ValueError(f"the determinant check needs a square matrix of size >= 7, got {tuple(s_hat.shape)}")
    s = s_hat.detach()
    j = s.argmax(dim=-1)  # (B, n)
    i = torch.arange(n, device=s.device).expand_as(j)  # (B, n)
    border = (i < 3) | (i > n - 4) | (j < 3) | (j > n - 4)
    row_norm = torch.sqrt((s * s).sum(-1) + eps)  # (B, n)
    dets = []
    for size in (7, 5):  # static loop over the two window sizes
        half = size // 2
        r0 = (i - half).clamp(0, n - size)
        c0 = (j - half).clamp(0, n - size)
        win = _windows(s, r0, c0, size)  # (B, n, size, size)
        rows = (r0.unsqueeze(-1) + torch.arange(size, device=s.device)).flatten(1)  # (B, n*size)
        rn = torch.gather(row_norm, 1, rows).reshape(-1, n, size, 1)  # (B, n, size, 1)
        win = win / rn
        dets.append(torch.linalg.det(win).abs())  # (B, n)
    absdet = torch.where(border, dets[1], dets[0])
    return absdet, border


def submatrix_check(s_hat: Tensor, det_threshold: float, min_rank: int) -> tuple[Tensor, Tensor]:
    """Row mask of the determinant check: (B, n, n) -> (mask (B, n) bool, absdet (B, n)).

    mask_i = |det_i| >= det_threshold, or all True where fewer than min_rank rows pass.
    """
    absdet, _ = window_determinants(s_hat)
    mask = absdet >= det_threshold
    too_few = mask.sum(-1, keepdim=True) < min_rank  # (B, 1)
    return mask | too_few, absdet


class SimilarityOutput(NamedTuple):
    s: Tensor  # (B, N', N') cosine similarity
    s_hat: Tensor  # (B, N', N') row softmax
    s_checked: Tensor  # (B, N', N') s_hat with rows failing the check zeroed
    row_mask: Tensor  # (B, N') bool, rows kept
    absdet: Tensor  # (B, N') window |det|
    l_reg: Tensor  # (B,) rank regulariser of s_checked


class SimilarityMatcher(nn.Module):
    """Similarity, row softmax, determinant check and rank regulariser.

    Args:
        temperature: softmax temperature of the row normalisation.
        rank: r, target rank of the regulariser.
        det_threshold: minimum window |det| of a kept row.
        min_rank: minimum number of kept rows (else all are kept).

    Shapes: forward(hs (B, N', C), ht (B, N', C)) -> SimilarityOutput.
    """

    def __init__(
        self, temperature: float = 0.05, rank: int = 35, det_threshold: float = 1e-3, min_rank: int = 16
    ) -> None:
        super().__init__()
        self.temperature = temperature
        self.rank = rank
        self.det_threshold = det_threshold
        self.min_rank = min_rank

    def forward(self, hs: Tensor, ht: Tensor) -> SimilarityOutput:
        s = similarity_matrix(hs, ht)  # (B, N', N')
        s_hat = row_softmax(s, self.temperature)  # (B, N', N')
        row_mask, absdet = submatrix_check(s_hat, self.det_threshold, self.min_rank)  # (B, N')
        s_checked = s_hat * row_mask.unsqueeze(-1).to(s_hat.dtype)
        l_reg = rank_regulariser(s_checked, self.rank)  # (B,)
        return SimilarityOutput(s, s_hat, s_checked, row_mask, absdet, l_reg)

    def extra_repr(self) -> str:
        return (
            f"temperature={self.temperature}, rank={self.rank}, "
            f"det_threshold={self.det_threshold}, min_rank={self.min_rank}"
        )
