"""The service's registration pipeline, in-process (no HTTP, no torch).

``LocalRegistrar`` opens the shipped ONNX models (``service/models/<profile>.onnx``)
with ``OnnxEngine`` and runs ``model.geometry.registration.register`` on them: the
same preprocessing, network, solver and refinement as the service, so for the same
model and the same float32 input it gives the same transform. It has the ``Client``
methods (``register``, ``register_batch``, ``health``, ``models``) and returns the same
``RegistrationResponse``, so code written against one runs with the other; the
command-line tools use it when no ``--url`` is given.

Input errors come out as the client's ``RequestError`` (code ``too_few_points``,
``invalid_points``, ``bad_file``), as the service would answer them with a 4xx.
"""

from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from model.geometry.pointio import PointCloudFormatError
from model.geometry.preprocess import TooFewPointsError
from model.geometry.profiles import PROFILES
from model.geometry.registration import MIN_FITNESS, SOLVERS, AmbiguousPoseError, default_solver, register
from model.geometry.threads import limit_blas_threads

from .client import PointsLike, RegistrationResponse, load_points
from .client_errors import EquiGSPRError, RequestError

__all__ = ["LocalRegistrar", "DEFAULT_MODELS_DIR"]

DEFAULT_MODELS_DIR = Path(__file__).resolve().parent / "models"


class LocalRegistrar:
    """Registration in this process on the ONNX model of each profile.

    ``models_dir`` holds ``indoor.onnx`` and ``outdoor.onnx``; a profile's model is
    opened on first use (so an indoor-only run never loads the outdoor model).
    ``providers`` / ``threads`` go to ``OnnxEngine`` (default: CUDA when it works, else
    CPU; onnxruntime's own thread count). ``blas_threads`` limits numpy's BLAS threads in
    this process (as the service does, see ``model.geometry.threads``; ``None``: leave it).
    ``min_fitness``: below it no pose is returned (``RequestError`` registration_failed),
    as the service's ``EQUIGSPR_MIN_FITNESS``.
    """

    def __init__(
        self,
        models_dir: str | Path = DEFAULT_MODELS_DIR,
        *,
        providers: list[str] | None = None,
        threads: int | None = None,
        blas_threads: int | None = 1,
        min_fitness: float = MIN_FITNESS,
    ) -> None:
        self.models_dir = Path(models_dir)
        self.providers = providers
        self.threads = threads
        self.min_fitness = min_fitness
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
        """The ``OnnxEngine`` of ``profile`` (opened on first use)."""
        if profile not in PROFILES:
            raise RequestError(f"unknown profile {profile!r}; expected one of {sorted(PROFILES)}",
                               code="invalid_profile", field="profile")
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
                self._engines[profile] = OnnxEngine(self.models_dir / f"{profile}.onnx",
                                                    providers=providers, threads=self.threads)
            return self._engines[profile]

    def register(
        self,
        source: PointsLike,
        target: PointsLike,
        profile: str = "indoor",
        refine: bool = True,
        solver: str | None = None,
        source_origin: Sequence[float] | np.ndarray | None = None,
        target_origin: Sequence[float] | np.ndarray | None = None,
    ) -> RegistrationResponse:
        """See ``service.client.Client.register``."""
        solver = solver or default_solver(profile)
        if solver not in SOLVERS:
            raise RequestError(f"unknown solver {solver!r}; expected one of {list(SOLVERS)}",
                               code="invalid_solver", field="solver")
        t0 = time.perf_counter()
        src = self._load(source, "source")
        tgt = self._load(target, "target")
        decode_ms = (time.perf_counter() - t0) * 1e3
        engine = self.engine(profile)
        try:
            res = register(
                src, tgt, engine, profile=profile, solver=solver, refine_pose=refine,
                source_origin=None if source_origin is None else np.asarray(source_origin, np.float64),
                target_origin=None if target_origin is None else np.asarray(target_origin, np.float64),
            )
        except TooFewPointsError as exc:
            raise RequestError(str(exc), code="too_few_points") from None
        except AmbiguousPoseError as exc:  # as the service: no pose rather than a wrong one
            raise RequestError(str(exc), code="registration_failed") from None
        if res.fitness < self.min_fitness:  # as the service: no pose rather than a wrong one
            raise RequestError(
                f"no reliable pose: only {100 * res.fitness:.1f} % of the source lies within tau of the target "
                f"after the best alignment found (min_fitness {self.min_fitness:g}); the scans may not overlap",
                code="registration_failed")
        timings = {"decode": decode_ms, **res.timings_ms}
        timings["total"] = decode_ms + res.timings_ms.get("total", 0.0)
        info = engine.info
        return RegistrationResponse(
            T_target_source=res.T_target_source, rotation_wxyz=res.rotation_wxyz, translation=res.translation,
            fitness=float(res.fitness), inlier_rmse=float(res.inlier_rmse), solver=res.solver,
            refined=bool(res.refined),
            model={"name": info.name, "version": info.version, "execution_provider": info.provider,
                   "profile": info.profile},
            timings_ms=timings, request_id=uuid.uuid4().hex, profile=res.profile,
            extra={"n_correspondences": res.n_correspondences, "inlier_ratio": res.inlier_ratio},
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
                kw = dict(profile=item.get("profile", profile), refine=item.get("refine", refine),
                          solver=item.get("solver", solver), source_origin=item.get("source_origin"),
                          target_origin=item.get("target_origin"))
                src, tgt = item["source"], item["target"]
            else:
                (src, tgt), kw = item, dict(profile=profile, refine=refine, solver=solver)
            try:
                out.append(self.register(src, tgt, **kw))
            except RequestError as exc:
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
            arr = load_points(points)
        except PointCloudFormatError as exc:
            raise RequestError(str(exc), code="bad_file", field=name) from None
        except ValueError as exc:
            raise RequestError(str(exc), code="invalid_points", field=name) from None
        return arr

    def __repr__(self) -> str:
        return f"LocalRegistrar({str(self.models_dir)!r}, loaded={sorted(self._engines)})"
