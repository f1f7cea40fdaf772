"""One SE(3)-equivariant graph layer: EGNN message passing with ClofNet edge frames.

Implements the paper's eqs. 2-6 in the form that keeps node features invariant and
coordinates equivariant. For node i with neighbours k (valid slots only), with
m_i the neighbourhood centre and (a, b, c)_ik the edge frame (:mod:`.frames`):

    s_ik  = [ |x_k - x_i|,  u.a, v.a, u.c,  (m_k - m_i).a, (m_k - m_i).b, (m_k - m_i).c ]
            with u = x_i - m_i, v = x_k - m_i                                  (invariants)
    m_ik  = phi_m(h_i, h_k, s_ik)                                            (eq. 2)
    (alpha, beta, gamma, e)_ik = phi_x(m_ik)
    w_ik  = exp(e_ik) / sum_{k'} exp(e_ik')                                  (masked softmax)
    x_i'  = x_i + sum_k w_ik (alpha_ik a_ik + beta_ik b_ik + gamma_ik c_ik)   (eqs. 3, 6)
    h_i'  = h_i + phi_h(h_i, mean_k m_ik)                                    (eq. 4)

phi_m = Linear -> SiLU -> Linear -> SiLU, phi_x = Linear (to 4), phi_h = Linear -> SiLU
-> Linear; the frame coefficients are bounded as max_step * tanh(.).

Decision: the coordinate weights are a learned softmax over neighbours,
C * exp(e_ik) with C = 1 / sum_k exp(e_ik) and e_ik = phi_x(m_ik) an invariant logit.
Reason: eq. 3's exp(x_k - x_i) is the exponential of a vector, which is undefined as a
scalar weight; any elementwise reading of it depends on the coordinate axes and breaks
rotation equivariance. An invariant logit keeps equivariance and still realises the
"normalised exponentially weighted sum" the paper describes.

Decision: the node update aggregates the invariant messages m_ik (mean over valid
neighbours), not the projected vectors m_hat_ik of eq. 4. Reason: a sum of vectors
fed into an MLP is not invariant (the MLP sees rotated coordinates); the invariant
message carries the same information (m_hat is built from it and the frame).

Decision: the invariants are the projections of the centred positions u = x_i - m_i,
v = x_k - m_i and of the neighbour's centre offset m_k - m_i onto (a, b, c), plus the
distance; eq. 2's |x_k - x_i|^(1/2) is read as the distance. Reason: projections of the
centred positions are the edge's invariant "coefficients" of eq. 6, but u.b = v.b = 0
(b is normal to the plane of x_i, x_k, m_i) and u.c = v.c (u - v is along a), so only
u.a, v.a, u.c carry information (the shape of the triangle m_i, x_i, x_k); m_k - m_i
adds the out-of-plane (b) information, which the triangle alone cannot give.

Decision: the graph (idx, mask) is built once on the input points and reused by every
layer, while frames and centres are recomputed from the updated coordinates. Reason:
fixed shapes and one TopK per cloud (the paper's "neighbouring search of x_i" is not
said to be repeated), and coordinates move by at most a few length scales.

Performance (same function, the order of float operations aside): phi_m's first Linear on
[h_i, h_k, s_ik] is split into W_i h_i + (W_k h)_k + W_s s_ik, with W_i h and W_k h
computed per node (one MatMul) and W_k h gathered, so the (B, N, k, 2C + 7) concatenation
is never built and the bias is added per node; W_s s_ik is accumulated onto the gathered
term in the same Gemm (addmm, s stored component-first (7, E) so it is built by plain
block copies). phi_x runs as one Gemm with the edges as columns, (4, C) x (C, E): its
output is already component-first, so the coefficients and the attention logits are
contiguous rows (a Gather of the 4th column of an (E, 4) tensor is slow in onnxruntime;
``docs/latency.md``, graph kernels). Every edge tensor is slot-major, (k, M, ...) with M = B * N
(:class:`~model.network.graph.SlotGraph`): node terms broadcast over contiguous blocks
and means over the neighbours are one MatMul. Geometry works on vectors stored as
tuples of component planes (:mod:`.frames`, ``vec_``).
Layer 0 may reuse the neighbour positions and centres that the descriptor computed on
the same points (``geometry``). The exported graph computes the frames and invariants
with two dot products fewer (``_frames_and_scalars_export``, same formulas rearranged;
eager keeps ``edge_frames_vec`` + ``_edge_scalars``). Inputs are in length_scale units (the network scales
them once).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .frames import Vec, dot_cf, edge_frames_vec, vec_cross, vec_scale, vec_sub
from .graph import SlotGraph, gather_slots, gather_slots_cf, slot_centre_cf, slot_graph, slot_mean, slot_sum

__all__ = ["EquivariantGraphLayer", "N_EDGE_SCALARS", "edge_scalars_cf", "masked_softmax"]

N_EDGE_SCALARS = 7


def masked_softmax(logits: Tensor, mask: Tensor | None, dim: int = -1) -> Tensor:
    """Softmax over axis ``dim`` restricted to valid slots; all-invalid rows give zeros.

    logits (B, N, k), mask (B, N, k) bool (or float 0/1) or None -> (B, N, k); any layout
    with the slots along ``dim`` (the network uses (k, M), dim=0). The max is taken over
    valid slots only (invalid ones are lowered by a finite 1e4, not -inf, so no NaN can
    appear), then invalid slots are zeroed and the row renormalised.
    """
    if mask is None:
        return torch.softmax(logits, dim=dim)
    valid = mask.to(logits.dtype)
    shifted = logits - 1e4 * (1.0 - valid)
    p = torch.exp(shifted - shifted.amax(dim, keepdim=True).detach()) * valid
    return p / p.sum(dim, keepdim=True).clamp_min(1e-30)


def edge_scalars_cf(u: Tensor, v: Tensor, dm: Tensor, a: Tensor, b: Tensor, c: Tensor) -> Tensor:
    """The 7 invariants s_ik of the layer docstring from component-first vectors.

    Args:
        u: x_i - m_i (3, B, N, 1); v: x_k - m_i (3, B, N, k); dm: m_k - m_i (3, B, N, k);
        a, b, c: the edge frames (3, B, N, k).

    Returns:
        (B, N, k, 7). The distance is u.a - v.a = (x_i - x_k).a (= |x_i - x_k| up to the
        frame's eps guard), which costs one subtraction instead of another norm.
    """
    return _edge_scalars(u, v, dm, a, b, c, dim=-1)


def _edge_scalars(u: Vec, v: Vec, dm: Vec, a: Vec, b: Vec, c: Vec, dim: int) -> Tensor:
    """The 7 invariants stacked along ``dim`` (-1: (B, N, k, 7); 0: (7, ...) component-first);
    vectors as (3, ...) tensors or tuples of components."""
    ua, va, uc = dot_cf(u, a), dot_cf(v, a), dot_cf(u, c)  # each (..., k)
    return torch.stack([ua - va, ua, va, uc, dot_cf(dm, a), dot_cf(dm, b), dot_cf(dm, c)], dim=dim)


def _frames_and_scalars_export(xv: Vec, x_nb: Vec, u: Vec, dm: Vec, eps: float) -> tuple[Vec, Vec, Vec, Tensor]:
    """``edge_frames_vec`` + ``_edge_scalars(dim=0)`` with fewer elementwise ops, for the
    exported graph (each op there is a kernel launch on a (k, M) tensor). Same function:
    with d = x_i - x_k = u - v and w = d x u = u x v (v = u - d), r_a = 1 / sqrt(|d|^2 + eps),
    r_b = 1 / sqrt(|w|^2 + eps): a = r_a d, b = r_b w, u.a - v.a = d.a = r_a |d|^2,
    v.a = u.a - d.a, and u.c = u.(a x b) = r_a r_b det(u, d, w) = -r_a r_b |w|^2 (since
    u x d = -w), instead of two more dot products. Float rounding differs from the eager
    path (which the parity gate checks); the eager numerics are not touched.
    """
    d = vec_sub(xv, x_nb)  # x_i - x_k, 3 x (k, M)
    w = vec_cross(d, u)  # = u x v
    dd, ww = dot_cf(d, d), dot_cf(w, w)
    ra, rb = torch.rsqrt(dd + eps), torch.rsqrt(ww + eps)
    a, b = vec_scale(d, ra), vec_scale(w, rb)
    c = vec_cross(a, b)
    ua, dist = dot_cf(u, a), dd * ra
    uc = -(ra * rb * ww)
    s = torch.stack([dist, ua, ua - dist, uc, dot_cf(dm, a), dot_cf(dm, b), dot_cf(dm, c)], dim=0)
    return a, b, c, s


class EquivariantGraphLayer(nn.Module):
    """EGNN layer with ClofNet frames: invariant h, equivariant x (see module docstring).

    Args:
        channels: node feature width C (in = out).
        edge_hidden: hidden width of phi_m.
        node_hidden: hidden width of phi_h.
        max_step: bound of each frame coefficient (length_scale units).
        eps: guard of smooth norms and normalisations (length_scale^2 units).

    Shapes:
        forward(h (B, N, C), x (B, N, 3), idx (B, N, k) long, mask (B, N, k) bool | None,
        weights (B, N, k, 1) | None = mean_weights(mask), graph: SlotGraph | None,
        geometry: (x_nb 3 x (k, M), centre 3 x (M,)) | None) -> (h' (B, N, C), x' (B, N, 3)).
        ``mask=None`` means every slot is valid (kNN). ``graph`` (the slot-major form of
        idx, mask and weights, built once per forward by the encoder) replaces them when
        given; ``geometry`` reuses neighbour positions and centres of the same x.
    """

    def __init__(
        self,
        channels: int = 32,
        edge_hidden: int = 32,
        node_hidden: int = 32,
        max_step: float = 1.0,
        eps: float = 1e-6,
    ) -> None:
        super().__init__()
        self.channels = channels
        self.edge_hidden = edge_hidden
        self.max_step = max_step
        self.eps = eps
        # phi_m, first layer split: [W_i | W_k] h per node (bias on the W_i half), W_s s per edge
        self.msg_node = nn.Linear(channels, 2 * edge_hidden)
        self.msg_edge = nn.Linear(N_EDGE_SCALARS, edge_hidden, bias=False)
        self.msg_out = nn.Linear(edge_hidden, channels)
        # phi_x: 3 frame coefficients + 1 attention logit
        self.coord_head = nn.Linear(channels, 4)
        # phi_h on [h_i, mean_k m_ik]
        self.node_mlp = nn.Sequential(nn.Linear(2 * channels, node_hidden), nn.SiLU(), nn.Linear(node_hidden, channels))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        for lin in (self.msg_node, self.msg_edge, self.msg_out, self.node_mlp[0], self.node_mlp[2]):
            lin.reset_parameters()
        # small coordinate steps at initialisation (EGNN uses a gain of 1e-3 here), so the
        # untrained stack starts close to the identity on coordinates
        nn.init.xavier_uniform_(self.coord_head.weight, gain=1e-2)
        nn.init.zeros_(self.coord_head.bias)

    def forward(
        self,
        h: Tensor,
        x: Tensor,
        idx: Tensor,
        mask: Tensor | None = None,
        weights: Tensor | None = None,
        graph: SlotGraph | None = None,
        geometry: tuple[Vec, Vec] | None = None,
    ) -> tuple[Tensor, Tensor]:
        eh, ch = self.edge_hidden, self.channels
        if graph is None:
            graph = slot_graph(idx, mask, x.dtype, weights)
        k = graph.k

        # geometry, vectors as tuples of (k, M) / (M,) components: neighbours, centres,
        # frames, invariants
        x_cols = x.reshape(-1, 3).t()  # (3, M)
        xv = tuple(x_cols.unbind(0))  # 3 x (M,)
        if geometry is None:
            x_nb = gather_slots_cf(x_cols, graph)  # 3 x (k, M)
            centre = slot_centre_cf(xv, x_nb, graph)  # 3 x (M,)
        else:
            x_nb, centre = geometry  # computed on the same x (layer 0: the descriptor's)
        centre_nb = gather_slots_cf(torch.stack(centre, dim=0), graph)  # 3 x (k, M)
        u = vec_sub(xv, centre)  # x_i - m_i, 3 x (M,), broadcast over the slots
        if torch.jit.is_tracing():
            a, b, c, s = _frames_and_scalars_export(xv, x_nb, u, vec_sub(centre_nb, centre), self.eps)
        else:
            v = vec_sub(x_nb, centre)  # x_k - m_i, 3 x (k, M)
            a, b, c = edge_frames_vec(u, v, self.eps)  # 3 x (k, M) each
            s = _edge_scalars(u, v, vec_sub(centre_nb, centre), a, b, c, dim=0)  # (7, k, M)
        s = s.reshape(N_EDGE_SCALARS, -1)  # (7, E)

        # phi_m: SiLU(W_i h_i + b + (W_k h)_k + W_s s_ik) -> Linear -> SiLU, edges slot-major
        h_rows = h.reshape(-1, ch)  # (M, C): 2-D, so MatMul + bias export as one Gemm
        node_terms = self.msg_node(h_rows)  # (M, 2 eh)
        hk = gather_slots(node_terms[:, eh:], graph)  # (E, eh)
        z = torch.addmm(hk, s.t(), self.msg_edge.weight.t())  # (E, eh), one Gemm
        z = F.silu(z.reshape(k, -1, eh) + node_terms[:, :eh]).reshape(-1, eh)  # (E, eh): 2-D for Gemm
        m = F.silu(self.msg_out(z))  # (E, C)

        # phi_x with the edges as columns: (4, C) x (C, E) -> coefficients and logits as rows
        head = torch.addmm(self.coord_head.bias.unsqueeze(1), self.coord_head.weight, m.t()).reshape(4, k, -1)
        h0, h1, h2, logit = head.unbind(0)  # (k, M) each
        sa = self.max_step * masked_softmax(logit, graph.valid, dim=0)  # (k, M)
        w0, w1, w2 = torch.tanh(h0) * sa, torch.tanh(h1) * sa, torch.tanh(h2) * sa  # bounded x attention
        step = [slot_sum(a[j] * w0 + b[j] * w1 + c[j] * w2, k) for j in range(3)]  # 3 x (M,)
        x_new = x + torch.stack(step, dim=-1).reshape(x.shape)  # (B, N, 3)

        # phi_h on invariant messages
        m_mean = slot_mean(m.reshape(k, -1, ch), graph, ch)  # (M, C)
        h_new = h + self.node_mlp(torch.cat([h_rows, m_mean], dim=-1)).reshape(h.shape)  # (B, N, C)
        return h_new, x_new

    def extra_repr(self) -> str:
        return f"channels={self.channels}, edge_hidden={self.edge_hidden}, max_step={self.max_step}"
