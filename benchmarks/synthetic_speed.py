"""Speed of the synthetic pair generator (model/data/synthetic.py): a table per profile.

    .venv/bin/python benchmarks/synthetic_speed.py [--seeds 8] [--profiles indoor outdoor]

For each profile it generates pairs for seeds 0..N-1 (after one warm-up pair) and prints
the median and maximum wall time per pair, the median CPU time of this process (less
sensitive than wall time to other processes on a shared machine), the point counts
(indoor fragments are returned voxel-downsampled at 1.5 cm; outdoor sweeps are raw), the
voxel counts at the profile's voxel size (5 cm / 30 cm), the overlap range and the mean
number of rendered target candidates per pair (indoor overlap control). A second table
times the sensors alone: one 50-frame fragment and one 64 x 2000 sweep.

The machine's load average is printed first: on a busy 2-core machine wall times can
double. Run on an idle machine, ideally with
MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=100000000000 (large temporaries otherwise
come and go through mmap and page faults, see DESIGN.md).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from model.data.synthetic import (
    OVERLAP_VOXEL,
    DepthCamera,
    SpinningLidar,
    make_pair,
    rebuild_scene,
)
from model.geometry.preprocess import voxel_downsample


def _timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--profiles", nargs="+", default=["indoor", "outdoor"])
    args = ap.parse_args()
    load = os.getloadavg()
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} CPUs; "
          f"MALLOC_MMAP_MAX_={os.environ.get('MALLOC_MMAP_MAX_', 'unset')}\n")
    print("| profile | pairs | wall p50 s | wall max s | cpu p50 s | source pts p50 | target pts p50 "
          "| voxels p50 | overlap min / p50 / max | renders per pair |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    sensor_rows = []
    for profile in args.profiles:
        make_pair(profile, 10_000)  # warm-up (imports, allocator)
        walls, cpus, ns, nt, nv, ov, att = [], [], [], [], [], [], []
        last = None
        for seed in range(args.seeds):
            pair, w, c = _timed(lambda: make_pair(profile, seed))
            walls.append(w)
            cpus.append(c)
            ns.append(len(pair.source))
            nt.append(len(pair.target))
            nv.append(len(voxel_downsample(pair.source, OVERLAP_VOXEL[profile])[0]))
            ov.append(pair.overlap)
            att.append(pair.info.get("attempts", 1))
            last = pair
        print(f"| {profile} | {args.seeds} | {np.median(walls):.3f} | {max(walls):.3f} | {np.median(cpus):.3f} "
              f"| {int(np.median(ns))} | {int(np.median(nt))} | {int(np.median(nv))} "
              f"| {min(ov):.2f} / {np.median(ov):.2f} / {max(ov):.2f} | {np.mean(att):.2f} |")
        # the sensors alone, in the last pair's scene
        scene = rebuild_scene(last)
        rng = np.random.default_rng(0)
        P = np.asarray(last.info["P_world_source"])
        if profile == "indoor":
            cam = DepthCamera()
            poses = np.repeat(P[None], last.info["frames_per_fragment"], axis=0)
            (pts, _), w, c = _timed(lambda: cam.scan_frames(scene, poses, rng))
            rays = f"{cam.lattice[1]}x{cam.lattice[0]}"
            sensor_rows.append(f"| DepthCamera, {len(poses)} frames (at one pose) of {rays} rays "
                               f"| {len(scene.primitives)} | {w:.3f} | {c:.3f} | {len(pts)} |")
        else:
            lidar = SpinningLidar()
            scan, w, c = _timed(lambda: lidar.scan(scene, P, rng))
            sensor_rows.append(f"| SpinningLidar, 64x{lidar.n_azimuth} rays | {len(scene.primitives)} "
                               f"| {w:.3f} | {c:.3f} | {len(scan.points)} |")
    print("\n| sensor (one scan) | primitives | wall s | cpu s | points |")
    print("|---|---|---|---|---|")
    for row in sensor_rows:
        print(row)


if __name__ == "__main__":
    main()
