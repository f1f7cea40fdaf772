"""OverrunLimiter: a short stage does not wait for stages that overrun; the loans are
bounded and taken back."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from service.cpu_lanes import OverrunLimiter

pytestmark = pytest.mark.anyio


async def test_a_short_stage_runs_beside_an_overrunning_one() -> None:
    lanes = OverrunLimiter(1, overrun_s=0.2)
    release = threading.Event()
    long_stage = asyncio.create_task(lanes.run_sync(release.wait, 10))
    await asyncio.sleep(0.05)
    t0 = time.monotonic()
    assert await lanes.run_sync(lambda: "short") == "short"
    waited = time.monotonic() - t0
    assert 0.15 < waited < 1.5, waited  # not before the overrun, not after the long stage
    assert lanes.lent == 1
    release.set()
    assert await long_stage is True
    for _ in range(50):
        if lanes.lent == 0:
            break
        await asyncio.sleep(0.05)
    assert lanes.lent == 0 and lanes.limiter.total_tokens == 1


async def test_loans_are_bounded() -> None:
    lanes = OverrunLimiter(1, overrun_s=0.1, max_extra=1)
    release = threading.Event()
    running = []
    lock = threading.Lock()
    most = [0]

    def stage() -> None:
        with lock:
            running.append(1)
            most[0] = max(most[0], len(running))
        release.wait(10)
        with lock:
            running.pop()

    tasks = [asyncio.create_task(lanes.run_sync(stage)) for _ in range(4)]
    await asyncio.sleep(0.8)
    assert most[0] == 2 and lanes.lent == 1  # one token, one loan: never more at once
    release.set()
    await asyncio.gather(*tasks)


def test_solver_halves_run_inline_while_the_pool_is_busy() -> None:
    from concurrent.futures import ThreadPoolExecutor

    from service.cpu_lanes import inline_when_busy

    release = threading.Event()
    with ThreadPoolExecutor(2) as pool:
        submit = inline_when_busy(pool.submit, 2)
        held = [submit(release.wait, 10) for _ in range(2)]  # every pool thread taken
        me = threading.get_ident()
        t0 = time.monotonic()
        fut = submit(threading.get_ident)
        assert fut.result(1) == me and time.monotonic() - t0 < 0.5  # ran here, at once
        release.set()
        assert all(f.result(5) for f in held)
        assert submit(threading.get_ident).result(5) != me  # the pool is free again
        failing = submit(lambda: 1 / 0)
        with pytest.raises(ZeroDivisionError):
            failing.result(5)
        assert submit(threading.get_ident).result(5) != me  # a failure gave its thread back
