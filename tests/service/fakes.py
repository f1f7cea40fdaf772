"""Engines and helpers for the service tests (no torch, no trained model needed).

``OracleEngine`` knows, for every pair a test announced with ``expect``, the canonical
ground-truth pose: it recognises each pair of a (micro-)batch by the bytes of its
canonical points, which the shared preprocessing makes deterministic, and answers with
that pose (regression outputs) and with random Fourier features of the ground-truth
aligned coordinates (what a perfect descriptor gives; the idea of
tests/model/test_registration.py). So an answer that belongs to another request of
the same batch is caught, and accuracy tests do not depend on the shipped models.
Pairs it was not told about get a deterministic pseudo-random answer.
"""

from __future__ import annotations

import contextlib
import hashlib
import threading
import time
from typing import AsyncIterator, Mapping

import httpx
import numpy as np

from model.engine.contract import EngineOutput
from model.geometry.preprocess import N_POINTS, PreparedPair, prepare_cloud
from model.geometry.profiles import PROFILES
from model.geometry.transforms import make_transform, matrix_to_quaternion, random_rotation
from model.registration import AcceptanceConfig, RegistrationConfig
from model.registration.config import VerificationConfig
from model.registration.frames import local_frame
from service.app import create_app
from service.registrar import fake_model_info
from service.settings import Settings


def pair_key(src: np.ndarray, tgt: np.ndarray) -> bytes:
    return hashlib.blake2b(
        np.ascontiguousarray(src, np.float32).tobytes() + np.ascontiguousarray(tgt, np.float32).tobytes(),
        digest_size=16,
    ).digest()


class OracleEngine:
    def __init__(self, profile: str, delay_s: float = 0.0, seed: int = 0):
        self.profile = profile
        self.prof = PROFILES[profile]
        self.info = fake_model_info(profile, "oracle", ("OracleProvider",))
        self.W = np.random.default_rng(seed).normal(size=(3, 32)) / (4 * self.prof.voxel_size)
        self.truth: dict[bytes, np.ndarray] = {}
        self.calls: list[int] = []  # batch size of every call (warm-up included)
        self.delay_s = delay_s
        self._lock = threading.Lock()

    def expect(
        self,
        source: np.ndarray,
        target: np.ndarray,
        T_target_source: np.ndarray,
        source_origin=None,
        target_origin=None,
    ) -> None:
        """Announce a pair (float32 clouds as the server will decode them) and its truth."""
        s, t = prepared_as_served(source, target, self.prof, source_origin, target_origin)
        T_can = PreparedPair(s, t, self.prof).to_canonical(T_target_source)
        with self._lock:
            self.truth[pair_key(s.points, t.points)] = T_can

    def features(self, p: np.ndarray) -> np.ndarray:
        z = p.astype(np.float64) @ self.W
        return np.concatenate([np.sin(z), np.cos(z)], axis=-1).astype(np.float32)

    def __call__(self, src: np.ndarray, tgt: np.ndarray) -> EngineOutput:
        with self._lock:
            self.calls.append(len(src))
        if self.delay_s:
            time.sleep(self.delay_s)
        qs, ts, fs, ft = [], [], [], []
        for a, b in zip(src, tgt):
            key = pair_key(a, b)
            T = self.truth.get(key)
            if T is None:  # unknown pair: deterministic junk
                rng = np.random.default_rng(int.from_bytes(key[:8], "little"))
                T = make_transform(random_rotation(rng), rng.normal(size=3))
            moved = a.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
            qs.append(matrix_to_quaternion(T[:3, :3]))
            ts.append(T[:3, 3])
            fs.append(self.features(moved))
            ft.append(self.features(b))
        return EngineOutput(np.asarray(qs, np.float32), np.asarray(ts, np.float32), np.stack(fs), np.stack(ft))


class GateEngine(OracleEngine):
    """An oracle that blocks every call until ``release()`` (holds requests in flight)."""

    def __init__(self, profile: str = "indoor", block_warmup: bool = False):
        super().__init__(profile)
        self.gate = threading.Event()
        self.entered = threading.Event()
        if not block_warmup:
            self._warm = True

    def release(self) -> None:
        self.gate.set()

    def __call__(self, src: np.ndarray, tgt: np.ndarray) -> EngineOutput:
        if getattr(self, "_warm", False):  # let the warm-up through
            self._warm = False
            return super().__call__(src, tgt)
        self.entered.set()
        if not self.gate.wait(30):
            raise RuntimeError("gate never released")
        return super().__call__(src, tgt)


def prepared_as_served(source, target, prof, source_origin=None, target_origin=None):
    """Both clouds as the server prepares them: float32, in the pair's local frame."""
    source, target = np.asarray(source, np.float32), np.asarray(target, np.float32)
    f = local_frame(source, target)
    return (
        prepare_cloud(source, prof, N_POINTS, source_origin, frame_origin=f.source_origin),
        prepare_cloud(target, prof, N_POINTS, target_origin, frame_origin=f.target_origin),
    )


class PoisonEngine(OracleEngine):
    """Raises for any batch that holds a poisoned pair: checks that the micro-batcher
    isolates the failure to that pair's request."""

    def __init__(self, profile: str = "indoor"):
        super().__init__(profile)
        self.poison: set[bytes] = set()

    def poison_pair(self, source: np.ndarray, target: np.ndarray) -> None:
        s, t = prepared_as_served(source, target, self.prof)
        self.poison.add(pair_key(s.points, t.points))

    def __call__(self, src: np.ndarray, tgt: np.ndarray) -> EngineOutput:
        if any(pair_key(a, b) in self.poison for a, b in zip(src, tgt)):
            with self._lock:
                self.calls.append(len(src))
            raise RuntimeError("poisoned pair in this batch")
        return super().__call__(src, tgt)


def oracle_engines(delay_s: float = 0.0) -> dict[str, OracleEngine]:
    return {"indoor": OracleEngine("indoor", delay_s, seed=1), "outdoor": OracleEngine("outdoor", delay_s, seed=2)}


#: the pipeline without its fitness floor and with a verification that only reports (for
#: scenes that do not overlap on purpose: every pose is returned)
NO_FITNESS_FLOOR = RegistrationConfig(
    acceptance=AcceptanceConfig(min_fitness=0.0), verification=VerificationConfig(refuse=False)
)


def make_settings(**kw) -> Settings:
    base = dict(cpu_threads=2, batch_max_size=8, batch_max_wait_ms=5.0, log_format="json", log_level="WARNING")
    base.update(kw)
    return Settings(**base)


@contextlib.asynccontextmanager
async def running_app(
    settings: Settings | None = None,
    engines: Mapping | None | str = "oracle",
    wait_ready: bool = True,
    headers: dict | None = None,
) -> AsyncIterator[tuple[httpx.AsyncClient, object]]:
    """The app with its lifespan running, and an httpx client on its ASGI transport.
    ``engines``: "oracle" (default: fresh oracle engines), None (the ONNX models of the
    settings), or a {profile: engine} mapping."""
    app = create_app(settings or make_settings(), oracle_engines() if engines == "oracle" else engines)  # type: ignore[arg-type]
    async with app.router.lifespan_context(app):
        if wait_ready:
            await app.state.registrar.wait_ready(30)
        transport = httpx.ASGITransport(app=app, raise_app_exceptions=False)
        async with httpx.AsyncClient(
            transport=transport, base_url="http://testserver", headers=headers, timeout=60
        ) as client:
            yield client, app


# ------------------------------------------------------------------------------------
# synthetic scenes
# ------------------------------------------------------------------------------------


def box_scene(rng: np.random.Generator, n: int = 6000, size: float = 4.0, boxes: int = 6) -> np.ndarray:
    """Points on a floor, two walls and a few boxes: enough structure for ICP."""
    parts = []
    m = n // 4
    parts.append(np.c_[rng.uniform(0, size, (m, 2)), np.zeros(m)])  # floor
    parts.append(np.c_[rng.uniform(0, size, m), np.zeros(m), rng.uniform(0, size / 2, m)])  # wall y=0
    parts.append(np.c_[np.zeros(m), rng.uniform(0, size, m), rng.uniform(0, size / 2, m)])  # wall x=0
    rest = n - 3 * m
    for b in range(boxes):
        k = rest // boxes
        lo = rng.uniform(0.3, size - 1.0, 3) * [1, 1, 0]
        dim = rng.uniform(0.2, 0.8, 3)
        p = rng.uniform(0, 1, (k, 3))
        face = rng.integers(0, 3, k)
        p[np.arange(k), face] = rng.integers(0, 2, k)  # snap one coordinate to a face
        parts.append(lo + p * dim)
    return np.concatenate(parts).astype(np.float32)


def random_motion(rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    return make_transform(random_rotation(rng), rng.normal(size=3) * scale)


def apply(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return (pts.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
