"""How good are the correspondences? Ground-truth inlier share of the mutual matches of
the network features and of FPFH, per real pair (a table).

For each pair of ../shared/data/pairs.json (each under ``--motions`` random motions of
the source, as ``equigspr evaluate``): the network's mutual feature matches on the
1024 points, and the FPFH mutual matches on the voxels (``model.registration.fpfh_solver`` with
the default ``FpfhConfig``). A match is an inlier when the ground truth puts its source point within
the solver's inlier threshold of its target point.

Descriptor models get the dense keypoint descriptors as the pipeline computes them.
The last rows give each profile's mean inlier share and the network / FPFH ratio.

    .venv/bin/python benchmarks/match_inliers.py [--motions 3] [--models service/models]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from model.data.cases import real_cases
from model.engine.contract import needs_descriptors
from model.geometry.correspondence import mutual_matches, sample_spacing
from model.geometry.descriptors import keypoint_descriptors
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
    ap.add_argument(
        "--models", type=Path, default=ROOT / "service" / "models", help="folder with indoor.onnx and outdoor.onnx"
    )
    args = ap.parse_args()
    limit_blas_threads(1)
    from model.engine.onnx_engine import OnnxEngine

    engines: dict = {}
    shares: dict[str, list[tuple[float, float]]] = {}
    print("| case | network matches | network inliers (%) | FPFH matches | FPFH inliers (%) |")
    print("|---|---:|---:|---:|---:|")
    for case in real_cases(ROOT.parent / "shared" / "data" / "pairs.json", args.motions):
        if case.profile not in engines:
            engines[case.profile] = OnnxEngine(args.models / f"{case.profile}.onnx", providers=["CPUExecutionProvider"])
        src, tgt, origin = case.load()
        pair = prepare_pair(src, tgt, case.profile, source_origin=origin)
        engine = engines[case.profile]
        if needs_descriptors(engine):
            vs = pair.profile.voxel_size
            out = engine(
                pair.source.points[None],
                pair.target.points[None],
                keypoint_descriptors(pair.source.caller_points, pair.source.voxels, vs)[None],
                keypoint_descriptors(pair.target.caller_points, pair.target.voxels, vs)[None],
            )
        else:
            out = engine(pair.source.points[None], pair.target.points[None])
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
        shares.setdefault(case.profile, []).append((net, fp))
    for profile, rows in shares.items():
        net, fp = np.mean(rows, axis=0)
        print(f"| **{profile} mean ({len(rows)} cases)** | | {100 * net:.1f} | | {100 * fp:.1f} |")
    for profile, rows in shares.items():
        net, fp = np.mean(rows, axis=0)
        print(f"{profile}: network / FPFH inlier share = {net / max(fp, 1e-12):.2f}x")


if __name__ == "__main__":
    main()
