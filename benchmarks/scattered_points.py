"""Work of the pipeline on scattered points: bounded by counted sizes (a table).

Hostile clouds whose points do not shrink under voxelisation (uniform in a cube of
+-1e5 m, issue 15's finding 3) go through the in-process pipeline with the shipped model
of the profile and the default solver (``hybrid``: random-looking network matches, so
its FPFH candidate runs). Per size: the FPFH description grid and the points described,
and each stage's time (prepare, network, finish), as far as the pair got.
``--surface-shares`` prints instead what ``fpfh_solver.check_surface`` reads (the share of
a cloud's voxels still apart 16 voxels wide; refused over 0.5) for every dev scan, a pair of
every synthetic sensor and the scattered clouds, with the time of each count.
``--predicted-grid`` reruns with the grid the pipeline chose before it counted (a
surface's shrink of 1 / 2.25 per 1.5x step assumed, not measured), to show what counting
bounds; ``--deadline`` gives each registration a time budget.

    .venv/bin/python benchmarks/scattered_points.py [--sizes 50000 250000] [--predicted-grid] [--deadline 10]
    .venv/bin/python benchmarks/scattered_points.py --surface-shares [--sizes 250000]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import model.registration.fpfh_solver as fpfh_solver  # noqa: E402
from model.engine.onnx_engine import OnnxEngine  # noqa: E402
from model.registration import Deadline, Options, Pipeline, RegistrationError  # noqa: E402
from model.registration.worker_pool import geometry_pool, submitter  # noqa: E402
from model.runtime.blas import limit_blas_threads  # noqa: E402


def predicted_grid(voxels, voxel_size, config, check=None):
    """The grid as chosen before counting: 1.5x steps until the *predicted* size, a
    surface's 1 / 2.25 per step, fits; the clouds are then voxelised once on it."""
    grid, n = voxel_size, max(len(v) for v in voxels)
    while n > config.max_described:
        grid *= config.grid_step
        n /= config.grid_step**2
    if grid == voxel_size:
        return grid, [np.asarray(v, np.float64) for v in voxels]
    return grid, [fpfh_solver.voxel_downsample(v, grid)[0].astype(np.float64) for v in voxels]


def surface_shares(sizes: list[int]) -> None:
    """The table of ``--surface-shares`` (module docstring)."""
    import json

    from model.data.synthetic import SENSORS, make_pair
    from model.geometry.pointio import read_points
    from model.geometry.profiles import get_profile

    data = REPO.parent / "shared" / "data"
    clouds: list[tuple[str, str, np.ndarray]] = []
    for pair in json.loads((data / "pairs.json").read_text()):
        for key in ("source", "target"):
            if all(pair[key] != name for name, _, _ in clouds):
                clouds.append((pair[key], pair["profile"], read_points(data / pair[key])))
    for name, preset in sorted(SENSORS.items()):
        pair = make_pair(preset.profile, 0, sensor=name, split=preset.split)
        clouds += [(f"synthetic {name} source", preset.profile, pair.source)]
        clouds += [(f"synthetic {name} target", preset.profile, pair.target)]
    rng = np.random.default_rng(0)
    for n in sizes:
        for prof in ("indoor", "outdoor"):
            clouds.append((f"{n} scattered points (+-1e5 m)", prof, rng.uniform(-1e5, 1e5, (n, 3)).astype(np.float32)))
    print(
        f"share of voxels apart on a grid 16 voxels wide; {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}\n"
    )
    print("| cloud | profile | points | voxels | share kept | count ms |")
    print("|---|---|---:|---:|---:|---:|")
    for name, prof, pts in clouds:
        vs = get_profile(prof).voxel_size
        voxels = fpfh_solver.voxel_downsample(pts, vs)[0]
        t0 = time.perf_counter()
        share = fpfh_solver.surface_shrink(voxels, vs)
        ms = (time.perf_counter() - t0) * 1e3
        print(f"| {name} | {prof} | {len(pts)} | {len(voxels)} | {share:.3f} | {ms:.0f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[50_000, 250_000])
    ap.add_argument("--profile", default="indoor", choices=["indoor", "outdoor"])
    ap.add_argument("--predicted-grid", action="store_true", help="the grid as predicted before counting")
    ap.add_argument("--deadline", type=float, default=None, help="seconds per registration (default: none)")
    ap.add_argument("--surface-shares", action="store_true", help="the table of check_surface's shares instead")
    args = ap.parse_args()
    if args.surface_shares:
        return surface_shares(args.sizes)
    limit_blas_threads(1)  # as the service runs the geometric stages
    engine = OnnxEngine(REPO / "service" / "models" / f"{args.profile}.onnx", providers=["CPUExecutionProvider"])
    seen: dict[str, object] = {}
    chooser = predicted_grid if args.predicted_grid else fpfh_solver.description_grid

    def spy(voxels, voxel_size, config, check=None):
        grid, clouds = chooser(voxels, voxel_size, config, check)
        seen.update(voxels=[len(v) for v in voxels], grid=grid, described=[len(c) for c in clouds])
        return grid, clouds

    fpfh_solver.description_grid = spy
    print(
        f"{'predicted' if args.predicted_grid else 'counted'} FPFH grid, profile {args.profile}, deadline "
        f"{args.deadline or 'none'}; {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}\n"
    )
    print(
        "| points per cloud | voxels src / tgt | FPFH grid (m) | described src / tgt | prepare s | network s "
        "| finish s | total s | outcome |"
    )
    print("|---:|---|---:|---|---:|---:|---:|---:|---|")
    rng = np.random.default_rng(0)
    pipe = Pipeline.for_model(args.profile, engine.info)
    submit = submitter(geometry_pool())
    for n in args.sizes:
        src = rng.uniform(-1e5, 1e5, (n, 3)).astype(np.float32)
        tgt = rng.uniform(-1e5, 1e5, (n, 3)).astype(np.float32)
        seen.clear()
        deadline = Deadline(args.deadline)
        times: list[float] = []
        t0 = time.perf_counter()
        try:
            prepared = pipe.prepare(src, tgt, deadline=deadline, submit=submit)
            times.append(time.perf_counter() - t0)
            out = pipe.infer(engine, prepared)
            deadline.check("inference")
            times.append(time.perf_counter() - t0 - sum(times))
            r = pipe.finish(prepared, out, Options(min_fitness=0.0, deadline=deadline), submit)
            times.append(time.perf_counter() - t0 - sum(times))
            outcome = f"pose, fitness {r.fitness:.2f}"
        except RegistrationError as exc:
            times.append(time.perf_counter() - t0 - sum(times))
            outcome = f"{exc.code}: {exc.message[:110]}"
        total = time.perf_counter() - t0
        cells = [f"{x:.2f}" for x in times] + ["-"] * (3 - len(times))
        vox = "/".join(str(v) for v in seen.get("voxels", ["-"]))
        desc = "/".join(str(v) for v in seen.get("described", ["-"]))
        grid = f"{seen['grid']:.1f}" if "grid" in seen else "-"
        print(f"| {n} | {vox} | {grid} | {desc} | " + " | ".join(cells) + f" | {total:.2f} | {outcome} |")


if __name__ == "__main__":
    main()
