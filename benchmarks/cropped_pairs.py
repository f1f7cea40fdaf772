"""Partial scans: how often is a wrong pose returned, and can its fitness tell? (a table)

Every real pair of ../shared/data is registered in-process with the shipped models
(``model.registration.register``: default solver, ICP) after cutting the
source down, as a scan of only part of the shared scene would be:

- ``none``: the whole source;
- ``half``: the source points with x above its median;
- ``quarter``: x and y above their medians;
- ``every 4th``: every fourth point (a sparser sensor; same extent).

Each cut is registered under ``--motions`` random rigid motions of the source (the
first is the identity). A pose counts as right within the profile's RE / TE
thresholds. ``refused`` counts pairs answered with no pose: ``hybrid`` found two
distinct poses that fit alike (``AmbiguousPoseError``), or the fitness is under the
service's default acceptance floor (``AcceptanceConfig.min_fitness``). ``returned wrong`` counts
wrong poses that pass both: those would be answered with 200.
``fitness at GT`` is the share of the cut source within tau at the ground-truth pose
(how much of it overlaps the target at all).

    python benchmarks/cropped_pairs.py [--motions 3] [--accept-fitness 0.65]

``--accept-fitness`` overrides ``hybrid``'s acceptance threshold
(``HYBRID_ACCEPT_FITNESS``) for the run, to compare thresholds.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from model.engine.onnx_engine import OnnxEngine
from model.geometry.metrics import fitness_and_rmse, rotation_error_deg, translation_error_m
from model.geometry.pointio import read_points
from model.geometry.preprocess import prepare_cloud
from model.geometry.profiles import PROFILES
from model.geometry.transforms import random_transform, transform_points
from model.registration import AcceptanceConfig, AmbiguousPoseError, RegistrationConfig, register

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
CUTS = ("none", "half", "quarter", "every 4th")


def cut(points: np.ndarray, how: str) -> np.ndarray:
    if how == "half":
        return points[points[:, 0] > np.median(points[:, 0])]
    if how == "quarter":
        return points[(points[:, 0] > np.median(points[:, 0])) & (points[:, 1] > np.median(points[:, 1]))]
    if how == "every 4th":
        return points[::4]
    return points


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--motions", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--accept-fitness",
        type=float,
        default=None,
        help=f"hybrid's acceptance threshold (default {AcceptanceConfig().hybrid_accept_fitness:g})",
    )
    args = ap.parse_args()
    acceptance = (
        AcceptanceConfig()
        if args.accept_fitness is None
        else AcceptanceConfig(hybrid_accept_fitness=args.accept_fitness)
    )
    config = RegistrationConfig(acceptance=acceptance)
    floor = acceptance.min_fitness
    print(f"hybrid acceptance threshold: {acceptance.hybrid_accept_fitness:g}\n")
    engines = {
        p: OnnxEngine(REPO / "service" / "models" / f"{p}.onnx", providers=["CPUExecutionProvider"])
        for p in ("indoor", "outdoor")
    }
    rng = np.random.default_rng(args.seed)
    rows: dict[tuple[str, str], list[tuple[bool, float, float]]] = {}
    for p in json.loads((DATA / "pairs.json").read_text()):
        prof = PROFILES[p["profile"]]
        src_all, tgt = read_points(DATA / p["source"]), read_points(DATA / p["target"])
        T_gt = np.asarray(p["T_target_source"], np.float64)
        tgt_vox = prepare_cloud(tgt, prof).voxels
        for how in CUTS:
            src = cut(src_all, how)
            gt_fit, _ = fitness_and_rmse(prepare_cloud(src, prof).voxels, tgt_vox, T_gt, prof.tau)
            for m in range(args.motions):
                M = np.eye(4) if m == 0 else random_transform(rng, 5.0 if prof.name == "outdoor" else 1.0)
                T_true = T_gt @ np.linalg.inv(M)
                try:
                    # no floor here: the table applies it, to show what it lets through
                    r = register(
                        transform_points(M, src), tgt, engines[prof.name], prof.name, config=config, min_fitness=0.0
                    )
                except AmbiguousPoseError:
                    rows.setdefault((prof.name, how), []).append((None, float("nan"), gt_fit))
                    continue
                right = (
                    rotation_error_deg(r.T_target_source, T_true) < prof.max_re_deg
                    and translation_error_m(r.T_target_source, T_true) < prof.max_te_m
                )
                rows.setdefault((prof.name, how), []).append((right, r.fitness, gt_fit))
    print(f"Wrong poses that pass the fitness floor ({floor:g}) would be returned by the service.\n")
    print(
        "| profile | cut | cases | right | refused | returned wrong | min fitness, right | max fitness, wrong | "
        "fitness at GT (range) |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---|")
    for (profile, how), v in rows.items():
        right = [f for ok, f, _ in v if ok and f >= floor]
        wrong = [f for ok, f, _ in v if ok is False and f >= floor]
        refused = sum(ok is None or f < floor for ok, f, _ in v)
        gts = [g for *_, g in v]
        print(
            f"| {profile} | {how} | {len(v)} | {len(right)} | {refused} | {len(wrong)} | "
            f"{min(right) if right else float('nan'):.2f} | {max(wrong) if wrong else float('nan'):.2f} | "
            f"{min(gts):.2f}-{max(gts):.2f} |"
        )


if __name__ == "__main__":
    main()
