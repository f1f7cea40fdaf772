"""Speed of the synthetic pair generator (model/data/synthetic/): tables per sensor preset
and scene type, and for the training draw.

    .venv/bin/python benchmarks/synthetic_speed.py [--seeds 3] [--pool-seeds 24]
        [--profiles indoor outdoor] [--sensors NAME ...]

Table 1, for every preset (``SENSORS``) and each scene type it scans, pairs for seeds
0..N-1 (mounts drawn by seed): CPU seconds per pair of this process (median and
maximum: less sensitive than wall time to other processes on a shared machine), the
median wall time, points per scan (median of source and target: RGB-D fragments and TLS
scans are returned voxelised at 1.5 / 2 cm, LiDAR sweeps raw), voxels per scan at the
profile's voxel size (5 cm / 30 cm: what the network's preprocessing keeps), overlap and
distance ranges. Table 2: ``make_pair(profile, seed)`` for seeds 0..M-1, i.e. the
training pool's own mix of train presets, scenes and mounts: mean and p90 CPU seconds
per pair.

The machine's load average is printed first: on a busy 2-core machine times grow. Run on
an idle machine, ideally with MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=100000000000
(large temporaries otherwise come and go through mmap and page faults, see DESIGN.md).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from model.data.synthetic import OVERLAP_VOXEL, SENSORS, make_pair
from model.geometry.preprocess import voxel_downsample


def _timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3, help="pairs per preset and scene type")
    ap.add_argument("--pool-seeds", type=int, default=24, help="pairs per profile for the training-draw table")
    ap.add_argument("--profiles", nargs="+", default=["indoor", "outdoor"])
    ap.add_argument("--sensors", nargs="*", default=None, help="presets for table 1 (default: all)")
    args = ap.parse_args()
    load = os.getloadavg()
    print(
        f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} CPUs; "
        f"MALLOC_MMAP_MAX_={os.environ.get('MALLOC_MMAP_MAX_', 'unset')}\n"
    )
    make_pair("indoor", 10_000)  # warm-up (imports, allocator)

    print(
        "| preset | split | scene | pairs | cpu p50 s | cpu max s | wall p50 s | points per scan p50 "
        "| voxels per scan p50 | overlap min / max | distance min / max m |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, p in SENSORS.items():
        if p.profile not in args.profiles or (args.sensors and name not in args.sensors):
            continue
        for scene in p.scenes:
            walls, cpus, pts, vox, ov, dist = [], [], [], [], [], []
            for seed in range(args.seeds):
                pair, w, c = _timed(lambda: make_pair(p.profile, seed, sensor=name, scene=scene))
                walls.append(w)
                cpus.append(c)
                for cloud in (pair.source, pair.target):
                    pts.append(len(cloud))
                    vox.append(len(voxel_downsample(cloud, OVERLAP_VOXEL[p.profile])[0]))
                ov.append(pair.overlap)
                dist.append(pair.info["distance"])
            print(
                f"| {name} | {p.split} | {scene} | {args.seeds} | {np.median(cpus):.2f} | {max(cpus):.2f} "
                f"| {np.median(walls):.2f} | {int(np.median(pts))} | {int(np.median(vox))} "
                f"| {min(ov):.2f} / {max(ov):.2f} | {min(dist):.1f} / {max(dist):.1f} |",
                flush=True,
            )

    print(
        "\n| training draw `make_pair(profile, seed)` | pairs | cpu mean s | cpu p90 s | wall mean s | presets drawn |"
    )
    print("|---|---|---|---|---|---|")
    for profile in args.profiles:
        cpus, walls, names = [], [], []
        for seed in range(args.pool_seeds):
            pair, w, c = _timed(lambda: make_pair(profile, seed))
            cpus.append(c)
            walls.append(w)
            names.append(pair.info["sensor"])
        drawn = ", ".join(f"{n} {names.count(n)}" for n in dict.fromkeys(names))
        print(
            f"| {profile} | {args.pool_seeds} | {np.mean(cpus):.2f} | {np.percentile(cpus, 90):.2f} "
            f"| {np.mean(walls):.2f} | {drawn} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
