"""The service's registration pipeline, in-process (no HTTP, no torch).

``LocalRegistrar`` opens the shipped ONNX models (``service/models/<profile>.onnx``)
with ``OnnxEngine`` and runs ``model.registration.register`` on them: the same
pipeline (preprocessing, descriptors where the model takes them, network, solver,
verification, refinement) as the service, so for the same model and the same float32
input it gives the same transform, or the same refusal. It has the ``Client`` methods
(``register``, ``register_batch``, ``health``, ``models``) and returns the same
``RegistrationResponse``, so code written against one runs with the other; the
command-line tools use it when no ``--url`` is given. Clouds keep the precision of their
source (``client_points.load_points_exact``: LAS / LAZ and float64 arrays in float64), so
survey tiles in map coordinates need no re-centring by the caller.

Errors come out as the client's: the pipeline's typed errors with the service's status
(``service.error_table``) and code, as ``RequestError`` (4xx) or ``ServerError`` (5xx);
unreadable files as ``invalid_file`` (400), as the service answers them.
"""

from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from model.geometry.pointio import PointCloudFormatError
from model.geometry.profiles import PROFILES
from model.registration import Deadline, RegistrationConfig, RegistrationError, default_solver, register
from model.registration.survey import survey_pair
from model.runtime.blas import limit_blas_threads

from .client import PointsLike, RegistrationResponse
from .client_errors import EquiGSPRError, RequestError, ServerError
from .client_points import load_points_exact
from .client_wire import GUESS_FIELDS
from .error_table import status_of

__all__ = ["LocalRegistrar", "DEFAULT_MODELS_DIR", "client_error"]

DEFAULT_MODELS_DIR = Path(__file__).resolve().parent / "models"


def client_error(exc: RegistrationError) -> EquiGSPRError:
    """The client's error for a pipeline error: the status and code the service answers."""
    status = status_of(exc)
    cls = RequestError if status < 500 else ServerError
    return cls(exc.message, status=status, code=exc.code, field=exc.field)


class LocalRegistrar:
    """Registration in this process on the ONNX model of each profile.

    Args:
        models_dir: holds ``indoor.onnx`` and ``outdoor.onnx``; a profile's model is
            opened on first use (an indoor-only run never loads the outdoor model).
        providers, threads: for ``OnnxEngine`` (default: CUDA when it works, else CPU;
            onnxruntime's own thread count).
        blas_threads: numpy's BLAS threads in this process (as the service does,
            ``model.runtime.blas``; None: leave it).
        min_fitness: the acceptance floor (None: the config's, as the service's default).
        config: the pipeline's tunables (default: ``RegistrationConfig()``).
        deadline_s: time budget of each registration (None: none).
    """

    def __init__(
        self,
        models_dir: str | Path = DEFAULT_MODELS_DIR,
        *,
        providers: list[str] | None = None,
        threads: int | None = None,
        blas_threads: int | None = 1,
        min_fitness: float | None = None,
        config: RegistrationConfig | None = None,
        deadline_s: float | None = None,
    ) -> None:
        self.models_dir = Path(models_dir)
        self.providers = providers
        self.threads = threads
        self.min_fitness = min_fitness
        self.config = config or RegistrationConfig()
        self.deadline_s = deadline_s
        limit_blas_threads(blas_threads)
        self._engines: dict[str, Any] = {}
        self._lock = threading.Lock()  # one engine per profile even when called from threads

    def __enter__(self) -> LocalRegistrar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._engines.clear()

    def engine(self, profile: str):
        """The ``OnnxEngine`` of ``profile`` (opened on first use).

        Raises:
            RequestError: an unknown profile (``invalid_choice``, as the service).
        """
        if profile not in PROFILES:
            raise RequestError(
                f"profile: unknown profile {profile!r}; expected one of {sorted(PROFILES)}",
                status=422,
                code="invalid_choice",
                field="profile",
            )
        with self._lock:
            if profile not in self._engines:
                import onnxruntime as ort  # only when a model is really needed

                from model.engine.onnx_engine import OnnxEngine

                providers = self.providers
                if providers is None:
                    # CUDA only where this onnxruntime build has it: asking for it on a
                    # CPU-only build makes the engine warn on every command-line run
                    providers = [p for p in ("CUDAExecutionProvider",) if p in ort.get_available_providers()]
                    providers.append("CPUExecutionProvider")
                self._engines[profile] = OnnxEngine(
                    self.models_dir / f"{profile}.onnx", providers=providers, threads=self.threads
                )
            return self._engines[profile]

    def register(
        self,
        source: PointsLike,
        target: PointsLike,
        profile: str | None = None,
        refine: bool = True,
        solver: str | None = None,
        source_origin: Sequence[float] | np.ndarray | None = None,
        target_origin: Sequence[float] | np.ndarray | None = None,
        initial_guess: Sequence[Sequence[float]] | np.ndarray | None = None,
        max_deviation_deg: float | None = None,
        max_deviation_m: float | None = None,
        global_search: bool = False,
    ) -> RegistrationResponse:
        """See ``service.client.Client.register``."""
        t0 = time.perf_counter()
        src = self._load(source, "source")
        tgt = self._load(target, "target")
        decode_ms = (time.perf_counter() - t0) * 1e3
        try:  # the pipeline's survey, as the service runs it: the profile (inferred where none is named), its scale
            survey = survey_pair(src, tgt, profile)
        except RegistrationError as exc:
            raise client_error(exc) from None
        profile = survey.scale or survey.profile  # an indoor hall runs at the outdoor scale (run_profile)
        engine = self.engine(profile)
        try:
            res = register(
                src,
                tgt,
                engine,
                profile,
                solver or default_solver(profile),
                refine,
                None if source_origin is None else np.asarray(source_origin, np.float64),
                None if target_origin is None else np.asarray(target_origin, np.float64),
                config=self.config,
                min_fitness=self.min_fitness,
                deadline=Deadline(self.deadline_s),
                initial_guess=initial_guess,
                max_deviation_deg=max_deviation_deg,
                max_deviation_m=max_deviation_m,
                global_search=global_search,
            )
        except RegistrationError as exc:  # as the service answers it
            raise client_error(exc) from None
        timings = {"decode": decode_ms, **res.timings_ms}
        timings["total"] = decode_ms + res.timings_ms.get("total", 0.0)
        info = engine.info
        return RegistrationResponse(
            T_target_source=res.T_target_source,
            rotation_wxyz=res.rotation_wxyz,
            translation=res.translation,
            fitness=float(res.fitness),
            inlier_rmse=float(res.inlier_rmse),
            solver=res.solver,
            refined=bool(res.refined),
            confidence=float(res.confidence),
            winner=res.winner,
            information=res.information,
            covariance=res.covariance,
            guess=None if res.guess is None else res.guess.as_dict(),
            model={
                "name": info.name,
                "version": info.version,
                "execution_provider": info.provider,
                "profile": info.profile,
            },
            timings_ms=timings,
            request_id=uuid.uuid4().hex,
            profile=res.profile,
            extra={
                "n_correspondences": res.n_correspondences,
                "inlier_ratio": res.inlier_ratio,
                "candidate": res.candidate,
            },
        )

    def register_batch(
        self,
        pairs: Iterable[Any],
        profile: str = "indoor",
        refine: bool = True,
        solver: str | None = None,
    ) -> list[RegistrationResponse | EquiGSPRError]:
        """See ``service.client.Client.register_batch`` (pairs run one after another)."""
        out: list[RegistrationResponse | EquiGSPRError] = []
        for item in pairs:
            if isinstance(item, Mapping):
                kw = dict(
                    profile=item.get("profile", profile),
                    refine=item.get("refine", refine),
                    solver=item.get("solver", solver),
                    source_origin=item.get("source_origin"),
                    target_origin=item.get("target_origin"),
                    **{k: item[k] for k in GUESS_FIELDS if item.get(k) is not None},
                )
                src, tgt = item["source"], item["target"]
            else:
                (src, tgt), kw = item, dict(profile=profile, refine=refine, solver=solver)
            try:
                out.append(self.register(src, tgt, **kw))
            except EquiGSPRError as exc:
                out.append(exc)
        return out

    def health(self) -> dict[str, Any]:
        return {"status": "ok", "mode": "in-process"}

    def ready(self) -> bool:
        return True

    def models(self) -> dict[str, Any]:
        """Metadata of the models opened so far (all profiles with a model file are opened)."""
        for profile in PROFILES:
            if (self.models_dir / f"{profile}.onnx").exists():
                self.engine(profile)
        return {"models": [e.info.as_dict() for e in self._engines.values()]}

    @staticmethod
    def _load(points: PointsLike, name: str) -> np.ndarray:
        try:
            # LAS / LAZ and float64 arrays stay float64: the pipeline voxelises in the
            # pair's local frame, so map coordinates keep their millimetres
            arr = load_points_exact(points)
        except PointCloudFormatError as exc:
            raise RequestError(f"{name}: {exc}", status=400, code="invalid_file", field=name) from None
        except ValueError as exc:
            raise RequestError(f"{name}: {exc}", status=422, code="invalid_points", field=name) from None
        return arr

    def __repr__(self) -> str:
        return f"LocalRegistrar({str(self.models_dir)!r}, loaded={sorted(self._engines)})"
