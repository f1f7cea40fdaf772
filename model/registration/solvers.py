"""The solvers, one function each, behind a registry that is the single list of names.

Every solver maps a prepared pair and the network's outputs for it to a ``Candidate``
(caller's frames). ``SOLVERS[name]`` is its ``SolverSpec``: the function, which network
outputs it reads (``uses``: the pose head, the per-point features, or none), and the
solver to run instead when those outputs are not finite (``fallback``).

- ``regression``: the paper's pose head (quaternion + translation), mapped back to the
  caller's frames.
- ``correspondence``: mutual nearest neighbours of the per-point invariant features,
  then the robust weighted Kabsch (``model.geometry.correspondence``).
- ``auto``: both of the above from the same network pass; the fitter pose wins.
- ``fpfh``: no network: FPFH descriptors of the voxels (``fpfh_solver``).
- ``hybrid`` (the default of both profiles): the ``correspondence`` pose, refined by ICP;
  unless it ``confirms`` (``acceptance``), also the ``fpfh`` pose, refined; the fitter
  one wins, unless the two lie apart and fit alike (``acceptance.ambiguity``: no pose).
  The candidates are verified after ICP also when the caller will not refine: unrefined
  fitness does not tell right from wrong poses; the chosen pose is then returned
  unrefined. Why this is the default: ``docs/decisions.md``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Callable, Literal

import numpy as np

from model.engine.contract import EngineOutput
from model.geometry.correspondence import correspondence_pose
from model.geometry.preprocess import PreparedPair
from model.geometry.transforms import make_transform, quaternion_to_matrix

from .acceptance import ambiguity, confirms, score
from .candidate import Candidate, no_pose
from .config import RegistrationConfig
from .errors import InvalidOptionError
from .fpfh_solver import fpfh_pose
from .pair_cache import PairCache
from .refinement import refine

__all__ = ["Solver", "SolverSpec", "SOLVERS", "SOLVER_NAMES", "DEFAULT_SOLVERS", "get_solver", "default_solver"]

#: solve(pair, outputs of the pair (batch of 1), cache, config) -> Candidate
Solver = Callable[[PreparedPair, EngineOutput, PairCache, RegistrationConfig], Candidate]
Uses = Literal["pose", "features", "none"]


@dataclass(frozen=True)
class SolverSpec:
    """A registered solver: ``solve``, the network outputs it ``uses``, and the solver to
    run instead where those are not finite (``fallback``; None: no pose then)."""

    name: str
    solve: Solver
    uses: Uses
    fallback: str | None = None

    def needed_outputs(self, out: EngineOutput) -> tuple[np.ndarray, ...]:
        """The arrays of ``out`` this solver reads."""
        if self.uses == "pose":
            return out.quaternion, out.translation
        if self.uses == "features":
            return out.source_features, out.target_features
        return ()


SOLVERS: dict[str, SolverSpec] = {}


def _register(name: str, uses: Uses, fallback: str | None = None) -> Callable[[Solver], Solver]:
    def add(fn: Solver) -> Solver:
        SOLVERS[name] = SolverSpec(name, fn, uses, fallback)
        return fn

    return add


@_register("regression", uses="pose")
def regression(pair: PreparedPair, out: EngineOutput, cache: PairCache, config: RegistrationConfig) -> Candidate:
    q = np.asarray(out.quaternion[0], np.float64)
    T_can = make_transform(quaternion_to_matrix(q), np.asarray(out.translation[0], np.float64))
    return Candidate(pair.local_from_canonical(T_can), "regression")


@_register("correspondence", uses="features")
def correspondence(pair: PreparedPair, out: EngineOutput, cache: PairCache, config: RegistrationConfig) -> Candidate:
    T, info = correspondence_pose(
        pair.source.local_points,
        pair.target.local_points,
        out.source_features[0],
        out.target_features[0],
        pair.profile.voxel_size,
        cache.source_spacing,
    )
    return Candidate(
        T, "correspondence", info["n_correspondences"], info["inlier_ratio"], second_inliers=info["second_inliers"]
    )


@_register("auto", uses="features")
def auto(pair: PreparedPair, out: EngineOutput, cache: PairCache, config: RegistrationConfig) -> Candidate:
    best: tuple[float, Candidate] | None = None
    for name in ("correspondence", "regression"):
        c = SOLVERS[name].solve(pair, out, cache, config)
        fit, _ = score(pair, c.T, cache, config.acceptance)
        if best is None or fit > best[0]:
            best = (fit, c)
    assert best is not None
    return best[1]


@_register("fpfh", uses="none")
def fpfh(pair: PreparedPair, out: EngineOutput, cache: PairCache, config: RegistrationConfig) -> Candidate:
    return fpfh_pose(pair, cache, config.fpfh)


@_register("hybrid", uses="features", fallback="fpfh")
def hybrid(pair: PreparedPair, out: EngineOutput, cache: PairCache, config: RegistrationConfig) -> Candidate:
    candidates: list[Candidate] = []
    refine_ms = 0.0
    for name in ("correspondence", "fpfh"):
        if candidates and confirms(candidates[0].fitness_refined, config.acceptance):
            break  # the network's refined pose is good enough: skip the classical candidate
        cache.deadline.check(f"solve ({name})")
        c = SOLVERS[name].solve(pair, out, cache, config)
        if not c.has_pose:
            continue
        t0 = time.perf_counter()
        T_ref = refine(pair, c.T, cache, config.icp).T
        refine_ms += (time.perf_counter() - t0) * 1e3
        fit, rmse = score(pair, T_ref, cache, config.acceptance)
        candidates.append(replace(c, T_refined=T_ref, fitness_refined=fit, rmse_refined=rmse))
    if not candidates:
        return no_pose("hybrid", refine_ms)
    best = max(candidates, key=lambda c: c.fitness_refined)
    for other in candidates:
        if other is not best:
            amb = ambiguity(
                pair.profile,
                (best.chosen, best.T_refined, best.fitness_refined),
                (other.chosen, other.T_refined, other.fitness_refined),
                pair.source.local_centroid,
                config.acceptance,
            )
            if amb is not None:
                return no_pose("hybrid", refine_ms, amb)
    others = tuple(float(c.fitness_refined) for c in candidates if c is not best)
    return replace(best, refine_ms=refine_ms, others=others)


#: every solver name, in the registry's order (the API's and the settings' choices)
SOLVER_NAMES: tuple[str, ...] = tuple(SOLVERS)
#: the default per profile, from the evaluation on the real pairs (docs/decisions.md)
DEFAULT_SOLVERS: dict[str, str] = {"indoor": "hybrid", "outdoor": "hybrid"}


def get_solver(name: str) -> SolverSpec:
    """The registered solver ``name``.

    Raises:
        InvalidOptionError: no such solver (field ``solver``).
    """
    try:
        return SOLVERS[name]
    except KeyError:
        raise InvalidOptionError(f"unknown solver {name!r}; expected one of {list(SOLVER_NAMES)}", "solver") from None


def default_solver(profile: str) -> str:
    """The solver used when a request names none."""
    return DEFAULT_SOLVERS.get(profile, "hybrid")
