"""Where point-to-plane ICP settles when it starts at the ground truth: ours and Open3D's.

For the indoor pairs of ../shared/data, both ICPs start at the ground-truth pose; the
table gives the rotation / translation error of the pose they settle at. Where both
leave the ground truth by the same amount, the geometry's optimum and the ground truth
disagree (a floor for the RE of any ICP-refined result), not the solver.

Needs open3d (not a dependency of this project): run it in an environment that has it,

    PYTHONPATH=. python benchmarks/icp_open3d_fixed_point.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d

from model.geometry.icp import point_to_plane_icp
from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.pointio import read_points
from model.geometry.preprocess import clean_points, voxel_downsample
from model.geometry.profiles import PROFILES

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def main() -> None:
    reg = o3d.pipelines.registration
    print(
        "| pair | ours: RE deg / TE cm | Open3D point-to-plane, threshold 7.5 / 5 / 3 cm: RE deg | Open3D point-to-point, same: RE deg |"
    )
    print("|---|---|---|---|")
    for p in json.loads((DATA / "pairs.json").read_text()):
        if p["profile"] != "indoor":
            continue
        vs = PROFILES["indoor"].voxel_size
        src, _ = voxel_downsample(clean_points(read_points(DATA / p["source"])), vs)
        tgt, _ = voxel_downsample(clean_points(read_points(DATA / p["target"])), vs)
        T_gt = np.asarray(p["T_target_source"], np.float64)
        ours = point_to_plane_icp(src, tgt, T_gt, max_distance=3 * vs, min_distance=1.5 * vs).T
        s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(read_points(DATA / p["source"]).astype(np.float64)))
        t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(read_points(DATA / p["target"]).astype(np.float64)))
        s, t = s.voxel_down_sample(vs), t.voxel_down_sample(vs)
        t.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * vs, max_nn=30))
        crit = reg.ICPConvergenceCriteria(max_iteration=100)
        plane, point = [], []
        for thr in (1.5 * vs, vs, 0.6 * vs):
            plane.append(
                rotation_error_deg(
                    reg.registration_icp(
                        s, t, thr, T_gt, reg.TransformationEstimationPointToPlane(), crit
                    ).transformation,
                    T_gt,
                )
            )
            point.append(
                rotation_error_deg(
                    reg.registration_icp(
                        s, t, thr, T_gt, reg.TransformationEstimationPointToPoint(), crit
                    ).transformation,
                    T_gt,
                )
            )
        print(
            f"| {p['id']} | {rotation_error_deg(ours, T_gt):.2f} / {100 * translation_error_m(ours, T_gt):.1f} | "
            f"{' / '.join(f'{v:.2f}' for v in plane)} | {' / '.join(f'{v:.2f}' for v in point)} |"
        )


if __name__ == "__main__":
    main()
