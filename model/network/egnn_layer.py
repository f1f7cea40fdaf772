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

Performance: phi_m's first Linear on [h_i, h_k, s_ik] is split into W_i h_i + (W_k h)_k
+ W_s s_ik, with W_i h and W_k h computed per node (one MatMul) and W_k h gathered, so
the (B, N, k, 2C + 7) concatenation is never built and the bias is added per node;
W_s s_ik is accumulated onto the gathered term in the same Gemm (addmm). Edge MLPs run
on the flattened (B*N*k, C) view, where Linear maps to one Gemm with a fused bias.
Geometry runs in the component-first layout (3, B, N, k) of :mod:`.frames`.
Inputs are in length_scale units (the network scales them once).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .frames import dot_cf, edge_frames_cf, neighbourhood_centre_cf
from .graph import gather_neighbours, gather_neighbours_cf, masked_mean, mean_weights

__all__ = ["EquivariantGraphLayer", "N_EDGE_SCALARS", "edge_scalars_cf", "masked_softmax"]

N_EDGE_SCALARS = 7


def masked_softmax(logits: Tensor, mask: Tensor | None) -> Tensor:
    """Softmax over the last axis restricted to valid slots; all-invalid rows give zeros.

    logits (B, N, k), mask (B, N, k) bool or None -> (B, N, k). The max is taken over
    valid slots only (invalid ones are lowered by a finite 1e4, not -inf, so no NaN can
    appear), then invalid slots are zeroed and the row renormalised.
    """
    if mask is None:
        return torch.softmax(logits, dim=-1)
    valid = mask.to(logits.dtype)
    shifted = logits - 1e4 * (1.0 - valid)
    p = torch.exp(shifted - shifted.amax(-1, keepdim=True).detach()) * valid
    return p / p.sum(-1, keepdim=True).clamp_min(1e-30)


def edge_scalars_cf(u: Tensor, v: Tensor, dm: Tensor, a: Tensor, b: Tensor, c: Tensor) -> Tensor:
    """The 7 invariants s_ik of the layer docstring from component-first vectors.

    Args:
        u: x_i - m_i (3, B, N, 1); v: x_k - m_i (3, B, N, k); dm: m_k - m_i (3, B, N, k);
        a, b, c: the edge frames (3, B, N, k).

    Returns:
        (B, N, k, 7). The distance is u.a - v.a = (x_i - x_k).a (= |x_i - x_k| up to the
        frame's eps guard), which costs one subtraction instead of another norm.
    """
    ua, va, uc = dot_cf(u, a), dot_cf(v, a), dot_cf(u, c)  # each (B, N, k)
    return torch.stack([ua - va, ua, va, uc, dot_cf(dm, a), dot_cf(dm, b), dot_cf(dm, c)], dim=-1)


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
        weights (B, N, k, 1) | None = mean_weights(mask)) -> (h' (B, N, C), x' (B, N, 3)).
        ``mask=None`` means every slot is valid (kNN). ``weights`` may be passed to reuse
        the masked-mean weights across layers.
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
        self.node_mlp = nn.Sequential(
            nn.Linear(2 * channels, node_hidden), nn.SiLU(), nn.Linear(node_hidden, channels)
        )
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
    ) -> tuple[Tensor, Tensor]:
        n, k = idx.shape[1], idx.shape[2]
        eh = self.edge_hidden
        if weights is None:
            weights = mean_weights(mask, x.dtype)

        # geometry, component-first (3, B, N, k): neighbours, centres, frames, invariants
        xc = x.permute(2, 0, 1)  # (3, B, N)
        x_nb = gather_neighbours_cf(xc, idx)  # (3, B, N, k)
        centre = neighbourhood_centre_cf(xc, x_nb, mask)  # (3, B, N)
        centre_nb = gather_neighbours_cf(centre, idx)  # (3, B, N, k)
        u = (xc - centre).unsqueeze(-1)  # (3, B, N, 1)   x_i - m_i
        v = x_nb - centre.unsqueeze(-1)  # (3, B, N, k)   x_k - m_i
        a, b, c = edge_frames_cf(u, v, self.eps)  # each (3, B, N, k)
        s = edge_scalars_cf(u, v, centre_nb - centre.unsqueeze(-1), a, b, c)  # (B, N, k, 7)

        # phi_m: SiLU(W_i h_i + b + (W_k h)_k + W_s s_ik) -> Linear -> SiLU
        node_terms = self.msg_node(h)  # (B, N, 2 eh)
        hi = node_terms[..., :eh]  # (B, N, eh)
        hk = gather_neighbours(node_terms[..., eh:], idx).reshape(-1, eh)  # (B*N*k, eh)
        z = torch.addmm(hk, s.reshape(-1, N_EDGE_SCALARS), self.msg_edge.weight.t())  # (B*N*k, eh), one Gemm
        z = F.silu(z.reshape(-1, n, k, eh) + hi.unsqueeze(2)).reshape(-1, eh)  # (B*N*k, eh): 2-D for Gemm
        m = F.silu(self.msg_out(z))  # (B*N*k, C)

        # phi_x: frame coefficients and attention logits
        head = self.coord_head(m).reshape(-1, n, k, 4)  # (B, N, k, 4)
        attn = masked_softmax(head[..., 3], mask)  # (B, N, k)
        # bounded coefficients times attention; tanh on the contiguous head
        wc = (torch.tanh(head)[..., :3] * (self.max_step * attn).unsqueeze(-1)).permute(3, 0, 1, 2)  # (3, B, N, k)
        step = (a * wc[0] + b * wc[1] + c * wc[2]).sum(-1)  # (3, B, N)
        x_new = x + step.permute(1, 2, 0)  # (B, N, 3)

        # phi_h on invariant messages
        m_mean = masked_mean(m.reshape(-1, n, k, self.channels), weights)  # (B, N, C)
        h_new = h + self.node_mlp(torch.cat([h, m_mean], dim=-1))  # (B, N, C)
        return h_new, x_new

    def extra_repr(self) -> str:
        return f"channels={self.channels}, edge_hidden={self.edge_hidden}, max_step={self.max_step}"
