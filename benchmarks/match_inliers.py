"""How good are the correspondences? Ground-truth inlier share of the mutual matches of
the network features and of FPFH, per real pair (a table).

For each pair of ../shared/data/pairs.json (each under ``--motions`` random motions of
the source, as ``equigspr evaluate``): the network's mutual feature matches on the
1024 points, and the FPFH mutual matches on the voxels (``model.registration.fpfh_solver`` with
the default ``FpfhConfig``). A match is an inlier when the ground truth puts its source point within
the solver's inlier threshold of its target point.

    .venv/bin/python benchmarks/match_inliers.py [--motions 3]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from model.data.cases import real_cases
from model.geometry.correspondence import mutual_matches, sample_spacing
from model.geometry.preprocess import prepare_pair
from model.geometry.transforms import transform_points
from model.registration import FpfhConfig
from model.registration.fpfh_solver import describe, description_grid
from model.runtime.blas import limit_blas_threads

ROOT = Path(__file__).resolve().parents[1]


def inlier_share(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, thr: float) -> float:
    return float(np.mean(np.linalg.norm(transform_points(T, src) - tgt, axis=1) < thr)) if len(src) else 0.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--motions", type=int, default=3)
    args = ap.parse_args()
    limit_blas_threads(1)
    from model.engine.onnx_engine import OnnxEngine

    engines: dict = {}
    print("| case | network matches | network inliers (%) | FPFH matches | FPFH inliers (%) |")
    print("|---|---:|---:|---:|---:|")
    for case in real_cases(ROOT.parent / "shared" / "data" / "pairs.json", args.motions):
        if case.profile not in engines:
            engines[case.profile] = OnnxEngine(ROOT / "service" / "models" / f"{case.profile}.onnx",
                                               providers=["CPUExecutionProvider"])
        src, tgt, origin = case.load()
        pair = prepare_pair(src, tgt, case.profile, source_origin=origin)
        out = engines[case.profile](pair.source.points[None], pair.target.points[None])
        sp, tp = pair.source.caller_points, pair.target.caller_points
        i, j, _ = mutual_matches(out.source_features[0], out.target_features[0])
        thr = 1.5 * max(sample_spacing(sp), pair.profile.voxel_size)  # as correspondence_pose
        net = inlier_share(sp[i], tp[j], case.T_target_source, thr)
        vs = pair.profile.voxel_size
        config = FpfhConfig()
        grid, (S, Tv) = description_grid((pair.source.voxels, pair.target.voxels), vs, config)
        fs, ft = describe(S, grid, config), describe(Tv, grid, config)
        a, b, _ = mutual_matches(fs, ft)
        fp = inlier_share(S[a], Tv[b], case.T_target_source, 2.25 * grid)  # as fpfh_pose
        print(f"| {case.id} | {len(i)} | {100 * net:.1f} | {len(a)} | {100 * fp:.1f} |")


if __name__ == "__main__":
    main()
