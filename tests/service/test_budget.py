"""The memory budget: reservations add up and never pass the capacity, from any thread;
the budget is derived from the container's limit."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from service.budget import (
    BASELINE_BYTES,
    MemoryBudget,
    admission_cost,
    body_cost,
    container_memory_limit,
    derive_budget,
    points_cost,
)
from service.settings import Settings


def test_reservations_add_up_and_refuse_past_the_capacity() -> None:
    budget = MemoryBudget(1000)
    a = budget.try_reserve(600)
    assert a is not None and budget.used == 600
    assert budget.try_reserve(500) is None and budget.used == 600  # refused: nothing taken
    assert a.grow_to(900) and budget.used == 900
    assert not a.grow_to(1001) and a.nbytes == 900  # a failed growth changes nothing
    assert a.grow_to(100) and a.nbytes == 900  # "at least": never shrinks
    b = budget.try_reserve(100)
    assert b is not None and budget.available == 0 and budget.peak == 1000
    a.release()
    a.release()  # idempotent
    assert budget.used == 100
    b.release()
    assert budget.used == 0
    assert budget.try_reserve(0) is not None  # an empty body costs nothing
    with pytest.raises(ValueError):
        MemoryBudget(0)


def test_reservations_from_many_threads_never_pass_the_capacity() -> None:
    budget = MemoryBudget(10_000)
    over = []

    def work() -> None:
        for _ in range(2000):
            r = budget.try_reserve(700)
            if r is not None:
                if budget.used > budget.capacity:
                    over.append(budget.used)
                r.grow_to(900)
                r.release()

    threads = [threading.Thread(target=work) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not over and budget.used == 0 and budget.peak <= budget.capacity


def test_prices_and_shrinking() -> None:
    assert body_cost(1000) == 4000
    assert points_cost(2) == 160
    assert admission_cost(1600) == body_cost(1600) + points_cost(100)  # 16 body bytes a float32 point
    budget = MemoryBudget(10_000)
    r = budget.try_reserve(8000)
    r.shrink_to(3000)
    assert r.nbytes == budget.used == 3000
    r.shrink_to(5000)  # "at most": never grows
    assert r.nbytes == 3000
    r.release()
    assert budget.used == 0


def test_container_limit_from_cgroup_files(tmp_path: Path) -> None:
    v2, v1 = tmp_path / "memory.max", tmp_path / "memory.limit_in_bytes"
    assert container_memory_limit((v2, v1)) is None  # neither file: no container limit
    v1.write_text("9223372036854771712\n")  # cgroup v1's "unlimited"
    assert container_memory_limit((v2, v1)) is None
    v1.write_text("1073741824\n")
    assert container_memory_limit((v2, v1)) == 2**30
    v2.write_text("max\n")
    assert container_memory_limit((v2, v1)) is None  # v2 decides when present
    v2.write_text("2147483648\n")
    assert container_memory_limit((v2, v1)) == 2**31


def test_budget_derived_from_the_memory_limit() -> None:
    limit = 2 * 2**30
    expected = int((limit - BASELINE_BYTES) * 0.9)
    assert derive_budget(limit) == expected
    assert Settings(memory_limit_bytes=limit).memory_budget() == expected
    assert Settings(memory_budget_bytes=12345, memory_limit_bytes=limit).memory_budget() == 12345
    with pytest.raises(ValueError, match="EQUIGSPR_MEMORY_BUDGET_BYTES"):
        derive_budget(560 * 2**20)
