"""The service's driver of the registration pipeline (``model.registration``).

For each decoded pair it runs the pipeline's stages: ``prepare_cloud`` for the two
clouds at once (two worker threads), ``infer`` through the profile's micro-batcher (one
dedicated inference thread for every profile), then ``finish`` in a worker thread.
Everything but the batching is the pipeline's, the same code as the in-process
drivers; its typed errors become HTTP answers by ``service.error_table``. CPU stages run
in worker threads (``anyio.to_thread`` with a bounded limiter).

Preprocessing settings come from the model's metadata (``Pipeline.for_model``: voxel
size, N, descriptors), not from a second copy.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import anyio
import anyio.to_thread
import numpy as np

from model.engine.contract import Engine, ModelInfo, NetworkInputs, run_engine
from model.engine.onnx_engine import OnnxEngine, ProviderError
from model.geometry.descriptors import keypoint_descriptors
from model.geometry.preprocess import N_POINTS
from model.geometry.profiles import PROFILES
from model.registration import Deadline, NoPoseError, Options, Pipeline, RegistrationError, RegistrationResult
from model.registration.frames import LocalFrame
from model.registration.pair_cache import PairCache
from model.registration.pipeline import CloudInputs, survey_pair
from model.registration.solvers import get_solver
from model.registration.worker_pool import Submit, submitter
from model.runtime.blas import limit_blas_threads
from model.runtime.malloc import keep_freed_memory

from .batching import BatcherClosed, MicroBatcher
from .cpu_lanes import OverrunLimiter, inline_when_busy
from .errors import ApiError, from_registration_error
from .metrics import Metrics
from .settings import CUDA, Settings

__all__ = ["Registrar", "PairInput", "load_engines", "fake_model_info"]

log = logging.getLogger("equigspr.registrar")


def fake_model_info(
    profile: str, name: str = "injected", providers: tuple[str, ...] = ("injected",), needs_descriptors: bool = False
) -> ModelInfo:
    """A ModelInfo for an injected engine that has none (tests, alternative backends)."""
    prof = PROFILES[profile]
    return ModelInfo(
        path="",
        name=name,
        version="0",
        profile=profile,
        voxel_size=prof.voxel_size,
        n_points=N_POINTS,
        k=16,
        opset=0,
        metadata={},
        providers=providers,
        needs_descriptors=needs_descriptors,
    )


def load_engines(settings: Settings) -> dict[str, OnnxEngine]:
    """One onnxruntime session per profile, as the settings ask (blocking; run in a thread)."""
    import onnxruntime as ort

    if settings.require_cuda and CUDA not in ort.get_available_providers():
        raise ProviderError(
            "EQUIGSPR_REQUIRE_CUDA is set but this onnxruntime build has no CUDAExecutionProvider "
            f"(available: {ort.get_available_providers()}); install onnxruntime-gpu and the CUDA libraries, "
            "or unset EQUIGSPR_REQUIRE_CUDA to run on CPU"
        )
    engines: dict[str, OnnxEngine] = {}
    for profile, path in settings.model_paths().items():
        engines[profile] = OnnxEngine(
            Path(path),
            providers=list(settings.providers),
            threads=settings.intra_op_threads or None,
            require=CUDA if settings.require_cuda else None,
            allow_spinning=settings.intra_op_spinning,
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

    def __init__(
        self, settings: Settings, engines: Mapping[str, Callable] | None = None, metrics: Metrics | None = None
    ):
        self.settings = settings
        self.metrics = metrics or Metrics()
        self._injected = dict(engines) if engines is not None else None
        self.engines: dict[str, Engine] = {}
        self.infos: dict[str, ModelInfo] = {}
        self.pipelines: dict[str, Pipeline] = {}
        self.batchers: dict[str, MicroBatcher] = {}
        self.state = "starting"  # starting -> warming -> ready | failed; stopped
        self.error: str | None = None
        self._ready = asyncio.Event()
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        # the independent halves of a pair's solver (model.registration.worker_pool);
        # made in start()
        self._solver_pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._solver_submit_fn: Submit | None = None
        # cpu_threads workers, and one more per stage that overruns (service/cpu_lanes.py):
        # a few long stages cannot keep every other request's short stages waiting
        self._lanes = OverrunLimiter(settings.cpu_threads)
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
            if not isinstance(info, ModelInfo):
                info = fake_model_info(
                    profile, type(engine).__name__, needs_descriptors=bool(getattr(engine, "needs_descriptors", False))
                )
            self.pipelines[profile] = Pipeline.for_model(profile, info, self.settings.registration)
            self.infos[profile] = info
            log.info(
                "model ready to serve",
                extra={
                    "profile": profile,
                    "model": info.name,
                    "version": info.version,
                    "execution_provider": info.provider,
                    "providers": list(info.providers),
                    "requested_providers": list(self.settings.providers),
                },
            )
            self.metrics.model.labels(profile, info.name, info.version, info.provider).set(1)
        # one inference thread for all profiles: on CPU a session already uses every
        # intra-op thread, two sessions at once would only fight over the cores
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="equigspr-infer")
        self._solver_pool = concurrent.futures.ThreadPoolExecutor(
            self.settings.cpu_threads, thread_name_prefix="equigspr-solve"
        )
        # one counter for every pair: while other pairs' halves take every thread, run inline
        self._solver_submit_fn = inline_when_busy(submitter(self._solver_pool), self.settings.cpu_threads)
        for profile, engine in self.engines.items():
            b = MicroBatcher(
                engine,
                self._executor,
                self.settings.batch_max_size,
                self.settings.batch_max_wait_ms,
                name=profile,
                on_batch=self._on_batch(profile),
                wait_for_announced=True,
            )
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
                pipe = self.pipelines[profile]
                rng = np.random.default_rng(0)
                # a blob of the profile's scale: realistic neighbourhoods, no degenerate edges
                blob = rng.standard_normal((pipe.n_points, 3)) * 20 * pipe.profile.voxel_size
                pts = blob.astype(np.float32)[None]
                desc = keypoint_descriptors(blob, blob, pipe.profile.voxel_size)[None] if pipe.descriptors else None
                inputs = NetworkInputs(pts, pts.copy(), desc, None if desc is None else desc.copy())
                t0 = time.perf_counter()
                out = await loop.run_in_executor(self._executor, run_engine, engine, inputs)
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

    def models(self) -> dict[str, dict[str, Any]]:
        out = {}
        for profile, info in self.infos.items():
            d = info.as_dict()
            d["file"] = Path(d.pop("path")).name if d.get("path") else None
            d["requested_providers"] = list(self.settings.providers)
            d["fallback"] = (
                bool(self.settings.providers) and info.provider != self.settings.providers[0] and self._injected is None
            )
            out[profile] = d
        return out

    # -- the pipeline ----------------------------------------------------------------
    def check_ready(self) -> None:
        """503 (with Retry-After) unless the models are loaded and warmed."""
        if self.state != "ready":
            reason = self.error or "the models are warming up"
            raise ApiError(
                503,
                "not_ready",
                f"the service is not ready ({reason})",
                None,
                {"Retry-After": str(self.settings.retry_after_s)},
            )

    def check_available(self, profile: str) -> None:
        self.check_ready()
        if profile not in self.batchers:
            raise ApiError(
                422,
                "profile_unavailable",
                f"profile {profile!r} is not served here (served: {sorted(self.batchers)})",
                "profile",
            )

    async def run_cpu(self, fn: Callable, *args: Any) -> Any:
        """Run a blocking CPU stage in the worker pool (``cpu_threads``, plus threads lent while
        stages overrun: service/cpu_lanes.py)."""
        return await self._lanes.run_sync(fn, *args)

    _cpu = run_cpu

    async def register(
        self,
        pair: PairInput,
        profile: str | None,
        solver: str,
        refine_pose: bool,
        deadline: Deadline | None = None,
        *,
        initial_guess: Any = None,
        max_deviation_deg: float | None = None,
        max_deviation_m: float | None = None,
        global_search: bool = False,
    ) -> dict[str, Any]:
        """Register one decoded pair; returns the response fields (less request_id,
        decode and total timings, which the route adds). ``initial_guess`` and its gate:
        ``Options`` (the fast path skips the micro-batcher). ``profile`` None: inferred
        from the clouds (``survey_pair``, the pipeline's first stage), else checked.

        Raises:
            ApiError: the pipeline's refusals (``service.error_table``), 503 when the
                service is not ready or shuts down.
        """
        if profile is None:
            self.check_ready()
        else:  # a named profile this server does not serve: no need to look at the clouds
            self.check_available(profile)
        fields = (pair.source_field, pair.target_field)
        t_survey = time.perf_counter()
        try:
            survey = await self.run_cpu(lambda: survey_pair(pair.source, pair.target, profile, fields=fields))
        except RegistrationError as exc:
            raise from_registration_error(exc) from None
        # an indoor hall runs at the outdoor scale where that model is served (run_profile)
        profile = survey.scale if survey.scale in self.pipelines else survey.profile
        self.check_available(profile)
        pipe = self.pipelines[profile]
        info = self.infos[profile]
        deadline = deadline if deadline is not None else Deadline()
        try:
            get_solver(solver)
            options = Options(
                solver,
                refine_pose,
                deadline=deadline,
                initial_guess=initial_guess,
                max_deviation_deg=max_deviation_deg,
                max_deviation_m=max_deviation_m,
                global_search=global_search,
            )
            return await self._register(pair, pipe, info, options, survey.frame, time.perf_counter() - t_survey)
        except NoPoseError as exc:
            self.metrics.pairs.labels(profile, solver, "failed").inc()
            log.warning("registration failed", extra={"profile": profile, "solver": solver, "reason": str(exc)})
            raise from_registration_error(exc) from None
        except RegistrationError as exc:
            raise from_registration_error(exc) from None
        except BaseException:  # the caller went away (cancelled): the worker stops at its next check
            deadline.cancel()
            raise

    async def _register(
        self,
        pair: PairInput,
        pipe: Pipeline,
        info: ModelInfo,
        options: Options,
        frame: LocalFrame,
        survey_s: float = 0.0,
    ) -> dict[str, Any]:
        timings: dict[str, float] = {}
        # prepare both clouds at once (two worker threads), each with its descriptors
        t0 = time.perf_counter() - survey_s  # the survey counts as preprocessing
        prepared: dict[str, CloudInputs] = {}

        async def prep(key: str, pts: np.ndarray, origin: np.ndarray | None, field: str) -> None:
            o = frame.source_origin if key == "source" else frame.target_origin  # the pair's local frame
            prepared[key] = await self.run_cpu(pipe.prepare_cloud, pts, origin, field, options.deadline, o)

        try:
            with self.batchers[pipe.profile.name].incoming():  # this pair will join a micro-batch soon
                async with anyio.create_task_group() as tg:
                    tg.start_soon(prep, "source", pair.source, pair.source_origin, pair.source_field)
                    tg.start_soon(prep, "target", pair.target, pair.target_origin, pair.target_field)
        except BaseExceptionGroup as eg:  # surface the first real error as itself
            raise _first(eg) from None
        both = pipe.pair(prepared["source"], prepared["target"])
        # the raw clouds are not needed past preprocessing (the voxels are): let them go
        # while the pair waits for the network and the solver
        pair.source = pair.target = None  # type: ignore[assignment]
        t1 = time.perf_counter()
        timings["preprocess"] = (t1 - t0) * 1e3

        cache = None
        if options.initial_guess is not None:  # a guess that verifies needs no network
            cache = PairCache(both.pair, self._solver_submit(), options.deadline)  # kept for the solver's path
            fast = await self.run_cpu(pipe.finish_from_guess, both, options, None, cache)
            if fast is not None:
                timings["inference"] = 0.0
                return self._response(fast, timings, info, 0)
        x = both.inputs
        try:
            batched = await self.batchers[pipe.profile.name].submit(
                x.source_points[0],
                x.target_points[0],
                None if x.source_descriptors is None else x.source_descriptors[0],
                None if x.target_descriptors is None else x.target_descriptors[0],
            )
        except BatcherClosed as exc:
            raise ApiError(
                503, "shutting_down", str(exc), None, {"Retry-After": str(self.settings.retry_after_s)}
            ) from None
        options.deadline.check("inference")
        t2 = time.perf_counter()
        timings["inference"] = (t2 - t1) * 1e3

        result: RegistrationResult = await self.run_cpu(
            pipe.finish, both, batched.output, options, self._solver_submit(), cache
        )
        return self._response(result, timings, info, batched.batch_size)

    def _response(
        self, result: RegistrationResult, timings: dict[str, float], info: ModelInfo, batch_size: int
    ) -> dict[str, Any]:
        """The response fields of a result (``timings`` holds preprocess and inference)."""
        timings["solve"] = result.timings_ms["solve"]
        timings["refine"] = result.timings_ms["refine"]
        self.metrics.pairs.labels(result.profile, result.solver, "ok").inc()
        T = result.T_target_source
        return {
            "T_target_source": T.tolist(),
            "rotation_wxyz": result.rotation_wxyz.tolist(),
            "translation": T[:3, 3].tolist(),
            "fitness": result.fitness,
            "inlier_rmse": result.inlier_rmse if math.isfinite(result.inlier_rmse) else None,
            "confidence": result.confidence,
            "winner": result.winner,
            "solver": result.solver,
            "profile": result.profile,
            "refined": result.refined,
            "timings_ms": timings,
            "model": {"name": info.name, "version": info.version, "execution_provider": info.provider},
            "information": None if result.information is None else result.information.tolist(),
            "covariance": None if result.covariance is None else result.covariance.tolist(),
            "guess": None if result.guess is None else result.guess.as_dict(),
            "batch_size": batch_size,
        }

    def _solver_submit(self) -> Submit | None:
        """The submit of the solver pool (runs inline once the pool is shut down, or while
        other pairs' halves take every thread: service/cpu_lanes.py), or None."""
        return None if self._solver_pool is None else self._solver_submit_fn


def _first(eg: BaseExceptionGroup) -> BaseException:
    for e in eg.exceptions:
        if isinstance(e, BaseExceptionGroup):
            return _first(e)
        if isinstance(e, (ApiError, RegistrationError)):
            return e
    inner = eg.exceptions[0]
    return _first(inner) if isinstance(inner, BaseExceptionGroup) else inner
