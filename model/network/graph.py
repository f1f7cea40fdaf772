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

Scan order (speed only). TopK scans each row of the (N, N) distance matrix in column
order and keeps a heap of the best k; every candidate that beats the heap's worst costs a
re-heapify with unpredictable branches. The network's points are ordered by range, so a
row meets its neighbours (which have similar ranges) in a long run of ever closer points
and re-heapifies at almost every one of them. The candidates are therefore scanned in a
fixed pseudo-random order (column j holds point (j * a) mod N, a coprime to N near
N / golden ratio) and the indices mapped back: the same neighbours, sorted the same way,
with a cheaper TopK in onnxruntime and PyTorch on real scans (``docs/latency.md``, graph kernels).

Slot-major layout (the network's hot path, :class:`SlotGraph`). Edge tensors are stored
(k, M, ...) with M = B * N: slot j of every node is one contiguous block. Broadcasting a
node tensor (M, C) or (3, 1, M) over the slots is then a loop over k large contiguous
blocks (onnxruntime's broadcast over a trailing axis of k = 16 is slower), and a mean
over the slots is one (1, k) x (k, M * C) MatMul, cheaper than a batched
(1, k) x (k, C) MatMul per node (measurements: ``docs/latency.md``, graph kernels).
"""

from __future__ import annotations

import math
import warnings
from typing import Literal, NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

__all__ = [
    "SlotGraph",
    "slot_graph",
    "gather_slots",
    "gather_slots_cf",
    "slot_mean",
    "slot_mean_cf",
    "slot_centre_cf",
    "scan_order",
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


_SCAN_CACHE: dict[tuple[int, torch.device], Tensor] = {}
_SELF_CACHE: dict[tuple[int, torch.dtype, torch.device], Tensor] = {}


def _scan_multiplier(n: int) -> int:
    """a of ``scan_order``: the integer coprime to n nearest above n / golden ratio."""
    a = max(1, int(round(n * (math.sqrt(5.0) - 1.0) / 2.0)))
    while math.gcd(a, n) != 1:
        a += 1
    return a


def scan_order(n: int, device: torch.device | None = None) -> Tensor:
    """The fixed candidate order of the neighbour search (see module docstring): (N,) long,
    entry j = (j * a) mod n, a coprime to n (``_scan_multiplier``)."""
    dev = torch.device(device) if device is not None else torch.device("cpu")
    if torch.jit.is_tracing():
        # not cached: every trace invocation must record the same ops (the trace checker
        # compares two of them); a constant after export either way, as intended
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            return torch.from_numpy((np.arange(n, dtype=np.int64) * _scan_multiplier(n)) % n).to(dev)
    key = (n, dev)
    if key not in _SCAN_CACHE:
        _SCAN_CACHE[key] = torch.from_numpy((np.arange(n, dtype=np.int64) * _scan_multiplier(n)) % n).to(dev)
    return _SCAN_CACHE[key]


def _static_int(v) -> int:
    """A size as a Python int. While tracing, sizes are traced tensors; the sizes used
    here (N) are fixed at export (LRFT's A is N x r), so a constant is what is wanted."""
    if isinstance(v, int):
        return v
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return int(v)


def _self_penalty(n: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """Cached (N, N) matrix, +inf where column j (in scan order) is node i itself, else 0
    (eager mode only)."""
    key = (n, dtype, device)
    if key not in _SELF_CACHE:
        ar = torch.arange(n, device=device)
        is_self = scan_order(n, device).unsqueeze(0) == ar.unsqueeze(1)  # (N, N)
        _SELF_CACHE[key] = torch.zeros((n, n), dtype=dtype, device=device).masked_fill(is_self, float("inf"))
    return _SELF_CACHE[key]


def _drop_self(vals: Tensor, idx: Tensor, k: int, ordered: bool = True, n: int | None = None) -> tuple[Tensor, Tensor]:
    """From k + 1 candidates, drop node i itself where present, else the last one (sorted
    candidates) or the farthest one (``ordered=False``: candidates in any order)."""
    n = idx.shape[1] if n is None else n
    node = torch.arange(n, device=idx.device).view(1, n, 1)
    slot = torch.arange(k + 1, device=idx.device)
    # position of self in the row (k + 1 when absent): keep the slots before it, shift the rest
    pos = torch.where(idx == node, slot, torch.full_like(slot, k + 1)).amin(-1, keepdim=True)  # (B, N, 1)
    if not ordered:
        pos = torch.where(pos > k, vals.argmax(-1, keepdim=True), pos)
    before = slot[:k] < pos  # (B, N, k)
    return torch.where(before, vals[..., :k], vals[..., 1:]), torch.where(before, idx[..., :k], idx[..., 1:])


def _pad_candidates(ya: Tensor, order: Tensor, groups: int) -> tuple[Tensor, Tensor]:
    """Append far-away dummy candidates to ya (B, N, 5) (see ``_augment``) so that their
    number is a multiple of ``groups``; their distance to any point is the dtype's largest
    finite value. ``order`` is extended with point 0 for them, so a position can never map
    out of range."""
    pad = (-_static_int(ya.shape[1])) % groups
    if pad == 0:
        return ya, order
    # [x, 1, |x|^2] . [0, 0, 0, fmax, 0] = the largest finite value: no real candidate
    # (finite coordinates) is farther, so a dummy can never be selected. A constant in an
    # exported graph (an initializer, not a run-time scatter).
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        dummy = torch.tensor([0.0, 0.0, 0.0, torch.finfo(ya.dtype).max, 0.0], dtype=ya.dtype, device=ya.device)
    ya = torch.cat([ya, dummy.expand(ya.shape[0], pad, 5)], dim=1)
    return ya, torch.cat([order, order.new_zeros(pad)])


def _nearest_others(x: Tensor, k: int, ordered: bool = True, ceiling: float | None = None) -> tuple[Tensor, Tensor]:
    """(idx (B, N, k) long, sq. distances (B, N, k)) of the k nearest points j != i.

    Self is excluded by index, so a duplicate of i at distance 0 is a neighbour while i
    is not. Candidates are scanned in ``scan_order`` (columns of the distance matrix are
    the points in that order; TopK positions are mapped back through it). Two equivalent
    implementations, chosen for speed:

    - eager: +inf where the column is node i itself, added inside the distance MatMul
      (baddbmm with a cached matrix, no extra pass), then TopK k. PyTorch's CPU TopK
      switches to a slower algorithm above k = N / 64, so TopK k + 1 would cost twice as
      much at N = 1024, k = 16.
    - tracing / export: TopK k + 1, then drop self (or the last candidate when self is
      not among them: then k + 1 points coincide with i and any k of them are right).
      No (N, N) constant in the ONNX file and no (N, N) pass at run time.

    A ceiling on the distances before the exported TopK (speed only). onnxruntime's TopK
    keeps a heap of the best k + 1 and re-heapifies for every candidate that beats its
    worst; clipped candidates tie at the ceiling and no longer displace one another.
    - ``ceiling`` given (the unordered ball query passes just above radius^2): on real
      indoor scans the TopK costs half as much. Distances below it, hence every neighbour
      inside the ball, are unchanged; only which outside points fill the masked slots
      changes, and the network never reads those (``slot_graph``).
    - otherwise a per-row bound: the columns are cut into k + 1 groups (padded with
      ``_pad_candidates`` far-away dummies to a multiple of k + 1); the largest of the
      group minima is the distance of one of k + 1 distinct candidates, so at least k + 1
      candidates lie within it, and the ceiling sits just above it. The k + 1 nearest
      keep their exact distances: the same neighbours, with the TopK and its bound
      together cheaper on KITTI scans (``docs/latency.md``, graph kernels).
    The returned distances are clipped too. Coordinates must be finite (the service drops
    non-finite points): a NaN reaches every row's bound in PyTorch's reductions.

    Both select the same neighbours up to the order of exactly tied distances. Sorted by
    increasing distance unless ``ordered=False``, which lets the exported TopK skip its
    final sort (a share of its time in onnxruntime; PyTorch's sorts for free and stays sorted).
    """
    n_int = _static_int(x.shape[1])
    if k >= n_int:  # also while tracing: the padded export would otherwise hide it
        raise ValueError(f"k={k} neighbours need more than {n_int} points")
    order = scan_order(n_int, x.device)  # (N,) constant
    xa, ya = _augment(x, x)
    ya = ya.index_select(1, order)  # candidates in scan order
    if torch.jit.is_tracing() or torch.compiler.is_compiling():
        if ceiling is None:
            ya, order = _pad_candidates(ya, order, k + 1)  # (B, N + pad, 5), (N + pad,)
        d2 = torch.matmul(xa, ya.transpose(1, 2))  # (B, N, N + pad)
        if ceiling is None:
            group_min = d2.reshape(-1, n_int, k + 1, d2.shape[-1] // (k + 1)).amin(-1)  # (B, N, k+1)
            bound = group_min.amax(-1, keepdim=True)  # (B, N, 1): >= the (k+1)-th distance
            d2 = torch.minimum(d2, bound + (bound.abs() + 1e-6) * 2.0**-10)  # just above it
        else:
            d2 = torch.clamp_max(d2, ceiling)
        vals, pos = torch.topk(d2, k + 1, dim=-1, largest=False, sorted=ordered)  # (B, N, k+1)
        # column -> point through the scan order, as one element gather (GatherElements:
        # several times cheaper in onnxruntime than (pos * a) mod N on int64, or a row Gather)
        idx = torch.gather(order.unsqueeze(0), 1, pos.reshape(1, -1)).reshape(pos.shape)
        vals, idx = _drop_self(vals, idx, k, ordered, n_int)
    else:
        d2 = torch.baddbmm(_self_penalty(n_int, x.dtype, x.device), xa, ya.transpose(1, 2))  # (B, N, N)
        vals, pos = torch.topk(d2, k, dim=-1, largest=False, sorted=True)  # (B, N, k)
        idx = order[pos]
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


def ball_query(x: Tensor, radius: float, k: int, ordered: bool = True) -> tuple[Tensor, Tensor]:
    """The k nearest other points within ``radius`` (inclusive), padded to k slots.

    Args:
        x: points (B, N, 3).
        radius: ball radius, same unit as x.
        k: slots per node, k < N.
        ordered: False lets the slots come in any order, padded slots holding the index
            of some point outside the ball (still valid, but masked); for consumers that
            only reduce over valid slots (the network), as it spares the sort when exported.

    Returns:
        idx (B, N, k) long: valid neighbours first, by increasing distance; padded slots
        repeat the nearest neighbour's index (valid even if that one is outside the ball).
        mask (B, N, k) bool: True for real neighbours. A node may have no valid slot.
    """
    if not radius > 0:  # also NaN; a zero ceiling would mark every slot valid
        raise ValueError(f"ball query radius must be > 0, got {radius}")
    # unordered slots: a TopK ceiling just above radius^2 (still distinct from it in
    # float32); ordered ones keep the true nearest point for the padding
    ceiling = None if ordered else radius * radius * (1.0 + 2.0**-10)
    idx, d2 = _nearest_others(x, k, ordered, ceiling=ceiling)
    mask = d2 <= radius * radius  # (B, N, k); sorted, so valid slots come first
    if ordered:
        idx = torch.where(mask, idx, idx[..., :1])
    return idx, mask


def build_graph(
    x: Tensor, kind: Literal["knn", "ball"], k: int, radius: float, ordered: bool = True
) -> tuple[Tensor, Tensor]:
    """``knn_graph`` or ``ball_query`` by name (``ordered``: see ``ball_query``)."""
    if kind == "knn":
        idx, _ = _nearest_others(x, k, ordered)
        return idx, torch.ones_like(idx, dtype=torch.bool)
    if kind == "ball":
        return ball_query(x, radius, k, ordered)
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
    a non-leading axis copies element by element (slower; ``docs/latency.md``, graph kernels).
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


# --- slot-major layout (the network's hot path) -------------------------------------


class SlotGraph(NamedTuple):
    """A neighbourhood graph in the slot-major layout (see module docstring).

    flat: (k * M,) long, row of slot (j, b, i) in a (B * N, ...) node table, ordered
        slot-major (j outermost), M = B * N.
    k: slots per node.
    valid: (k, M) float 0/1 of real neighbours, or None (all valid, kNN).
    count: (M,) float, valid slots per node, or None.
    weights: (k, M) float, valid / max(count, 1), the masked-mean weights, or None.
    cache: per-forward cache (weights expanded to a feature width, shared by layers).
    rep: (M,) long, row in the (k * M) slot table of each node's representative slot
        (its first valid one, slot 0 if none), or None. Invalid slots hold the
        representative's neighbour in ``flat``, so their values duplicate its values
        exactly; ``slot_mean`` uses that (see there).
    n_dup: (M, 1) float, invalid slots per node (k - count); inv_count: (M, 1) float,
        1 / count, 0 where count = 0; both None without a mask.
    """

    flat: Tensor
    k: int
    valid: Tensor | None
    count: Tensor | None
    weights: Tensor | None
    cache: dict
    rep: Tensor | None = None
    n_dup: Tensor | None = None
    inv_count: Tensor | None = None


def slot_graph(
    idx: Tensor, mask: Tensor | None, dtype: torch.dtype, weights: Tensor | None = None, k: int | None = None
) -> SlotGraph:
    """SlotGraph of idx (B, N, k) long and mask (B, N, k) bool | None (all valid).

    ``weights`` (B, N, k, 1), from ``mean_weights``, may be given; by default they are
    computed from the mask. ``k`` (a Python int, e.g. the configuration's) keeps the
    slot count a constant in an exported graph.
    """
    bsz, n = idx.shape[0], idx.shape[1]
    k = idx.shape[2] if k is None else k
    offset = torch.arange(bsz, device=idx.device).view(-1, 1, 1) * n  # (B, 1, 1)
    flat = (idx + offset).permute(2, 0, 1).reshape(-1)  # (k * B * N,)
    if mask is None:
        return SlotGraph(flat, k, None, None, None, {})
    valid = mask.permute(2, 0, 1).reshape(k, -1).to(dtype)  # (k, M)
    count = slot_sum(valid, k)  # (M,)
    if weights is None:
        w = valid / count.clamp_min(1.0)
    else:
        w = weights.squeeze(-1).permute(2, 0, 1).reshape(k, -1).to(dtype)
    # invalid slots -> the representative (first valid) slot's neighbour: every masked
    # reduction ignores them, so the network's function is unchanged, and their values
    # become exact copies that slot_mean can subtract instead of multiplying by a mask
    m = valid.shape[1]
    rep = torch.argmax(valid, dim=0) * m + torch.arange(m, device=idx.device)  # (M,)
    flat_km = flat.reshape(k, -1)  # (k, M)
    flat = torch.where(valid > 0, flat_km, flat.index_select(0, rep).unsqueeze(0)).reshape(-1)
    n_dup = (float(k) - count).unsqueeze(1)  # (M, 1)
    # 0 without a valid slot: that node's mean is then exactly 0, not the rounding residue
    # of subtracting its copies (which depends on what the padding points at)
    inv_count = ((count > 0).to(dtype) / count.clamp_min(1.0)).unsqueeze(1)  # (M, 1)
    return SlotGraph(flat, k, valid, count, w, {}, rep, n_dup, inv_count)


def gather_slots(table: Tensor, graph: SlotGraph) -> Tensor:
    """Neighbour rows of a node table: (M, C) -> (k * M, C), slot-major."""
    return table.index_select(0, graph.flat)


def gather_slots_cf(cols: Tensor, graph: SlotGraph) -> tuple[Tensor, Tensor, Tensor]:
    """Neighbour 3-vectors as a tuple of components: cols (3, M) -> 3 x (k, M).

    One element gather along the node axis, with the slot index expanded to (3, k * M)
    once per graph (``graph.cache``): a GatherElements in onnxruntime, cheaper than a
    row Gather of (M, 3) plus a transpose there (its Gather pays per index whatever
    the row width, and copies element by element along a non-leading axis; profile in
    ``docs/latency.md``). Exact (a gather), so eager and export agree bit for bit.
    """
    if "flat3" not in graph.cache:
        graph.cache["flat3"] = graph.flat.unsqueeze(0).expand(3, -1)  # (3, E)
    planes = torch.gather(cols, 1, graph.cache["flat3"]).reshape(3, graph.k, -1)  # (3, k, M)
    return tuple(planes.unbind(0))


def slot_mean(values: Tensor, graph: SlotGraph, width: int | None = None) -> Tensor:
    """Mean over the valid slots: values (k, M, C) -> (M, C); nodes without valid slot -> 0.

    One (1, k) x (k, M * C) MatMul. With a mask the values are first multiplied by the
    weights expanded to (k, M, C), built once per width and forward as a rank-1 product
    (E, 1) x (1, C) (exact: w * 1) and kept in ``graph.cache`` (onnxruntime's Expand and
    broadcasting Mul over a trailing axis are slower; ``docs/latency.md``). ``width`` = C as a Python int
    (the cache key; while tracing, sizes are tensors).
    """
    k = graph.k
    c = values.shape[-1] if width is None else width
    flat = values.reshape(k, -1)
    if graph.weights is None:
        return torch.matmul(values.new_full((1, k), 1.0 / k), flat).reshape(-1, c)
    if graph.rep is not None:
        # invalid slots are copies of the representative valid slot (slot_graph), so the
        # masked mean is (sum of all slots - n_dup * representative) / count: an (M, C)
        # correction instead of a (k, M, C) mask product (the ball query's main extra cost)
        total = torch.matmul(values.new_ones((1, k)), flat).reshape(-1, c)  # (M, C)
        dup = values.reshape(-1, c).index_select(0, graph.rep)  # (M, C)
        return (total - graph.n_dup * dup) * graph.inv_count
    key = ("expanded", c if isinstance(c, int) else _static_int(c))
    if key not in graph.cache:
        graph.cache[key] = torch.matmul(graph.weights.reshape(-1, 1), values.new_ones((1, c))).reshape(k, -1)
    return torch.matmul(values.new_ones((1, k)), flat * graph.cache[key]).reshape(-1, c)


def slot_sum(values: Tensor, k: int | None = None) -> Tensor:
    """Sum over the slots of a scalar field: (k, M) -> (M,), as a (1, k) x (k, M) MatMul
    (onnxruntime's ReduceSum over a leading axis is several times slower). ``k`` as a
    Python int keeps the (1, k) ones a constant in an exported graph."""
    return torch.matmul(values.new_ones((1, values.shape[0] if k is None else k)), values).reshape(-1)


def slot_mean_cf(values: tuple[Tensor, ...], graph: SlotGraph) -> tuple[Tensor, ...]:
    """Mean over the valid slots of each component: 3 x (k, M) -> 3 x (M,)."""
    if graph.weights is None:
        return tuple(slot_sum(v, graph.k) * (1.0 / graph.k) for v in values)
    return tuple(slot_sum(v * graph.weights, graph.k) for v in values)


def slot_centre_cf(x: tuple[Tensor, ...], x_nb: tuple[Tensor, ...], graph: SlotGraph) -> tuple[Tensor, ...]:
    """Neighbourhood centre m_i (node and its valid neighbours), per component:
    x 3 x (M,), x_nb 3 x (k, M) -> 3 x (M,)."""
    if graph.valid is None:
        return tuple((xj + slot_sum(nj, graph.k)) / (graph.k + 1) for xj, nj in zip(x, x_nb))
    denom = 1.0 + graph.count  # (M,)
    return tuple((xj + slot_sum(nj * graph.valid, graph.k)) / denom for xj, nj in zip(x, x_nb))


class GraphBuilder(nn.Module):
    """Module wrapper of ``build_graph`` (so cost tables can attribute its MatMul + TopK).

    Args:
        kind: "knn" or "ball".
        k: neighbours per node.
        radius: ball radius (same unit as the points passed to ``forward``).
        ordered: see ``ball_query`` (the network passes False: it only reduces over slots).

    Shapes: points (B, N, 3) -> idx (B, N, k) long, mask (B, N, k) bool.
    """

    def __init__(self, kind: Literal["knn", "ball"], k: int, radius: float, ordered: bool = True) -> None:
        super().__init__()
        self.kind = kind
        self.k = k
        self.radius = radius
        self.ordered = ordered

    def forward(self, points: Tensor) -> tuple[Tensor, Tensor]:
        return build_graph(points, self.kind, self.k, self.radius, self.ordered)

    def extra_repr(self) -> str:
        return f"kind={self.kind}, k={self.k}, radius={self.radius}"
