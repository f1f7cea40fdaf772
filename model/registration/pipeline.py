"""The registration pipeline: one definition, run by every driver (its inputs and result:
``result``).

Stages, per pair (``Pipeline``):
0. ``survey_pair`` (``survey``), before a pipeline is chosen: the profile (inferred when
   none is named, ``profile_mismatch`` when the named one clearly does not fit) and the
   pair's local frame (``frames``). Solvers, ICP and scores work in that frame; ``finish``
   maps the pose back to the caller's frames in float64.
1. ``prepare_cloud`` (each cloud, independently: the drivers run the two in parallel):
   preprocessing (``model.geometry.preprocess``) in the local frame, the degeneracy check
   (``degeneracy``: ``degenerate_geometry`` for a line or a plane), and the per-point
   descriptors (``model.geometry.descriptors``) when the model takes them.
2. ``infer``: the network (``model.engine``); the service micro-batches this stage
   across requests instead.
3. ``finish(prepared, outputs, options)``, in one worker thread:
   - ``solve``: the named solver (``solvers``); where the network outputs it reads are
     not finite, its fallback (``hybrid`` -> ``fpfh``) or no pose;
   - ``verify``: no pose when the solver found two that fit alike or none that is
     finite; the rotation projected onto SO(3) (``acceptance``);
   - ``refine``: ICP (``refinement``), unless the solver already refined the pose; a
     diverged ICP keeps the solver's pose (``refined`` false);
   - ``accept``: fitness of the pose, and no pose below ``min_fitness``;
   - ``verification``: the cues of the final pose and their calibrated ``confidence``;
     no pose under its threshold (``verification``: ``no_overlap`` or ``ambiguous``).
   It returns a ``RegistrationResult`` or raises a ``RegistrationError`` (``errors``).

``register(source, target, engine)`` is the one obvious call: all stages in this
process. The deadline (``Options.deadline``) is checked between stages and inside the
long ones.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time

import numpy as np

from model.engine.contract import Engine, EngineOutput, ModelInfo, NetworkInputs, needs_descriptors, run_engine
from model.geometry.descriptors import keypoint_descriptors
from model.geometry.preprocess import (
    N_POINTS,
    PreparedPair,
    TooFewPointsError,
    prepare_cloud,
    valid_mean,
)
from model.geometry.profiles import PROFILES, Profile

from .acceptance import check_fitness, check_overlap, nearest_rigid, score
from .candidate import Candidate
from .config import RegistrationConfig
from .deadline import Deadline
from .degeneracy import check_cloud
from .errors import (
    AmbiguousPoseError,
    InvalidOptionError,
    InvalidPointsError,
    NonFiniteOutputError,
    NotEnoughPointsError,
    RegistrationError,
    SolverFailedError,
)
from .frames import LocalFrame, frame_from_means
from .guess import GuessCheck, check_gate, deviation
from .information import PoseInformation, in_source_frame, pose_information
from .pair_cache import PairCache
from .refinement import refine
from .result import CloudInputs, Options, Prepared, RegistrationResult
from .solvers import SolverSpec, default_solver, get_solver
from .survey import PairSurvey, survey_pair
from .verification import verify as verify_pose
from .verification import winner_of
from .worker_pool import Submit, geometry_pool, submitter

__all__ = [
    "Options",
    "CloudInputs",
    "Prepared",
    "RegistrationResult",
    "Pipeline",
    "register",
    "survey_pair",
    "PairSurvey",
]

log = logging.getLogger("equigspr.pipeline")
_NUMERICAL = (ValueError, FloatingPointError, np.linalg.LinAlgError)


def _local_frame(source: np.ndarray, target: np.ndarray, fields: tuple[str, str]) -> LocalFrame:
    """``frames.local_frame``, its errors naming the field (the source's first)."""
    means = []
    for pts, f in ((source, fields[0]), (target, fields[1])):
        try:
            means.append(valid_mean(pts))
        except ValueError as exc:
            raise InvalidPointsError(f"{f.split('.')[0]}: {exc}", f) from None
    return frame_from_means(*means)


def _profile(profile: Profile | str) -> Profile:
    if isinstance(profile, Profile):
        return profile
    try:
        return PROFILES[profile]
    except KeyError:
        raise InvalidOptionError(
            f"unknown profile {profile!r}; expected one of {sorted(PROFILES)}", "profile"
        ) from None


class Pipeline:
    """The stages of one profile (module docstring).

    Args:
        profile: the sensor profile (or its name).
        config: the tunables (default: ``RegistrationConfig()``).
        n_points: the network's N.
        descriptors: compute per-point descriptors for the network.

    Raises:
        InvalidOptionError: an unknown profile name.
    """

    def __init__(
        self,
        profile: Profile | str,
        config: RegistrationConfig | None = None,
        n_points: int = N_POINTS,
        descriptors: bool = False,
    ):
        self.profile = _profile(profile)
        self.config = config or RegistrationConfig()
        self.n_points = n_points
        self.descriptors = descriptors

    @classmethod
    def for_model(cls, profile: str, info: ModelInfo, config: RegistrationConfig | None = None) -> Pipeline:
        """The pipeline of ``profile`` as the model's metadata sets it (N, voxel size,
        descriptors): a model whose voxel size differs from the profile table is run with
        its own (and a warning).

        Raises:
            ValueError: the model was exported for another profile.
        """
        prof = _profile(profile)
        if info.profile not in (prof.name, "unknown"):
            raise ValueError(
                f"the model for profile {prof.name!r} ({info.path}) was exported for profile {info.profile!r}; "
                f"check EQUIGSPR_{prof.name.upper()}_MODEL"
            )
        vs = info.voxel_size
        if math.isfinite(vs) and vs > 0 and not math.isclose(vs, prof.voxel_size):
            log.warning(
                "model voxel size differs from the profile table; using the model's",
                extra={"profile": prof.name, "model_voxel_size": vs, "profile_voxel_size": prof.voxel_size},
            )
            prof = dataclasses.replace(prof, voxel_size=vs)
        return cls(prof, config, info.n_points, info.needs_descriptors)

    # -- prepare ------------------------------------------------------------------------
    def prepare_cloud(
        self,
        points: np.ndarray,
        origin: np.ndarray | None = None,
        field: str = "source",
        deadline: Deadline | None = None,
        frame_origin: np.ndarray | None = None,
    ) -> CloudInputs:
        """Preprocess one cloud in its local frame, refuse a degenerate one, and describe
        its N points when the model takes descriptors.

        Args:
            points: (n, 3) the cloud in the caller's frame.
            origin: (3,) its sensor origin (points are ordered by range from it).
            field: the request field it came from, named in errors (``source.data``).
            deadline: checked after each step.
            frame_origin: (3,) its local frame's origin (``survey_pair(...).frame``);
                None: the caller's frame.

        Raises:
            InvalidPointsError: not a numeric (n, 3) array.
            NotEnoughPointsError: too few valid voxels.
            DegenerateGeometryError: the voxels lie on a line or a plane.
            DeadlineExceeded, RequestCancelled: from ``deadline``.
        """
        name = field.split(".")[0]
        try:
            cloud = prepare_cloud(points, self.profile, self.n_points, origin, frame_origin=frame_origin)
        except TooFewPointsError as exc:
            raise NotEnoughPointsError(f"{name}: {exc}", field) from None
        except ValueError as exc:
            raise InvalidPointsError(f"{name}: {exc}", field) from None
        check_cloud(cloud, self.profile.voxel_size, name, field)
        if deadline is not None:
            deadline.check(f"prepare ({name})")
        desc = None
        if self.descriptors:
            desc = keypoint_descriptors(cloud.local_points, cloud.local_voxels, self.profile.voxel_size)
            if deadline is not None:
                deadline.check(f"prepare ({name} descriptors)")
        # the sensor origin in the cloud's local frame, where the verification works
        o = None if origin is None else np.asarray(origin, np.float64).reshape(3) - cloud.frame_origin
        return CloudInputs(cloud, desc, o if o is not None and np.isfinite(o).all() else None)

    def pair(self, source: CloudInputs, target: CloudInputs) -> Prepared:
        """The prepared pair and its network inputs from its two prepared clouds."""
        desc = self.descriptors
        inputs = NetworkInputs(
            source.cloud.points[None],
            target.cloud.points[None],
            source.descriptors[None] if desc else None,
            target.descriptors[None] if desc else None,
        )
        return Prepared(PreparedPair(source.cloud, target.cloud, self.profile), inputs, (source.origin, target.origin))

    def prepare(
        self,
        source: np.ndarray,
        target: np.ndarray,
        source_origin: np.ndarray | None = None,
        target_origin: np.ndarray | None = None,
        *,
        fields: tuple[str, str] = ("source", "target"),
        deadline: Deadline | None = None,
        submit: Submit | None = None,
        frame: LocalFrame | None = None,
    ) -> Prepared:
        """Both clouds through ``prepare_cloud`` in the pair's local frame (``frame``,
        default ``frames.local_frame`` of the two): the source with ``submit`` (a worker),
        the target meanwhile in this thread. A bad source is reported before a bad target."""
        if frame is None:
            frame = _local_frame(source, target, fields)
        fs, ft = frame.source_origin, frame.target_origin
        pending = submit(self.prepare_cloud, source, source_origin, fields[0], deadline, fs) if submit else None
        try:
            tgt, tgt_error = self.prepare_cloud(target, target_origin, fields[1], deadline, ft), None
        except RegistrationError as exc:
            tgt, tgt_error = None, exc
        src = (
            pending.result()
            if pending is not None
            else self.prepare_cloud(source, source_origin, fields[0], deadline, fs)
        )
        if tgt_error is not None:
            raise tgt_error
        assert tgt is not None
        return self.pair(src, tgt)

    # -- infer --------------------------------------------------------------------------
    def infer(self, engine: Engine, prepared: Prepared) -> EngineOutput:
        """The network on one prepared pair (in this process; the service batches it)."""
        return run_engine(engine, prepared.inputs)

    # -- finish -------------------------------------------------------------------------
    def finish(
        self,
        prepared: Prepared | PreparedPair,
        outputs: EngineOutput,
        options: Options,
        submit: Submit | None = None,
        cache: PairCache | None = None,
    ) -> RegistrationResult:
        """solve -> verify -> refine -> accept (module docstring), in this thread.

        Args:
            prepared: the pair (``Prepared`` or its ``PreparedPair``).
            outputs: the network's outputs for this pair (batch of one).
            options: solver, refine, acceptance floor, deadline.
            submit: where the target's KD-tree and the FPFH halves run meanwhile.
            cache: a ``PairCache`` to use (default: a new one with ``submit``).

        Raises:
            InvalidOptionError: unknown solver.
            NoPoseError: no trustworthy pose (its subclass says why).
            DeadlineExceeded, RequestCancelled: from the deadline.
        """
        pair = prepared.pair if isinstance(prepared, Prepared) else prepared
        origins = prepared.origins if isinstance(prepared, Prepared) else (None, None)
        spec = get_solver(options.solver or default_solver(self.profile.name))
        options.deadline.check("solve")
        t0 = time.perf_counter()
        cache = cache if cache is not None else PairCache(pair, submit, options.deadline)
        candidate = self.solve(pair, outputs, spec, cache)
        min_fitness = self.config.acceptance.min_fitness if options.min_fitness is None else options.min_fitness
        if candidate.ambiguity is not None:  # two candidates that both fit too little: no overlap, not ambiguity
            check_overlap(candidate.ambiguity, min_fitness, pair.profile.tau)
        T = self.verify(candidate, spec.name)
        t1 = time.perf_counter()
        T, refined = self.refine(pair, T, candidate, cache) if options.refine else (T, False)
        t2 = time.perf_counter()
        cache.deadline.check("score")
        if refined and candidate.fitness_refined is not None:  # the solver scored this very pose
            fitness, rmse = candidate.fitness_refined, float(candidate.rmse_refined)  # type: ignore[arg-type]
        else:
            fitness, rmse = score(pair, T, cache, self.config.acceptance)
        t3 = time.perf_counter()
        check_fitness(fitness, min_fitness, pair.profile.tau)
        confidence, cues = verify_pose(pair, T, candidate, cache.target_index, origins, self.config.verification)
        guess = self.gate(pair, T, options)
        t4 = time.perf_counter()
        info = self.information(pair, T, cache)
        timings = {
            # ICP inside the solver (hybrid) is booked as refinement
            "solve": (t1 - t0) * 1e3 - candidate.refine_ms,
            "refine": (t2 - t1) * 1e3 + candidate.refine_ms,
            "score": (t3 - t2) * 1e3,
            "verify": (t4 - t3) * 1e3,
            "information": (time.perf_counter() - t4) * 1e3,
        }
        return RegistrationResult(
            T_target_source=pair.from_local(T),  # the local frame's pose, in the caller's frames
            fitness=float(fitness),
            inlier_rmse=float(rmse),
            solver=spec.name,
            candidate=candidate.chosen,
            refined=refined,
            profile=self.profile.name,
            timings_ms=timings,
            n_correspondences=int(candidate.n_correspondences),
            inlier_ratio=float(candidate.inlier_ratio),
            confidence=float(confidence),
            winner=winner_of(candidate.chosen),
            cues=cues,
            information=info.information,
            covariance=info.covariance,
            guess=guess,
        )

    def information(self, pair: PreparedPair, T: np.ndarray, cache: PairCache) -> PoseInformation:
        """The information of the local pose ``T`` (``information``), on the points and at
        the radius of ICP's last iterations, carried to the caller's source frame."""
        radius = self.config.icp.end_voxels * pair.profile.voxel_size
        local = pose_information(pair.source.local_voxels, cache.target_index, T, radius)
        return in_source_frame(local, pair.source.frame_origin)

    def gate(self, pair: PreparedPair, T: np.ndarray, options: Options, verified: bool = False) -> GuessCheck | None:
        """How far the local pose ``T`` lies from the guess (None without one).

        Raises:
            GuessMismatchError: outside the gate, and no global search was asked for.
        """
        if options.initial_guess is None:
            return None
        cfg = self.config.guess
        rot, dist = deviation(T, pair.to_local(options.initial_guess), pair.source.local_centroid)
        if not options.global_search:
            check_gate(
                rot,
                dist,
                options.max_deviation_deg or cfg.max_deviation_deg,
                options.max_deviation_m or cfg.max_deviation_m,
            )
        return GuessCheck(rot, dist, verified)

    def finish_from_guess(
        self,
        prepared: Prepared | PreparedPair,
        options: Options,
        submit: Submit | None = None,
        cache: PairCache | None = None,
    ) -> RegistrationResult | None:
        """The fast path of an initial guess (``guess``): ICP from it, no network, no solver.

        Returns the result when the ICP pose lies inside the gate with at least
        ``GuessConfig.accept_fitness`` (its ``confidence`` from the verification's cues,
        without refusing), else None: the caller runs ``infer`` and ``finish``.
        """
        if options.initial_guess is None:
            return None
        pair = prepared.pair if isinstance(prepared, Prepared) else prepared
        origins = prepared.origins if isinstance(prepared, Prepared) else (None, None)
        cfg = self.config.guess
        options.deadline.check("refine (initial guess)")
        t0 = time.perf_counter()
        cache = cache if cache is not None else PairCache(pair, submit, options.deadline)
        start = Candidate(pair.to_local(options.initial_guess), "initial_guess")
        T, refined = self.refine(pair, start.T, start, cache)
        t1 = time.perf_counter()
        fitness, rmse = score(pair, T, cache, self.config.acceptance)
        rot, dist = deviation(T, start.T, pair.source.local_centroid)
        max_deg = options.max_deviation_deg or cfg.max_deviation_deg
        max_m = options.max_deviation_m or cfg.max_deviation_m
        if not refined or fitness < cfg.accept_fitness or rot > max_deg or dist > max_m:
            log.info(
                "initial guess did not verify", extra={"fitness": fitness, "rotation_deg": rot, "distance_m": dist}
            )
            return None
        t2 = time.perf_counter()
        reporting = self.config.verification.model_copy(update={"refuse": False})
        confidence, cues = verify_pose(pair, T, start, cache.target_index, origins, reporting)
        t3 = time.perf_counter()
        info = self.information(pair, T, cache)
        timings = {
            "solve": 0.0,
            "refine": (t1 - t0) * 1e3,
            "score": (t2 - t1) * 1e3,
            "verify": (t3 - t2) * 1e3,
            "information": (time.perf_counter() - t3) * 1e3,
        }
        return RegistrationResult(
            T_target_source=pair.from_local(T),
            fitness=float(fitness),
            inlier_rmse=float(rmse),
            solver=options.solver or default_solver(self.profile.name),
            candidate="initial_guess",
            refined=True,
            profile=self.profile.name,
            timings_ms=timings,
            confidence=float(confidence),
            winner="initial_guess",
            cues=cues,
            information=info.information,
            covariance=info.covariance,
            guess=GuessCheck(rot, dist, True),
        )

    def solve(self, pair: PreparedPair, outputs: EngineOutput, spec: SolverSpec, cache: PairCache) -> Candidate:
        """The solver's candidate; its fallback where the network outputs it reads are not finite.

        Raises:
            NonFiniteOutputError: such outputs and no fallback.
            SolverFailedError: the solver failed numerically (degenerate geometry).
        """
        with np.errstate(all="ignore"):
            if not all(np.isfinite(a).all() for a in spec.needed_outputs(outputs)):
                if spec.fallback is None:
                    raise NonFiniteOutputError("the network gave non-finite outputs for this pair")
                log.warning("non-finite network outputs: %s falls back to %s", spec.name, spec.fallback)
                spec = get_solver(spec.fallback)  # the network cannot help; the fallback can
            try:
                return spec.solve(pair, outputs, cache, self.config)
            except RegistrationError:
                raise
            except _NUMERICAL as exc:
                log.warning("solver failed numerically", exc_info=True)
                raise SolverFailedError(f"the {spec.name} solver failed on this pair ({exc})") from None

    @staticmethod
    def verify(candidate: Candidate, solver: str) -> np.ndarray:
        """The candidate's pose, projected onto SO(3).

        Raises:
            AmbiguousPoseError: two poses fit alike.
            SolverFailedError: no finite pose.
        """
        if candidate.ambiguity is not None:
            raise AmbiguousPoseError(candidate.ambiguity)
        if not candidate.has_pose:
            raise SolverFailedError(f"the {solver} solver found no valid pose for this pair")
        return nearest_rigid(candidate.T)

    def refine(
        self, pair: PreparedPair, T: np.ndarray, candidate: Candidate, cache: PairCache
    ) -> tuple[np.ndarray, bool]:
        """(pose, refined): ICP from ``T``, or the solver's refined pose; ``T`` itself
        (refined False) where ICP fails or diverges."""
        cache.deadline.check("refine")
        with np.errstate(all="ignore"):
            if candidate.T_refined is not None:
                T_ref = np.asarray(candidate.T_refined, np.float64)
            else:
                try:
                    T_ref = refine(pair, T, cache, self.config.icp).T
                except RegistrationError:
                    raise
                except _NUMERICAL:
                    log.warning("refinement failed numerically", exc_info=True)
                    T_ref = np.full((4, 4), np.nan)
        if np.isfinite(T_ref).all():
            return nearest_rigid(T_ref), True
        log.warning("refinement diverged; returning the solver's pose (refined=false)")
        return T, False


def register(
    source: np.ndarray,
    target: np.ndarray,
    engine: Engine,
    profile: Profile | str | None = None,
    solver: str | None = None,
    refine_pose: bool = True,
    source_origin: np.ndarray | None = None,
    target_origin: np.ndarray | None = None,
    *,
    config: RegistrationConfig | None = None,
    min_fitness: float | None = None,
    deadline: Deadline | None = None,
    n_points: int | None = None,
    initial_guess: np.ndarray | None = None,
    max_deviation_deg: float | None = None,
    max_deviation_m: float | None = None,
    global_search: bool = False,
) -> RegistrationResult:
    """Register ``source`` (n, 3) to ``target`` (m, 3) in this process: the one obvious call.

    Args:
        engine: the network (``model.engine``); an engine with ``info`` (``OnnxEngine``)
            sets N, the voxel size and the descriptors from its model's metadata.
        profile: ``indoor`` / ``outdoor`` (or a ``Profile``); None: inferred from the
            clouds (``survey_pair``). A named one that clearly does not fit is refused.
        solver: a registered solver (None: the profile's default).
        refine_pose: run ICP.
        source_origin, target_origin: (3,) sensor origins.
        config: the tunables (default: ``RegistrationConfig()``).
        min_fitness: the acceptance floor (None: the config's).
        deadline: the time budget (default: none).
        n_points: the network's N (default: the model's, else 1024).
        initial_guess: (4, 4) ``T_target_source`` to start from: the fast ICP-only path
            where it verifies, else the whole pipeline, whose pose must then lie within
            ``max_deviation_deg`` / ``max_deviation_m`` of it unless ``global_search``
            (``guess``).

    Raises:
        RegistrationError: a refusal (its subclass and ``code`` say which).
    """
    if profile is not None:
        _profile(profile)  # an unknown name fails before any work
    named = profile.name if isinstance(profile, Profile) else profile
    t0 = time.perf_counter()  # the survey counts as preprocessing
    survey = survey_pair(source, target, named)
    prof = profile if isinstance(profile, Profile) else _profile(survey.profile)
    options = Options(
        solver or default_solver(prof.name),
        refine_pose,
        min_fitness,
        deadline or Deadline(),
        initial_guess,
        max_deviation_deg,
        max_deviation_m,
        global_search,
    )
    get_solver(options.solver)  # an unknown solver fails before any work
    info = getattr(engine, "info", None)
    if isinstance(info, ModelInfo) and n_points is None:
        pipe = (
            Pipeline.for_model(prof.name, info, config)
            if not isinstance(profile, Profile)
            else Pipeline(prof, config, info.n_points, info.needs_descriptors)
        )
    else:
        pipe = Pipeline(prof, config, n_points or N_POINTS, needs_descriptors(engine))
    submit = submitter(geometry_pool())
    prepared = pipe.prepare(
        source, target, source_origin, target_origin, deadline=options.deadline, submit=submit, frame=survey.frame
    )
    t1 = time.perf_counter()
    cache = PairCache(prepared.pair, submit, options.deadline)  # shared by the guess's path and the solver's
    res = pipe.finish_from_guess(prepared, options, submit, cache)
    infer_ms = 0.0  # a guess that verifies needs no network
    if res is None:
        t_infer = time.perf_counter()
        outputs = pipe.infer(engine, prepared)
        options.deadline.check("inference")
        infer_ms = (time.perf_counter() - t_infer) * 1e3
        res = pipe.finish(prepared, outputs, options, submit, cache)
    timings = {
        "preprocess": (t1 - t0) * 1e3,
        "inference": infer_ms,
        **res.timings_ms,
        "total": (time.perf_counter() - t0) * 1e3,
    }
    return dataclasses.replace(res, timings_ms=timings)
