"""An exactly SE(3)-equivariant pose head: robust weighted Procrustes on the network's
feature matches, unrolled into fixed-size tensor operations (exportable to ONNX).

The paper regresses the pose with an MLP (``decoder.PoseDecoder``), which has to learn
rotation from data. This head solves for it instead. With f_s, f_t the invariant
per-point features and x, y the (equivariant) input points:

1. Matches: S = f̂_s f̂_tᵀ (cosine); each source point i takes its best target j(i) =
   argmax_j S_ij with score s_i, plus 1 if the match is mutual. The ``candidates``
   highest-scoring matches (x_a, y_a) go on.
2. Spatial compatibility (a rigid motion keeps lengths; PointDSC, SC²-PCR):
   C_ab = max(0, 1 - (|x_a - x_b| - |y_a - y_b|)² / σ²), σ = ``inlier_factor`` x the
   source's sample spacing (mean nearest-neighbour distance, at least ``min_spacing``).
3. Hypotheses: the ``seeds`` matches of highest compatibility degree Σ_b C_ab; seed s
   weights every match by C_sa and solves weighted Procrustes (Horn's quaternion method).
4. Each hypothesis counts the matches it explains (residual |R x_a + t - y_a| < σ);
   the best one is refined by ``refine`` re-weighted Procrustes steps with truncated
   quadratic weights w_a = max(0, 1 - r_a² / σ²).

Horn's method needs the top eigenvector of a symmetric 4x4 matrix; ONNX has no
eigensolver, so it is the power method by repeated squaring of the shifted matrix
(N + c I, c >= its spectral radius, squared ``squarings`` times, normalised each time),
which converges for any non-degenerate rotation.

Equivariance: rotating and translating the source by g1 and the target by g2 moves
every residual consistently (the features are invariant, lengths unchanged), so the
pose becomes g2 T g1⁻¹ exactly, up to float rounding and ties.

Shapes: forward(source (B, N, 3), target (B, N, 3), f_s (B, N, C), f_t (B, N, C)) ->
quaternion (B, 4) unit (w, x, y, z) with w >= 0, translation (B, 3), same frames and
units as the points.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .rotations import canonical_quaternion, quaternion_to_matrix

__all__ = ["ProcrustesHead", "horn_quaternion", "weighted_procrustes"]


def _top_eigenvector(N: Tensor, squarings: int) -> Tensor:
    """Unit top eigenvector (..., 4) of symmetric (..., 4, 4) matrices."""
    c = torch.sqrt((N * N).sum(dim=(-2, -1), keepdim=True)) + 1e-12  # Frobenius >= spectral radius
    eye = torch.eye(4, dtype=N.dtype, device=N.device)
    P = (N + c * eye) / (2.0 * c)  # eigenvalues in [0, 1]
    for _ in range(squarings):
        P = P @ P
        P = P / (P.abs().amax(dim=(-2, -1), keepdim=True) + 1e-30)
    # every column is (top eigenvector) x (its component): take the longest
    norms = (P * P).sum(dim=-2)  # (..., 4)
    col = norms.argmax(dim=-1, keepdim=True)  # (..., 1)
    v = torch.gather(P, -1, col.unsqueeze(-2).expand(*P.shape[:-1], 1)).squeeze(-1)
    return F.normalize(v, dim=-1)


def horn_quaternion(Sxy: Tensor, squarings: int = 10) -> Tensor:
    """The rotation maximising Σ w (y - ȳ) · R (x - x̄), as a unit quaternion (..., 4) with
    w >= 0, from the cross-covariance Sxy = Σ w (x - x̄)(y - ȳ)ᵀ (..., 3, 3) (Horn 1987)."""
    s = Sxy
    xx, xy, xz = s[..., 0, 0], s[..., 0, 1], s[..., 0, 2]
    yx, yy, yz = s[..., 1, 0], s[..., 1, 1], s[..., 1, 2]
    zx, zy, zz = s[..., 2, 0], s[..., 2, 1], s[..., 2, 2]
    rows = [
        [xx + yy + zz, yz - zy, zx - xz, xy - yx],
        [yz - zy, xx - yy - zz, xy + yx, zx + xz],
        [zx - xz, xy + yx, -xx + yy - zz, yz + zy],
        [xy - yx, zx + xz, yz + zy, -xx - yy + zz],
    ]
    N = torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)
    return canonical_quaternion(_top_eigenvector(N, squarings))


def weighted_procrustes(x: Tensor, y: Tensor, w: Tensor, squarings: int = 10) -> tuple[Tensor, Tensor, Tensor]:
    """Weighted rigid fit y ~ R x + t for H hypotheses at once.

    Args:
        x, y: (B, M, 3) matched points. w: (B, H, M) non-negative weights.

    Returns:
        quaternion (B, H, 4), rotation (B, H, 3, 3), translation (B, H, 3). Zero total
        weight gives some rotation about the plain centroids (no NaN).
    """
    wn = w / (w.sum(dim=-1, keepdim=True) + 1e-12)  # (B, H, M)
    cx = torch.einsum("bhm,bmd->bhd", wn, x)
    cy = torch.einsum("bhm,bmd->bhd", wn, y)
    Sxy = torch.einsum("bhm,bmi,bmj->bhij", wn, x, y) - cx.unsqueeze(-1) * cy.unsqueeze(-2)
    q = horn_quaternion(Sxy, squarings)
    R = quaternion_to_matrix(q)
    t = cy - torch.einsum("bhij,bhj->bhi", R, cx)
    return q, R, t


def _residuals(R: Tensor, t: Tensor, x: Tensor, y: Tensor) -> Tensor:
    """|R x_a + t - y_a|² (B, H, M) for rotations (B, H, 3, 3), translations (B, H, 3)."""
    moved = torch.einsum("bhij,bmj->bhmi", R, x) + t.unsqueeze(-2)
    d = moved - y.unsqueeze(1)
    return (d * d).sum(-1)


def _sample_spacing(x: Tensor, floor: float, stride: int = 4) -> Tensor:
    """Mean nearest-neighbour distance (B,) of each cloud (B, N, 3), over every
    ``stride``-th point (an estimate at a quarter of the cost), coincident points skipped."""
    q = x[:, ::stride]  # (B, Q, 3)
    sq_q, sq = (q * q).sum(-1), (x * x).sum(-1)
    d2 = sq_q.unsqueeze(-1) + sq.unsqueeze(-2) - 2.0 * q @ x.transpose(-1, -2)  # (B, Q, N)
    self_hit = (torch.arange(q.shape[1], device=x.device) * stride).unsqueeze(-1) == torch.arange(
        x.shape[1], device=x.device
    )
    d2 = torch.where(self_hit, torch.finfo(x.dtype).max, d2)
    nn_d2 = d2.clamp_min(0.0).amin(dim=-1)  # (B, Q)
    valid = (nn_d2 > (1e-6 * floor) ** 2).to(x.dtype)
    mean = (torch.sqrt(nn_d2 + 1e-30) * valid).sum(-1) / valid.sum(-1).clamp_min(1.0)
    return mean.clamp_min(floor)


class ProcrustesHead(nn.Module):
    """Robust weighted Procrustes on feature matches (see module docstring). No weights.

    Args:
        candidates: M, matches kept for the solver.
        seeds: hypotheses (each a seed match and its compatible neighbourhood).
        inlier_factor: σ in units of the source's sample spacing.
        min_spacing: floor of the spacing in metres (the profile's voxel size).
        refine: re-weighted Procrustes steps after choosing the best hypothesis.
        squarings: power-method squarings of Horn's 4x4 matrix.

    Shapes: see the module docstring.
    """

    def __init__(
        self,
        candidates: int = 256,
        seeds: int = 32,
        inlier_factor: float = 1.5,
        min_spacing: float = 0.05,
        refine: int = 3,
        squarings: int = 10,
    ) -> None:
        super().__init__()
        if seeds > candidates:
            raise ValueError(f"seeds={seeds} must be <= candidates={candidates}")
        self.candidates, self.seeds = candidates, seeds
        self.inlier_factor, self.min_spacing = inlier_factor, min_spacing
        self.refine, self.squarings = refine, squarings

    def forward(self, source: Tensor, target: Tensor, f_s: Tensor, f_t: Tensor) -> tuple[Tensor, Tensor]:
        B, N, _ = source.shape
        M = min(self.candidates, N)
        H = min(self.seeds, M)
        fs, ft = F.normalize(f_s, dim=-1), F.normalize(f_t, dim=-1)
        score, j = torch.einsum("bnc,bmc->bnm", fs, ft).max(dim=-1)  # (B, N): best target of each source
        # the transposed product, not an argmax over columns: contiguous rows are much faster
        back = torch.einsum("bmc,bnc->bmn", ft, fs).argmax(dim=-1)  # (B, N): best source of each target
        mutual = (torch.gather(back, 1, j) == torch.arange(N, device=j.device)).to(score.dtype)
        _, a = torch.topk(score + mutual, M, dim=-1)  # (B, M) candidate source rows
        x = torch.gather(source, 1, a.unsqueeze(-1).expand(B, M, 3))
        y = torch.gather(target, 1, torch.gather(j, 1, a).unsqueeze(-1).expand(B, M, 3))
        sigma = self.inlier_factor * _sample_spacing(source, self.min_spacing)  # (B,)
        s2 = (sigma * sigma)[:, None, None]
        dx = torch.sqrt(((x.unsqueeze(2) - x.unsqueeze(1)) ** 2).sum(-1) + 1e-12)
        dy = torch.sqrt(((y.unsqueeze(2) - y.unsqueeze(1)) ** 2).sum(-1) + 1e-12)
        C = torch.relu(1.0 - (dx - dy) ** 2 / s2)  # (B, M, M)
        _, seed = torch.topk(C.sum(-1), H, dim=-1)  # (B, H)
        w = torch.gather(C, 1, seed.unsqueeze(-1).expand(B, H, M))  # (B, H, M)
        _, R, t = weighted_procrustes(x, y, w, self.squarings)
        inliers = (_residuals(R, t, x, y) < s2).to(x.dtype).sum(-1)  # (B, H)
        best = inliers.argmax(dim=-1)  # (B,)
        R = torch.gather(R, 1, best[:, None, None, None].expand(B, 1, 3, 3))
        t = torch.gather(t, 1, best[:, None, None].expand(B, 1, 3))
        q = None
        for _ in range(self.refine):
            w = torch.relu(1.0 - _residuals(R, t, x, y) / s2)  # (B, 1, M)
            q, R, t = weighted_procrustes(x, y, w, self.squarings)
        if q is None:
            from .rotations import matrix_to_quaternion

            q = canonical_quaternion(matrix_to_quaternion(R))
        return q[:, 0], t[:, 0]
