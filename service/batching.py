"""Micro-batching of network calls across concurrent requests.

One ``MicroBatcher`` per profile. ``await batcher.submit(src, tgt)`` queues one pair of
preprocessed (N, 3) clouds (with their (N, D) descriptors, for a model that takes them:
``submit(src, tgt, src_desc, tgt_desc)``) and returns that pair's slice of the network
outputs; a batch stacks all its pairs' inputs (``model.engine.contract.NetworkInputs``). A
collector task takes the first queued pair, then more until ``max_size`` pairs or until
``max_wait_ms`` after the *first pair's arrival* (so pairs that queued while the
session was busy go at once, without waiting again), and runs the batch in the
inference executor: a dedicated thread, so the event loop never blocks on
onnxruntime. While a batch runs, new pairs queue up and form the next batch: under
load the batches grow by themselves, at low load a pair waits at most ``max_wait_ms``.

Announced arrivals: with ``wait_for_announced=True`` the collector waits only while
some caller has announced a pair that is still on its way (``with batcher.incoming():``
around its preprocessing). A lone request then runs at once instead of waiting
``max_wait_ms`` for company that is not coming, and under load the batch waits for the
pairs that are still being preprocessed.

Isolation: a failing batch is retried pair by pair, so one pair that breaks the
network fails alone; a pair whose caller went away (cancelled future) is dropped
before the run.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Iterator

import numpy as np

from model.engine.contract import Engine, EngineOutput, NetworkInputs, run_engine

__all__ = ["MicroBatcher", "BatchedOutput", "BatcherClosed"]

log = logging.getLogger("equigspr.batching")


class BatcherClosed(RuntimeError):
    """The batcher was stopped (server shutting down) before the pair ran."""


@dataclass
class BatchedOutput:
    """One pair's network outputs (batch axis of length 1) and how it was run."""

    output: EngineOutput
    batch_size: int
    wait_ms: float  # from submit to the start of the session run
    run_ms: float  # the session run of the whole batch


@dataclass
class _Item:
    inputs: NetworkInputs  # one pair, unbatched: (N, 3) points, (N, D) descriptors or None
    future: asyncio.Future
    arrived: float = field(default_factory=time.perf_counter)


class MicroBatcher:
    def __init__(
        self,
        engine: Engine,
        executor: concurrent.futures.Executor,
        max_size: int = 8,
        max_wait_ms: float = 5.0,
        name: str = "",
        on_batch: Callable[[int, float], None] | None = None,
        wait_for_announced: bool = False,
    ):
        self.engine = engine
        self.executor = executor
        self.max_size = max(1, int(max_size))
        self.max_wait = max(0.0, float(max_wait_ms)) / 1e3
        self.name = name
        self.on_batch = on_batch  # (batch size, run seconds) -> None, for metrics
        self._queue: asyncio.Queue[_Item] | None = None
        self._task: asyncio.Task | None = None
        self._closed = False
        self.wait_for_announced = wait_for_announced
        self._announced = 0  # pairs on their way (inside ``incoming()``), not yet queued

    # -- lifecycle -------------------------------------------------------------------
    def start(self) -> None:
        """Start the collector on the running loop (idempotent)."""
        if self._task is None or self._task.done():
            self._queue = asyncio.Queue()
            self._closed = False
            self._task = asyncio.get_running_loop().create_task(self._collect(), name=f"microbatch-{self.name}")

    async def stop(self) -> None:
        """Stop collecting; pairs still queued fail with ``BatcherClosed``."""
        self._closed = True
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):
                pass
            self._task = None
        if self._queue is not None:
            while not self._queue.empty():
                item = self._queue.get_nowait()
                if not item.future.done():
                    item.future.set_exception(BatcherClosed("the server is shutting down"))

    # -- API -------------------------------------------------------------------------
    @contextlib.contextmanager
    def incoming(self) -> Iterator[None]:
        """Announce a pair that will be submitted soon (wrap its preprocessing in this)."""
        self._announced += 1
        try:
            yield
        finally:
            self._announced -= 1

    @property
    def announced(self) -> int:
        return self._announced

    async def submit(
        self,
        source: np.ndarray,
        target: np.ndarray,
        source_descriptors: np.ndarray | None = None,
        target_descriptors: np.ndarray | None = None,
    ) -> BatchedOutput:
        """Queue one pair of (N, 3) float32 clouds (and their (N, D) descriptors, both or
        neither); its outputs when its batch has run."""
        inputs = NetworkInputs(source, target, source_descriptors, target_descriptors)
        if self._closed:
            raise BatcherClosed("the server is shutting down")
        if self._task is None or self._task.done():
            self.start()
        assert self._queue is not None
        fut: asyncio.Future = asyncio.get_running_loop().create_future()
        await self._queue.put(_Item(inputs, fut))
        return await fut

    # -- collector -------------------------------------------------------------------
    async def _collect(self) -> None:
        assert self._queue is not None
        queue = self._queue
        loop = asyncio.get_running_loop()
        while True:
            first = await queue.get()
            items = [first]
            deadline = first.arrived + self.max_wait
            while len(items) < self.max_size:
                if not queue.empty():
                    items.append(queue.get_nowait())
                    continue
                if self.wait_for_announced and self._announced == 0:
                    break  # nobody else is on the way: run now
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    break
                try:
                    items.append(await asyncio.wait_for(queue.get(), remaining))
                except asyncio.TimeoutError:
                    break
            live = [it for it in items if not it.future.done()]  # drop callers that went away
            if not live:
                continue
            try:
                await self._run(loop, live)
            except asyncio.CancelledError:
                for it in live:
                    if not it.future.done():
                        it.future.set_exception(BatcherClosed("the server is shutting down"))
                raise
            except Exception as exc:  # never let the collector die
                log.exception("micro-batch %s failed unexpectedly", self.name)
                for it in live:
                    if not it.future.done():
                        it.future.set_exception(exc)

    async def _run(self, loop: asyncio.AbstractEventLoop, items: list[_Item]) -> None:
        start = time.perf_counter()
        try:
            out, run_s = await loop.run_in_executor(self.executor, self._call, items)
        except Exception as exc:
            if len(items) == 1:
                if not items[0].future.done():
                    items[0].future.set_exception(exc)
                return
            # isolate the failure: run each pair alone, so only the pair that fails fails
            log.warning("micro-batch of %d on %s failed (%s); retrying pair by pair", len(items), self.name, exc)
            for it in items:
                await self._run(loop, [it])
            return
        if self.on_batch is not None:
            self.on_batch(len(items), run_s)
        for i, it in enumerate(items):
            if not it.future.done():
                it.future.set_result(BatchedOutput(out.pair(i), len(items), (start - it.arrived) * 1e3, run_s * 1e3))

    def _call(self, items: list[_Item]) -> tuple[EngineOutput, float]:
        batch = NetworkInputs.stack([it.inputs for it in items])
        t0 = time.perf_counter()
        out = run_engine(self.engine, batch)
        run_s = time.perf_counter() - t0
        for name, a in zip(EngineOutput._fields, out):
            if a.shape[0] != len(items):
                raise RuntimeError(f"engine returned {name} with batch {a.shape[0]} for {len(items)} pairs")
        return out, run_s
