"""Low-Rank Feature Transformation (paper eq. 7).

    H_hat = (A B)^T H,     A: N x r,  B: r x N',  H: (N, C)  ->  H_hat: (N', C)

LRFT mixes *points* (rows), not channels: each of the N' output rows is a learned
linear combination of the N input rows, through a rank-r bottleneck. It relies on the
input rows being in a fixed order (descending ray length, paper Method), so N is fixed.
Computed as B^T (A^T H): two MatMuls of r x N x C and N' x r x C; the N x N' product AB
is never formed.

Decision: A ~ N(0, 1/N) and B ~ N(0, 1/r) at initialisation.
Reason: with these variances each stage preserves the root-mean-square of its input
((A^T H)_jc has variance mean_n H_nc^2), so H_hat starts at the scale of H. The paper's
"standard deviation sqrt(r)" for A would scale the output by about sqrt(N r) ~ 190
(we read it as the usual 1/sqrt(fan-in) convention), and its "B close to zero"
(LoRA's zero init) cannot be used here: LoRA adds BA to a pretrained weight, whereas
here (AB)^T H is the only path, so B = 0 gives H_hat = 0, an undefined (all-equal)
similarity after row normalisation, and zero gradient for A. A constant B would give
N' identical rows (rank 1). A random, unit-scale B avoids both.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["LowRankFeatureTransform"]


class LowRankFeatureTransform(nn.Module):
    """H (B, N, C) -> (AB)^T H (B, N', C).

    Args:
        n_in: N, input rows (points), fixed.
        rank: r, inner rank (35 in the paper).
        n_out: N', output rows (128 in the paper).

    Shapes: forward(H (B, N, C)) -> (B, N', C); batch axis free, N must equal n_in.
    """

    def __init__(self, n_in: int = 1024, rank: int = 35, n_out: int = 128) -> None:
        super().__init__()
        self.n_in, self.rank, self.n_out = n_in, rank, n_out
        self.A = nn.Parameter(torch.empty(n_in, rank))
        self.B = nn.Parameter(torch.empty(rank, n_out))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.normal_(self.A, std=1.0 / math.sqrt(self.n_in))
        nn.init.normal_(self.B, std=1.0 / math.sqrt(self.rank))

    def forward(self, H: Tensor) -> Tensor:
        if H.shape[-2] != self.n_in:
            raise ValueError(f"LRFT expects {self.n_in} rows (points), got {H.shape[-2]}")
        low = torch.matmul(self.A.t(), H)  # (B, r, C)
        return torch.matmul(self.B.t(), low)  # (B, N', C)

    def extra_repr(self) -> str:
        return f"n_in={self.n_in}, rank={self.rank}, n_out={self.n_out}"
