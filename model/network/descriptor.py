"""Per-point descriptors (paper eq. 1), SE(3)-invariant, and supplied descriptors.

Both descriptors share one interface (:class:`PointDescriptor`)::

    forward(points (B, N, 3), idx (B, N, k), mask (B, N, k) | None, supplied=None) -> (B, N, C)

``points`` are in units of ``NetworkConfig.length_scale`` (the network divides by it
once), so that the same weights see numbers of order one for indoor (5 cm voxels) and
outdoor (30 cm voxels) scans.

:class:`PointNetDescriptor` implements eq. 1 with l_1 layers,

    h_i^{l+1} = mean_{k in N(i)} f_h(h_k^l, rel_ik),      f_h = Linear -> SiLU -> Linear,

the mean over the *valid* neighbours only.

Decision: rel_ik is not the raw x_k - x_i of eq. 1 but three rotation-invariant
quantities of it: the distance r_ik = |x_k - x_i|, the signed projection
p_ik = (x_k - x_i) . u_i onto the node's axis u_i = normalize(m_i - x_i) (m_i the
neighbourhood mean), and the distance from that axis |(x_k - x_i) x u_i|.
Reason: x_k - x_i rotates with the scan, so a descriptor built on it is not rotation
invariant and would spoil the invariance of the whole encoder. The axis u_i needs no
eigendecomposition (ONNX has no eigh) and no sign disambiguation (it points from the
point to the centre of its patch). When the patch is symmetric (m_i = x_i) the smooth
normalisation shrinks u_i to 0, so p -> 0 and the axis distance -> r continuously.

Decision: h^0 (the paper leaves it open) are six per-point invariants of the
neighbourhood, eigen-free: the share of valid slots, |m_i - x_i|, sqrt(tr C_i), the mean
neighbour distance, the anisotropy ||C_i||_F / tr C_i (1 for a line, 1/sqrt(2) for a
disc, 1/sqrt(3) for a ball) and the sphericity 27 det C_i / (tr C_i)^3 (0 for a plane,
1 for an isotropic blob), C_i the covariance of the patch about m_i.
Reason: lengths are in length_scale units and the two shape ratios are scale-free, so the
inputs stay O(1) for indoor and outdoor scales; trace, Frobenius norm and determinant
are polynomials of the entries (traceable), unlike eigenvalues.

Decision: the second Linear of f_h is applied after the mean (mean_k W z_k + b =
W mean_k z_k + b). Reason: identical result, one node-level MatMul instead of an
edge-level one. A node with no valid neighbour (ball query) gets f_h's output bias.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .frames import dot_cf, neighbourhood_centre_cf, smooth_normalize_cf
from .graph import gather_neighbours, gather_neighbours_cf, masked_mean, mean_weights

__all__ = [
    "PointDescriptor",
    "PointNetDescriptor",
    "SuppliedDescriptor",
    "point_invariants",
    "edge_invariants",
    "point_invariants_cf",
    "edge_invariants_cf",
    "N_POINT_INVARIANTS",
    "N_EDGE_INVARIANTS",
]

N_POINT_INVARIANTS = 6
N_EDGE_INVARIANTS = 3


class PointDescriptor(nn.Module):
    """Base class of descriptors: ``forward(points, idx, mask, supplied=None) -> (B, N, out_dim)``."""

    out_dim: int

    def forward(  # pragma: no cover - interface
        self, points: Tensor, idx: Tensor, mask: Tensor | None, supplied: Tensor | None = None
    ) -> Tensor:
        raise NotImplementedError


def point_invariants_cf(p: Tensor, p_nb: Tensor, centre: Tensor, mask: Tensor | None, eps: float) -> Tensor:
    """Six SE(3)-invariant features of each point's neighbourhood (see module docstring).

    Args:
        p: points (3, B, N), component-first. p_nb: neighbours (3, B, N, k).
        centre: m_i (3, B, N). mask: (B, N, k) bool or None. eps: guard (squared lengths).

    Returns:
        (B, N, 6): [fill, |m - x|, sqrt(tr C), mean |x_k - x_i|, ||C||_F / tr C, 27 det C / tr^3 C].
    """
    k = p_nb.shape[-1]
    w = torch.ones_like(p_nb[0]) if mask is None else mask.to(p.dtype)  # (B, N, k)
    count = w.sum(-1)  # (B, N)
    # covariance about m_i of {x_i} U valid neighbours: 6 entries, each a masked sum over k
    dc_self = p - centre  # (3, B, N)
    dc = p_nb - centre.unsqueeze(-1)  # (3, B, N, k)
    dcw = dc * w  # (3, B, N, k), zero on invalid slots
    x0, x1, x2 = dc_self.unbind(0)
    d0, d1, d2 = dc.unbind(0)
    w0, w1, w2 = dcw.unbind(0)
    inv = 1.0 / (count + 1.0)

    def cov(si: Tensor, sj: Tensor, di: Tensor, wj: Tensor) -> Tensor:
        return (si * sj + (di * wj).sum(-1)) * inv  # (B, N)

    xx, yy, zz = cov(x0, x0, d0, w0), cov(x1, x1, d1, w1), cov(x2, x2, d2, w2)
    xy, xz, yz = cov(x0, x1, d0, w1), cov(x0, x2, d0, w2), cov(x1, x2, d1, w2)
    tr = xx + yy + zz
    fro = torch.sqrt(xx * xx + yy * yy + zz * zz + 2.0 * (xy * xy + xz * xz + yz * yz) + eps * eps)
    det = xx * (yy * zz - yz * yz) - xy * (xy * zz - yz * xz) + xz * (xy * yz - yy * xz)
    spread = torch.sqrt(tr + eps)
    offset = torch.sqrt(dot_cf(dc_self, dc_self) + eps)
    d = p_nb - p.unsqueeze(-1)  # (3, B, N, k)
    dist = torch.sqrt(dot_cf(d, d) + eps)  # (B, N, k)
    mean_dist = (dist * w).sum(-1) / count.clamp_min(1.0)
    aniso = fro / (tr + eps)
    spher = 27.0 * det / (tr * tr * tr + eps)
    return torch.stack([count / k, offset, spread, mean_dist, aniso, spher], dim=-1)


def edge_invariants_cf(p: Tensor, p_nb: Tensor, centre: Tensor, eps: float) -> Tensor:
    """Rotation-invariant encoding of x_k - x_i: (distance, projection on u_i, distance
    from the axis u_i), u_i = smooth_normalize(m_i - x_i); component-first inputs
    p (3, B, N), p_nb (3, B, N, k), centre (3, B, N) -> (B, N, k, 3).

    The axis distance is |d x u| = sqrt(|d|^2 |u|^2 - (d.u)^2) (Lagrange's identity,
    clamped at 0 against rounding), which needs no cross product."""
    d = p_nb - p.unsqueeze(-1)  # (3, B, N, k)
    u = smooth_normalize_cf(centre - p, eps).unsqueeze(-1)  # (3, B, N, 1)
    r2 = dot_cf(d, d)  # (B, N, k)
    proj = dot_cf(d, u)  # (B, N, k)
    q2 = (r2 * dot_cf(u, u) - proj * proj).clamp_min(0.0)
    return torch.stack([torch.sqrt(r2 + eps), proj, torch.sqrt(q2 + eps)], dim=-1)


def _to_cf(points: Tensor, p_nb: Tensor, centre: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    return points.permute(2, 0, 1), p_nb.permute(3, 0, 1, 2), centre.permute(2, 0, 1)


def point_invariants(points: Tensor, p_nb: Tensor, centre: Tensor, mask: Tensor | None, eps: float) -> Tensor:
    """``point_invariants_cf`` for (B, N, 3) points, (B, N, k, 3) neighbours, (B, N, 3) centres."""
    p, nb, c = _to_cf(points, p_nb, centre)
    return point_invariants_cf(p, nb, c, mask, eps)


def edge_invariants(points: Tensor, p_nb: Tensor, centre: Tensor, eps: float) -> Tensor:
    """``edge_invariants_cf`` for (B, N, 3) points, (B, N, k, 3) neighbours, (B, N, 3) centres."""
    p, nb, c = _to_cf(points, p_nb, centre)
    return edge_invariants_cf(p, nb, c, eps)


class PointNetDescriptor(PointDescriptor):
    """Eq. 1: h_i^{l+1} = mean_{k in N(i), valid} f_h(h_k^l, rel_ik), invariant inputs.

    Args:
        out_dim: descriptor width C (32 in the paper).
        hidden: hidden width of each f_h.
        layers: l_1 (2 in the paper).
        eps: guard of smooth norms (length_scale^2 units).

    Shapes:
        points (B, N, 3) in length_scale units, idx (B, N, k) long, mask (B, N, k) bool or
        None -> (B, N, out_dim), SE(3)-invariant and permutation-equivariant.
    """

    def __init__(self, out_dim: int = 32, hidden: int = 32, layers: int = 2, eps: float = 1e-6) -> None:
        super().__init__()
        self.out_dim = out_dim
        self.eps = eps
        dims = [N_POINT_INVARIANTS] + [out_dim] * (layers - 1)
        # f_h(h_k, rel) = W_out SiLU(W_node h_k + W_edge rel + b) + b_out, split so that
        # W_node runs per node (then gathered) and only W_edge (3 -> hidden) per edge,
        # accumulated onto the gathered term in the same Gemm (addmm).
        self.node_lin = nn.ModuleList(nn.Linear(d, hidden) for d in dims)
        self.edge_lin = nn.ModuleList(nn.Linear(N_EDGE_INVARIANTS, hidden, bias=False) for _ in dims)
        self.out_lin = nn.ModuleList(nn.Linear(hidden, out_dim) for _ in dims)
        self.hidden = hidden

    def forward(
        self, points: Tensor, idx: Tensor, mask: Tensor | None, supplied: Tensor | None = None
    ) -> Tensor:
        n, k = idx.shape[1], idx.shape[2]
        pc = points.permute(2, 0, 1)  # (3, B, N), component-first geometry
        p_nb = gather_neighbours_cf(pc, idx)  # (3, B, N, k)
        centre = neighbourhood_centre_cf(pc, p_nb, mask)  # (3, B, N)
        weights = mean_weights(mask, points.dtype)  # (B, N, k, 1) or None
        h = point_invariants_cf(pc, p_nb, centre, mask, self.eps)  # (B, N, 6)
        rel = edge_invariants_cf(pc, p_nb, centre, self.eps).reshape(-1, N_EDGE_INVARIANTS)  # (B*N*k, 3)
        for node_lin, edge_lin, out_lin in zip(self.node_lin, self.edge_lin, self.out_lin):
            hk = gather_neighbours(node_lin(h), idx).reshape(-1, self.hidden)  # (B*N*k, hidden)
            z = torch.addmm(hk, rel, edge_lin.weight.t()).reshape(-1, n, k, self.hidden)  # one Gemm
            h = out_lin(masked_mean(F.silu(z), weights))  # (B, N, out_dim)
        return h


class SuppliedDescriptor(PointDescriptor):
    """Projects externally supplied per-point descriptors (e.g. FPFH, 33-d) to out_dim.

    LayerNorm -> Linear -> SiLU -> Linear, per point. LayerNorm makes the projection
    independent of the descriptor's overall scale (FPFH histograms sum to 300 per point,
    FCGF features are unit vectors). Invariance is the supplied descriptor's property.

    Shapes: supplied (B, N, in_dim) -> (B, N, out_dim); points, idx, mask are unused.
    """

    def __init__(self, in_dim: int = 33, out_dim: int = 32, hidden: int = 32) -> None:
        super().__init__()
        self.out_dim = out_dim
        self.mlp = nn.Sequential(
            nn.LayerNorm(in_dim), nn.Linear(in_dim, hidden), nn.SiLU(), nn.Linear(hidden, out_dim)
        )

    def forward(
        self, points: Tensor, idx: Tensor, mask: Tensor | None, supplied: Tensor | None = None
    ) -> Tensor:
        if supplied is None:
            raise ValueError("SuppliedDescriptor needs the per-point descriptors (supplied=...)")
        if supplied.shape[:2] != points.shape[:2]:
            raise ValueError(f"supplied descriptors {tuple(supplied.shape)} do not match points {tuple(points.shape)}")
        return self.mlp(supplied.to(points.dtype))
