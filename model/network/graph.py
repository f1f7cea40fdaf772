"""Dense, export-friendly neighbourhood graphs (no torch_cluster / torch_scatter).

Every graph has a fixed number k of neighbour slots per node, so every tensor has a
static shape and the whole thing traces to ONNX as MatMul + TopK + Gather:

- ``knn_graph``: the k nearest other points (self excluded by index, not by distance, so
  a duplicate of point i is a neighbour of i at distance 0).
- ``ball_query``: the k nearest other points within ``radius``, padded to k; padded
  slots point at the nearest neighbour (a valid index, so gathers never read garbage)
  and carry ``mask = False``.

Ties (duplicate points). TopK is deterministic run to run, but the order among exactly
equal distances is the implementation's (ONNX specifies lower index first, PyTorch's CPU
partial sort does not promise it). Equal distances to *coincident* points are harmless:
the candidates have the same coordinates, and coincident points get the same features,
so the output does not depend on which one is taken. The set of selected distances is
always the brute-force one (tested).

Reductions over the neighbour axis take a validity mask; ``mask=None`` means "all slots
valid" (kNN), which lets the network skip the masking arithmetic.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor, nn

__all__ = [
    "pairwise_sq_distances",
    "knn_graph",
    "ball_query",
    "build_graph",
    "gather_neighbours",
    "gather_neighbours_cf",
    "flat_neighbour_index",
    "masked_mean",
    "mean_weights",
    "GraphBuilder",
]


def _augment(x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """[x, 1, |x|^2] and [-2 y, |y|^2, 1]: their dot product is |x - y|^2."""
    xx = (x * x).sum(-1, keepdim=True)  # (B, N, 1)
    yy = (y * y).sum(-1, keepdim=True)  # (B, M, 1)
    xa = torch.cat([x, torch.ones_like(xx), xx], dim=-1)  # (B, N, 5)
    ya = torch.cat([-2.0 * y, yy, torch.ones_like(yy)], dim=-1)  # (B, M, 5)
    return xa, ya


def pairwise_sq_distances(x: Tensor, y: Tensor | None = None) -> Tensor:
    """|x_i - y_j|^2 for x (B, N, 3), y (B, M, 3) -> (B, N, M) in one batched MatMul.

    The squared norms are folded into the product, [x, 1, |x|^2] . [-2 y, |y|^2, 1], so
    no (B, N, M) broadcast additions are needed. Values can be slightly negative from
    cancellation; callers only rank them or clamp the few they keep.
    """
    xa, ya = _augment(x, x if y is None else y)
    return torch.matmul(xa, ya.transpose(1, 2))  # (B, N, M)


_SELF_CACHE: dict[tuple[int, torch.dtype, torch.device], Tensor] = {}


def _self_penalty(n: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """Cached (N, N) matrix with +inf on the diagonal and 0 elsewhere (eager mode only)."""
    key = (n, dtype, device)
    if key not in _SELF_CACHE:
        ar = torch.arange(n, device=device)
        eye = ar.unsqueeze(0) == ar.unsqueeze(1)  # (N, N)
        _SELF_CACHE[key] = torch.zeros((n, n), dtype=dtype, device=device).masked_fill(eye, float("inf"))
    return _SELF_CACHE[key]


def _drop_self(vals: Tensor, idx: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """From k + 1 sorted candidates, drop node i itself where present, else the last one."""
    n = idx.shape[1]
    node = torch.arange(n, device=idx.device).view(1, n, 1)
    slot = torch.arange(k + 1, device=idx.device)
    # position of self in the row (k + 1 when absent): keep the slots before it, shift the rest
    pos = torch.where(idx == node, slot, torch.full_like(slot, k + 1)).amin(-1, keepdim=True)  # (B, N, 1)
    before = slot[:k] < pos  # (B, N, k)
    return torch.where(before, vals[..., :k], vals[..., 1:]), torch.where(before, idx[..., :k], idx[..., 1:])


def _nearest_others(x: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """(idx (B, N, k) long, sq. distances (B, N, k)) of the k nearest points j != i.

    Self is excluded by index, so a duplicate of i at distance 0 is a neighbour while i
    is not. Two equivalent implementations, chosen for speed:

    - eager: +inf on the diagonal, added inside the distance MatMul (baddbmm with a
      cached matrix, no extra pass), then TopK k. PyTorch's CPU TopK switches to a slower
      algorithm above k = N / 64, so TopK k + 1 would cost twice as much at N = 1024, k = 16.
    - tracing / export: TopK k + 1, then drop self (or the last candidate when self is
      not among them: then k + 1 points coincide with i and any k of them are right).
      No (N, N) constant in the ONNX file and no (N, N) pass at run time.

    Both select the same neighbours up to the order of exactly tied distances.
    """
    n = x.shape[1]
    if not torch.jit.is_tracing() and k >= n:
        raise ValueError(f"k={k} neighbours need more than {n} points")
    xa, ya = _augment(x, x)
    if torch.jit.is_tracing() or torch.compiler.is_compiling():
        d2 = torch.matmul(xa, ya.transpose(1, 2))  # (B, N, N)
        vals, idx = torch.topk(d2, k + 1, dim=-1, largest=False, sorted=True)  # (B, N, k+1)
        vals, idx = _drop_self(vals, idx, k)
    else:
        d2 = torch.baddbmm(_self_penalty(n, x.dtype, x.device), xa, ya.transpose(1, 2))  # (B, N, N)
        vals, idx = torch.topk(d2, k, dim=-1, largest=False, sorted=True)  # (B, N, k)
    return idx, vals.clamp_min(0.0)


def knn_graph(x: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """k nearest neighbours of every point, self excluded.

    Args:
        x: points (B, N, 3).
        k: neighbours per node, k < N.

    Returns:
        idx (B, N, k) long, sorted by increasing distance; mask (B, N, k) bool, all True.
    """
    idx, _ = _nearest_others(x, k)
    return idx, torch.ones_like(idx, dtype=torch.bool)


def ball_query(x: Tensor, radius: float, k: int) -> tuple[Tensor, Tensor]:
    """The k nearest other points within ``radius`` (inclusive), padded to k slots.

    Args:
        x: points (B, N, 3).
        radius: ball radius, same unit as x.
        k: slots per node, k < N.

    Returns:
        idx (B, N, k) long: valid neighbours first, by increasing distance; padded slots
        repeat the nearest neighbour's index (valid even if that one is outside the ball).
        mask (B, N, k) bool: True for real neighbours. A node may have no valid slot.
    """
    idx, d2 = _nearest_others(x, k)
    mask = d2 <= radius * radius  # (B, N, k); sorted, so valid slots come first
    idx = torch.where(mask, idx, idx[..., :1])
    return idx, mask


def build_graph(
    x: Tensor, kind: Literal["knn", "ball"], k: int, radius: float
) -> tuple[Tensor, Tensor]:
    """``knn_graph`` or ``ball_query`` by name."""
    if kind == "knn":
        return knn_graph(x, k)
    if kind == "ball":
        return ball_query(x, radius, k)
    raise ValueError(f"unknown graph kind {kind!r}")


def flat_neighbour_index(idx: Tensor, n: int) -> Tensor:
    """Row indices into a (B*N, ...) table: idx (B, M, k) -> (B*M*k,) with batch offsets."""
    offset = torch.arange(idx.shape[0], device=idx.device).view(-1, 1, 1) * n  # (B, 1, 1)
    return (idx + offset).reshape(-1)


def gather_neighbours(t: Tensor, idx: Tensor) -> Tensor:
    """Neighbour rows: t (B, N, C), idx (B, M, k) -> (B, M, k, C) with out[b, i, j] = t[b, idx[b, i, j]].

    One row Gather on the flattened (B*N, C) tensor with batch offsets, cheaper than a
    GatherElements with a (B, M*k, C) expanded index. Works with a dynamic batch size.
    """
    n, c = t.shape[1], t.shape[2]
    m, k = idx.shape[1], idx.shape[2]
    flat = flat_neighbour_index(idx, n)  # (B*M*k,)
    return t.reshape(-1, c).index_select(0, flat).reshape(-1, m, k, c)


def gather_neighbours_cf(t: Tensor, idx: Tensor) -> Tensor:
    """Component-first gather: t (C, B, N), idx (B, M, k) -> (C, B, M, k).

    For 3-vectors stored as (3, B, N) (see ``model.network.frames``). Implemented as a
    row Gather of the (B*N, C) table followed by a transpose: onnxruntime's Gather along
    a non-leading axis copies element by element and was 2.5x slower.
    """
    c, n = t.shape[0], t.shape[2]
    m, k = idx.shape[1], idx.shape[2]
    flat = flat_neighbour_index(idx, n)
    rows = t.permute(1, 2, 0).reshape(-1, c).index_select(0, flat)  # (B*M*k, C)
    return rows.t().reshape(c, -1, m, k)


def mean_weights(mask: Tensor | None, dtype: torch.dtype) -> Tensor | None:
    """Per-slot weights (B, N, k, 1) of a masked mean: mask / max(count, 1); None -> None.

    Computed once per graph and reused by every layer, so a masked mean is a single
    multiply-and-sum over the neighbour axis. A node without valid slots gets all zeros.
    """
    if mask is None:
        return None
    w = mask.to(dtype)  # (B, N, k)
    w = w / w.sum(-1, keepdim=True).clamp_min(1.0)
    return w.unsqueeze(-1)  # (B, N, k, 1)


def masked_mean(values: Tensor, weights: Tensor | None) -> Tensor:
    """Mean over the neighbour axis: values (B, N, k, C), weights from ``mean_weights``.

    ``weights=None`` is the plain mean (all slots valid). Nodes with no valid slot get 0.
    """
    if weights is None:
        return values.mean(dim=2)
    # a batched (1 x k) @ (k x C) product: faster than multiply-and-sum in torch and onnxruntime
    return torch.matmul(weights.transpose(-1, -2), values).squeeze(-2)  # (B, N, C)


class GraphBuilder(nn.Module):
    """Module wrapper of ``build_graph`` (so cost tables can attribute its MatMul + TopK).

    Args:
        kind: "knn" or "ball".
        k: neighbours per node.
        radius: ball radius (same unit as the points passed to ``forward``).

    Shapes: points (B, N, 3) -> idx (B, N, k) long, mask (B, N, k) bool.
    """

    def __init__(self, kind: Literal["knn", "ball"], k: int, radius: float) -> None:
        super().__init__()
        self.kind = kind
        self.k = k
        self.radius = radius

    def forward(self, points: Tensor) -> tuple[Tensor, Tensor]:
        return build_graph(points, self.kind, self.k, self.radius)

    def extra_repr(self) -> str:
        return f"kind={self.kind}, k={self.k}, radius={self.radius}"
