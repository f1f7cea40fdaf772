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
Refinement: point-to-plane ICP on the voxelised clouds (``icp.point_to_plane_icp``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Literal, NamedTuple, Protocol

import numpy as np
from scipy.spatial import cKDTree

from .correspondence import consistent_pose, mutual_matches
from .icp import estimate_normals, point_to_plane_icp
from .metrics import fitness_and_rmse
from .preprocess import N_POINTS, PreparedPair, prepare_pair
from .profiles import Profile, get_profile
from .transforms import make_transform, matrix_to_quaternion, quaternion_to_matrix

SolverName = Literal["regression", "correspondence", "auto"]
SOLVERS: tuple[str, ...] = ("regression", "correspondence", "auto")
DEFAULT_SOLVER: SolverName = "correspondence"

__all__ = [
    "EngineOutput",
    "Engine",
    "RegistrationResult",
    "SOLVERS",
    "DEFAULT_SOLVER",
    "solve",
    "correspondence_pose",
    "refine",
    "register",
    "sample_spacing",
]


class EngineOutput(NamedTuple):
    """Network outputs for a batch, canonical frame (ONNX contract names)."""

    quaternion: np.ndarray  # (B, 4) w x y z
    translation: np.ndarray  # (B, 3)
    source_features: np.ndarray  # (B, N, C)
    target_features: np.ndarray  # (B, N, C)


class Engine(Protocol):
    def __call__(self, source_points: np.ndarray, target_points: np.ndarray) -> EngineOutput:
        """(B, N, 3) float32 canonical source and target -> outputs for the batch."""
        ...


@dataclass
class RegistrationResult:
    """What ``register`` returns. ``T_target_source`` maps source points into the target frame."""

    T_target_source: np.ndarray
    fitness: float  # share of source voxels with a target voxel within tau after alignment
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
) -> tuple[np.ndarray, dict]:
    """Pose from per-point features of the N network points (any common frame pair)."""
    i, j, score = mutual_matches(source_features, target_features)
    # inliers within about one sample spacing: the two clouds are sampled
    # independently, so true partners are up to a spacing apart
    spacing = max(sample_spacing(source_points), voxel_size)
    est = consistent_pose(source_points[i], target_points[j], inlier_threshold=1.5 * spacing,
                          weights=np.maximum(score, 1e-3))
    return est.T, {"n_correspondences": est.n_correspondences, "inlier_ratio": est.inlier_ratio}


def solve(pair: PreparedPair, out: EngineOutput, index: int = 0, solver: str = DEFAULT_SOLVER) -> tuple[np.ndarray, dict]:
    """Pose in the caller's frames from the network outputs of one pair of the batch.

    Returns (T_target_source, info) with info holding correspondence statistics.
    """
    if solver == "regression":
        q = np.asarray(out.quaternion[index], np.float64)
        T_can = make_transform(quaternion_to_matrix(q), np.asarray(out.translation[index], np.float64))
        return pair.to_caller(T_can), {}
    if solver == "correspondence":
        return correspondence_pose(
            pair.source.caller_points, pair.target.caller_points,
            out.source_features[index], out.target_features[index], pair.profile.voxel_size,
        )
    if solver == "auto":
        tree = cKDTree(pair.target.voxels)
        best: tuple[float, np.ndarray, dict] | None = None
        for name in ("correspondence", "regression"):
            T, info = solve(pair, out, index, name)
            fit, _ = fitness_and_rmse(pair.source.voxels, pair.target.voxels, T, pair.profile.tau, tree)
            if best is None or fit > best[0]:
                best = (fit, T, {**info, "chosen": name, "fitness_before_refine": fit})
        assert best is not None
        return best[1], best[2]
    raise ValueError(f"unknown solver {solver!r}; expected one of {list(SOLVERS)}")


def refine(pair: PreparedPair, T: np.ndarray, cache: dict | None = None) -> tuple[np.ndarray, object]:
    """Point-to-plane ICP of the voxelised source onto the voxelised target, from T."""
    prof = pair.profile
    cache = {} if cache is None else cache
    tgt = pair.target.voxels
    if "tree" not in cache:
        cache["tree"] = cKDTree(tgt)
    if "normals" not in cache:
        cache["normals"] = estimate_normals(tgt, tree=cache["tree"])
    spacing = max(sample_spacing(pair.source.caller_points), prof.voxel_size)
    res = point_to_plane_icp(
        pair.source.voxels, tgt, T,
        max_distance=3.0 * spacing, min_distance=1.5 * prof.voxel_size,
        target_tree=cache["tree"], target_normals=cache["normals"],
    )
    return res.T, res


def register(
    source: np.ndarray,
    target: np.ndarray,
    engine: Engine | Callable[[np.ndarray, np.ndarray], EngineOutput],
    profile: Profile | str = "indoor",
    solver: str = DEFAULT_SOLVER,
    refine_pose: bool = True,
    source_origin: np.ndarray | None = None,
    target_origin: np.ndarray | None = None,
    n_points: int = N_POINTS,
) -> RegistrationResult:
    """Register ``source`` (n, 3) to ``target`` (m, 3): the one obvious call."""
    prof = get_profile(profile) if isinstance(profile, str) else profile
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; expected one of {list(SOLVERS)}")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    pair = prepare_pair(source, target, prof, n_points, source_origin, target_origin)
    t1 = time.perf_counter()
    out = engine(pair.source.points[None], pair.target.points[None])
    t2 = time.perf_counter()
    T, info = solve(pair, out, 0, solver)
    t3 = time.perf_counter()
    cache: dict = {}
    if refine_pose:
        T, _ = refine(pair, T, cache)
    t4 = time.perf_counter()
    tree = cache.get("tree") or cKDTree(pair.target.voxels)
    fitness, rmse = fitness_and_rmse(pair.source.voxels, pair.target.voxels, T, prof.tau, tree)
    t5 = time.perf_counter()
    timings.update(
        preprocess=(t1 - t0) * 1e3, inference=(t2 - t1) * 1e3, solve=(t3 - t2) * 1e3,
        refine=(t4 - t3) * 1e3, score=(t5 - t4) * 1e3, total=(t5 - t0) * 1e3,
    )
    return RegistrationResult(
        T_target_source=T, fitness=fitness, inlier_rmse=rmse, solver=solver,
        refined=refine_pose, profile=prof.name, timings_ms=timings,
        n_correspondences=int(info.get("n_correspondences", 0)),
        inlier_ratio=float(info.get("inlier_ratio", float("nan"))),
    )
