"""Service settings, read from the environment (prefix ``EQUIGSPR_``) by pydantic-settings.

Every field carries a description: ``settings_table()`` renders them as the Markdown
table of ``docs/settings.md`` (``python -m service.settings`` prints it, and a test checks
that the document matches the fields).

List values (``EQUIGSPR_PROVIDERS``) accept a JSON list or a comma-separated string;
provider short names (``cuda``, ``cpu``, ``tensorrt``...) are expanded to onnxruntime's
names. Booleans accept 1/0, true/false, yes/no.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from model.registration.config import RegistrationConfig
from model.registration.solvers import DEFAULT_SOLVERS, SOLVER_NAMES

__all__ = ["Settings", "get_default_settings", "settings_table", "PROVIDER_ALIASES", "MODELS_DIR"]

MODELS_DIR = Path(__file__).resolve().parent / "models"
CUDA = "CUDAExecutionProvider"
CPU = "CPUExecutionProvider"

#: short, case-insensitive names an operator may write instead of onnxruntime's
PROVIDER_ALIASES: dict[str, str] = {
    "cpu": CPU,
    "cuda": CUDA,
    "tensorrt": "TensorrtExecutionProvider",
    "trt": "TensorrtExecutionProvider",
    "rocm": "ROCMExecutionProvider",
    "migraphx": "MIGraphXExecutionProvider",
    "openvino": "OpenVINOExecutionProvider",
    "dml": "DmlExecutionProvider",
    "coreml": "CoreMLExecutionProvider",
}


#: settings that were renamed: an old name in the environment is an error, not silently ignored
RENAMED = {"EQUIGSPR_MIN_FITNESS": "EQUIGSPR_REGISTRATION__ACCEPTANCE__MIN_FITNESS"}


def _solver_defaults() -> str:
    return ", ".join(f"`{s}` for {p}" for p, s in DEFAULT_SOLVERS.items())


def _default_cpu_threads() -> int:
    return max(2, os.cpu_count() or 2)


class Settings(BaseSettings):
    """Settings of the HTTP registration service (``equigspr serve``)."""

    model_config = SettingsConfigDict(
        env_prefix="EQUIGSPR_", env_nested_delimiter="__", extra="ignore", validate_default=True
    )

    # -- network -------------------------------------------------------------------
    host: str = Field(
        "127.0.0.1", description="Address `equigspr serve` binds (`--host` overrides; use 0.0.0.0 in a container)."
    )
    port: int = Field(8000, ge=0, le=65535, description="TCP port `equigspr serve` listens on (`--port` overrides).")

    # -- models and onnxruntime ----------------------------------------------------
    indoor_model: Path = Field(
        MODELS_DIR / "indoor.onnx", description="ONNX model served for `profile=indoor` (default: the shipped model)."
    )
    outdoor_model: Path = Field(
        MODELS_DIR / "outdoor.onnx", description="ONNX model served for `profile=outdoor` (default: the shipped model)."
    )
    providers: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: [CUDA, CPU],
        description="onnxruntime execution providers in order of preference (JSON list or comma-separated; "
        "short names cuda, cpu, tensorrt... allowed). Unavailable ones are skipped and CPU is always the last "
        "resort; the providers each session really got are logged and shown by `/v1/models`.",
    )
    require_cuda: bool = Field(
        False,
        description="Strict mode: refuse to start unless every model session really runs on "
        "CUDAExecutionProvider (instead of falling back to CPU).",
    )
    intra_op_threads: int = Field(
        0,
        ge=0,
        description="onnxruntime intra-op threads per session (0: onnxruntime's default, one per physical core).",
    )
    intra_op_spinning: bool = Field(
        False,
        description="Let onnxruntime's intra-op threads spin-wait between runs (its default). Off here: "
        "the CPU stages run next to the session and need those cycles (`docs/decisions.md`, Runtime).",
    )
    blas_threads: int = Field(
        1,
        ge=0,
        description="Threads numpy's BLAS may use inside one CPU stage (0: the library's default, one per "
        "core). 1: requests already run in parallel worker threads next to onnxruntime, and small matrix "
        "products with more BLAS threads contend with them (`docs/decisions.md`, Runtime).",
    )
    malloc_keep_freed: bool = Field(
        True,
        description="Keep freed memory in the process (glibc mallopt: arrays under 32 MiB from the heap, "
        "up to 1 GiB of free heap kept) instead of returning it to the OS after every request, so the next request "
        "does not page-fault its arrays again; RSS then stays near its peak (`docs/decisions.md`, Runtime). "
        "No effect without glibc.",
    )
    cpu_threads: int = Field(
        default_factory=_default_cpu_threads,
        ge=1,
        description="Worker threads for the CPU stages (decode, preprocess, solve, refine) that run off the event "
        "loop; numpy and scipy release the GIL there. Default: the number of CPUs (at least 2).",
    )

    # -- micro-batching ------------------------------------------------------------
    batch_max_size: int = Field(
        8, ge=1, le=256, description="Most pairs of one profile run in one onnxruntime session call (micro-batch)."
    )
    batch_max_wait_ms: float = Field(
        20.0,
        ge=0.0,
        le=1000.0,
        description="Longest a pair waits for others to join its micro-batch, in ms, counted "
        "from its arrival. It waits only while other requests of its profile are still being preprocessed (they "
        "announce themselves), so a lone request never waits; pairs queued while the session was busy go at once.",
    )

    # -- limits --------------------------------------------------------------------
    max_body_bytes: int = Field(
        64 * 1024 * 1024,
        ge=1024,
        description="Largest request body in bytes (Content-Length and streamed bytes); larger -> 413.",
    )
    max_points: int = Field(2_000_000, ge=1, description="Most points per cloud (before voxelisation); more -> 422.")
    max_batch_pairs: int = Field(16, ge=1, description="Most pairs in one `POST /register/batch`; more -> 422.")
    max_in_flight: int = Field(
        32,
        ge=1,
        description="Most registration requests (single or batch) registering at once. A request takes its "
        "slot once its body is in and waits for one in arrival order; when as many again are already waiting, a new "
        "request gets 503 with Retry-After before its body is read. Health, readiness and metrics are not counted "
        "and never refused.",
    )
    max_abs_coordinate: float = Field(
        1.0e6,
        gt=0,
        description="Largest accepted |x|, |y|, |z| in metres (float32 keeps about 6 cm of resolution "
        "at 1e6 m); re-centre map coordinates before sending. Larger -> 422.",
    )
    retry_after_s: int = Field(
        1, ge=0, description="Seconds sent in Retry-After with a 503 (overloaded or warming up)."
    )
    request_timeout_s: float = Field(
        60.0,
        gt=0,
        description="Deadline of a registration request once its body is in: waiting for a slot, decoding "
        "and the pipeline; past it the work stops at the next stage and the request gets 504 `deadline_exceeded` "
        "(a batch: each unfinished pair).",
    )

    # -- memory --------------------------------------------------------------------
    memory_limit_bytes: int | None = Field(
        None,
        gt=0,
        description="Memory the process may use in bytes. Unset: the container's limit (cgroup "
        "`memory.max`), else the machine's memory. Only used to derive `memory_budget_bytes`.",
    )
    memory_budget_bytes: int | None = Field(
        None,
        gt=0,
        description="Bytes that registration requests in flight may hold in all (bodies, decoded clouds, "
        "the pipeline's arrays; `service/budget.py` prices each request). A request that does not fit is refused "
        "with 503 before its body is read, or once its point counts are known. Unset: derived from "
        "`memory_limit_bytes` (`docs/deploy.md`).",
    )

    # -- connections ---------------------------------------------------------------
    max_connections: int = Field(
        1024,
        ge=1,
        description="Most open client connections; a request on a connection past it gets 503 and the "
        "connection is closed.",
    )
    header_timeout_s: float = Field(
        10.0,
        gt=0,
        description="Longest a client may take to send a request's headers, counted from the connection "
        "or from the request's first byte; then 408 and the connection is closed.",
    )
    max_header_bytes: int = Field(
        65536,
        ge=1024,
        description="Largest request line and headers in bytes; larger -> 431 and the connection is closed.",
    )
    body_timeout_s: float = Field(
        60.0,
        gt=0,
        description="Longest a request body may take to arrive; then 408 and the connection is closed. "
        "The body is read before the request takes a registration slot, so a slow client holds no slot.",
    )
    body_min_rate_bytes_s: int = Field(
        65536,
        ge=0,
        description="Slowest average rate a request body may arrive at, in bytes per second, after a "
        "2 s start; slower -> 408 and the connection is closed. 0 disables the check.",
    )
    shutdown_grace_s: float = Field(
        10.0,
        ge=0,
        description="On SIGTERM, how long requests in flight may finish; those still running then "
        "get 503 `shutting_down`.",
    )

    # -- security ------------------------------------------------------------------
    api_key: SecretStr | None = Field(
        None,
        description="When set, the registration and model routes need `Authorization: Bearer <key>` (401 "
        "otherwise); /healthz, /readyz, /metrics, /docs and /openapi.json stay open for probes and scrapers.",
    )

    # -- logging -------------------------------------------------------------------
    log_format: Literal["json", "text"] = Field(
        "json", description="Log line format: one JSON object per line, or plain text."
    )
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"] = Field(
        "INFO", description="Log level of the service's loggers."
    )

    # -- registration defaults -----------------------------------------------------
    default_profile: Literal["indoor", "outdoor"] | None = Field(
        None,
        description="Profile used when a request names none (e.g. `curl -F source=@a.ply -F target=@b.ply`). "
        "Unset: inferred from the clouds (extent, point pattern: `docs/decisions.md`).",
    )
    default_solver: Literal[SOLVER_NAMES] | None = Field(  # type: ignore[valid-type]
        None,
        description="Solver used when a request names none, for every profile. Unset: each profile's "
        f"measured default (`model.registration.solvers.DEFAULT_SOLVERS`: {_solver_defaults()}; "
        "`docs/decisions.md`).",
    )
    refine_default: bool = Field(
        True, description="Whether ICP refinement runs when a request does not say (`refine` omitted)."
    )
    warmup: bool = Field(
        True, description="Run one dummy batch per model after loading; /readyz answers 503 until it is done."
    )

    # -- the pipeline's tunables (EQUIGSPR_REGISTRATION__<SECTION>__<FIELD>) ----------
    registration: RegistrationConfig = Field(
        default_factory=RegistrationConfig,
        description="The registration pipeline's tunables, by section "
        "(`model.registration.config`; the reasons for each value: `docs/decisions.md`).",
    )

    @field_validator("log_level", mode="before")
    @classmethod
    def _upper_level(cls, v: Any) -> Any:
        return v.upper() if isinstance(v, str) else v

    @field_validator("log_format", mode="before")
    @classmethod
    def _lower_format(cls, v: Any) -> Any:
        return v.lower() if isinstance(v, str) else v

    @field_validator("providers", mode="before")
    @classmethod
    def _parse_providers(cls, v: Any) -> Any:
        if isinstance(v, str):
            s = v.strip()
            v = json.loads(s) if s.startswith("[") else [p for p in (x.strip() for x in s.split(",")) if p]
        if isinstance(v, (list, tuple)):
            return [PROVIDER_ALIASES.get(str(p).strip().lower(), str(p).strip()) for p in v]
        return v

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_key_is_none(cls, v: Any) -> Any:
        # EQUIGSPR_API_KEY= (empty) means "no key", not "the empty key"
        return None if isinstance(v, str) and not v.strip() else v

    @model_validator(mode="after")
    def _cuda_first_when_required(self) -> "Settings":
        if not self.providers:
            self.providers = [CPU]
        if self.require_cuda and CUDA not in self.providers:
            self.providers = [CUDA, *self.providers]
        return self

    @model_validator(mode="before")
    @classmethod
    def _refuse_renamed(cls, data: Any) -> Any:
        old = sorted(name for name in RENAMED if name in os.environ)
        if old:
            raise ValueError("; ".join(f"{name} was renamed {RENAMED[name]}" for name in old))
        return data

    def model_paths(self) -> dict[str, Path]:
        return {"indoor": self.indoor_model, "outdoor": self.outdoor_model}

    def memory_budget(self) -> int:
        """``memory_budget_bytes``, else the budget derived from the memory limit (``service.budget``)."""
        from .budget import container_memory_limit, derive_budget, physical_memory

        if self.memory_budget_bytes is not None:
            return self.memory_budget_bytes
        limit = self.memory_limit_bytes or container_memory_limit() or physical_memory() or 2**31
        return derive_budget(limit)


def get_default_settings() -> Settings:
    """Settings from the environment (a fresh read each call)."""
    return Settings()


def _default_text(name: str, field) -> str:
    if name == "cpu_threads":
        return "number of CPUs (>= 2)"
    if name in ("indoor_model", "outdoor_model"):
        return f"`service/models/{name.split('_')[0]}.onnx`"
    value = field.get_default(call_default_factory=True)
    if value is None:
        return "unset"
    if isinstance(value, bool):
        return "`true`" if value else "`false`"
    if isinstance(value, list):
        return "`" + ",".join(value) + "`"
    return f"`{value}`"


def _rows(model: type[BaseModel], prefix: str) -> list[str]:
    """One table row per field; a section (a nested model) gives its fields' rows."""
    rows = []
    for name, field in model.model_fields.items():
        env = f"{prefix}{name.upper()}"
        kind = field.annotation
        if isinstance(kind, type) and issubclass(kind, BaseModel):
            rows += _rows(kind, f"{env}__")
            continue
        desc = (field.description or "").replace("|", "\\|")
        rows.append(f"| `{env}` | {_default_text(name, field)} | {desc} |")
    return rows


def settings_table() -> str:
    """The Markdown table of every setting: variable, default, description (the
    sections of ``registration`` one row per field)."""
    lines = ["| variable | default | description |", "|---|---|---|", *_rows(Settings, "EQUIGSPR_")]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(settings_table(), end="")
