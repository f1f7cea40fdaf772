"""Latency of the torch-free stages after the network, per real pair (a table).

For each pair of ../shared/data/pairs.json: preprocess, the network once (the shipped
ONNX model, onnxruntime on CPU), then each solver with and without ICP, each stage timed
separately (median of ``--repeats`` runs, with a fresh target KD-tree/normal cache per
run so nothing is reused across runs). ``--blas-threads`` sets numpy's BLAS threads (the
service uses 1: ``model.runtime.blas``); run it with 0 and 1 to compare.

    .venv/bin/python benchmarks/geometry_speed.py [--repeats 5] [--blas-threads 1]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from model.geometry.pointio import read_points
from model.geometry.preprocess import prepare_pair
from model.geometry.profiles import get_profile
from model.registration import RegistrationConfig
from model.registration.acceptance import score
from model.registration.candidate import Candidate
from model.registration.pair_cache import PairCache
from model.registration.refinement import refine
from model.registration.solvers import get_solver
from model.registration.worker_pool import geometry_pool, submitter
from model.runtime.blas import blas_threads, limit_blas_threads
from model.runtime.malloc import keep_freed_memory

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def timed(fn, repeats: int):
    ts, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return out, float(np.median(ts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--blas-threads", type=int, default=1, help="0: the BLAS library's default")
    ap.add_argument("--solvers", nargs="+", default=["correspondence", "fpfh", "hybrid"])
    args = ap.parse_args()
    limit_blas_threads(args.blas_threads)
    keep_freed_memory()  # as the service runs (EQUIGSPR_MALLOC_KEEP_FREED)
    from model.engine.onnx_engine import OnnxEngine

    engines = {}
    print(
        f"BLAS threads: {blas_threads()}; {os.cpu_count()} CPUs; load average {os.getloadavg()[0]:.2f}; "
        f"median of {args.repeats} runs\n"
    )
    print("| pair | voxels src / tgt | preprocess ms | network ms | solver | solve ms | ICP ms | score ms |")
    print("|---|---|---:|---:|---|---:|---:|---:|")
    for p in json.loads((DATA / "pairs.json").read_text()):
        prof = get_profile(p["profile"])
        if prof.name not in engines:
            engines[prof.name] = OnnxEngine(
                ROOT / "service" / "models" / f"{prof.name}.onnx", providers=["CPUExecutionProvider"]
            )
        src, tgt = read_points(DATA / p["source"]), read_points(DATA / p["target"])
        pair, t_pre = timed(lambda: prepare_pair(src, tgt, prof), args.repeats)
        out, t_net = timed(lambda: engines[prof.name](pair.source.points[None], pair.target.points[None]), args.repeats)
        config = RegistrationConfig()
        for solver in args.solvers:

            def run_solve() -> tuple[Candidate, PairCache]:
                # as the service runs it: the target's KD-tree beside the solver, FPFH's
                # two clouds at once (geometry_pool)
                cache = PairCache(pair, submitter(geometry_pool()))
                return get_solver(solver).solve(pair, out, cache, config), cache

            (c, cache), t_solve = timed(run_solve, args.repeats)
            if not c.has_pose:  # hybrid refused: no pose to refine or score
                print(
                    f"| {p['id']} | {len(pair.source.voxels)} / {len(pair.target.voxels)} | {t_pre:.1f} | {t_net:.1f} | "
                    f"{solver} (ambiguous: no pose) | {t_solve:.1f} | - | - |"
                )
                continue
            tree = cache.target_index.tree

            def run_icp():  # from a fresh cache (a tree is given, the normals are not)
                return (
                    c.T_refined
                    if c.T_refined is not None
                    else refine(pair, c.T, PairCache(pair, tree=tree), config.icp).T
                )

            T, t_icp = timed(run_icp, args.repeats)
            scored = PairCache(pair, tree=cKDTree(pair.target.voxels))  # the service's score: <= 5000 source voxels
            _, t_score = timed(lambda: score(pair, T, scored, config.acceptance), args.repeats)
            print(
                f"| {p['id']} | {len(pair.source.voxels)} / {len(pair.target.voxels)} | {t_pre:.1f} | {t_net:.1f} | "
                f"{solver} | {t_solve:.1f} | {t_icp:.1f} | {t_score:.1f} |"
            )


if __name__ == "__main__":
    main()
