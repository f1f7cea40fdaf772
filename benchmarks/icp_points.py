"""ICP accuracy and time against the number of source points (a table; not a test).

For every real pair of ../shared/data, the ground-truth pose is disturbed by random
motions of the size the network's solver leaves (3 deg outdoors, 6 deg indoors, 0.7
sample spacings), and ``point_to_plane_icp`` refines it from there with each
``max_source_points`` (and each convergence tolerance, number of shrinking iterations and
robust scale while the radius shrinks, when several are given; the final robust scale
stays at the default); RE / TE are against the ground truth.

    python benchmarks/icp_points.py [--motions 6] [--points 500 1000 2000 4000]
        [--tolerance 1e-4 1e-3] [--shrink 6 4]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from model.geometry.correspondence import sample_spacing
from model.geometry.icp import TargetIndex, point_to_plane_icp
from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.pointio import read_points
from model.geometry.preprocess import prepare_pair
from model.geometry.profiles import PROFILES
from model.geometry.transforms import make_transform
from model.registration import IcpConfig
from model.runtime.blas import limit_blas_threads
from model.runtime.malloc import keep_freed_memory

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--motions", type=int, default=6)
    ap.add_argument("--points", type=int, nargs="+", default=[500, 1000, 2000, 4000])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--tolerance",
        type=float,
        nargs="+",
        default=[1e-3],
        help="convergence tolerances to compare (default: point_to_plane_icp's)",
    )
    ap.add_argument("--shrink", type=int, nargs="+", default=[6], help="shrink iterations to compare")
    ap.add_argument(
        "--robust-scale",
        type=float,
        nargs="+",
        default=[1.0],
        help="robust scales while the radius shrinks (default: point_to_plane_icp's)",
    )
    ap.add_argument("--coarse-points", type=int, default=500, help="source points matched at coarse radii")
    ap.add_argument(
        "--coarse-voxels",
        type=float,
        nargs="+",
        default=[3.0],
        help="radii (in voxels) above which only --coarse-points are matched (0: refine's default; inf: never)",
    )
    args = ap.parse_args()
    keep_freed_memory()  # as the service runs
    limit_blas_threads(1)
    rng = np.random.default_rng(args.seed)
    rows: dict[tuple[str, int], list[tuple[float, float, float, int]]] = {}
    for p in json.loads((DATA / "pairs.json").read_text()):
        prof = PROFILES[p["profile"]]
        pair = prepare_pair(read_points(DATA / p["source"]), read_points(DATA / p["target"]), prof)
        T_gt = np.asarray(p["T_target_source"], np.float64)
        spacing = max(sample_spacing(pair.source.caller_points), prof.voxel_size)
        tree = TargetIndex(pair.target.voxels).tree
        for _ in range(args.motions):
            axis = rng.normal(size=3)
            angle = np.radians(3.0 if prof.name == "outdoor" else 6.0)
            dT = make_transform(
                Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix(),
                rng.normal(size=3) * 0.7 * spacing,
            )
            for n in args.points:
                for tol in args.tolerance:
                    for shrink, rs, cv in (
                        (a, b, c) for a in args.shrink for b in args.robust_scale for c in args.coarse_voxels
                    ):
                        index = TargetIndex(pair.target.voxels, tree=tree)  # fresh normals: part of the cost
                        t0 = time.perf_counter()
                        res = point_to_plane_icp(
                            pair.source.voxels,
                            index,
                            dT @ T_gt,
                            3 * spacing,
                            1.5 * prof.voxel_size,
                            max_source_points=n,
                            tolerance=tol,
                            shrink_iterations=shrink,
                            robust_scale=rs,
                            coarse_points=args.coarse_points,
                            coarse_radius=(cv or IcpConfig().coarse_radius_voxels) * prof.voxel_size,
                        )
                        ms = (time.perf_counter() - t0) * 1e3
                        rows.setdefault((prof.name, n, tol, shrink, rs, cv), []).append(
                            (rotation_error_deg(res.T, T_gt), translation_error_m(res.T, T_gt), ms, res.iterations)
                        )
    print(
        "| profile | source points | tolerance | shrink iterations | robust scale | coarse above (voxels) | cases | RE p50 (deg) | RE max | TE p50 (cm) | "
        "TE max (cm) | ms p50 | iterations (mean) |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for (profile, n, tol, shrink, rs, cv), v in sorted(rows.items()):
        a = np.asarray(v)
        print(
            f"| {profile} | {n} | {tol:g} | {shrink} | {rs:.2f} | {cv or IcpConfig().coarse_radius_voxels:g} | {len(a)} | {np.median(a[:, 0]):.3f} | {a[:, 0].max():.3f} | "
            f"{100 * np.median(a[:, 1]):.2f} | {100 * a[:, 1].max():.2f} | {np.median(a[:, 2]):.1f} | {a[:, 3].mean():.1f} |"
        )


if __name__ == "__main__":
    main()
