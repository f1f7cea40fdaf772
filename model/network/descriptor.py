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

from .frames import Vec, dot_cf, vec_normalize, vec_sub
from .graph import SlotGraph, gather_slots, gather_slots_cf, slot_centre_cf, slot_graph, slot_mean, slot_sum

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
        self,
        points: Tensor,
        idx: Tensor,
        mask: Tensor | None,
        supplied: Tensor | None = None,
        graph: SlotGraph | None = None,
        geometry: tuple[Vec, Vec] | None = None,
    ) -> Tensor:
        """``graph``: the slot-major form of (idx, mask), built by the caller once per
        forward; ``geometry``: neighbour positions 3 x (k, M) and centres 3 x (M,) of
        ``points`` (component tuples) computed by the caller (both optional, for speed)."""
        raise NotImplementedError


def point_invariants_cf(p: Tensor, p_nb: Tensor, centre: Tensor, mask: Tensor | None, eps: float) -> Tensor:
    """Six SE(3)-invariant features of each point's neighbourhood (see module docstring).

    Args:
        p: points (3, B, N), component-first. p_nb: neighbours (3, B, N, k).
        centre: m_i (3, B, N). mask: (B, N, k) bool or None. eps: guard (squared lengths).

    Returns:
        (B, N, 6): [fill, |m - x|, sqrt(tr C), mean |x_k - x_i|, ||C||_F / tr C, 27 det C / tr^3 C].
    """
    bsz, n, k = p_nb.shape[1], p_nb.shape[2], p_nb.shape[3]
    valid = None if mask is None else mask.permute(2, 0, 1).reshape(k, -1).to(p.dtype)
    out = _point_invariants_slots(
        tuple(p.reshape(3, -1).unbind(0)),
        tuple(p_nb.permute(0, 3, 1, 2).reshape(3, k, -1).unbind(0)),
        tuple(centre.reshape(3, -1).unbind(0)),
        valid,
        eps,
        k,
    )
    return out.reshape(bsz, n, N_POINT_INVARIANTS)


def _point_invariants_slots(p: Vec, p_nb: Vec, centre: Vec, valid: Tensor | None, eps: float, k: int) -> Tensor:
    """``point_invariants_cf`` in the slot-major layout, vectors as component tuples:
    p 3 x (M,), p_nb 3 x (k, M), centre 3 x (M,), valid (k, M) float 0/1 or None (all
    valid), k slots -> (M, 6)."""
    # covariance about m_i of {x_i} U valid neighbours: 6 entries, each a masked sum over k
    dc_self = vec_sub(p, centre)  # 3 x (M,)
    dc = vec_sub(p_nb, centre)  # 3 x (k, M)
    dcw = dc if valid is None else tuple(d * valid for d in dc)  # 3 x (k, M), zero on invalid slots
    if valid is None:
        count = torch.full_like(p[0], float(k))  # (M,)
    else:
        count = slot_sum(valid, k)  # (M,)
    x0, x1, x2 = dc_self
    d0, d1, d2 = dc
    w0, w1, w2 = dcw
    inv = 1.0 / (count + 1.0)

    def cov(si: Tensor, sj: Tensor, di: Tensor, wj: Tensor) -> Tensor:
        return (si * sj + slot_sum(di * wj, k)) * inv  # (M,)

    xx, yy, zz = cov(x0, x0, d0, w0), cov(x1, x1, d1, w1), cov(x2, x2, d2, w2)
    xy, xz, yz = cov(x0, x1, d0, w1), cov(x0, x2, d0, w2), cov(x1, x2, d1, w2)
    tr = xx + yy + zz
    fro = torch.sqrt(xx * xx + yy * yy + zz * zz + 2.0 * (xy * xy + xz * xz + yz * yz) + eps * eps)
    det = xx * (yy * zz - yz * yz) - xy * (xy * zz - yz * xz) + xz * (xy * yz - yy * xz)
    spread = torch.sqrt(tr + eps)
    offset = torch.sqrt(dot_cf(dc_self, dc_self) + eps)
    d = vec_sub(p_nb, p)  # 3 x (k, M)
    dist = torch.sqrt(dot_cf(d, d) + eps)  # (k, M)
    mean_dist = slot_sum(dist if valid is None else dist * valid, k) / count.clamp_min(1.0)
    aniso = fro / (tr + eps)
    spher = 27.0 * det / (tr * tr * tr + eps)
    return torch.stack([count / k, offset, spread, mean_dist, aniso, spher], dim=-1)


def edge_invariants_cf(p: Tensor, p_nb: Tensor, centre: Tensor, eps: float) -> Tensor:
    """Rotation-invariant encoding of x_k - x_i: (distance, projection on u_i, distance
    from the axis u_i), u_i = smooth_normalize(m_i - x_i); component-first inputs
    p (3, B, N), p_nb (3, B, N, k), centre (3, B, N) -> (B, N, k, 3).

    The axis distance is |d x u| = sqrt(|d|^2 |u|^2 - (d.u)^2) (Lagrange's identity,
    clamped at 0 against rounding), which needs no cross product."""
    p, p_nb, centre = (tuple(t.unbind(0)) for t in (p.unsqueeze(-1), p_nb, centre.unsqueeze(-1)))
    return _edge_invariants(p, p_nb, centre, eps, dim=-1)


def _edge_invariants(p: Vec, p_nb: Vec, centre: Vec, eps: float, dim: int) -> Tensor:
    """``edge_invariants_cf`` on component tuples, node components broadcastable to the
    neighbours', stacked along ``dim`` (-1: (..., 3); 0: (3, ...) component-first)."""
    d = vec_sub(p_nb, p)
    u = vec_normalize(vec_sub(centre, p), eps)  # broadcast over the slots
    r2 = dot_cf(d, d)
    proj = dot_cf(d, u)
    q2 = (r2 * dot_cf(u, u) - proj * proj).clamp_min(0.0)
    return torch.stack([torch.sqrt(r2 + eps), proj, torch.sqrt(q2 + eps)], dim=dim)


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
        # accumulated onto the gathered term in the same Gemm (addmm). Edges are
        # slot-major (k, M, hidden), see model.network.graph.SlotGraph.
        self.node_lin = nn.ModuleList(nn.Linear(d, hidden) for d in dims)
        self.edge_lin = nn.ModuleList(nn.Linear(N_EDGE_INVARIANTS, hidden, bias=False) for _ in dims)
        self.out_lin = nn.ModuleList(nn.Linear(hidden, out_dim) for _ in dims)
        self.hidden = hidden

    def forward(
        self,
        points: Tensor,
        idx: Tensor,
        mask: Tensor | None,
        supplied: Tensor | None = None,
        graph: SlotGraph | None = None,
        geometry: tuple[Vec, Vec] | None = None,
    ) -> Tensor:
        if graph is None:
            graph = slot_graph(idx, mask, points.dtype)
        k = graph.k
        cols = points.reshape(-1, 3).t()  # (3, M)
        pv = tuple(cols.unbind(0))  # 3 x (M,), vectors as component tuples
        if geometry is None:
            p_nb = gather_slots_cf(cols, graph)  # 3 x (k, M)
            centre = slot_centre_cf(pv, p_nb, graph)  # 3 x (M,)
        else:
            p_nb, centre = geometry
        h = _point_invariants_slots(pv, p_nb, centre, graph.valid, self.eps, k)  # (M, 6)
        rel = _edge_invariants(pv, p_nb, centre, self.eps, dim=0)  # (3, k, M)
        rel = rel.reshape(N_EDGE_INVARIANTS, -1)  # (3, E), component-first
        for node_lin, edge_lin, out_lin in zip(self.node_lin, self.edge_lin, self.out_lin):
            hk = gather_slots(node_lin(h), graph)  # (E, hidden), slot-major
            z = torch.addmm(hk, rel.t(), edge_lin.weight.t()).reshape(k, -1, self.hidden)  # one Gemm
            h = out_lin(slot_mean(F.silu(z), graph, self.hidden))  # (M, out_dim)
        return h.reshape(points.shape[0], -1, self.out_dim)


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
        self.mlp = nn.Sequential(nn.LayerNorm(in_dim), nn.Linear(in_dim, hidden), nn.SiLU(), nn.Linear(hidden, out_dim))

    def forward(
        self,
        points: Tensor,
        idx: Tensor,
        mask: Tensor | None,
        supplied: Tensor | None = None,
        graph: SlotGraph | None = None,
        geometry: tuple[Vec, Vec] | None = None,
    ) -> Tensor:
        if supplied is None:
            raise ValueError("SuppliedDescriptor needs the per-point descriptors (supplied=...)")
        if supplied.shape[:2] != points.shape[:2]:
            raise ValueError(f"supplied descriptors {tuple(supplied.shape)} do not match points {tuple(points.shape)}")
        return self.mlp(supplied.to(points.dtype))
