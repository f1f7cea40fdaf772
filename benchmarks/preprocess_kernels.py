"""The three numpy choices inside ``model.geometry.preprocess.voxel_downsample``, timed
against the obvious alternative on a real scan's voxel grid (docs/decisions.md, Preprocessing).

1. the sort key: ``_radix_order`` (one or two passes of numpy's 16-bit radix sort) vs a
   stable int64 ``argsort``;
2. the grid's corner: a reduction per column vs one axis-0 reduction of the (n, 3) array;
3. one row per voxel: ``np.take(grid, rows, axis=0)`` vs ``grid[rows]``.

    .venv/bin/python benchmarks/preprocess_kernels.py                  # KITTI scan 000000
    .venv/bin/python benchmarks/preprocess_kernels.py --cloud PATH --voxel 0.05

Prints the median of ``--repeats`` runs of each, in ms, and the ratio. Single-threaded
numpy kernels: run it on an idle core for absolute times.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from model.geometry.pointio import read_points
from model.geometry.preprocess import _radix_order

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CLOUD = ROOT.parent / "shared" / "data" / "kitti-00" / "000000.bin"


def median_ms(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` over ``repeats`` runs, after one warm-up run."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cloud", type=Path, default=DEFAULT_CLOUD, help="point cloud file (default: KITTI 000000)")
    ap.add_argument("--voxel", type=float, default=0.30, help="voxel size in m (default 0.30, outdoor)")
    ap.add_argument("--repeats", type=int, default=21, help="timed runs per kernel (default 21)")
    args = ap.parse_args()

    pts = read_points(args.cloud).astype(np.float64)
    grid = np.floor(pts / args.voxel).astype(np.int64)
    lo = grid.min(axis=0)
    span = grid.max(axis=0) - lo
    bits = [int(s).bit_length() for s in span]
    key = ((grid[:, 0] - lo[0]) << (bits[1] + bits[2])) | ((grid[:, 1] - lo[1]) << bits[2]) | (grid[:, 2] - lo[2])
    assert sum(bits) <= 32, f"key of {sum(bits)} bits: the radix path needs <= 32"
    order = _radix_order(key, sum(bits))
    assert np.array_equal(order, np.argsort(key, kind="stable"))
    sk = key[order]
    rows = order[np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]])]

    cases = [
        (
            "sort key: _radix_order vs stable int64 argsort",
            lambda: _radix_order(key, sum(bits)),
            lambda: np.argsort(key, kind="stable"),
        ),
        (
            "grid corner: per-column min vs min(axis=0)",
            lambda: [int(grid[:, k].min()) for k in range(3)],
            lambda: grid.min(axis=0),
        ),
        ("voxel rows: np.take(axis=0) vs grid[rows]", lambda: np.take(grid, rows, axis=0), lambda: grid[rows]),
    ]
    print(f"{args.cloud.name}: {len(pts)} points, {len(rows)} voxels of {args.voxel} m, key {sum(bits)} bits")
    print("| kernel | chosen ms | alternative ms | alternative / chosen |")
    print("|---|---:|---:|---:|")
    for name, chosen, other in cases:
        a, b = median_ms(chosen, args.repeats), median_ms(other, args.repeats)
        print(f"| {name} | {a:.2f} | {b:.2f} | {b / a:.1f} |")


if __name__ == "__main__":
    main()
