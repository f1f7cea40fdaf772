"""A real backend as the check: the service's answers on the dev KITTI scans 0, 1 and 5 as
a GTSAM pose graph (two sequential edges and a loop edge, each with the answer's
covariance as BetweenFactorPose3 noise), a deliberately wrong loop proposal that the
service refuses, and the optimised trajectory against the ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from model.geometry.transforms import rotation_angle_deg
from model.registration.information import se3_exp
from service.client import load_points
from service.client_errors import RequestError
from service.client_pose_graph import Edge, edge_of, loop_candidates, merged_map, optimise
from service.local import DEFAULT_MODELS_DIR, LocalRegistrar
from tests.conftest import SHARED_DATA
from tests.service.reporting import REPORTING

gtsam = pytest.importorskip("gtsam")

SCANS = (0, 1, 5)


@pytest.fixture(scope="module")
def kitti(real_pairs):
    if not (DEFAULT_MODELS_DIR / "outdoor.onnx").exists():
        pytest.skip("no shipped outdoor model")
    by_id = {p["id"]: p["T"] for p in real_pairs}
    clouds = [load_points(SHARED_DATA / "kitti-00" / f"{k:06d}.bin") for k in SCANS]
    # ground-truth poses of scans 0, 1, 5 in scan 0's frame
    truth = np.stack([np.eye(4), by_id["outdoor-1-0"], by_id["outdoor-5-0"]])
    return clouds, truth


def _errors(poses: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    dt = max(float(np.linalg.norm(p[:3, 3] - g[:3, 3])) for p, g in zip(poses, truth))
    dr = max(float(rotation_angle_deg(p[:3, :3].T @ g[:3, :3])) for p, g in zip(poses, truth))
    return dt, dr


@pytest.mark.slow
def test_the_service_answers_make_a_pose_graph_that_gtsam_optimises_onto_the_ground_truth(kitti) -> None:
    clouds, truth = kitti
    # the verification reports its confidence without refusing: the refusal under test here
    # is the initial guess's gate (the verification's own are tested with it)
    with LocalRegistrar(config=REPORTING) as reg:
        # sequential edges: scan k+1 (source) onto scan k (target), the odometry's motion as the guess
        r01 = reg.register(clouds[1], clouds[0], profile="outdoor")
        r12 = reg.register(
            clouds[2], clouds[1], profile="outdoor", initial_guess=r01.T_target_source, global_search=True
        )  # constant velocity is a prior, not a veto
        chained = np.stack([np.eye(4), r01.T_target_source, r01.T_target_source @ r12.T_target_source])
        # the loop proposal 5 -> 0 where odometry puts it: it verifies
        assert loop_candidates(chained, min_gap=2, radius=20.0) == [(0, 2)]
        r02 = reg.register(clouds[2], clouds[0], profile="outdoor", initial_guess=chained[2])
        assert r02.guess is not None and r02.guess["rotation_deviation_deg"] < 2.0
        # a wrong loop proposal (place recognition confused: 29 deg and 4 m off) is refused
        wrong = chained[2] @ se3_exp(np.array([0.0, 0.0, 0.5, 4.0, 0.0, 0.0]))
        with pytest.raises(RequestError) as refused:
            reg.register(clouds[2], clouds[0], profile="outdoor", initial_guess=wrong)
        assert refused.value.status == 422 and refused.value.code == "guess_mismatch"
        assert refused.value.field == "initial_guess"

    for r in (r01, r12, r02):
        cov = r.covariance
        assert cov is not None and cov.shape == (6, 6) and np.linalg.eigvalsh(cov).min() > 0
    edges = [edge_of(0, 1, r01), edge_of(1, 2, r12), edge_of(0, 2, r02, loop=True)]
    poses, error = optimise(chained, edges)
    dt, dr = _errors(poses, truth)
    # the ground truth is GICP-refined and itself good to about 0.5 cm / 0.03 deg (shared/data/README.md)
    assert dt < 0.10 and dr < 0.3, (dt, dr)
    assert error < 50.0, error  # chi2 / 2 of 3 edges x 6 dof: consistent, not a bent graph

    # the backend's own guard: the wrong proposal forced in anyway (with the loop answer's
    # covariance) is down-weighted by the loop edges' Cauchy kernel
    forced = [*edges, Edge(0, 2, wrong, r02.covariance, loop=True)]
    poses_forced, _ = optimise(chained, forced)
    dt_forced, dr_forced = _errors(poses_forced, truth)
    assert dt_forced < 0.25 and dr_forced < 1.0, (dt_forced, dr_forced)

    cloud = merged_map(clouds, poses, 0.3)
    assert cloud.dtype == np.float32 and cloud.shape[1] == 3
    # the three scans overlap: the merged map holds far fewer voxels than the three apart
    assert len(cloud) < 0.8 * sum(len(merged_map([c], np.eye(4)[None], 0.3)) for c in clouds)
