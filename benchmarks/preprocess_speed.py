"""Preprocessing latency on the real scans of ../shared/data (a table, median of runs).

Run on an idle machine: `.venv/bin/python benchmarks/preprocess_speed.py [--repeats 20]
[--malloc default|tuned]`. ``tuned`` applies the service's glibc settings
(``model.runtime.malloc.keep_freed_memory``, on by default in the service); compare
the two in separate runs (the setting is process-wide and cannot be undone).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from model.geometry.pointio import read_points
from model.geometry.preprocess import clean_points, prepare_cloud, voxel_downsample
from model.runtime.malloc import keep_freed_memory

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def median_ms(fn, repeats: int) -> tuple[float, float]:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(ts)), float(np.percentile(ts, 95))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--only", default="", help="only the scans whose name contains this (e.g. kitti)")
    ap.add_argument(
        "--malloc",
        choices=("default", "tuned"),
        default="tuned",
        help="glibc malloc as the service runs it (tuned) or untouched (default)",
    )
    args = ap.parse_args()
    if args.malloc == "tuned" and not keep_freed_memory():
        print("warning: mallopt not applied (not glibc?)")
    print(f"malloc: {args.malloc}\n")
    pairs = json.loads((DATA / "pairs.json").read_text())
    files = {}
    for p in pairs:
        for key in ("source", "target"):
            files.setdefault(p[key], p["profile"])
    print("| scan | profile | points | voxels | clean ms | voxel ms | prepare p50 ms | prepare p95 ms |")
    print("|---|---|---|---|---|---|---|---|")
    for name, profile in files.items():
        if args.only not in name:
            continue
        pts = read_points(DATA / name)
        c = prepare_cloud(pts, profile)
        clean_ms, _ = median_ms(lambda: clean_points(pts), args.repeats)
        vs = 0.05 if profile == "indoor" else 0.30
        valid = clean_points(pts)
        vox_ms, _ = median_ms(lambda: voxel_downsample(valid, vs), args.repeats)
        p50, p95 = median_ms(lambda: prepare_cloud(pts, profile), args.repeats)
        print(
            f"| {name} | {profile} | {len(pts)} | {len(c.voxels)} | {clean_ms:.1f} | {vox_ms:.1f} | {p50:.1f} | {p95:.1f} |"
        )


if __name__ == "__main__":
    main()
