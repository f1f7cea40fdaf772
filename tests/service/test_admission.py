"""Registration slots (first come first served, cancellable, bounded wait), admission by
declared size before the body is read, and the body reader's deadline, rate, price and
client-gone handling, on fake ASGI messages."""

from __future__ import annotations

import asyncio

import pytest
from starlette.requests import Request

from service import body_reader
from service.admission import RegistrationSlots, admit
from service.body_reader import ClientClosed, read_body
from service.budget import MemoryBudget, admission_cost
from service.errors import ApiError
from service.metrics import Metrics

from .fakes import make_settings

pytestmark = pytest.mark.anyio


async def test_slots_are_handed_out_in_arrival_order() -> None:
    slots = RegistrationSlots(1)
    order: list[int] = []
    release = asyncio.Event()

    async def user(i: int) -> None:
        async with slots.hold():
            order.append(i)
            await release.wait()

    first = asyncio.create_task(user(0))
    await asyncio.sleep(0)
    rest = [asyncio.create_task(user(i)) for i in range(1, 4)]
    await asyncio.sleep(0.01)
    assert (slots.busy, slots.waiting, order) == (1, 3, [0])
    assert slots.queue_full()
    release.set()
    await asyncio.gather(first, *rest)
    assert order == [0, 1, 2, 3] and (slots.busy, slots.waiting) == (0, 0)


async def test_a_cancelled_waiter_leaves_the_queue_and_loses_no_slot() -> None:
    slots = RegistrationSlots(1)
    gate = asyncio.Event()

    async def hold() -> None:
        async with slots.hold():
            await gate.wait()

    holder = asyncio.create_task(hold())
    await asyncio.sleep(0)
    waiter = asyncio.create_task(hold())
    await asyncio.sleep(0.01)
    assert slots.waiting == 1
    waiter.cancel()
    await asyncio.gather(waiter, return_exceptions=True)
    assert slots.waiting == 0
    gate.set()
    await holder
    assert slots.busy == 0
    async with slots.hold():  # the slot is free again
        assert slots.busy == 1


async def test_a_wait_past_its_deadline_is_504() -> None:
    slots = RegistrationSlots(1)
    async with slots.hold():
        with pytest.raises(ApiError) as info:
            async with slots.hold(wait_s=0.05, timeout_s=7):
                pass
    assert (info.value.status, info.value.code) == (504, "deadline_exceeded") and "7 s" in info.value.message
    assert (slots.busy, slots.waiting) == (0, 0)


def _request(headers: dict[str, str], messages: list[dict] | None = None, delays: list[float] | None = None) -> Request:
    queue = list(messages or [])
    waits = list(delays or [0.0] * len(queue))

    async def receive() -> dict:
        if not queue:
            await asyncio.sleep(3600)
        await asyncio.sleep(waits.pop(0))
        return queue.pop(0)

    scope = {
        "type": "http",
        "method": "POST",
        "path": "/register",
        "headers": [(k.lower().encode(), v.encode()) for k, v in headers.items()],
    }
    return Request(scope, receive)


async def test_admission_before_the_body() -> None:
    metrics = Metrics()
    budget = MemoryBudget(20_000)
    slots = RegistrationSlots(1)
    res = admit(_request({"content-length": "1000"}), budget, slots, metrics, 2)
    assert res.nbytes == admission_cost(1000) == 4000 + 62 * 80 and budget.used == res.nbytes
    with pytest.raises(ApiError) as info:
        admit(_request({"content-length": "2000"}), budget, slots, metrics, 2)  # 18000 more: over
    assert (info.value.status, info.value.code, info.value.headers) == (503, "over_capacity", {"Retry-After": "2"})
    res.release()
    # a full queue: every slot busy and as many waiting
    slots.busy = 1
    slots._waiters.append(asyncio.get_running_loop().create_future())
    with pytest.raises(ApiError) as info:
        admit(_request({"content-length": "10"}), budget, slots, metrics, 2)
    assert info.value.code == "overloaded"
    assert budget.used == 0
    assert 'equigspr_rejected_total{reason="over_capacity"} 1.0' in metrics.render().decode()


def _body(chunks: list[bytes]) -> list[dict]:
    return [{"type": "http.request", "body": c, "more_body": i < len(chunks) - 1} for i, c in enumerate(chunks)]


async def test_a_body_that_trickles_is_cut_by_the_minimum_rate(monkeypatch) -> None:
    monkeypatch.setattr(body_reader, "GRACE_S", 0.1)
    settings = make_settings(body_min_rate_bytes_s=1000, body_timeout_s=30)
    chunks = [b"x"] * 50
    req = _request({"content-length": "50"}, _body(chunks), [0.05] * 50)  # 20 bytes/s
    budget = MemoryBudget(10**6)
    t0 = asyncio.get_running_loop().time()
    with pytest.raises(ApiError) as info:
        await read_body(req, settings, budget.try_reserve(0))
    elapsed = asyncio.get_running_loop().time() - t0
    assert (info.value.status, info.value.code) == (408, "body_timeout")
    assert "too slowly" in info.value.message and info.value.headers == {"Connection": "close"}
    assert elapsed < 1.0


async def test_a_body_past_its_deadline_is_408() -> None:
    settings = make_settings(body_min_rate_bytes_s=0, body_timeout_s=0.2)
    req = _request({"content-length": "10"}, _body([b"12345", b"67890"]), [0.0, 5.0])
    with pytest.raises(ApiError) as info:
        await read_body(req, settings, MemoryBudget(100).try_reserve(0))
    assert info.value.status == 408 and "did not arrive within 0.2 s (5 bytes came)" in info.value.message


async def test_a_normal_body_and_a_client_that_leaves() -> None:
    settings = make_settings()
    budget = MemoryBudget(10**6)
    req = _request({"content-length": "10"}, _body([b"12345", b"67890"]))
    assert await read_body(req, settings, budget.try_reserve(40)) == b"1234567890"
    gone = _request({"content-length": "10"}, [*_body([b"12345", b"6"])[:1], {"type": "http.disconnect"}])
    with pytest.raises(ClientClosed, match="after 5 bytes"):
        await read_body(gone, settings, budget.try_reserve(0))


async def test_a_chunked_body_is_priced_as_it_arrives() -> None:
    settings = make_settings()
    budget = MemoryBudget(100)
    res = budget.try_reserve(0)
    req = _request({}, _body([b"x" * 10, b"x" * 10, b"x" * 10]))  # no Content-Length
    with pytest.raises(ApiError) as info:
        await read_body(req, settings, res)
    assert (info.value.status, info.value.code) == (503, "over_capacity")
    assert res.nbytes == 80  # 20 bytes at 4 bytes a byte; the third chunk did not fit
    ok = _request({}, _body([b"x" * 10, b"y" * 5]))
    res.release()
    res = budget.try_reserve(0)
    assert await read_body(ok, settings, res) == b"x" * 10 + b"y" * 5 and res.nbytes == 60
