"""The classical candidate: FPFH descriptors of the voxelised clouds, no network.

0. ``check_surface``: a cloud too large to describe on the profile's voxels must merge
   when coarsened, as a scanned surface does; scattered points that stay one voxel each
   even 16 voxels apart are refused (422 ``no_surface``) before the grid search, whose
   work on them only the request's deadline bounded (issue 15).
1. ``description_grid``: one grid for both clouds (descriptors at different scales do
   not match): the profile's voxel, coarsened by ``grid_step`` until each cloud, counted
   on the grid, has at most ``max_described`` points. Counted, not predicted: scattered
   points do not shrink like a surface, and a prediction then left every point
   described (and the matching quadratic in the cloud's size).
2. ``describe``: normals oriented towards the cloud's centroid (FPFH depends on their
   signs; the centroid moves with the cloud, so this is rigid-motion invariant), then
   ``model.geometry.fpfh.fpfh``.
3. ``fpfh_pose``: mutual matches of the descriptors (at most ``max_points`` source points,
   an even stride, each against every described target point, so each keeps its true
   partner), at most ``max_matches`` of them (an even spread: the most similar would be
   the least distinctive, every planar patch looks alike), then the robust Kabsch.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from model.geometry.correspondence import consistent_pose, mutual_matches
from model.geometry.fpfh import fpfh
from model.geometry.icp import TargetIndex, estimate_normals
from model.geometry.preprocess import PreparedPair, voxel_downsample

from .candidate import Candidate
from .config import FpfhConfig
from .errors import NoSurfaceError
from .pair_cache import PairCache

__all__ = ["check_surface", "surface_shrink", "description_grid", "describe", "fpfh_pose"]

#: the coarsening step grows to at most this factor per pass (bounds the overshoot)
_MAX_STEP = 16.0
#: ``check_surface``: voxels counted on at most this many (an even stride), and the share of
#: them that may stay apart on a grid ``_MAX_STEP`` profile voxels wide
_SURVEY_VOXELS = 65536
_MAX_KEPT = 0.5


def surface_shrink(voxels: np.ndarray, voxel_size: float) -> float:
    """Share of a cloud's voxels (m, 3) still apart on a grid ``_MAX_STEP`` x ``voxel_size``.

    Counted on an even stride of at most ``_SURVEY_VOXELS`` of them, so the cost is bounded
    whatever the cloud's size (a stride thins a surface, which only raises the share: the
    test errs towards keeping a cloud). A surface's voxels merge about as the square of the
    coarsening (the dev scans and every synthetic sensor keep at most a few per cent,
    ``tests/model/registration/test_no_surface.py``); points scattered further apart than
    the coarse cells keep nearly all.
    """
    v = np.asarray(voxels)
    if len(v) == 0:
        return 0.0
    if len(v) > _SURVEY_VOXELS:
        v = v[np.linspace(0, len(v) - 1, _SURVEY_VOXELS).astype(np.int64)]
    return len(voxel_downsample(v, _MAX_STEP * voxel_size)[0]) / len(v)


def check_surface(
    voxels: tuple[np.ndarray, ...],
    voxel_size: float,
    config: FpfhConfig,
    fields: tuple[str, ...] = ("source", "target"),
) -> None:
    """Refuse a cloud the FPFH grid search would have to coarsen but that does not merge.

    Only clouds over ``max_described`` voxels are looked at (the others are described on
    the profile's voxels, at a cost bounded by that size). Why refuse: such points have no
    surface at any scale the descriptors work at (their normals and histograms are noise),
    and the grid search, description and matching of hundreds of thousands of them took
    tens of seconds of CPU before the deadline cut them.

    Raises:
        NoSurfaceError: ``field`` names the first such cloud.
    """
    for v, name in zip(voxels, fields):
        if len(v) <= config.max_described:
            continue
        kept = surface_shrink(v, voxel_size)
        if kept > _MAX_KEPT:
            raise NoSurfaceError(
                f"no_surface: the {name} cloud's {len(v)} voxels of {voxel_size:g} m do not merge on a grid "
                f"{_MAX_STEP:g} times coarser ({kept:.0%} of them stay apart; a scanned surface keeps a few per "
                f"cent): scattered points, nothing to register",
                name,
            )


def _on_grid(voxels: tuple[np.ndarray, ...], grid: float) -> list[np.ndarray]:
    return [voxel_downsample(v, grid)[0].astype(np.float64) for v in voxels]


def description_grid(
    voxels: tuple[np.ndarray, ...], voxel_size: float, config: FpfhConfig, check: Callable[[], None] | None = None
) -> tuple[float, list[np.ndarray]]:
    """(grid, each cloud on that grid (float64)) with every cloud at most ``max_described``.

    Surfaces coarsen by ``grid_step`` per pass. After a pass that shrank the largest cloud
    by less than ``grid_step`` the step grows (squared, up to 16): points that are no
    surface at this scale need far coarser grids, and a fixed step would take dozens of
    passes over them. A grown step overshoots, so the grid is then searched back
    (geometric bisection) to within ``grid_step`` of the finest one counted to hold the
    bound. ``check`` runs before each pass.
    """
    grid, lo = voxel_size, None
    clouds = [np.asarray(v, np.float64) for v in voxels]
    step = config.grid_step
    while max(len(c) for c in clouds) > config.max_described:
        if check is not None:
            check()
        before = max(len(c) for c in clouds)
        lo, grid = grid, grid * step
        clouds = _on_grid(voxels, grid)
        if max(len(c) for c in clouds) * config.grid_step > before:
            step = min(step * step, _MAX_STEP)  # barely shrank: scattered points, coarsen faster
    while lo is not None and grid > lo * config.grid_step * (1 + 1e-9):  # lo is over the bound, grid holds it
        if check is not None:
            check()
        mid = float(np.sqrt(lo * grid))
        trial = _on_grid(voxels, mid)
        if max(len(c) for c in trial) <= config.max_described:
            grid, clouds = mid, trial
        else:
            lo = mid
    return grid, clouds


def describe(points: np.ndarray, grid: float, config: FpfhConfig, index: TargetIndex | None = None) -> np.ndarray:
    """FPFH (m, 33) of ``points`` (m, 3) on ``grid``.

    ``index`` (the target's, when ``points`` are its voxels): its tree and lazy normals
    are reused, and those normals then serve ICP.
    """
    if index is not None:
        tree = index.tree
        normals = index.normals(np.arange(len(points)))
    else:
        tree = cKDTree(points)
        normals = estimate_normals(points, tree=tree)
    flip = np.einsum("ij,ij->i", normals, points.mean(axis=0) - points) < 0
    normals = np.where(flip[:, None], -normals, normals)
    return fpfh(points, normals, config.radius_voxels * grid, tree=tree)


def fpfh_pose(pair: PreparedPair, cache: PairCache, config: FpfhConfig) -> Candidate:
    """The FPFH candidate of a pair (module docstring), in the caller's frames."""
    vs = pair.profile.voxel_size
    check = cache.deadline.checker("solve (FPFH)")
    check_surface((pair.source.local_voxels, pair.target.local_voxels), vs, config)
    grid, (S, T) = description_grid((pair.source.local_voxels, pair.target.local_voxels), vs, config, check)
    on_voxels = grid == vs
    # the two clouds are independent: describe the source in the pool meanwhile
    submit = cache.submit
    source = submit(describe, S, grid, config) if submit is not None else None
    if on_voxels:
        T = cache.target_index.points
    f_tgt = describe(T, grid, config, cache.target_index if on_voxels else None)
    f_src = source.result() if source is not None else describe(S, grid, config)
    check()
    if len(S) > config.max_points:
        rows = np.linspace(0, len(S) - 1, config.max_points).astype(np.int64)
        S, f_src = S[rows], f_src[rows]
    i, j, sim = mutual_matches(f_src, f_tgt, submit=submit, check=check)
    if len(i) > config.max_matches:  # an even spread over the source, not the most similar
        pick = np.linspace(0, len(i) - 1, config.max_matches).astype(np.int64)
        keep = np.sort(np.argsort(i, kind="stable")[pick])
        i, j, sim = i[keep], j[keep], sim[keep]
    check()
    # centroids of two independent grids: true partners lie up to about a cell apart,
    # plus the noise of the centroids
    est = consistent_pose(
        S[i], T[j], inlier_threshold=2.25 * grid, weights=np.maximum(sim, 1e-3), n_seeds=128, n_random=512
    )
    return Candidate(
        est.T,
        "fpfh",
        n_correspondences=est.n_correspondences,
        inlier_ratio=est.inlier_ratio,
        second_inliers=est.second_inliers,
    )
