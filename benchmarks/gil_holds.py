"""Which numpy kernels of the voxel grid hold the GIL, and for how long (a table).

Why: the service answers ``/healthz`` on its event loop while worker threads run the
geometric stages; a kernel that keeps the GIL for its whole call stops the loop for as
long (issue 15: ``/healthz`` within 1 s while any hostile body is handled). A watchdog
thread sleeps 2 ms at a time while the main thread runs a kernel; its longest gap is how
long it waited for the GIL (plus the scheduler's delays on a loaded machine: a kernel
that releases the GIL shows that floor). Kernels of ``model.geometry.preprocess.
voxel_downsample`` on a scattered cloud (every point its own voxel, issue 15's finding
3), then ``voxel_downsample`` itself on that cloud and on a real KITTI scan tiled to the
same size (a surface: few voxels).

    .venv/bin/python benchmarks/gil_holds.py [--points 2000000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from model.geometry.pointio import read_points  # noqa: E402
from model.geometry.preprocess import _SEGMENT_BLOCK, _segment_sums, voxel_downsample  # noqa: E402

DATA = REPO.parent / "shared" / "data"


def held(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """(seconds per call, the watchdog's longest wait in seconds) while ``fn`` runs."""
    gaps: list[float] = []
    stop = threading.Event()

    def watch() -> None:
        while not stop.is_set():
            t0 = time.perf_counter()
            time.sleep(0.002)
            gaps.append(time.perf_counter() - t0)

    watcher = threading.Thread(target=watch)
    watcher.start()
    time.sleep(0.05)
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    per_call = (time.perf_counter() - t0) / repeats
    stop.set()
    watcher.join()
    return per_call, max(gaps)


def tiled_scan(n: int) -> np.ndarray:
    base = read_points(DATA / "kitti-00" / "000000.bin")
    rng = np.random.default_rng(1)
    reps = -(-n // len(base))
    return np.concatenate([base + rng.normal(0, 0.01, base.shape).astype(np.float32) for _ in range(reps)])[:n]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=int, default=2_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    n = args.points
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1e5, 1e5, (n, 3)).astype(np.float32)
    g64 = pts.astype(np.float64)
    order = rng.permutation(n)
    every = np.arange(n)  # scattered: every point its own voxel
    surface = tiled_scan(n)
    big = rng.random(3 * n)
    # the voxel grid's block sums (since 45975ad) are one reduceat's, bit for bit
    assert np.array_equal(_segment_sums(g64, every), np.add.reduceat(g64, every, axis=0))
    cases: list[tuple[str, Callable[[], object]]] = [
        (f"np.sort of {3 * n:,} float64 (releases the GIL: the floor)", lambda: np.sort(big)),
        (f"np.take ({n:,}, 3) float32 rows", lambda: np.take(pts, order, axis=0)),
        (f"(n, 3).mean(axis=0), n = {n:,}", lambda: g64.mean(axis=0)),
        (f"np.add.reduceat, {n:,} segments", lambda: np.add.reduceat(g64, every, axis=0)),
        (
            f"np.add.reduceat, {n:,} segments, in blocks of {_SEGMENT_BLOCK:,} (voxel_downsample's)",
            lambda: _segment_sums(g64, every),
        ),
        (f"voxel_downsample, {n:,} scattered points at 0.05 m", lambda: voxel_downsample(pts, 0.05)),
        (f"voxel_downsample, a KITTI scan tiled to {n:,} points at 0.30 m", lambda: voxel_downsample(surface, 0.3)),
    ]
    load = os.getloadavg()[0]
    print(f"## GIL holds of the voxel grid's kernels ({os.cpu_count()} CPUs, load average {load:.1f} before)\n")
    print("| kernel | ms per call | longest wait for the GIL ms |")
    print("|---|---:|---:|")
    for name, fn in cases:
        per_call, gap = held(fn, args.repeats)
        print(f"| {name} | {per_call * 1e3:.0f} | {gap * 1e3:.0f} |", flush=True)
    print(f"\n(load average after {os.getloadavg()[0]:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
