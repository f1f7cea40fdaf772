"""The service's answers as a GTSAM pose graph on the dev KITTI scans 0, 1, 5 (in-process).

Edges: 1 -> 0 and 5 -> 1 (sequential; the second with the first's motion as its guess),
the loop 5 -> 0 registered from its chained odometry pose as the guess, each with the
answer's covariance as ``BetweenFactorPose3`` noise. Then a wrong loop proposal (the
chained pose moved by 29 deg and 4 m: a confused place recognition) is sent: the service
refuses it (``guess_mismatch``). Printed: the largest error of the three poses against
the ground truth for odometry alone, the optimised graph, and the graph with the wrong
edge forced in (the loop kernel on and off), plus each answer's predicted standard
deviations. The verification reports without refusing (``refuse: false``): the refusal
measured here is the guess's gate.

    python benchmarks/pose_graph_kitti.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import service.client_pose_graph as pg
from model.geometry.transforms import rotation_angle_deg
from model.registration import RegistrationConfig
from model.registration.information import se3_exp
from service.client import load_points
from service.client_errors import RequestError
from service.local import LocalRegistrar

#: the verification (where the pipeline has it) reports its confidence without refusing
REPORTING = RegistrationConfig(
    **({"verification": {"refuse": False}} if "verification" in RegistrationConfig.model_fields else {})
)
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _err(poses: np.ndarray, truth: np.ndarray) -> str:
    dt = max(float(np.linalg.norm(p[:3, 3] - g[:3, 3])) for p, g in zip(poses, truth))
    dr = max(float(rotation_angle_deg(p[:3, :3].T @ g[:3, :3])) for p, g in zip(poses, truth))
    return f"{dt * 100:.2f} cm / {dr:.3f} deg"


def main() -> None:
    gt = {p["id"]: np.asarray(p["T_target_source"]) for p in json.loads((DATA / "pairs.json").read_text())}
    truth = np.stack([np.eye(4), gt["outdoor-1-0"], gt["outdoor-5-0"]])
    clouds = [load_points(DATA / "kitti-00" / f"{k:06d}.bin") for k in (0, 1, 5)]
    with LocalRegistrar(config=REPORTING) as reg:
        r01 = reg.register(clouds[1], clouds[0], profile="outdoor")
        r12 = reg.register(
            clouds[2], clouds[1], profile="outdoor", initial_guess=r01.T_target_source, global_search=True
        )
        chained = np.stack([np.eye(4), r01.T_target_source, r01.T_target_source @ r12.T_target_source])
        r02 = reg.register(clouds[2], clouds[0], profile="outdoor", initial_guess=chained[2])
        wrong = chained[2] @ se3_exp(np.array([0.0, 0.0, 0.5, 4.0, 0.0, 0.0]))
        try:
            reg.register(clouds[2], clouds[0], profile="outdoor", initial_guess=wrong)
            refusal = "accepted (!)"
        except RequestError as exc:
            refusal = f"{exc.status} {exc.code}"
    print("| answer | guess verified | predicted std rot (deg) | predicted std trans (cm) |")
    print("|---|---|---|---|")
    for name, r in (("1 -> 0", r01), ("5 -> 1", r12), ("5 -> 0 (loop)", r02)):
        std = np.sqrt(np.diag(r.covariance))
        verified = None if r.guess is None else r.guess["verified"]
        print(f"| {name} | {verified} | {np.degrees(std[:3]).max():.4f} | {std[3:].max() * 100:.2f} |")
    print(f"\nwrong loop proposal 5 -> 0 (29 deg, 4 m off): {refusal}\n")
    edges = [pg.edge_of(0, 1, r01), pg.edge_of(1, 2, r12), pg.edge_of(0, 2, r02, loop=True)]
    forced = pg.Edge(0, 2, wrong, r02.covariance, loop=True)
    optimised, error = pg.optimise(chained, edges)
    with_wrong, _ = pg.optimise(chained, [*edges, forced])
    kernel, pg.LOOP_KERNEL = pg.LOOP_KERNEL, 1e9  # a kernel this wide is no kernel: plain least squares
    try:
        no_kernel, _ = pg.optimise(chained, [*edges, forced])
    finally:
        pg.LOOP_KERNEL = kernel
    print("| trajectory (scans 0, 1, 5) | largest error vs ground truth |")
    print("|---|---|")
    print(f"| odometry (chained 1 -> 0, 5 -> 1) | {_err(chained, truth)} |")
    print(f"| pose graph with the loop (final error {error:.2f}) | {_err(optimised, truth)} |")
    print(f"| + the wrong loop forced in, Cauchy kernel | {_err(with_wrong, truth)} |")
    print(f"| + the wrong loop forced in, no kernel | {_err(no_kernel, truth)} |")


if __name__ == "__main__":
    main()
