"""The registration pipeline, torch-free: it only composes the parts.

``register(source, target, engine)`` runs prepare -> infer -> solve -> refine -> score
and returns a ``RegistrationResult`` with ``T_target_source``. The ``engine`` is any
callable mapping canonical point batches to the network's outputs: the onnxruntime
session in serving, the PyTorch module in evaluation, a fake in tests. The service
runs the same stages itself so that it can micro-batch ``infer`` across requests.

Solvers:
- ``regression``: the paper's pose head (quaternion + translation), mapped back to the
  caller's frames.
- ``correspondence``: mutual nearest neighbours of the per-point invariant features,
  then robust weighted Kabsch (``correspondence.consistent_pose``).
- ``auto``: both of the above from the same network pass; keeps the pose whose fitness
  (share of source voxels within tau of the target) is higher. Costs one extra
  nearest-neighbour query of the voxelised source.
- ``fpfh``: no network: FPFH descriptors (``fpfh.fpfh``) of all voxels, mutual nearest
  neighbours, the same robust Kabsch. The classical baseline, computed in-process.
- ``hybrid``: the ``correspondence`` candidate refined by ICP; unless its fitness reaches
  ``HYBRID_ACCEPT_FITNESS``, also the ``fpfh`` candidate, and the one with the higher
  fitness after refinement wins; two candidates that lie apart but score alike
  (``AMBIGUITY_MARGIN``) give no pose at all (``info["ambiguous"]``). Decision: the default of both profiles. Reason: on
  the real indoor pairs the network's features, trained on synthetic rooms only, give
  0-4 % inlier matches and the network alone registers 2 in 3 cases, while the
  classical candidate recovers the rest (``docs/results.md``). Outdoors the network
  alone registers every case, and ``hybrid`` then costs nothing over
  ``correspondence`` (the network's pose passes the test); the classical candidate is
  a fallback for LiDAR the network was not trained for. The candidates are verified
  after ICP also when the caller does not refine (``refine=false``): unrefined fitness
  does not separate right from wrong poses (wrong ones scored up to 0.78); the chosen
  pose is then returned unrefined.
Refinement: point-to-plane ICP on the voxelised clouds (``icp.point_to_plane_icp``).
"""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np
from scipy.spatial import cKDTree

from model.engine.contract import Engine, EngineOutput

from .correspondence import consistent_pose, mutual_matches
from .fpfh import fpfh
from .icp import IcpResult, TargetIndex, estimate_normals, point_to_plane_icp
from .metrics import fitness_and_rmse, rotation_error_deg
from .preprocess import N_POINTS, PreparedPair, prepare_pair, voxel_downsample
from .profiles import Profile, get_profile
from .transforms import make_transform, matrix_to_quaternion, quaternion_to_matrix

SolverName = Literal["regression", "correspondence", "auto", "fpfh", "hybrid"]
SOLVERS: tuple[str, ...] = ("regression", "correspondence", "auto", "fpfh", "hybrid")
DEFAULT_SOLVER: SolverName = "hybrid"
#: the default per profile, from the evaluation on the real pairs (docs/results.md)
DEFAULT_SOLVERS: dict[str, str] = {"indoor": "hybrid", "outdoor": "hybrid"}
#: below this fitness the service withholds the pose (422 registration_failed): on the
#: real pairs, after ICP, correct poses scored >= 0.54 and wrong indoor ones <= 0.37
#: (docs/results.md), and 0.2 keeps correct poses of scans that overlap by about a
#: third. It is a floor for scans that do not overlap, not a proof of correctness;
#: unrefined poses are not separated by fitness at all (wrong ones up to 0.78)
MIN_FITNESS = 0.2
#: hybrid: a network pose with at least this fitness after ICP is kept without computing
#: the FPFH candidate (half the source within tau); below it both candidates are
#: refined, and the fitter one wins unless they are ambiguous (``AMBIGUITY_MARGIN``).
#: On the whole real pairs wrong network poses scored <= 0.37 after ICP and right ones
#: >= 0.54. On partial indoor scans wrong ones reached 0.53: 0.65 would have them
#: confirmed too, but caught one more wrong pose of 18 (3 -> 2) for 75 -> 221 ms per
#: indoor pair (``benchmarks/cropped_pairs.py``, ``docs/results.md``), so it stays 0.5
HYBRID_ACCEPT_FITNESS = 0.5
#: hybrid: two refined candidates at least the profile's RE / TE thresholds apart (the
#: translation measured at the source's centroid) whose fitness differs by less than
#: this are ambiguous: no pose is returned, as the fitness cannot say which (if either)
#: is right
AMBIGUITY_MARGIN = 0.1
#: fitness (and the hybrid's test) is scored on at most this many source voxels, an
#: even stride over the voxels (in lexicographic order of their coordinates, so spread): the standard error of a
#: share is then under 0.01, at a quarter of the cost on a 20k-voxel LiDAR scan
FITNESS_MAX_POINTS = 5000
#: ICP matches only 500 source points while its radius is over this many voxels
#: (``point_to_plane_icp``'s ``coarse_radius``): matches that far apart are coarse
#: anyway. On the KITTI pairs that is the first four of the six shrinking iterations
#: (-3.5 ms, same RE / TE: ``benchmarks/icp_points.py``). On the 3DMatch fragments the
#: radius starts at exactly 3 voxels (the 1024 points lie about a voxel apart), so none;
#: a threshold of 2 voxels made the indoor worst case worse (TE max 3.5 -> 7.5 cm)
COARSE_RADIUS_VOXELS = 3.0
#: FPFH: feature radius in profile voxels, and the most source points that are matched
#: (against every described target point)
FPFH_RADIUS_VOXELS = 7.5
FPFH_MAX_POINTS = 6000
#: clouds with more voxels than this are described on a coarser grid (memory bound)
FPFH_MAX_DESCRIBED = 60000
#: at most this many mutual matches go to the robust solver (its work is K x K)
FPFH_MAX_MATCHES = 3000

__all__ = [
    "AmbiguousPoseError",
    "ambiguity_message",
    "poses_apart",
    "EngineOutput",
    "Engine",
    "RegistrationResult",
    "SOLVERS",
    "DEFAULT_SOLVER",
    "DEFAULT_SOLVERS",
    "MIN_FITNESS",
    "default_solver",
    "fpfh_pose",
    "refined_pose",
    "solve",
    "correspondence_pose",
    "refine",
    "target_index",
    "prefetch_target_index",
    "solver_cache",
    "geometry_pool",
    "score",
    "register",
    "sample_spacing",
]


@dataclass
class RegistrationResult:
    """What ``register`` returns. ``T_target_source`` maps source points into the target frame."""

    T_target_source: np.ndarray
    fitness: float  # share of source voxels with a target voxel within tau after alignment (``score``)
    inlier_rmse: float  # m, over those voxels
    solver: str
    refined: bool
    profile: str
    timings_ms: dict[str, float] = field(default_factory=dict)
    n_correspondences: int = 0
    inlier_ratio: float = float("nan")

    @property
    def rotation_wxyz(self) -> np.ndarray:
        return matrix_to_quaternion(self.T_target_source[:3, :3])

    @property
    def translation(self) -> np.ndarray:
        return self.T_target_source[:3, 3].copy()

    def __repr__(self) -> str:
        t = self.translation
        angle = np.degrees(2 * np.arccos(np.clip(self.rotation_wxyz[0], -1, 1)))
        return (
            f"RegistrationResult(solver={self.solver}{'+icp' if self.refined else ''}, "
            f"profile={self.profile}, fitness={self.fitness:.3f}, inlier_rmse={self.inlier_rmse:.4f} m, "
            f"rotation={angle:.2f} deg, translation=[{t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}] m, "
            f"total={self.timings_ms.get('total', float('nan')):.1f} ms)"
        )


def sample_spacing(points: np.ndarray) -> float:
    """Median nearest-neighbour distance of the sampled network points (m)."""
    d, _ = cKDTree(points).query(points, k=2)
    pos = d[:, 1][d[:, 1] > 0]
    return float(np.median(pos)) if len(pos) else 0.0


def correspondence_pose(
    source_points: np.ndarray, target_points: np.ndarray,
    source_features: np.ndarray, target_features: np.ndarray, voxel_size: float,
    spacing: float | None = None,
) -> tuple[np.ndarray, dict]:
    """Pose from per-point features of the N network points (any common frame pair).

    ``spacing``: the source's sample spacing, if known (else computed here); at least
    ``voxel_size`` is used either way.
    """
    i, j, sim = mutual_matches(source_features, target_features)
    # inliers within about one sample spacing: the two clouds are sampled
    # independently, so true partners are up to a spacing apart
    spacing = max(sample_spacing(source_points) if spacing is None else spacing, voxel_size)
    est = consistent_pose(source_points[i], target_points[j], inlier_threshold=1.5 * spacing,
                          weights=np.maximum(sim, 1e-3))
    return est.T, {"n_correspondences": est.n_correspondences, "inlier_ratio": est.inlier_ratio}


def default_solver(profile: str) -> str:
    """The solver used when a request names none."""
    return DEFAULT_SOLVERS.get(profile, DEFAULT_SOLVER)


def _fpfh_grid(voxel_size: float, *counts: int) -> float:
    """One grid for both clouds (descriptors at different scales do not match): the
    profile's voxel, coarsened by 1.5x until the larger cloud would have at most
    ``FPFH_MAX_DESCRIBED`` voxels (a surface keeps about 1 / 2.25 per step)."""
    grid, n = voxel_size, max(counts)
    while n > FPFH_MAX_DESCRIBED:
        grid *= 1.5
        n /= 2.25
    return grid


def _fpfh_cloud(
    voxels: np.ndarray, voxel_size: float, grid: float, index: TargetIndex | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(points, FPFH) of the voxelised cloud described on ``grid`` (>= the voxel size).

    Normals are oriented towards the cloud's centroid before describing: FPFH depends
    on their signs, and eigenvectors come with arbitrary ones (the centroid moves with
    the cloud, so the orientation is the same under any rigid motion). ``index`` (the
    target's, when the grid is the profile's voxel): its tree and normals are reused,
    and those normals then serve ICP.
    """
    if grid > voxel_size * (1 + 1e-9):
        pts = voxel_downsample(voxels, grid)[0].astype(np.float64)
        index = None
    else:
        pts = np.asarray(voxels, np.float64)
    if index is not None:
        pts, tree = index.points, index.tree
        normals = index.normals(np.arange(len(pts)))
    else:
        tree = cKDTree(pts)
        normals = estimate_normals(pts, tree=tree)
    flip = np.einsum("ij,ij->i", normals, pts.mean(axis=0) - pts) < 0
    normals = np.where(flip[:, None], -normals, normals)
    return pts, fpfh(pts, normals, FPFH_RADIUS_VOXELS * grid, tree=tree)


def fpfh_pose(pair: PreparedPair, cache: dict | None = None) -> tuple[np.ndarray, dict]:
    """Pose from FPFH descriptors of the voxelised clouds (no network), caller's frames.

    All mutual matches go to the solver (up to ``FPFH_MAX_MATCHES``, evenly spread):
    truncating them by similarity would keep the least distinctive ones (every planar
    patch has nearly the same histogram). Above ``FPFH_MAX_POINTS`` described points,
    only the source is thinned (an even stride) and matched against the whole target,
    so every kept source point keeps its true partner.
    """
    vs = pair.profile.voxel_size
    submit = (cache or {}).get("submit")
    grid = _fpfh_grid(vs, len(pair.source.voxels), len(pair.target.voxels))
    # the two clouds are independent: describe the source in the pool meanwhile
    source = submit(_fpfh_cloud, pair.source.voxels, vs, grid) if submit is not None else None
    T, f_tgt = _fpfh_cloud(pair.target.voxels, vs, grid, target_index(pair, cache))
    S, f_src = source.result() if source is not None else _fpfh_cloud(pair.source.voxels, vs, grid)
    if len(S) > FPFH_MAX_POINTS:
        rows = np.linspace(0, len(S) - 1, FPFH_MAX_POINTS).astype(np.int64)
        S, f_src = S[rows], f_src[rows]
    i, j, score = mutual_matches(f_src, f_tgt, submit=submit)
    if len(i) > FPFH_MAX_MATCHES:  # bound the solver's K x K work: an even spread, not the most similar
        keep = np.sort(np.argsort(i, kind="stable")[np.linspace(0, len(i) - 1, FPFH_MAX_MATCHES).astype(np.int64)])
        i, j, score = i[keep], j[keep], score[keep]
    # voxel centroids of two independent grids: true partners lie up to about a voxel
    # apart, plus the noise of the centroids
    est = consistent_pose(S[i], T[j], inlier_threshold=2.25 * grid,
                          weights=np.maximum(score, 1e-3), n_seeds=128, n_random=512)
    return est.T, {"n_correspondences": est.n_correspondences, "inlier_ratio": est.inlier_ratio}


def solve(
    pair: PreparedPair, out: EngineOutput, index: int = 0, solver: str = DEFAULT_SOLVER, cache: dict | None = None,
) -> tuple[np.ndarray, dict]:
    """Pose in the caller's frames from the network outputs of one pair of the batch.

    ``cache`` (per pair, ``solver_cache``) shares the target's KD-tree and normals with
    the refinement and the score; with ``"submit"`` in it, the FPFH path describes the
    two clouds and matches in both directions at once.

    Returns (T_target_source, info) with info holding correspondence statistics; the
    ``hybrid`` solver also puts its ICP-refined pose in ``info["T_refined"]`` (which
    ``refined_pose`` then reuses) and the time of its ICP runs in ``info["refine_ms"]``
    (which callers count as refinement, not as solving). Where ``hybrid``'s two
    candidates are ambiguous, T (and ``info["T_refined"]``) is NaN and
    ``info["ambiguous"]`` says why (``ambiguity_message``). ``hybrid`` verifies its
    candidates after ICP even when the caller will not refine: unrefined fitness does
    not separate right from wrong poses; it then returns the chosen pose unrefined.
    """
    if solver == "regression":
        q = np.asarray(out.quaternion[index], np.float64)
        T_can = make_transform(quaternion_to_matrix(q), np.asarray(out.translation[index], np.float64))
        return pair.to_caller(T_can), {}
    if solver == "correspondence":
        return correspondence_pose(
            pair.source.caller_points, pair.target.caller_points,
            out.source_features[index], out.target_features[index], pair.profile.voxel_size,
            _source_spacing(pair, cache),
        )
    if solver == "auto":
        cache = {} if cache is None else cache
        best: tuple[float, np.ndarray, dict] | None = None
        for name in ("correspondence", "regression"):
            T, info = solve(pair, out, index, name, cache)
            fit, _ = score(pair, T, cache)
            if best is None or fit > best[0]:
                best = (fit, T, {**info, "chosen": name, "fitness_before_refine": fit})
        assert best is not None
        return best[1], best[2]
    if solver == "fpfh":
        return fpfh_pose(pair, cache)
    if solver == "hybrid":
        cache = {} if cache is None else cache
        candidates: list[tuple[float, np.ndarray, dict]] = []
        refine_ms = 0.0
        for name in ("correspondence", "fpfh"):
            if candidates and candidates[0][0] >= HYBRID_ACCEPT_FITNESS:
                break  # the network's refined pose is good enough: skip the classical candidate
            T, info = solve(pair, out, index, name, cache)
            if not np.isfinite(T).all():
                continue
            t0 = time.perf_counter()
            T_ref, _ = refine(pair, T, cache)
            refine_ms += (time.perf_counter() - t0) * 1e3
            fit, rmse = score(pair, T_ref, cache)
            candidates.append((fit, T, {**info, "chosen": name, "T_refined": T_ref, "fitness_refined": fit,
                                        "rmse_refined": rmse}))
        if not candidates:
            return np.full((4, 4), np.nan), {"refine_ms": refine_ms}
        best = max(candidates, key=lambda c: c[0])
        other = next((c for c in candidates if c is not best), None)
        if other is not None:
            re, te = poses_apart(best[2]["T_refined"], other[2]["T_refined"], pair.source.centroid)
            if _ambiguous(pair.profile, re, te, best[0], other[0]):
                nan = np.full((4, 4), np.nan)
                return nan, {"refine_ms": refine_ms, "T_refined": nan, "ambiguous": {
                    "fitness": [best[0], other[0]], "solvers": [best[2]["chosen"], other[2]["chosen"]],
                    "rotation_apart_deg": re, "translation_apart_m": te}}
        # the ICP runs inside this solver; callers book its time as refinement
        return best[1], {**best[2], "refine_ms": refine_ms}
    raise ValueError(f"unknown solver {solver!r}; expected one of {list(SOLVERS)}")


class AmbiguousPoseError(RuntimeError):
    """``register`` found two distinct poses that fit about equally well (``hybrid``):
    it returns neither. ``details`` is the solver's ``info["ambiguous"]``."""

    def __init__(self, details: dict):
        super().__init__(ambiguity_message(details))
        self.details = details


def ambiguity_message(a: dict) -> str:
    """The explanation of a ``hybrid`` refusal (``info["ambiguous"]``), for callers."""
    return (f"ambiguous: two poses {a['rotation_apart_deg']:.0f} deg and {a['translation_apart_m']:.2f} m apart fit "
            f"about equally well (fitness {a['fitness'][0]:.2f} for {a['solvers'][0]}, {a['fitness'][1]:.2f} for "
            f"{a['solvers'][1]}); the scans overlap too little or are too self-similar to tell which is right")


def poses_apart(Ta: np.ndarray, Tb: np.ndarray, at: np.ndarray) -> tuple[float, float]:
    """How far two poses of one source lie apart: (rotation angle between them in deg,
    distance in m between where they put the point ``at``, e.g. the source's centroid).
    Unlike the difference of the translations, this does not grow with the distance of
    the caller's frame from the scan."""
    at = np.asarray(at, np.float64)
    moved = Ta[:3, :3] @ at + Ta[:3, 3] - (Tb[:3, :3] @ at + Tb[:3, 3])
    return rotation_error_deg(Ta, Tb), float(np.linalg.norm(moved))


def _ambiguous(prof: Profile, apart_deg: float, apart_m: float, fitness_a: float, fitness_b: float) -> bool:
    """Two refined candidates that lie apart (at least the profile's success thresholds,
    ``poses_apart``) and score within ``AMBIGUITY_MARGIN`` of each other."""
    apart = apart_deg >= prof.max_re_deg or apart_m >= prof.max_te_m
    return bool(apart and abs(fitness_a - fitness_b) < AMBIGUITY_MARGIN - 1e-9)  # 0.60 vs 0.50 is not within 0.1


_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def geometry_pool() -> ThreadPoolExecutor:
    """A process-wide pool of 2 threads for the independent halves of one pair's solver
    (the target's KD-tree beside the correspondence solver, the two clouds' FPFH). numpy,
    scipy and BLAS release the GIL there, so on an idle machine they overlap; under load
    they only change which thread does the work. Created on first use, dropped in a
    forked child (its threads do not survive a fork)."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(2, thread_name_prefix="equigspr-geometry")
        return _POOL


def _forget_pool() -> None:
    global _POOL, _POOL_LOCK
    _POOL, _POOL_LOCK = None, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def solver_cache(pair: PreparedPair, submit: Callable[..., Future] | None = None) -> dict:
    """A pair's cache for ``solve`` / ``refine`` / ``score`` as the service runs them: with
    ``submit`` (an executor's, e.g. ``geometry_pool().submit``), the target's KD-tree is
    started there at once, and FPFH uses it for its two clouds."""
    cache: dict = {}
    if submit is not None:
        cache["submit"] = submit
        prefetch_target_index(pair, cache, submit)
    return cache


def target_index(pair: PreparedPair, cache: dict | None = None) -> TargetIndex:
    """The voxelised target's KD-tree and lazy normals, built once per pair (in ``cache``;
    taken from a ``prefetch_target_index`` build when one was started)."""
    cache = {} if cache is None else cache
    if "target" not in cache:
        pending = cache.pop("target_future", None)
        if pending is not None and not pending.cancelled():
            cache["target"] = pending.result()
        else:  # none started, or cancelled by a shut-down executor: build it here
            cache["target"] = TargetIndex(pair.target.voxels, tree=cache.get("tree"))
        cache["tree"] = cache["target"].tree
    return cache["target"]


def prefetch_target_index(pair: PreparedPair, cache: dict, submit: Callable[..., Future]) -> None:
    """Start building the target's index with ``submit`` (an executor's): the KD-tree
    build releases the GIL, so it overlaps the correspondence solver, which needs none.
    (The source's sample spacing, 0.6 ms, is not worth a thread: waiting for it there
    cost the solver 1.5 ms, in GIL hand-overs.)"""
    try:
        if "target" not in cache and "target_future" not in cache:
            cache["target_future"] = submit(TargetIndex, pair.target.voxels, tree=cache.get("tree"))
    except RuntimeError:  # the executor is shut down: it is built inline when needed
        pass


def score(pair: PreparedPair, T: np.ndarray, cache: dict | None = None) -> tuple[float, float]:
    """(fitness, inlier RMSE) of pose T on the voxelised pair, the source thinned to at
    most ``FITNESS_MAX_POINTS`` voxels (``metrics.fitness_and_rmse`` for the definitions)."""
    src = pair.source.voxels
    if len(src) > FITNESS_MAX_POINTS:
        src = src[:: int(np.ceil(len(src) / FITNESS_MAX_POINTS))]
    return fitness_and_rmse(src, pair.target.voxels, T, pair.profile.tau, target_index(pair, cache).tree)


def _spacing_of(pair: PreparedPair) -> float:
    return max(sample_spacing(pair.source.caller_points), pair.profile.voxel_size)


def _source_spacing(pair: PreparedPair, cache: dict | None) -> float:
    """The source's sample spacing (at least a voxel), computed once per pair."""
    if cache is None:
        return _spacing_of(pair)
    if "spacing" not in cache:
        cache["spacing"] = _spacing_of(pair)
    return cache["spacing"]


def refine(pair: PreparedPair, T: np.ndarray, cache: dict | None = None) -> tuple[np.ndarray, IcpResult]:
    """Point-to-plane ICP of the voxelised source onto the voxelised target, from T.

    The first match radius is three sample spacings of the network points (the
    solver's pose is good to about that), the last 1.5 voxels.
    """
    prof = pair.profile
    index = target_index(pair, cache)
    spacing = _source_spacing(pair, cache)
    res = point_to_plane_icp(
        pair.source.voxels, index, T,
        max_distance=3.0 * spacing, min_distance=1.5 * prof.voxel_size,
        coarse_radius=COARSE_RADIUS_VOXELS * prof.voxel_size,
    )
    return res.T, res


def refined_pose(pair: PreparedPair, T: np.ndarray, info: dict, cache: dict | None = None) -> np.ndarray:
    """``refine``, unless the solver already refined this pose (``info["T_refined"]``)."""
    if "T_refined" in info:
        return np.asarray(info["T_refined"], np.float64)
    return refine(pair, T, cache)[0]


def register(
    source: np.ndarray,
    target: np.ndarray,
    engine: Engine | Callable[[np.ndarray, np.ndarray], EngineOutput],
    profile: Profile | str = "indoor",
    solver: str | None = None,
    refine_pose: bool = True,
    source_origin: np.ndarray | None = None,
    target_origin: np.ndarray | None = None,
    n_points: int = N_POINTS,
) -> RegistrationResult:
    """Register ``source`` (n, 3) to ``target`` (m, 3): the one obvious call.

    ``solver`` None: the profile's default (``DEFAULT_SOLVERS``). Raises
    ``AmbiguousPoseError`` where ``hybrid`` finds two distinct poses that fit alike.
    """
    prof = get_profile(profile) if isinstance(profile, str) else profile
    solver = solver or default_solver(prof.name)
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; expected one of {list(SOLVERS)}")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    pair = prepare_pair(source, target, prof, n_points, source_origin, target_origin)
    t1 = time.perf_counter()
    out = engine(pair.source.points[None], pair.target.points[None])
    t2 = time.perf_counter()
    cache = solver_cache(pair, geometry_pool().submit)  # as the service runs it
    T, info = solve(pair, out, 0, solver, cache)
    if "ambiguous" in info:
        raise AmbiguousPoseError(info["ambiguous"])
    t3 = time.perf_counter()
    if refine_pose:
        T = refined_pose(pair, T, info, cache)
    t4 = time.perf_counter()
    fitness, rmse = score(pair, T, cache)
    t5 = time.perf_counter()
    inner = float(info.get("refine_ms", 0.0))  # ICP inside the solver (hybrid)
    timings.update(
        preprocess=(t1 - t0) * 1e3, inference=(t2 - t1) * 1e3, solve=(t3 - t2) * 1e3 - inner,
        refine=(t4 - t3) * 1e3 + inner, score=(t5 - t4) * 1e3, total=(t5 - t0) * 1e3,
    )
    return RegistrationResult(
        T_target_source=T, fitness=fitness, inlier_rmse=rmse, solver=solver,
        refined=refine_pose, profile=prof.name, timings_ms=timings,
        n_correspondences=int(info.get("n_correspondences", 0)),
        inlier_ratio=float(info.get("inlier_ratio", float("nan"))),
    )
