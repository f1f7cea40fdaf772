"""The initial guess's fast path against the whole pipeline, on the dev pairs (in-process).

For each pair of ../shared/data/pairs.json: ``model.registration.register`` with the
shipped ONNX model, without a guess and with the ground truth moved by a small motion
as the guess (``--guess-deg`` about a random axis, ``--guess-m`` in a random direction:
what an odometry prior is off by). Printed: the median total time of ``--repeats`` runs
of each, the speed-up, whether the guess verified (the ICP-only path), and the error of
both answers against the ground truth. The verification runs without refusing
(``refuse: false``), so both paths answer every pair and their times compare.

    python benchmarks/initial_guess_speed.py --repeats 3
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from model.engine.onnx_engine import OnnxEngine
from model.geometry.transforms import rotation_angle_deg
from model.registration import RegistrationConfig, RegistrationError, register
from model.registration.information import se3_exp
from service.client_points import load_points

#: the verification (where the pipeline has it) reports its confidence without refusing
REPORTING = RegistrationConfig(
    **({"verification": {"refuse": False}} if "verification" in RegistrationConfig.model_fields else {})
)
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
MODELS = Path(__file__).resolve().parents[1] / "service" / "models"


def _error(T: np.ndarray, gt: np.ndarray) -> str:
    return (
        f"{rotation_angle_deg(T[:3, :3].T @ gt[:3, :3]):.2f} deg / {np.linalg.norm(T[:3, 3] - gt[:3, 3]) * 100:.1f} cm"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--guess-deg", type=float, default=2.0)
    ap.add_argument("--guess-m", type=float, default=0.1)
    ap.add_argument("--threads", type=int, default=1, help="onnxruntime threads")
    args = ap.parse_args()
    config = REPORTING
    rng = np.random.default_rng(0)
    engines = {
        p: OnnxEngine(MODELS / f"{p}.onnx", providers=["CPUExecutionProvider"], threads=args.threads)
        for p in ("indoor", "outdoor")
    }
    print(
        f"load average {os.getloadavg()[0]:.1f}; {args.repeats} runs each; guess = truth moved by "
        f"{args.guess_deg:g} deg and {args.guess_m:g} m"
    )
    print("| pair | without guess (ms) | with guess (ms) | speed-up | guess verified | error without | error with |")
    print("|---|---|---|---|---|---|---|")
    speedups = []
    for p in json.loads((DATA / "pairs.json").read_text()):
        src, tgt = load_points(DATA / p["source"]), load_points(DATA / p["target"])
        gt = np.asarray(p["T_target_source"], np.float64)
        axis = rng.normal(size=3)
        direction = rng.normal(size=3)
        xi = np.concatenate(
            [
                axis / np.linalg.norm(axis) * np.radians(args.guess_deg),
                direction / np.linalg.norm(direction) * args.guess_m,
            ]
        )
        guess = gt @ se3_exp(xi)
        rows = {}
        for name, g in (("full", None), ("guess", guess)):
            times, res = [], None
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                try:
                    res = register(src, tgt, engines[p["profile"]], p["profile"], config=config, initial_guess=g)
                except RegistrationError as exc:
                    res = exc
                times.append((time.perf_counter() - t0) * 1e3)
            rows[name] = (float(np.median(times)), res)
        (t_full, r_full), (t_guess, r_guess) = rows["full"], rows["guess"]
        verified = getattr(getattr(r_guess, "guess", None), "verified", None)
        err_full = _error(r_full.T_target_source, gt) if hasattr(r_full, "T_target_source") else r_full.code
        err_guess = _error(r_guess.T_target_source, gt) if hasattr(r_guess, "T_target_source") else r_guess.code
        speedups.append(t_full / t_guess)
        print(
            f"| {p['id']} | {t_full:.0f} | {t_guess:.0f} | {t_full / t_guess:.1f}x | {verified} | {err_full} "
            f"| {err_guess} |",
            flush=True,
        )
    print(f"median speed-up {np.median(speedups):.1f}x; load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
