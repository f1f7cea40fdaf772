"""The registration pipeline of the service: preprocess -> micro-batched network -> solve
-> optional refine -> score, for decoded clouds.

It runs the same torch-free stages as ``model.geometry.registration.register`` (the
shared ``prepare_cloud``, ``solve``, ``refine``, ``fitness_and_rmse``), split so that the
network call can be micro-batched across requests. CPU stages run in worker threads
(``anyio.to_thread`` with a bounded limiter); the network runs in one dedicated thread.

Preprocessing settings come from the model's metadata (voxel size, N), not from a
second copy: a model whose metadata disagrees with the profile table is served with
its own voxel size (and a warning), a model exported for another profile is refused.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import anyio
import anyio.to_thread
import numpy as np

from model.geometry.allocator import keep_freed_memory
from model.geometry.preprocess import N_POINTS, PreparedPair, TooFewPointsError, prepare_cloud
from model.geometry.profiles import PROFILES, Profile
from model.geometry.registration import SOLVERS, EngineOutput, ambiguity_message, refined_pose, score, solve, solver_cache
from model.geometry.threads import limit_blas_threads
from model.geometry.transforms import make_transform, matrix_to_quaternion

from .batching import BatcherClosed, MicroBatcher
from model.engine.onnx_engine import ModelInfo, OnnxEngine, ProviderError
from .errors import ApiError
from .metrics import Metrics
from .settings import CUDA, Settings

__all__ = ["Registrar", "RegistrationFailed", "load_engines", "fake_model_info"]

log = logging.getLogger("equigspr.registrar")


class RegistrationFailed(RuntimeError):
    pass


def fake_model_info(profile: str, name: str = "injected", providers: tuple[str, ...] = ("injected",)) -> ModelInfo:
    """A ModelInfo for an injected engine that has none (tests, alternative backends)."""
    prof = PROFILES[profile]
    return ModelInfo(path="", name=name, version="0", profile=profile, voxel_size=prof.voxel_size,
                     n_points=N_POINTS, k=16, opset=0, metadata={}, providers=providers)


def load_engines(settings: Settings) -> dict[str, OnnxEngine]:
    """One onnxruntime session per profile, as the settings ask (blocking; run in a thread)."""
    import onnxruntime as ort

    if settings.require_cuda and CUDA not in ort.get_available_providers():
        raise ProviderError(
            "EQUIGSPR_REQUIRE_CUDA is set but this onnxruntime build has no CUDAExecutionProvider "
            f"(available: {ort.get_available_providers()}); install onnxruntime-gpu and the CUDA libraries, "
            "or unset EQUIGSPR_REQUIRE_CUDA to run on CPU")
    engines: dict[str, OnnxEngine] = {}
    for profile, path in settings.model_paths().items():
        engines[profile] = OnnxEngine(
            Path(path), providers=list(settings.providers), threads=settings.intra_op_threads or None,
            require=CUDA if settings.require_cuda else None, allow_spinning=settings.intra_op_spinning,
        )
    return engines


@dataclass
class PairInput:
    """A decoded pair and the request fields to name in errors (``Registrar.register``
    consumes the arrays: it drops them after preprocessing)."""

    source: np.ndarray
    target: np.ndarray
    source_origin: np.ndarray | None = None
    target_origin: np.ndarray | None = None
    source_field: str = "source.data"
    target_field: str = "target.data"


class Registrar:
    """Owns the engines, their micro-batchers and the thread pools; registers pairs."""

    def __init__(self, settings: Settings, engines: Mapping[str, Callable] | None = None,
                 metrics: Metrics | None = None):
        self.settings = settings
        self.metrics = metrics or Metrics()
        self._injected = dict(engines) if engines is not None else None
        self.engines: dict[str, Callable[[np.ndarray, np.ndarray], EngineOutput]] = {}
        self.infos: dict[str, ModelInfo] = {}
        self.profiles: dict[str, Profile] = {}
        self.batchers: dict[str, MicroBatcher] = {}
        self.state = "starting"  # starting -> warming -> ready | failed; stopped
        self.error: str | None = None
        self._ready = asyncio.Event()
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        # the independent halves of a pair's solver (the target's KD-tree beside the
        # correspondence solver, FPFH's two clouds): GIL released there, so CPU time is
        # not added, only moved next to the single-threaded solver; made in start()
        self._solver_pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._limiter = anyio.CapacityLimiter(settings.cpu_threads)
        self._warm_task: asyncio.Task | None = None

    # -- lifecycle -------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        return self.state == "ready"

    async def start(self) -> None:
        """Load (or adopt) the engines, start the batchers, warm up in the background."""
        self._ready = asyncio.Event()
        limit_blas_threads(self.settings.blas_threads)
        if self.settings.malloc_keep_freed:
            keep_freed_memory()
        if self._injected is None:
            engines = await anyio.to_thread.run_sync(load_engines, self.settings)
        else:
            engines = self._injected
        self.engines = dict(engines)
        for profile, engine in self.engines.items():
            if profile not in PROFILES:
                raise ValueError(f"no profile {profile!r}; expected one of {sorted(PROFILES)}")
            info = getattr(engine, "info", None)
            info = info if isinstance(info, ModelInfo) else fake_model_info(profile, type(engine).__name__)
            if info.profile not in (profile, "unknown"):
                raise ValueError(f"the model for profile {profile!r} ({info.path}) was exported for "
                                 f"profile {info.profile!r}; check EQUIGSPR_{profile.upper()}_MODEL")
            self.infos[profile] = info
            self.profiles[profile] = self._profile_for(profile, info)
            log.info("model ready to serve", extra={
                "profile": profile, "model": info.name, "version": info.version,
                "execution_provider": info.provider, "providers": list(info.providers),
                "requested_providers": list(self.settings.providers)})
            self.metrics.model.labels(profile, info.name, info.version, info.provider).set(1)
        # one inference thread for all profiles: on CPU a session already uses every
        # intra-op thread, two sessions at once would only fight over the cores
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="equigspr-infer")
        self._solver_pool = concurrent.futures.ThreadPoolExecutor(self.settings.cpu_threads,
                                                                 thread_name_prefix="equigspr-solve")
        for profile, engine in self.engines.items():
            b = MicroBatcher(engine, self._executor, self.settings.batch_max_size, self.settings.batch_max_wait_ms,
                             name=profile, on_batch=self._on_batch(profile), wait_for_announced=True)
            b.start()
            self.batchers[profile] = b
        if self.settings.warmup:
            self.state = "warming"
            self._warm_task = asyncio.get_running_loop().create_task(self._warmup(), name="equigspr-warmup")
        else:
            self._set_ready()

    async def stop(self) -> None:
        if self._warm_task is not None and not self._warm_task.done():
            self._warm_task.cancel()
            try:
                await self._warm_task
            except (asyncio.CancelledError, Exception):
                pass
        for b in self.batchers.values():
            await b.stop()
        self.batchers.clear()
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = None
        if self._solver_pool is not None:
            # queued work still runs (a pair in its solver waits for it); a pair that
            # submits later runs the work inline (_solver_submit)
            self._solver_pool.shutdown(wait=False)
            self._solver_pool = None
        self.state = "stopped"
        self.metrics.ready.set(0)

    async def wait_ready(self, timeout: float = 60.0) -> None:
        await asyncio.wait_for(self._ready.wait(), timeout)
        if self.state != "ready":
            raise RuntimeError(f"registrar is {self.state}: {self.error}")

    def _set_ready(self) -> None:
        self.state = "ready"
        self.metrics.ready.set(1)
        self._ready.set()

    async def _warmup(self) -> None:
        """One dummy batch per model, through the inference thread (serialised with traffic)."""
        loop = asyncio.get_running_loop()
        try:
            for profile, engine in self.engines.items():
                n = self.infos[profile].n_points
                rng = np.random.default_rng(0)
                # a blob of the profile's scale: realistic neighbourhoods, no degenerate edges
                pts = (rng.standard_normal((1, n, 3)) * 20 * self.profiles[profile].voxel_size).astype(np.float32)
                t0 = time.perf_counter()
                out = await loop.run_in_executor(self._executor, engine, pts, pts.copy())
                if not all(np.isfinite(np.asarray(a)).all() for a in out):
                    raise RuntimeError(f"warm-up of the {profile} model gave non-finite outputs")
                log.info("warm-up done", extra={"profile": profile, "ms": round((time.perf_counter() - t0) * 1e3, 1)})
            self._set_ready()
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            self.state = "failed"
            self.error = f"warm-up failed: {exc}"
            log.exception("warm-up failed; /readyz stays 503")
            self._ready.set()

    def _on_batch(self, profile: str) -> Callable[[int, float], None]:
        def record(size: int, run_s: float) -> None:
            self.metrics.batch_size.labels(profile).observe(size)
            self.metrics.batch_run.labels(profile).observe(run_s)
        return record

    def _profile_for(self, name: str, info: ModelInfo) -> Profile:
        prof = PROFILES[name]
        if math.isfinite(info.voxel_size) and info.voxel_size > 0 and not math.isclose(info.voxel_size, prof.voxel_size):
            log.warning("model voxel size differs from the profile table; using the model's",
                        extra={"profile": name, "model_voxel_size": info.voxel_size, "profile_voxel_size": prof.voxel_size})
            prof = dataclasses.replace(prof, voxel_size=info.voxel_size)
        return prof

    def models(self) -> dict[str, dict[str, Any]]:
        out = {}
        for profile, info in self.infos.items():
            d = info.as_dict()
            d["file"] = Path(d.pop("path")).name if d.get("path") else None
            d["requested_providers"] = list(self.settings.providers)
            d["fallback"] = bool(self.settings.providers) and info.provider != self.settings.providers[0] \
                and self._injected is None
            out[profile] = d
        return out

    # -- the pipeline ----------------------------------------------------------------
    def check_ready(self) -> None:
        """503 (with Retry-After) unless the models are loaded and warmed."""
        if self.state != "ready":
            reason = self.error or "the models are warming up"
            raise ApiError(503, "not_ready", f"the service is not ready ({reason})", None,
                           {"Retry-After": str(self.settings.retry_after_s)})

    def check_available(self, profile: str) -> None:
        self.check_ready()
        if profile not in self.batchers:
            raise ApiError(422, "profile_unavailable", f"profile {profile!r} is not served here "
                           f"(served: {sorted(self.batchers)})", "profile")

    async def run_cpu(self, fn: Callable, *args: Any) -> Any:
        """Run a blocking CPU stage in the worker pool (bounded by ``cpu_threads``)."""
        return await anyio.to_thread.run_sync(fn, *args, limiter=self._limiter)

    _cpu = run_cpu

    async def register(self, pair: PairInput, profile: str, solver: str, refine_pose: bool) -> dict[str, Any]:
        """Register one decoded pair; returns the response fields (less request_id,
        decode and total timings, which the route adds)."""
        self.check_available(profile)
        if solver not in SOLVERS:
            raise ApiError(422, "invalid_choice", f"unknown solver {solver!r}; expected one of {list(SOLVERS)}", "solver")
        prof = self.profiles[profile]
        info = self.infos[profile]
        timings: dict[str, float] = {}

        # preprocess both clouds at once (two worker threads)
        t0 = time.perf_counter()
        prepared: dict[str, Any] = {}

        async def prep(key: str, pts: np.ndarray, origin: np.ndarray | None, field: str) -> None:
            try:
                prepared[key] = await self._cpu(prepare_cloud, pts, prof, info.n_points, origin)
            except TooFewPointsError as exc:
                raise ApiError(422, "too_few_points", f"{field.split('.')[0]}: {exc}", field) from None

        try:
            with self.batchers[profile].incoming():  # this pair will join a micro-batch soon
                async with anyio.create_task_group() as tg:
                    tg.start_soon(prep, "source", pair.source, pair.source_origin, pair.source_field)
                    tg.start_soon(prep, "target", pair.target, pair.target_origin, pair.target_field)
        except BaseExceptionGroup as eg:  # surface the first real error (ApiError) as itself
            raise _first(eg) from None
        prepared_pair = PreparedPair(source=prepared["source"], target=prepared["target"], profile=prof)
        # the raw clouds are not needed past preprocessing (the voxels are): let them go
        # while the pair waits for the network and the solver
        pair.source = pair.target = None  # type: ignore[assignment]
        t1 = time.perf_counter()
        timings["preprocess"] = (t1 - t0) * 1e3

        try:
            batched = await self.batchers[profile].submit(prepared_pair.source.points, prepared_pair.target.points)
        except BatcherClosed as exc:
            raise ApiError(503, "shutting_down", str(exc), None, {"Retry-After": str(self.settings.retry_after_s)}) from None
        t2 = time.perf_counter()
        timings["inference"] = (t2 - t1) * 1e3

        try:
            result = await self._cpu(self._finish, prepared_pair, batched.output, solver, refine_pose,
                                     self.settings.min_fitness, self._solver_submit())
        except RegistrationFailed as exc:
            self.metrics.pairs.labels(profile, solver, "failed").inc()
            log.warning("registration failed", extra={"profile": profile, "solver": solver, "reason": str(exc)})
            raise ApiError(422, "registration_failed", str(exc), None) from None
        timings["solve"] = result.pop("solve_ms")
        timings["refine"] = result.pop("refine_ms")
        result["timings_ms"] = timings
        result["model"] = {"name": info.name, "version": info.version, "execution_provider": info.provider}
        result["batch_size"] = batched.batch_size
        self.metrics.pairs.labels(profile, solver, "ok").inc()
        return result

    def _solver_submit(self) -> Callable | None:
        pool = self._solver_pool
        if pool is None:
            return None

        def submit(fn: Callable, *args: Any, **kwargs: Any) -> concurrent.futures.Future:
            try:
                return pool.submit(fn, *args, **kwargs)
            except RuntimeError:  # shut down meanwhile: run it here, in the caller's thread
                done: concurrent.futures.Future = concurrent.futures.Future()
                try:
                    done.set_result(fn(*args, **kwargs))
                except BaseException as exc:  # delivered by .result(), as from the pool
                    done.set_exception(exc)
                return done
        return submit

    @staticmethod
    def _finish(pair: PreparedPair, out: EngineOutput, solver: str, refine_pose: bool,
                min_fitness: float = 0.0, submit: Callable | None = None) -> dict[str, Any]:
        """solve -> refine -> score, in one worker thread (blocking). A pose whose fitness is
        below ``min_fitness`` is withheld (``RegistrationFailed``): a wrong pose must not
        pass silently. ``submit`` (an executor's): where the target's KD-tree is built
        while the solver runs, and the source's FPFH while the target's is computed."""
        t0 = time.perf_counter()
        cache = solver_cache(pair, submit)
        with np.errstate(all="ignore"):
            needed = (out.quaternion, out.translation) if solver == "regression" else (out.source_features, out.target_features)
            if solver != "fpfh" and not all(np.isfinite(a).all() for a in needed):
                if solver != "hybrid":
                    raise RegistrationFailed("the network gave non-finite outputs for this pair")
                log.warning("non-finite network features: the hybrid solver falls back to its FPFH candidate")
                solver_run = "fpfh"  # the network cannot help; the classical candidate can
            else:
                solver_run = solver
            try:
                T, info = solve(pair, out, 0, solver_run, cache)
            except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:  # degenerate geometry
                log.warning("solver failed numerically", exc_info=True)
                raise RegistrationFailed(f"the {solver} solver failed on this pair ({exc})") from None
        if "ambiguous" in info:
            raise RegistrationFailed(ambiguity_message(info["ambiguous"]))
        if not np.isfinite(T).all():
            raise RegistrationFailed(f"the {solver} solver found no valid pose for this pair")
        T = _nearest_rigid(T)
        t1 = time.perf_counter()
        refined = False
        if refine_pose:
            with np.errstate(all="ignore"):
                try:
                    T_ref = refined_pose(pair, T, info, cache)
                except (ValueError, FloatingPointError, np.linalg.LinAlgError):
                    log.warning("refinement failed numerically", exc_info=True)
                    T_ref = np.full((4, 4), np.nan)
            if np.isfinite(T_ref).all():
                T, refined = _nearest_rigid(T_ref), True
            else:
                log.warning("refinement diverged; returning the solver's pose (refined=false)")
        t2 = time.perf_counter()
        if refined and "fitness_refined" in info:  # the hybrid solver scored this very pose
            fitness, rmse = float(info["fitness_refined"]), float(info["rmse_refined"])
        else:
            fitness, rmse = score(pair, T, cache)
        if fitness < min_fitness:
            raise RegistrationFailed(
                f"no reliable pose: only {100 * fitness:.1f} % of the source lies within {pair.profile.tau:g} m of the "
                f"target after the best alignment found (EQUIGSPR_MIN_FITNESS is {min_fitness:g}); the scans may "
                "not overlap, or overlap too little to register")
        return {
            "T_target_source": T.tolist(),
            "rotation_wxyz": matrix_to_quaternion(T[:3, :3]).tolist(),
            "translation": T[:3, 3].tolist(),
            "fitness": float(fitness),
            "inlier_rmse": float(rmse) if math.isfinite(rmse) else None,
            "solver": solver,
            "refined": refined,
            # ICP inside the solver (hybrid) is booked as refinement
            "solve_ms": (t1 - t0) * 1e3 - float(info.get("refine_ms", 0.0)),
            "refine_ms": (t2 - t1) * 1e3 + float(info.get("refine_ms", 0.0)),
        }


def _nearest_rigid(T: np.ndarray) -> np.ndarray:
    """Project the rotation block onto SO(3) (removes drift accumulated by ICP updates)."""
    T = np.asarray(T, np.float64)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return make_transform(U @ D @ Vt, T[:3, 3])


def _first(eg: BaseExceptionGroup) -> BaseException:
    for e in eg.exceptions:
        if isinstance(e, BaseExceptionGroup):
            return _first(e)
        if isinstance(e, ApiError):
            return e
    inner = eg.exceptions[0]
    return _first(inner) if isinstance(inner, BaseExceptionGroup) else inner
