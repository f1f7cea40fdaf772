"""MicroBatcher: batching, failure isolation and waiting only for announced pairs."""

from __future__ import annotations

import asyncio
import concurrent.futures
import time

import numpy as np
import pytest

from model.engine.contract import EngineOutput
from service.batching import MicroBatcher


class RecordingEngine:
    """Returns each pair's first source coordinate as its translation; records batch sizes."""

    def __init__(self, fail_on: float | None = None):
        self.sizes: list[int] = []
        self.fail_on = fail_on

    def __call__(self, src: np.ndarray, tgt: np.ndarray) -> EngineOutput:
        self.sizes.append(len(src))
        if self.fail_on is not None and np.any(src[:, 0, 0] == self.fail_on):
            raise RuntimeError("poisoned pair")
        B, N = src.shape[:2]
        q = np.tile([1.0, 0, 0, 0], (B, 1)).astype(np.float32)
        return EngineOutput(q, src[:, 0, :].copy(), np.zeros((B, N, 4), np.float32), np.zeros((B, N, 4), np.float32))


def _pair(v: float) -> tuple[np.ndarray, np.ndarray]:
    return np.full((8, 3), v, np.float32), np.zeros((8, 3), np.float32)


def run(coro):
    return asyncio.run(coro)


@pytest.fixture
def executor():
    ex = concurrent.futures.ThreadPoolExecutor(1)
    yield ex
    ex.shutdown(wait=True)


def test_pairs_queued_together_run_in_one_batch_and_get_their_own_outputs(executor):
    engine = RecordingEngine()

    async def main():
        b = MicroBatcher(engine, executor, max_size=8, max_wait_ms=50)
        b.start()
        outs = await asyncio.gather(*(b.submit(*_pair(float(i))) for i in range(5)))
        await b.stop()
        return outs

    outs = run(main())
    assert engine.sizes == [5]
    for i, o in enumerate(outs):
        assert o.batch_size == 5
        np.testing.assert_array_equal(o.output.translation, [[i, i, i]])


def test_a_failing_pair_fails_alone(executor):
    engine = RecordingEngine(fail_on=2.0)

    async def main():
        b = MicroBatcher(engine, executor, max_size=8, max_wait_ms=50)
        b.start()
        res = await asyncio.gather(*(b.submit(*_pair(float(i))) for i in range(4)), return_exceptions=True)
        await b.stop()
        return res

    res = run(main())
    assert isinstance(res[2], RuntimeError)
    assert all(not isinstance(r, Exception) for k, r in enumerate(res) if k != 2)


def test_a_lone_pair_does_not_wait_when_nobody_is_announced(executor):
    engine = RecordingEngine()

    async def main():
        b = MicroBatcher(engine, executor, max_size=8, max_wait_ms=5000, wait_for_announced=True)
        b.start()
        t0 = time.perf_counter()
        out = await asyncio.wait_for(b.submit(*_pair(1.0)), 2.0)  # far below the 5 s wait
        dt = time.perf_counter() - t0
        await b.stop()
        return out, dt

    out, dt = run(main())
    assert out.batch_size == 1 and dt < 2.0


def test_the_batch_waits_for_an_announced_pair(executor):
    engine = RecordingEngine()

    async def main():
        b = MicroBatcher(engine, executor, max_size=8, max_wait_ms=5000, wait_for_announced=True)
        b.start()

        async def late():
            with b.incoming():  # "preprocessing" for 0.2 s
                await asyncio.sleep(0.2)
            return await b.submit(*_pair(2.0))

        with b.incoming():
            pass  # the first pair was announced and is ready at once
        t = asyncio.create_task(late())
        await asyncio.sleep(0)  # let the late pair announce itself
        first = await b.submit(*_pair(1.0))
        second = await t
        await b.stop()
        return first, second, b.announced

    first, second, announced = run(main())
    assert first.batch_size == second.batch_size == 2
    assert engine.sizes == [2] and announced == 0


def test_without_announcements_the_old_wait_applies(executor):
    """wait_for_announced=False: a lone pair waits max_wait_ms for company."""
    engine = RecordingEngine()

    async def main():
        b = MicroBatcher(engine, executor, max_size=8, max_wait_ms=300)
        b.start()
        t0 = time.perf_counter()
        out = await b.submit(*_pair(1.0))
        dt = time.perf_counter() - t0
        await b.stop()
        return out, dt

    out, dt = run(main())
    assert out.batch_size == 1 and dt >= 0.29
