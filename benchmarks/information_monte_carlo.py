"""The information matrix against Monte Carlo: predicted covariance vs the spread of ICP poses.

Each trial redraws both clouds of a synthetic room (floor, four walls, two boxes; the
scene of tests/model/registration/test_information.py) with Gaussian noise, voxelises
them with the indoor profile, runs ICP as the pipeline's refine stage does (first
radius 3 x 1.5 voxels, last 1.5 voxels) from the truth perturbed by about 0.6 deg /
3.5 cm, and records the error ``e = Log(T_gt^-1 T)`` (GTSAM's right perturbation, rotation
first) and the predicted covariance. Printed per noise level and estimator: empirical
and predicted standard deviations (rotation in deg, translation in mm, the mean over
the three axes), their ratio, and the NEES (mean of e^T C^-1 e; 6 when consistent).

Estimators: ``shipped`` is ``pose_information`` (the M-estimator covariance of ICP's
robust cost); ``irls`` is the plain reweighted Gauss-Newton Hessian over the weighted
residual variance, for comparison.

    python benchmarks/information_monte_carlo.py --trials 30 --noise 0.005 0.01 0.02
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from model.geometry.icp import TargetIndex, point_to_plane_icp
from model.geometry.preprocess import prepare_pair
from model.geometry.profiles import PROFILES
from model.registration.information import pose_information, se3_exp, se3_log

ROOM = [
    ((0, 0, 0), (4, 0, 0), (0, 3, 0)),
    ((0, 0, 0), (4, 0, 0), (0, 0, 2.5)),
    ((0, 0, 0), (0, 3, 0), (0, 0, 2.5)),
    ((4, 0, 0), (0, 3, 0), (0, 0, 2.5)),
    ((1, 1, 0), (0.8, 0, 0), (0, 0, 0.7)),
    ((1, 1, 0.7), (0.8, 0, 0), (0, 0.6, 0)),
    ((1, 1, 0), (0, 0.6, 0), (0, 0, 0.7)),
    ((2.5, 2, 0), (0, 0.5, 0), (0, 0, 1.2)),
    ((2.5, 2, 1.2), (0.4, 0, 0), (0, 0.5, 0)),
]


def room(rng: np.random.Generator, n: int, noise: float) -> np.ndarray:
    P = np.asarray(ROOM, np.float64)
    areas = np.linalg.norm(np.cross(P[:, 1], P[:, 2]), axis=1)
    k = rng.choice(len(P), n, p=areas / areas.sum())
    u, v = rng.uniform(size=(2, n))
    pts = P[k, 0] + u[:, None] * P[k, 1] + v[:, None] * P[k, 2]
    return pts + rng.normal(scale=noise, size=pts.shape)


def irls_covariance(source: np.ndarray, target: TargetIndex, T: np.ndarray, radius: float) -> np.ndarray:
    """The plain IRLS estimate: (sum w J^T J)^-1 * sum w r^2 / (sum w - 6)."""
    src = np.asarray(source, np.float64)
    src = src[:: int(np.ceil(len(src) / 1000))] if len(src) > 1000 else src
    R, t = T[:3, :3], T[:3, 3]
    moved = src @ R.T + t
    d, j = target.tree.query(moved, distance_upper_bound=radius)
    ok = np.isfinite(d)
    n = target.normals(j[ok])
    r = np.einsum("ij,ij->i", moved[ok] - target.points[j[ok]], n)
    s = radius / 3
    w = (s * s / (s * s + r * r)) ** 2
    m = n @ R
    J = np.concatenate([np.cross(src[ok], m), m], axis=1)
    H = J.T @ (J * w[:, None])
    return np.linalg.inv(H) * float(np.sum(w * r * r) / (w.sum() - 6))


def run(noise: float, target_noise: float, trials: int, points: int, seed: int) -> dict[str, tuple]:
    prof = PROFILES["indoor"]
    vs = prof.voxel_size
    rng = np.random.default_rng(seed)
    T_gt = se3_exp(np.array([0.1, -0.2, 0.3, 0.5, -0.3, 0.2]))
    E, C = [], {"shipped": [], "irls": []}
    for _ in range(trials):
        tgt = room(rng, points, target_noise)
        src = (room(rng, points, noise) - T_gt[:3, 3]) @ T_gt[:3, :3]
        pair = prepare_pair(src, tgt, prof)
        index = TargetIndex(pair.target.voxels)
        start = T_gt @ se3_exp(rng.normal(scale=[0.01] * 3 + [0.02] * 3))
        res = point_to_plane_icp(pair.source.voxels, index, start, 4.5 * vs, 1.5 * vs, coarse_radius=3 * vs)
        E.append(se3_log(np.linalg.inv(T_gt) @ res.T))
        C["shipped"].append(pose_information(pair.source.voxels, index, res.T, 1.5 * vs).covariance)
        C["irls"].append(irls_covariance(pair.source.voxels, index, res.T, 1.5 * vs))
    E = np.array(E)
    emp = np.sqrt(np.diag(np.cov(E.T)))
    out = {}
    for name, covs in C.items():
        covs = np.array(covs)
        pred = np.sqrt(np.diag(covs.mean(axis=0)))
        nees = float(np.mean([e @ np.linalg.solve(c, e) for e, c in zip(E, covs)]))
        out[name] = (emp, pred, nees)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--points", type=int, default=20000, help="points per cloud before the 5 cm voxel grid")
    ap.add_argument("--noise", type=float, nargs="+", default=[0.005, 0.01, 0.02], help="m, std of each coordinate")
    ap.add_argument("--noise-free-target", action="store_true", help="also each level with a noise-free target")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print(
        "| noise (source / target) | estimator | rot std emp / pred (deg) | trans std emp / pred (mm) "
        "| std ratio emp/pred | NEES (6 = consistent) |"
    )
    print("|---|---|---|---|---|---|")
    levels = [(n, n) for n in args.noise] + ([(n, 0.0) for n in args.noise] if args.noise_free_target else [])
    for src_noise, tgt_noise in levels:
        t0 = time.perf_counter()
        res = run(src_noise, tgt_noise, args.trials, args.points, args.seed)
        for name, (emp, pred, nees) in res.items():
            rot_e, rot_p = np.degrees(emp[:3].mean()), np.degrees(pred[:3].mean())
            tr_e, tr_p = emp[3:].mean() * 1e3, pred[3:].mean() * 1e3
            ratio = float(np.mean(emp / pred))
            print(
                f"| {src_noise * 1e3:g} / {tgt_noise * 1e3:g} mm | {name} | {rot_e:.4f} / {rot_p:.4f} "
                f"| {tr_e:.2f} / {tr_p:.2f} | {ratio:.2f} | {nees:.1f} |",
                flush=True,
            )
        print(f"<!-- {args.trials} trials in {time.perf_counter() - t0:.0f} s -->", flush=True)


if __name__ == "__main__":
    main()
