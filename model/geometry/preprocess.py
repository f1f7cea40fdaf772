"""Preprocessing from a raw scan to the network's input: one definition for training,
export and serving (numpy only).

Pipeline per cloud (``prepare_cloud``):
1. ``clean_points``: drop rows with NaN or Inf and exact (0, 0, 0) rows (LiDAR dropouts).
   Float64 input stays float64 until step 2 (a map frame 1e6 m out keeps its millimetres).
2. ``voxel_downsample``: centroid of each occupied voxel of the profile's size, in the
   cloud's *local frame*: the caller's frame shifted by ``frame_origin`` (float64).
   Without a ``frame_origin`` (training, its cached pool, the default) the local frame is
   the caller's: the grid is anchored at (0, 0, 0) and the points are read as float32,
   exactly as before the local frame existed. The registration pipeline passes one
   (``model.registration.frames``: for a pair, the mean of the target's valid points,
   shared by both clouds). Reason: anchored at the absolute origin, the voxels, hence
   the sample, the network's input and the pose, changed when both clouds were moved by
   the same vector, and float32 coordinates 5 km out lost ICP's precision. The local
   frame moves with the clouds, so sampling, solvers, ICP and scoring are the same for
   any shift; the pose is mapped back to the caller's frames in float64
   (``PreparedPair.from_local``). Two scans of one place in one pair sharing a frame
   still get the same keys for the same voxels.
3. ``select_indices``: exactly N points.
   - more than N voxels: the N voxels with the smallest hash of their integer voxel key
     (splitmix64). This is a uniform random sample over the occupied voxels, so uniform
     over the scanned surface, but deterministic and independent of the input order:
     the same scene gives the same sample however the caller orders its points.
   - fewer than N (but at least ``MIN_POINTS``): nearest-index upsampling of the
     range-ordered points, ``idx = floor(arange(N) * m / N)``: every point appears
     floor(N/m) or ceil(N/m) times, duplicates sit next to each other, and the order
     stays non-increasing in range. The network tolerates coincident points.
   - fewer than ``MIN_POINTS``: ``TooFewPointsError``.
4. ``order_by_range``: descending distance from the sensor origin (paper, Method), ties
   broken by the coordinates so the order is total.
5. Canonical frame: each cloud is translated by its own centroid (of its N points).
   Decision: the paper moves the source to a canonical frame and expresses the target
   "relative to it"; we centre the target on its own centroid as well. Reason: a
   mapping backend may send a target in map coordinates kilometres away from the
   source's sensor frame; centring both keeps the regression's translation target at
   the scale of the scene overlap instead of the caller's coordinate offsets, and no
   rotation is touched, so the network's rotation equivariance is preserved.

Poses: with c_s, c_t the centroids, the canonical pose is
``T_can = Trans(-c_t) @ T_target_source @ Trans(c_s)`` and ``PreparedPair.to_caller``
inverts it. With o_s, o_t the frame origins, the local pose (what solvers and ICP work
on) is ``T_local = Trans(-o_t) @ T_target_source @ Trans(o_s)`` (``to_local`` /
``from_local``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .profiles import Profile, get_profile
from .transforms import make_transform

N_POINTS = 1024
#: Below this many occupied voxels a scan cannot be registered meaningfully.
MIN_POINTS = 64
_MASK21 = (1 << 21) - 1

__all__ = [
    "N_POINTS",
    "MIN_POINTS",
    "TooFewPointsError",
    "clean_points",
    "valid_mean",
    "voxel_downsample",
    "select_indices",
    "order_by_range",
    "PreparedCloud",
    "PreparedPair",
    "prepare_cloud",
    "prepare_pair",
]


class TooFewPointsError(ValueError):
    """A cloud has fewer valid voxels than ``MIN_POINTS``."""


def as_points(points: np.ndarray, keep_float64: bool = False) -> np.ndarray:
    """Validate the (n, 3) shape; returns a float32 C-contiguous view or copy (float64
    input stays float64 with ``keep_float64``)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"expected an (n, 3) point array, got shape {points.shape}")
    if not (np.issubdtype(points.dtype, np.floating) or np.issubdtype(points.dtype, np.integer)):
        raise ValueError(f"expected numeric points, got dtype {points.dtype}")
    dtype = np.float64 if keep_float64 and points.dtype == np.float64 else np.float32
    return np.ascontiguousarray(points, dtype=dtype)


def clean_points(points: np.ndarray, keep_float64: bool = False) -> np.ndarray:
    """Drop non-finite rows and exact (0, 0, 0) rows (float64 kept with ``keep_float64``)."""
    points = as_points(points, keep_float64)
    # |p|^2 in float64 (no overflow or underflow from float32): non-finite iff a
    # coordinate is, zero iff the row is; one pass instead of two row reductions
    r2 = np.einsum("ij,ij->i", points, points, dtype=np.float64)
    keep = np.isfinite(r2) & (r2 > 0)
    return points if keep.all() else points[keep]


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """A fixed 64-bit integer hash (vectorised), used for order-free sampling."""
    x = x.astype(np.uint64, copy=True)
    with np.errstate(over="ignore"):
        x += np.uint64(0x9E3779B97F4A7C15)
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        x = x ^ (x >> np.uint64(31))
    return x


def _radix_order(key: np.ndarray, bits: int) -> np.ndarray:
    """Stable argsort of non-negative int64 keys below 2**bits (bits <= 32): one or two
    passes of numpy's 16-bit radix sort, faster than a stable int64 argsort
    (``benchmarks/preprocess_kernels.py``, docs/decisions.md)."""
    lo = (key & 0xFFFF).astype(np.uint16)
    order = np.argsort(lo, kind="stable")
    if bits > 16:
        hi = (key >> 16).astype(np.uint16)
        order = order[np.argsort(hi[order], kind="stable")]
    return order


def valid_mean(points: np.ndarray) -> np.ndarray:
    """The float64 mean (3,) of a cloud's valid rows (those ``clean_points`` keeps);
    zeros for a cloud without one. It moves with the cloud: a local frame there does
    not depend on the caller's frame."""
    return _mean_of(clean_points(points, keep_float64=True))


#: segments summed per ``np.add.reduceat`` call in ``_segment_sums``
_SEGMENT_BLOCK = 65536


def _segment_sums(values: np.ndarray, starts: np.ndarray, block: int = _SEGMENT_BLOCK) -> np.ndarray:
    """``np.add.reduceat(values, starts, axis=0)``, bit for bit, in blocks of ``block`` segments.

    Why: one ``reduceat`` call holds the GIL for its whole run, and a cloud whose points
    are each their own voxel has as many segments as points (issue 15: the service's
    event loop waited for it). Each segment is still summed alone and in the same order,
    so the sums, hence training's cached pool and descriptors, do not change.

    Shapes: values (n, 3), starts (m,) strictly increasing from 0 -> (m, 3).
    """
    if len(starts) <= block:
        return np.add.reduceat(values, starts, axis=0)
    out = np.empty((len(starts),) + values.shape[1:], values.dtype)
    for i in range(0, len(starts), block):
        s0 = int(starts[i])
        s1 = int(starts[i + block]) if i + block < len(starts) else len(values)
        np.add.reduceat(values[s0:s1], starts[i : i + block] - s0, axis=0, out=out[i : i + block])  # no temporary
    return out


def voxel_downsample(
    points: np.ndarray, voxel_size: float, origin: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Centroids of the occupied voxels and their integer keys.

    Returns (centroids (m, 3) float32, keys (m,) int64) in lexicographic order of the
    voxels' integer coordinates, so the result does not depend on the order of the input
    rows. Keys pack 21 bits per axis of the voxel coordinates (wrapped: they depend on
    where a voxel is, not on the cloud's extent, so the same place gets the same key,
    hence the same sample, in any scan voxelised from the same origin); extents over 2
    million voxels per axis get a spatial hash instead.

    ``origin`` (3,): the grid is anchored there and the centroids are relative to it
    (the local frame, module docstring); float64 points are then read as float64.
    None: anchored at (0, 0, 0), float32 points, as before the local frame.
    """
    points = as_points(points, keep_float64=origin is not None)
    if voxel_size <= 0:
        raise ValueError("voxel_size must be positive")
    if len(points) == 0:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.int64)
    o = None if origin is None else np.asarray(origin, np.float64).reshape(3)
    # the integer voxel coordinates (n, 3), a column at a time through one float64 buffer
    # (a whole float64 copy of the cloud beside the grid doubled this step's memory)
    grid = np.empty((len(points), 3), np.int64)
    col = np.empty(len(points), np.float64)
    for k in range(3):
        if o is None:
            np.multiply(points[:, k], 1.0 / voxel_size, out=col, dtype=np.float64)
        else:
            np.subtract(points[:, k], o[k], out=col, dtype=np.float64)
            col *= 1.0 / voxel_size
        grid[:, k] = np.floor(col, out=col)
    del col
    # per column: an axis-0 reduction of an (n, 3) array is many times slower
    lo = [int(grid[:, k].min()) for k in range(3)]
    span = [int(grid[:, k].max()) - lo[k] for k in range(3)]
    bits = [s.bit_length() for s in span]
    if sum(bits) <= 63:
        # the voxel coordinates relative to the cloud's corner, packed (n,): the sort key
        rel = (grid[:, 0] - lo[0]) << (bits[1] + bits[2])
        rel |= (grid[:, 1] - lo[1]) << bits[2]
        rel |= grid[:, 2] - lo[2]
        order = _radix_order(rel, sum(bits)) if sum(bits) <= 32 else np.argsort(rel, kind="stable")
        sk = np.take(rel, order)
        del rel
    else:
        # rows in lexicographic (x, y, z) order, ties in input order; the voxel index of
        # each sorted row as the key. lexsort releases the GIL, where np.unique(axis=0)
        # sorts a structured view holding it (seconds for scattered clouds: issue 15)
        order = np.lexsort((grid[:, 2], grid[:, 1], grid[:, 0]))
        g = np.take(grid, order, axis=0)
        sk = np.cumsum(np.r_[True, (g[1:] != g[:-1]).any(axis=1)]) - 1
        del g
    # one sort, then segment sums: cheaper than np.unique(return_inverse) + bincounts
    starts = np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]])
    del sk
    ug = np.take(grid, order[starts], axis=0)  # (m, 3) one row per voxel; take: faster than []
    del grid  # each array goes as soon as it is used: a cloud of 2M points is 24 MB a column
    if max(span) < (1 << 21):
        g = ug & _MASK21
        keys = (g[:, 0] << 42) | (g[:, 1] << 21) | g[:, 2]
        del g
    else:
        keys = (ug[:, 0] * 73856093) ^ (ug[:, 1] * 19349663) ^ (ug[:, 2] * 83492791)
    del ug
    counts = np.diff(np.r_[starts, len(order)]).astype(np.float64)
    gathered = np.take(points, order, axis=0)
    del order
    sums = _segment_sums(gathered.astype(np.float64, copy=False), starts)  # (m, 3)
    del gathered
    sums /= counts[:, None]
    if o is not None:
        sums -= o  # float64: a voxel of a cloud 1e6 m out keeps its micrometres
    return sums.astype(np.float32), keys.astype(np.int64)


def order_by_range(points: np.ndarray, origin: np.ndarray | None = None) -> np.ndarray:
    """Indices that sort points by descending distance from ``origin`` (ties: by x, y, z)."""
    o = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    p = points.astype(np.float64)
    r2 = ((p - o) ** 2).sum(axis=1)
    return np.lexsort((p[:, 2], p[:, 1], p[:, 0], -r2))


def select_indices(keys: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """Indices of the n voxels with the smallest hash of (key, seed), ascending.

    Requires len(keys) >= n. ``seed`` lets training draw other deterministic samples of
    the same scan; serving always uses seed 0.
    """
    if len(keys) < n:
        raise ValueError("select_indices needs at least n keys")
    if len(keys) == n:
        return np.arange(n)
    h = _splitmix64(keys.astype(np.uint64) ^ _splitmix64(np.array([seed], np.uint64)))
    return np.sort(np.argpartition(h, n - 1)[:n])


@dataclass
class PreparedCloud:
    """One cloud ready for the network, plus what is needed to map results back.

    points: (N, 3) float32 in the canonical frame, ordered by descending range.
    centroid: (3,) float64, the translation from canonical back to the caller's frame.
    local_voxels: (m, 3) float32 voxelised cloud in the local frame (caller's frame minus
        ``frame_origin``): what the solvers, ICP and the scores work on.
    indices: (N,) rows of ``local_voxels`` that ``points`` came from (with repeats if padded).
    frame_origin: (3,) float64, the local frame's origin in the caller's frame.
    """

    points: np.ndarray
    centroid: np.ndarray
    local_voxels: np.ndarray
    indices: np.ndarray
    n_input: int
    n_valid: int
    padded: bool
    frame_origin: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def local_centroid(self) -> np.ndarray:
        """(3,) float64: the canonical frame's origin in the local frame."""
        return self.centroid - self.frame_origin

    @property
    def local_points(self) -> np.ndarray:
        """The N network points (N, 3) float64 in the local frame."""
        return self.points.astype(np.float64) + self.local_centroid

    @property
    def voxels(self) -> np.ndarray:
        """The voxelised cloud (m, 3) float32 in the caller's frame (for evaluations and
        plots; float32 far from the origin rounds, so the pipeline uses ``local_voxels``)."""
        if not self.frame_origin.any():  # the caller's frame: the array itself
            return self.local_voxels
        return (self.local_voxels.astype(np.float64) + self.frame_origin).astype(np.float32)

    @property
    def caller_points(self) -> np.ndarray:
        """The N network points in the caller's frame."""
        return (self.points.astype(np.float64) + self.centroid).astype(np.float32)


def prepare_cloud(
    points: np.ndarray,
    profile: Profile | str,
    n: int = N_POINTS,
    origin: np.ndarray | None = None,
    seed: int = 0,
    min_points: int = MIN_POINTS,
    frame_origin: np.ndarray | None = None,
) -> PreparedCloud:
    """Clean, voxelise, sample/pad to n, order by range, centre. See the module doc.

    ``origin``: the sensor origin in the caller's frame (default (0, 0, 0));
    ``frame_origin``: (3,) the local frame's origin in the caller's frame (float64 input
    is then read as float64 up to the subtraction). None: the caller's frame, float32,
    the grid anchored at (0, 0, 0), as training has always prepared its pairs.
    """
    prof = get_profile(profile) if isinstance(profile, str) else profile
    local = frame_origin is not None
    raw = as_points(points, keep_float64=local)
    valid = clean_points(raw, keep_float64=local)
    fo = np.asarray(frame_origin, np.float64).reshape(3) if local else np.zeros(3)
    voxels, keys = voxel_downsample(valid, prof.voxel_size, origin=fo if local else None)
    m = len(voxels)
    if m < min_points:
        raise TooFewPointsError(
            f"{m} occupied {prof.voxel_size:g} m voxels after removing invalid points "
            f"({len(raw)} given, {len(valid)} valid); at least {min_points} are needed"
        )
    sensor = (np.zeros(3) if origin is None else np.asarray(origin, np.float64).reshape(3)) - fo
    chosen = select_indices(keys, n, seed) if m >= n else np.arange(m)
    order = chosen[order_by_range(voxels[chosen], sensor)]
    if m < n:
        order = order[(np.arange(n) * m) // n]
    sampled = voxels[order].astype(np.float64)
    centroid = sampled.mean(axis=0)
    return PreparedCloud(
        points=(sampled - centroid).astype(np.float32),
        centroid=centroid + fo,
        local_voxels=voxels,
        indices=order,
        n_input=len(raw),
        n_valid=len(valid),
        padded=m < n,
        frame_origin=fo,
    )


def _mean_of(valid: np.ndarray) -> np.ndarray:
    if not len(valid):
        return np.zeros(3)
    return np.array([valid[:, k].mean(dtype=np.float64) for k in range(3)])


@dataclass
class PreparedPair:
    """Two prepared clouds of one profile; the pose conversions between the caller's,
    the local and the canonical frames (module docstring)."""

    source: PreparedCloud
    target: PreparedCloud
    profile: Profile
    meta: dict = field(default_factory=dict)

    def to_canonical(self, T_target_source: np.ndarray) -> np.ndarray:
        """Caller-frame pose -> canonical pose (what the network is trained to predict)."""
        return (
            make_transform(np.eye(3), -self.target.centroid)
            @ np.asarray(T_target_source, dtype=np.float64)
            @ make_transform(np.eye(3), self.source.centroid)
        )

    def to_caller(self, T_canonical: np.ndarray) -> np.ndarray:
        """Canonical pose (network output) -> ``T_target_source`` in the caller's frames."""
        return (
            make_transform(np.eye(3), self.target.centroid)
            @ np.asarray(T_canonical, dtype=np.float64)
            @ make_transform(np.eye(3), -self.source.centroid)
        )

    def to_local(self, T_target_source: np.ndarray) -> np.ndarray:
        """Caller-frame pose -> local pose ``Trans(-o_t) T Trans(o_s)`` (float64)."""
        return (
            make_transform(np.eye(3), -self.target.frame_origin)
            @ np.asarray(T_target_source, dtype=np.float64)
            @ make_transform(np.eye(3), self.source.frame_origin)
        )

    def from_local(self, T_local: np.ndarray) -> np.ndarray:
        """Local pose (solvers, ICP) -> ``T_target_source`` in the caller's frames."""
        return (
            make_transform(np.eye(3), self.target.frame_origin)
            @ np.asarray(T_local, dtype=np.float64)
            @ make_transform(np.eye(3), -self.source.frame_origin)
        )

    def local_from_canonical(self, T_canonical: np.ndarray) -> np.ndarray:
        """Canonical pose (network output) -> local pose."""
        return (
            make_transform(np.eye(3), self.target.local_centroid)
            @ np.asarray(T_canonical, dtype=np.float64)
            @ make_transform(np.eye(3), -self.source.local_centroid)
        )


def prepare_pair(
    source: np.ndarray,
    target: np.ndarray,
    profile: Profile | str,
    n: int = N_POINTS,
    source_origin: np.ndarray | None = None,
    target_origin: np.ndarray | None = None,
    seed: int = 0,
    frame_origins: tuple[np.ndarray, np.ndarray] | None = None,
) -> PreparedPair:
    """Both clouds through ``prepare_cloud``; ``seed`` varies the sample (training only).

    ``frame_origins``: (source's, target's) local frame origins (3,) each; None: the
    caller's frames (module docstring, step 2).
    """
    prof = get_profile(profile) if isinstance(profile, str) else profile
    fs, ft = frame_origins if frame_origins is not None else (None, None)
    return PreparedPair(
        source=prepare_cloud(source, prof, n, source_origin, seed, frame_origin=fs),
        target=prepare_cloud(target, prof, n, target_origin, seed, frame_origin=ft),
        profile=prof,
    )
