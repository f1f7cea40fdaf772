"""ClofNet local frames per edge (eqs. 4-5), on neighbourhood-centred coordinates.

For an edge (i, k) with the centre m_i of node i's neighbourhood:

    a_ik = (x_i - x_k) / |x_i - x_k|
    b_ik = ((x_i - m_i) x (x_k - m_i)) / |(x_i - m_i) x (x_k - m_i)|
    c_ik = a_ik x b_ik

b is orthogonal to (x_i - m_i) and (x_k - m_i), hence to their difference x_i - x_k, so
(a, b, c) is orthonormal and right-handed wherever it is defined. Under a rotation R and
translation t of the cloud, every axis becomes R axis: projections onto the frame are
SE(3)-invariant and vectors rebuilt from it are SE(3)-equivariant.

Decision: the centre is the neighbourhood mean m_i (node i and its valid neighbours),
not the origin (the paper's x_i x x_k) and not a global centroid.
Reason: the cross product of raw positions is not translation invariant, and a global
centroid is not a property of the edge: source and target overlap only partially, so
their centroids differ, and the same physical edge would get different frames (and
features) in the two scans. The neighbourhood mean depends only on the local patch.
Node i itself is included so the centre is defined for every node, also for a node with
no valid neighbour under ball query.

Decision: degenerate edges (coincident, duplicate or collinear points, all-identical
clouds) are guarded by the smooth normalisation v / sqrt(|v|^2 + eps) instead of
v / |v|. Reason: it is exactly equivariant (it only uses |v|), differentiable everywhere
with finite gradients (bounded by 1 / sqrt(eps)), equal to v / |v| up to a relative
eps / (2 |v|^2) for normal edges, and it shrinks a degenerate axis to zero instead of
producing NaN, so the projections onto that axis fade out continuously.

Layouts. The public functions take the usual (..., 3) layout; the ``_cf`` functions the
component-first layout (3, B, N, k): every component is a contiguous plane, so dot and
cross products are plain elementwise ops on contiguous memory (no strided Slice /
ReduceSum over a trailing axis of size 3, which dominated onnxruntime's profile). The
network's hot path goes one step further (functions with ``vec_``): a vector is a tuple
of its three component tensors, so no op ever splits or stacks components (in
onnxruntime every ``v[0]`` of a (3, ...) tensor is a Split that copies, and every stack a
Concat); the three planes of a gather are split once. Same formulas, same numbers.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "cross",
    "smooth_norm",
    "smooth_normalize",
    "neighbourhood_centre",
    "edge_frames",
    "dot_cf",
    "cross_cf",
    "smooth_normalize_cf",
    "neighbourhood_centre_cf",
    "edge_frames_cf",
    "Vec",
    "vec_sub",
    "vec_scale",
    "vec_cross",
    "vec_normalize",
    "edge_frames_vec",
]


# --- (..., 3) layout ----------------------------------------------------------------


def cross(u: Tensor, v: Tensor) -> Tensor:
    """Cross product over the last axis (size 3), broadcasting (exports to ONNX)."""
    u, v = torch.broadcast_tensors(u, v)
    return torch.linalg.cross(u, v, dim=-1)


def smooth_norm(v: Tensor, eps: float) -> Tensor:
    """sqrt(|v|^2 + eps) over the last axis, keepdim: a norm with a finite gradient at 0."""
    return torch.sqrt((v * v).sum(-1, keepdim=True) + eps)


def smooth_normalize(v: Tensor, eps: float) -> Tensor:
    """v / sqrt(|v|^2 + eps): unit length for |v|^2 >> eps, tends to 0 as v -> 0."""
    return v * torch.rsqrt((v * v).sum(-1, keepdim=True) + eps)


def neighbourhood_centre(x: Tensor, x_nb: Tensor, mask: Tensor | None) -> Tensor:
    """m_i = mean of x_i and its valid neighbours.

    Args:
        x: node positions (B, N, 3).
        x_nb: neighbour positions (B, N, k, 3).
        mask: (B, N, k) bool or None (all valid).

    Returns:
        (B, N, 3), always defined (node i is part of its own mean).
    """
    if mask is None:
        return (x + x_nb.sum(2)) / (x_nb.shape[2] + 1)
    w = mask.to(x.dtype).unsqueeze(-1)  # (B, N, k, 1)
    return (x + (x_nb * w).sum(2)) / (1.0 + w.sum(2))


def edge_frames(x: Tensor, x_nb: Tensor, centre: Tensor, eps: float) -> tuple[Tensor, Tensor, Tensor]:
    """The frame (a, b, c) of every edge (i, k).

    Args:
        x: node positions x_i (B, N, 3).
        x_nb: neighbour positions x_k (B, N, k, 3).
        centre: m_i (B, N, 3), e.g. from ``neighbourhood_centre``.
        eps: guard of the smooth normalisation (squared length units).

    Returns:
        a, b, c, each (B, N, k, 3); orthonormal for non-degenerate edges, shrunk towards
        0 (never NaN) for degenerate ones.
    """
    u = (x - centre).unsqueeze(2).permute(3, 0, 1, 2)  # (3, B, N, 1)
    v = (x_nb - centre.unsqueeze(2)).permute(3, 0, 1, 2)  # (3, B, N, k)
    a, b, c = edge_frames_cf(u, v, eps)
    return a.permute(1, 2, 3, 0), b.permute(1, 2, 3, 0), c.permute(1, 2, 3, 0)


# --- component-first (3, ...) layout ------------------------------------------------


def dot_cf(u: Tensor, v: Tensor) -> Tensor:
    """Dot product over the leading component axis: (3, ...) x (3, ...) -> (...).

    Written as u0 v0 + u1 v1 + u2 v2 on contiguous planes (a ReduceSum over the leading
    axis was twice as slow in onnxruntime)."""
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def cross_cf(u: Tensor, v: Tensor) -> Tensor:
    """Cross product over the leading component axis, broadcasting: -> (3, ...)."""
    return torch.stack(vec_cross(tuple(u.unbind(0)), tuple(v.unbind(0))), dim=0)


def smooth_normalize_cf(v: Tensor, eps: float) -> Tensor:
    """v / sqrt(|v|^2 + eps) over the leading component axis."""
    return v * torch.rsqrt(dot_cf(v, v) + eps)


def neighbourhood_centre_cf(x: Tensor, x_nb: Tensor, mask: Tensor | None) -> Tensor:
    """Component-first ``neighbourhood_centre``: x (3, B, N), x_nb (3, B, N, k) -> (3, B, N)."""
    if mask is None:
        return (x + x_nb.sum(-1)) / (x_nb.shape[-1] + 1)
    w = mask.to(x.dtype)  # (B, N, k)
    return (x + (x_nb * w).sum(-1)) / (1.0 + w.sum(-1))


def edge_frames_cf(u: Tensor, v: Tensor, eps: float) -> tuple[Tensor, Tensor, Tensor]:
    """Frames from centred positions, component-first.

    Args:
        u: x_i - m_i, (3, B, N, 1) (broadcast over the neighbours).
        v: x_k - m_i, (3, B, N, k).
        eps: guard of the smooth normalisations.

    Returns:
        a, b, c, each (3, B, N, k).
    """
    a, b, c = edge_frames_vec(tuple(u.unbind(0)), tuple(v.unbind(0)), eps)
    return torch.stack(a, dim=0), torch.stack(b, dim=0), torch.stack(c, dim=0)


# --- vectors as tuples of component tensors (the network's hot path) ---------------

Vec = tuple[Tensor, Tensor, Tensor]


def vec_sub(u: Vec, v: Vec) -> Vec:
    """u - v, broadcasting each component."""
    return (u[0] - v[0], u[1] - v[1], u[2] - v[2])


def vec_scale(v: Vec, s: Tensor) -> Vec:
    """v * s for a scalar field s (broadcast)."""
    return (v[0] * s, v[1] * s, v[2] * s)


def vec_cross(u: Vec, v: Vec) -> Vec:
    """u x v, broadcasting each component."""
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def vec_normalize(v: Vec, eps: float) -> Vec:
    """v / sqrt(|v|^2 + eps) (``smooth_normalize``)."""
    return vec_scale(v, torch.rsqrt(dot_cf(v, v) + eps))


def edge_frames_vec(u: Vec, v: Vec, eps: float) -> tuple[Vec, Vec, Vec]:
    """``edge_frames_cf`` on tuples: u = x_i - m_i (broadcast over the neighbours),
    v = x_k - m_i -> a, b, c."""
    a = vec_normalize(vec_sub(u, v), eps)
    b = vec_normalize(vec_cross(u, v), eps)
    c = vec_cross(a, b)
    return a, b, c
