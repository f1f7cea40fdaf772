"""The memory budget: bytes that requests in flight may hold, and what each one costs.

Why: a request's memory is set by its size, not by how many requests there are (a
pair of two 2M-point clouds holds sixteen times what a pair of KITTI scans holds), so a
count of requests in flight cannot keep a pod under its memory limit. Every
registration request instead holds a ``Reservation`` on one ``MemoryBudget``:

1. admission, before its body is read: ``admission_cost(Content-Length)``, the body and
   the points such a body holds as uncompressed float32 (the densest common encoding);
   a request the budget cannot take is refused (503) without reading a byte of its body.
   A body without Content-Length is charged chunk by chunk as it arrives;
2. once the point counts are known (the JSON ``count`` fields, a file's header), before
   anything of that size is decoded: grown to the body plus ``points_cost(points)`` (plus
   a file reader's decode buffers) when that is more; a request that no longer fits
   (a compressed body, float16) is refused (503) then;
3. shrunk to ``points_cost(points)`` once the clouds are decoded (the body is gone),
   released when the answer is ready.

The prices are measured upper bounds (the commands are in ``docs/deploy.md``):
``POINT_BYTES`` per input point covers the pipeline's peak (both clouds preprocessed at
once), ``BODY_BYTES_PER_BYTE`` a body until its clouds are decoded. ``derive_budget``
turns the container's memory limit into the budget: the limit less the server's own
baseline (models, onnxruntime arenas, the interpreter) and a margin for the allocator.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

__all__ = [
    "MemoryBudget",
    "Reservation",
    "BODY_BYTES_PER_BYTE",
    "POINT_BYTES",
    "BASELINE_BYTES",
    "BODY_BYTES_PER_POINT",
    "admission_cost",
    "body_cost",
    "points_cost",
    "container_memory_limit",
    "physical_memory",
    "derive_budget",
]

#: bytes a request holds per byte of its body until its clouds are decoded (the body, its
#: chunks while they are joined, and the parsed strings)
BODY_BYTES_PER_BYTE = 4
#: bytes the pipeline holds per input point at its peak (both clouds preprocessed at once)
POINT_BYTES = 80
#: body bytes per point of the densest common encoding (base64 of float32 x, y, z)
BODY_BYTES_PER_POINT = 16
#: the server itself: both models, onnxruntime's arenas, the interpreter and its modules
BASELINE_BYTES = 512 * 2**20


def body_cost(nbytes: int) -> int:
    """Bytes to reserve for a body of ``nbytes`` before it is read."""
    return int(nbytes) * BODY_BYTES_PER_BYTE


def admission_cost(nbytes: int) -> int:
    """Bytes to reserve before reading a body of ``nbytes``: the body, and the points it
    holds if it is uncompressed float32 (``BODY_BYTES_PER_POINT``)."""
    return body_cost(nbytes) + points_cost(int(nbytes) // BODY_BYTES_PER_POINT)


def points_cost(points: int) -> int:
    """Bytes to reserve for registering a pair of ``points`` input points in all."""
    return int(points) * POINT_BYTES


class MemoryBudget:
    """A byte count shared by the requests in flight; never waits, never blocks.

    ``try_reserve`` and ``Reservation.grow`` either take the bytes at once or say no
    (the caller answers 503): a request that waited for memory while holding some would
    let a crowd of them deadlock. Thread-safe (worker threads grow reservations while
    reading files).
    """

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"a memory budget needs at least one byte, not {capacity}")
        self.capacity = int(capacity)
        self.used = 0
        self.peak = 0
        self._lock = threading.Lock()

    @property
    def available(self) -> int:
        return self.capacity - self.used

    def try_reserve(self, nbytes: int) -> "Reservation | None":
        """A reservation of ``nbytes``, or None when the budget cannot take it now."""
        res = Reservation(self)
        return res if res.grow_to(nbytes) else None

    def _take(self, nbytes: int) -> bool:
        with self._lock:
            if nbytes > 0 and self.used + nbytes > self.capacity:
                return False
            self.used += nbytes
            self.peak = max(self.peak, self.used)
            return True


class Reservation:
    """Bytes one request holds on a ``MemoryBudget`` (``nbytes``), until ``release``."""

    def __init__(self, budget: MemoryBudget):
        self.budget = budget
        self.nbytes = 0

    def grow_to(self, nbytes: int) -> bool:
        """Hold at least ``nbytes`` in all; False (nothing changed) when the budget is short."""
        extra = int(nbytes) - self.nbytes
        if extra <= 0:
            return True
        if not self.budget._take(extra):
            return False
        self.nbytes += extra
        return True

    def shrink_to(self, nbytes: int) -> None:
        """Hold at most ``nbytes`` (what a request no longer needs goes back at once)."""
        extra = self.nbytes - max(int(nbytes), 0)
        if extra > 0:
            self.budget._take(-extra)
            self.nbytes -= extra

    def release(self) -> None:
        """Give every byte back (idempotent)."""
        if self.nbytes:
            self.budget._take(-self.nbytes)
            self.nbytes = 0


CGROUP_LIMIT_FILES = (Path("/sys/fs/cgroup/memory.max"), Path("/sys/fs/cgroup/memory/memory.limit_in_bytes"))


def container_memory_limit(files: tuple[Path, ...] = CGROUP_LIMIT_FILES) -> int | None:
    """The memory limit of this process's container in bytes (cgroup v2 ``memory.max``, else
    cgroup v1 ``memory.limit_in_bytes``), or None when there is none (unlimited)."""
    for path in files:
        try:
            text = path.read_text().strip()
        except OSError:
            continue
        if text == "max":
            return None
        try:
            value = int(text)
        except ValueError:
            continue
        # cgroup v1 writes "unlimited" as a huge page-aligned number
        return value if 0 < value < 2**60 else None
    return None


def physical_memory() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def derive_budget(memory_limit: int) -> int:
    """The bytes requests may hold in a process limited to ``memory_limit`` bytes: the
    limit less ``BASELINE_BYTES``, less a tenth for the allocator's fragmentation (a file
    reader's decode buffers are part of its request's reservation); at least 64 MiB.

    Raises ValueError when the limit leaves less than that for requests.
    """
    budget = int((memory_limit - BASELINE_BYTES) * 0.9)
    if budget < 64 * 2**20:
        raise ValueError(
            f"a memory limit of {memory_limit / 2**20:.0f} MiB leaves {max(budget, 0) / 2**20:.0f} MiB for requests "
            f"(the server itself needs {BASELINE_BYTES / 2**20:.0f} MiB); raise the limit, or set "
            "EQUIGSPR_MEMORY_BUDGET_BYTES"
        )
    return budget
