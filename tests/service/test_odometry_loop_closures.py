"""``equigspr odometry --loop-closures`` on the dev KITTI scans 0, 1, 5 (in-process): the
previous motion as each step's guess, the loop 5 -> 0 registered from its chained pose,
the GTSAM-optimised trajectory against the ground truth, and the merged map (PLY)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import service.client_args as client_args
from service.client import load_points
from service.client_cli import main
from service.local import DEFAULT_MODELS_DIR, LocalRegistrar
from tests.conftest import SHARED_DATA
from tests.service.reporting import REPORTING

pytest.importorskip("gtsam")


def _read_kitti(path: Path) -> np.ndarray:
    rows = np.loadtxt(path).reshape(-1, 3, 4)
    return np.concatenate([rows, np.tile([0.0, 0.0, 0.0, 1.0], (len(rows), 1, 1))], axis=1)


@pytest.mark.slow
def test_odometry_with_loop_closures_writes_an_optimised_trajectory_and_a_merged_map(
    real_pairs, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    if not (DEFAULT_MODELS_DIR / "outdoor.onnx").exists():
        pytest.skip("no shipped outdoor model")
    scans = tmp_path / "scans"
    scans.mkdir()
    for k in (0, 1, 5):
        (scans / f"{k:06d}.bin").symlink_to(SHARED_DATA / "kitti-00" / f"{k:06d}.bin")
    # the verification reports without refusing: this test is about the graph (the
    # verification's refusals are tested with it)
    guesses: list[bool] = []

    class Recording(LocalRegistrar):
        def register(self, *a, **kw):
            guesses.append(kw.get("initial_guess") is not None)
            return super().register(*a, **kw)

    monkeypatch.setattr(client_args, "registrar", lambda args: Recording(config=REPORTING))
    out = tmp_path / "run" / "poses.txt"
    code = main(
        [
            "odometry",
            str(scans),
            "--out",
            str(out),
            "--loop-closures",
            "--loop-min-gap",
            "2",
            "--loop-radius",
            "20",
            "--no-progress",
        ]
    )
    text = capsys.readouterr().out
    assert code == 0, text
    assert "1 proposed" in text and "1 accepted" in text, text
    # step 1 -> 0 has no previous motion; 5 -> 1 gets 1 -> 0's; the loop gets its chained pose
    assert guesses == [False, True, True]
    by_id = {p["id"]: p["T"] for p in real_pairs}
    truth = np.stack([np.eye(4), by_id["outdoor-1-0"], by_id["outdoor-5-0"]])
    optimised = _read_kitti(out.with_name("poses.optimised.txt"))
    assert optimised.shape == (3, 4, 4)
    assert np.abs(optimised[:, :3, 3] - truth[:, :3, 3]).max() < 0.10
    assert out.with_name("poses.optimised.tum").read_text().count("\n") == 3
    cloud = load_points(out.with_suffix(".ply"))
    assert 10_000 < len(cloud) < 100_000  # three 120k-point scans on one 0.3 m grid
