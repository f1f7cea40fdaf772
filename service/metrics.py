"""Prometheus metrics, one registry per app (so several apps in one process, as in the
tests, do not collide). ``route`` labels are route templates, never raw paths, so an
unknown path cannot blow up the label space ("unmatched")."""

from __future__ import annotations

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    PlatformCollector,
    ProcessCollector,
    generate_latest,
)
from prometheus_client.exposition import CONTENT_TYPE_LATEST

__all__ = ["Metrics", "CONTENT_TYPE_LATEST", "STAGES"]

STAGES = ("decode", "preprocess", "inference", "solve", "refine", "total")
_LATENCY = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        ProcessCollector(registry=r)  # process_resident_memory_bytes, cpu seconds, open fds
        PlatformCollector(registry=r)
        self.requests = Counter(
            "equigspr_http_requests",
            "HTTP requests by route, method and status",
            ["route", "method", "status"],
            registry=r,
        )
        self.errors = Counter(
            "equigspr_http_errors",
            "HTTP error answers (status >= 400) by route, status and error code",
            ["route", "status", "code"],
            registry=r,
        )
        self.latency = Histogram(
            "equigspr_http_request_duration_seconds",
            "HTTP request latency by route",
            ["route"],
            buckets=_LATENCY,
            registry=r,
        )
        self.in_flight = Gauge("equigspr_http_requests_in_flight", "HTTP requests being served now", registry=r)
        self.stage = Histogram(
            "equigspr_stage_duration_seconds",
            "Registration stage latency per pair",
            ["stage", "profile"],
            buckets=_LATENCY,
            registry=r,
        )
        self.batch_size = Histogram(
            "equigspr_microbatch_size",
            "Pairs per onnxruntime session run",
            ["profile"],
            buckets=(1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 128, 256),
            registry=r,
        )
        self.batch_run = Histogram(
            "equigspr_microbatch_run_seconds",
            "onnxruntime session run time per micro-batch",
            ["profile"],
            buckets=_LATENCY,
            registry=r,
        )
        self.pairs = Counter(
            "equigspr_pairs",
            "Registered pairs by profile, solver and outcome",
            ["profile", "solver", "outcome"],
            registry=r,
        )
        self.rejected = Counter(
            "equigspr_rejected",
            "Requests refused before any work (overloaded, over_capacity, not ready)",
            ["reason"],
            registry=r,
        )
        self.ready = Gauge("equigspr_ready", "1 when the models are loaded and warmed", registry=r)
        # admission (service/admission.py, service/budget.py): read when scraped
        self.memory_budget = Gauge(
            "equigspr_memory_budget_bytes", "Bytes requests in flight may hold in all", registry=r
        )
        self.memory_reserved = Gauge(
            "equigspr_memory_reserved_bytes", "Bytes reserved by requests in flight now", registry=r
        )
        self.slots_busy = Gauge("equigspr_registration_slots_busy", "Registration slots held now", registry=r)
        self.slots_waiting = Gauge(
            "equigspr_registration_slots_waiting", "Requests waiting for a registration slot", registry=r
        )
        self.model = Gauge(
            "equigspr_model_info",
            "Loaded models (value 1)",
            ["profile", "name", "version", "execution_provider"],
            registry=r,
        )

    def watch_admission(self, budget, slots) -> None:
        """Report a ``MemoryBudget`` and ``RegistrationSlots`` through the gauges above."""
        self.memory_budget.set(budget.capacity)
        self.memory_reserved.set_function(lambda: budget.used)
        self.slots_busy.set_function(lambda: slots.busy)
        self.slots_waiting.set_function(lambda: slots.waiting)

    def observe_stages(self, profile: str, timings_ms: dict[str, float]) -> None:
        for stage in STAGES:
            if stage in timings_ms:
                self.stage.labels(stage, profile).observe(timings_ms[stage] / 1e3)

    def render(self) -> bytes:
        return generate_latest(self.registry)
