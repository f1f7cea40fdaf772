"""The classical peer on the same cases: Open3D FPFH + RANSAC at the same 1024 points.

Same cases as ``equigspr evaluate`` (``model.data.cases.real_cases``: the real pairs under
known random motions, same seed), same preprocessing (``prepare_pair``: the network's
1024 points), same metrics (``model.geometry.metrics.evaluate_pair`` on the voxelised
clouds). RANSAC on feature matches (mutual filter off), 10k and 100k iterations,
confidence 0.999, edge-length and distance checkers.

Radii and threshold are in sample spacings of the 1024 points (at least one voxel). The
defaults (normals 3, FPFH 15, threshold 2.5) were tuned on these same cases at 10k and
100k iterations, which favours the peer. Open3D's tutorial values (normals 2, FPFH 5,
threshold 1.5) reach 13 % indoor and 22.5 % outdoor here; the tuned ones about 80 % and
50 % at 100k (``docs/results.md``).

Open3D is a benchmark-only dependency (never needed to serve); it needs Debian's
libusb-1.0-0. Run in an environment that has it, with this repository on PYTHONPATH:

    apt-get install -y libusb-1.0-0
    python3 -m venv /tmp/o3d && /tmp/o3d/bin/pip install open3d==0.20.0 -e .
    /tmp/o3d/bin/python benchmarks/open3d_peer.py --motions 10 --out docs/open3d_peer.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from model.data.cases import real_cases
from model.geometry.correspondence import sample_spacing
from model.geometry.metrics import evaluate_pair
from model.geometry.preprocess import prepare_pair
from model.geometry.profiles import get_profile
from model.training.evaluate import DEFAULT_PAIRS, markdown_table, summarise


def fpfh(points: np.ndarray, spacing: float, normal_radius: float, feature_radius: float):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius * spacing, max_nn=30))
    f = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=feature_radius * spacing, max_nn=100)
    )
    return pcd, f


def ransac(src, tgt, fs, ft, threshold: float, iterations: int) -> np.ndarray:
    reg = o3d.pipelines.registration
    res = reg.registration_ransac_based_on_feature_matching(
        src,
        tgt,
        fs,
        ft,
        False,
        threshold,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(threshold)],
        reg.RANSACConvergenceCriteria(iterations, 0.999),
    )
    return np.asarray(res.transformation)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=Path, default=DEFAULT_PAIRS)
    ap.add_argument("--motions", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iterations", type=int, nargs="+", default=[10_000, 100_000])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--normal-radius", type=float, default=3.0, help="in sample spacings")
    ap.add_argument("--feature-radius", type=float, default=15.0, help="FPFH radius, in sample spacings")
    ap.add_argument("--threshold", type=float, default=2.5, help="RANSAC inlier distance, in sample spacings")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    o3d.utility.random.seed(args.seed)
    rows = []
    for case in real_cases(args.pairs, args.motions, args.seed):
        prof = get_profile(case.profile)
        src, tgt, origin = case.load()
        t0 = time.perf_counter()
        pair = prepare_pair(src, tgt, prof, source_origin=origin)
        sp = max(sample_spacing(pair.source.caller_points), prof.voxel_size)
        ps, fs = fpfh(pair.source.caller_points, sp, args.normal_radius, args.feature_radius)
        pt, ft = fpfh(pair.target.caller_points, sp, args.normal_radius, args.feature_radius)
        t1 = time.perf_counter()
        tree = cKDTree(pair.target.voxels)
        for it in args.iterations:
            t2 = time.perf_counter()
            T = ransac(ps, pt, fs, ft, args.threshold * sp, it)
            t3 = time.perf_counter()
            m = evaluate_pair(T, case.T_target_source, pair.source.voxels, pair.target.voxels, prof, tree)
            rows.append(
                {
                    "case": case.id,
                    "profile": case.profile,
                    "method": f"open3d-fpfh-ransac-{it // 1000}k",
                    **m.as_dict(),
                    "time_ms": (t1 - t0 + t3 - t2) * 1e3,
                }
            )
        print(
            case.id,
            " ".join(f"{r['method']}:{'ok' if r['success'] else 'fail'}" for r in rows[-len(args.iterations) :]),
            flush=True,
        )
    summary = summarise(rows, "real")
    print(markdown_table(summary))
    if args.out:
        args.out.write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
