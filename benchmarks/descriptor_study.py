"""Which dense descriptor should the network's keypoints get? Raw descriptors, no
network: mutual-match inlier share and correspondence-solver recall on the dev pairs
(a table).

For each real pair of ../shared/data/pairs.json under ``--motions`` random motions
(``model.data.cases``), the 1024 network points are described on the whole voxel cloud
by each candidate, matched mutually by cosine similarity, and solved with the robust
Kabsch of ``model.geometry.correspondence`` (as ``solver=correspondence``, no ICP):

- ``fpfh-7.5v-32``: FPFH (Open3D's definition), radius 7.5 voxels, 32 neighbours,
  normals oriented toward the sensor origin (needs origins);
- ``fpfh-7.5v-64``: the same with 64 neighbours;
- ``keypoint-raw``: ``model.geometry.descriptors`` without the square root (histograms);
- ``keypoint``: ``model.geometry.descriptors`` as shipped (Hellinger map), intrinsic.

    .venv/bin/python benchmarks/descriptor_study.py [--motions 3]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from model.data.cases import real_cases
from model.geometry.correspondence import correspondence_pose, mutual_matches, sample_spacing
from model.geometry.descriptors import keypoint_descriptors
from model.geometry.fpfh import fpfh
from model.geometry.icp import estimate_normals
from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.preprocess import prepare_pair
from model.geometry.transforms import transform_points

ROOT = Path(__file__).resolve().parents[1]


def _fpfh_at(cloud, origin, voxel: float, neighbours: int) -> np.ndarray:
    V = cloud.voxels.astype(np.float64)
    tree = cKDTree(V)
    n = estimate_normals(V, tree=tree)
    o = np.zeros(3) if origin is None else np.asarray(origin, np.float64)
    n = np.where((np.einsum("ij,ij->i", n, o - V) < 0)[:, None], -n, n)
    return fpfh(V, n, 7.5 * voxel, max_neighbours=neighbours, tree=tree)[cloud.indices]


CANDIDATES = {
    "fpfh-7.5v-32": lambda c, o, v: _fpfh_at(c, o, v, 32),
    "fpfh-7.5v-64": lambda c, o, v: _fpfh_at(c, o, v, 64),
    "keypoint-raw": lambda c, o, v: keypoint_descriptors(c.caller_points, c.voxels, v) ** 2,
    "keypoint": lambda c, o, v: keypoint_descriptors(c.caller_points, c.voxels, v),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--motions", type=int, default=3)
    ap.add_argument("--pairs", type=Path, default=ROOT.parent / "shared" / "data" / "pairs.json")
    args = ap.parse_args()
    rows: dict[tuple[str, str], list] = {}
    for case in real_cases(args.pairs, args.motions):
        src, tgt, origin = case.load()
        pair = prepare_pair(src, tgt, case.profile, source_origin=origin)
        vs = pair.profile.voxel_size
        sp, tp = pair.source.caller_points, pair.target.caller_points
        thr = 1.5 * max(sample_spacing(sp), vs)
        for name, fn in CANDIDATES.items():
            t0 = time.perf_counter()
            fs = fn(pair.source, origin, vs)
            ms = (time.perf_counter() - t0) * 1e3
            ft = fn(pair.target, None, vs)
            i, j, _ = mutual_matches(fs, ft)
            inl = float(np.mean(np.linalg.norm(transform_points(case.T_target_source, sp[i]) - tp[j], axis=1) < thr))
            T, _ = correspondence_pose(sp, tp, fs, ft, vs)
            ok = pair.profile.success(
                rotation_error_deg(T, case.T_target_source), translation_error_m(T, case.T_target_source)
            )
            rows.setdefault((case.profile, name), []).append((inl, ok, ms))
    print(
        f"{args.motions} motions per dev pair; inliers: share of mutual matches within 1.5 sample spacings "
        "under the ground truth; RR: correspondence solver without ICP; ms: one cloud's descriptors\n"
    )
    print("| profile | descriptor | cases | inliers median (%) | inliers mean (%) | RR (%) | ms p50 |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for (profile, name), r in sorted(rows.items()):
        a = np.array(r, dtype=np.float64)
        print(
            f"| {profile} | {name} | {len(a)} | {100 * np.median(a[:, 0]):.1f} | {100 * a[:, 0].mean():.1f} | "
            f"{100 * a[:, 1].mean():.1f} | {np.median(a[:, 2]):.0f} |"
        )


if __name__ == "__main__":
    main()
