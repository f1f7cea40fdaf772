"""Calibration data for the verification stage, and the fit of its confidence.

``collect`` registers synthetic pairs with known ground truth (``model.data.synthetic_cases``:
heldout sensors, low overlap, baselines, every scene type; and the generator's default
draw; seeds far from training's)
in several variants, each with both of ``hybrid``'s candidates (the network's
correspondence pose and the classical FPFH pose, each refined by ICP), and writes one
row per refined candidate: its cues (``model.registration.verification.measure``) and
whether it is right (the profile's RE / TE thresholds). Where the ground truth is known,
one more row (solver ``oracle``): ICP from the ground truth, with the solver cues the
network's matches give at that pose; it adds right poses to fit on (the shipped models
find few on the harder sets) and never counts as one of today's answers. Variants:

- ``full``: the pair as generated (moved by a random rigid motion);
- ``half``, ``quarter``: the source cut to x (and y) above its median (partial scans);
- ``cross-scene``: this pair's source against another pair's target (no right pose);
- ``cross-domain`` (outdoor only): an indoor fragment against an outdoor scan, under
  the outdoor profile (a small source on a large target; no right pose).

Rows are appended as JSON lines (resumable: pairs already in the file are skipped), each
with the digest of the model that made it; ``fit`` uses the rows of the shipped models only.
``fit`` fits one logistic model per profile (``verification.fit_logistic``) on those
rows and picks each profile's threshold: the highest confidence that keeps
``--keep`` (default 95 %) of the right poses that pass today's acceptance, then writes
the table (``model/registration/verification/calibration.json``). Rows with a known
free-space cue enter twice, with and without it, so the model also holds where a
caller sends no sensor origins. The dev pairs of ../shared/data are never used here:
they are the test (``benchmarks/verification_table.py``).

    python benchmarks/verification_calibrate.py collect --profile indoor --per-set 6 \\
        --rows /work/wip/cache/verification/indoor.jsonl
    python benchmarks/verification_calibrate.py fit --rows /work/wip/cache/verification/*.jsonl
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from model.engine.onnx_engine import OnnxEngine  # noqa: E402
from model.geometry.correspondence import mutual_matches  # noqa: E402
from model.geometry.metrics import rotation_error_deg, translation_error_m  # noqa: E402
from model.geometry.transforms import make_transform, transform_points  # noqa: E402
from model.registration import RegistrationConfig  # noqa: E402
from model.registration.acceptance import nearest_rigid, poses_apart, score  # noqa: E402
from model.registration.candidate import Candidate  # noqa: E402
from model.registration.errors import RegistrationError  # noqa: E402
from model.registration.pair_cache import PairCache  # noqa: E402
from model.registration.pipeline import Pipeline  # noqa: E402
from model.registration.refinement import refine  # noqa: E402
from model.registration.solvers import SOLVERS  # noqa: E402
from model.registration.verification import (  # noqa: E402
    CALIBRATION_PATH,
    FEATURES,
    SIGNS,
    Calibration,
    ProfileModel,
    fit_logistic,
)
from model.registration.verification.cues import measure  # noqa: E402

MODELS = REPO / "service" / "models"
DEFAULT_ROWS = Path("/work/wip/cache/verification/rows.jsonl")  # outside the repository


def _oracle_candidate(pair, out, cache: PairCache, T_gt_caller: np.ndarray, found: list):
    """ICP from the ground truth, with the solver cues the correspondence solver would
    report for that pose: its mutual feature matches within its inlier threshold there,
    and as runner-up the solver's own pose where that lies apart (else its runner-up).
    Labelled by the ground truth like any row; never one of today's answers (``picked``
    false): it adds right poses to fit on, not answers to count."""
    T_loc = (
        make_transform(np.eye(3), -pair.target.frame_origin)
        @ T_gt_caller
        @ make_transform(np.eye(3), pair.source.frame_origin)
    )
    with np.errstate(all="ignore"):
        T = refine(pair, T_loc, cache, RegistrationConfig().icp).T
    if not np.isfinite(T).all():
        return None
    T = nearest_rigid(T)
    i, j, _ = mutual_matches(out.source_features[0], out.target_features[0])
    thr = 1.5 * max(cache.source_spacing, pair.profile.voxel_size)
    ps, pt = pair.source.local_points[i].astype(np.float64), pair.target.local_points[j].astype(np.float64)
    d = np.linalg.norm(ps @ T[:3, :3].T + T[:3, 3] - pt, axis=1)
    n_in = int((d < thr).sum())
    corr = [c for c, _, _ in found if c.chosen == "correspondence"]
    second = 0
    if corr:
        c = corr[0]
        re, te = poses_apart(c.T, T, ps.mean(axis=0) if len(ps) else np.zeros(3))
        second = c.n_inliers if (re > 10.0 or te > 3 * thr) else c.second_inliers
    cand = Candidate(T, "oracle", n_correspondences=len(i), inlier_ratio=n_in / max(len(i), 1), second_inliers=second)
    fit, _ = score(pair, T, cache, RegistrationConfig().acceptance)
    return (cand, T, fit)


def candidates_of(
    pipe: Pipeline,
    engine: OnnxEngine,
    src,
    tgt,
    o_src,
    o_tgt,
    config: RegistrationConfig,
    T_gt_caller: np.ndarray | None = None,
):
    """[(solver, refined T (caller's frames), fitness, cues, picked)] of hybrid's two candidates on one pair, as hybrid
    would see them: the FPFH fitness is the correspondence pose's rival only where the
    correspondence pose does not confirm (``hybrid_accept_fitness``)."""
    prepared = pipe.prepare(src, tgt, o_src, o_tgt)
    out = pipe.infer(engine, prepared)
    pair = prepared.pair
    cache = PairCache(pair)
    found = []
    for name in ("correspondence", "fpfh"):
        try:
            c = SOLVERS[name].solve(pair, out, cache, config)
            if not c.has_pose:
                continue
            with np.errstate(all="ignore"):
                T = refine(pair, c.T, cache, config.icp).T
            if not np.isfinite(T).all():
                continue
            T = nearest_rigid(T)
        except (RegistrationError, ValueError, np.linalg.LinAlgError):
            continue
        fit, _ = score(pair, T, cache, config.acceptance)
        found.append((c, T, fit))
    if T_gt_caller is not None:  # the right pose as the network's solver would have reported it
        oracle = _oracle_candidate(pair, out, cache, T_gt_caller, found)
        if oracle is not None:
            found.append(oracle)
    rows = []
    confirmed = (
        bool(found)
        and found[0][0].chosen == "correspondence"
        and found[0][2] >= config.acceptance.hybrid_accept_fitness
    )
    for k, (c, T, fit) in enumerate(found):
        others = (
            ()
            if (confirmed and k == 0)
            else tuple(f for m, (o, _, f) in enumerate(found) if m != k and o.chosen != "oracle")
        )
        as_solver = "correspondence" if c.chosen == "oracle" else c.chosen
        cues = measure(
            pair,
            T,
            replace(c, others=others, chosen=as_solver),
            cache.target_index,
            prepared.origins,
            config.verification.max_points,
        )
        real = [x for x in found if x[0].chosen != "oracle"]
        best = max(real, key=lambda x: x[2]) if real else None
        picked = c.chosen != "oracle" and ((k == 0) if confirmed else (best is not None and c is best[0]))
        rows.append((c.chosen, pair.from_local(T), fit, cues, picked))  # the pose in the caller's frames
    return rows


def _cut(points: np.ndarray, how: str) -> np.ndarray:
    if how == "half":
        return points[points[:, 0] > np.median(points[:, 0])]
    if how == "quarter":
        return points[(points[:, 0] > np.median(points[:, 0])) & (points[:, 1] > np.median(points[:, 1]))]
    return points


def default_cases(profile: str, n: int, seed: int) -> list:
    """``n`` pairs of the generator's default draw (the training sensors and scenes, as
    the dev scans are), from evaluation seeds: the generalisation sets alone are harder
    than the service's usual input, and give few right poses to calibrate on."""
    from model.data.cases import random_motion
    from model.data.synthetic_cases import SEED_BASE, SyntheticCase

    rng = np.random.default_rng([seed, 7])
    return [
        SyntheticCase(f"default#{i}", profile, "default", SEED_BASE + 900_000 + i, {}, random_motion(rng, profile, 2.0))
        for i in range(n)
    ]


def collect(args: argparse.Namespace) -> None:
    from model.data.synthetic import make_pair
    from model.data.synthetic_cases import synthetic_cases

    rows_path = Path(args.rows)
    rows_path.parent.mkdir(parents=True, exist_ok=True)
    done = set()
    if rows_path.exists():
        done = {r["pair"] for r in load_rows(rows_path) if r.get("model") == model_digest(args.profile)}
    config = RegistrationConfig()
    prof = args.profile
    engines = {prof: OnnxEngine(MODELS / f"{prof}.onnx", providers=["CPUExecutionProvider"])}
    pipes = {prof: Pipeline.for_model(prof, engines[prof].info, config)}
    digest = model_digest(prof)
    cases = synthetic_cases(prof, per_set=args.per_set, seed=args.seed) + default_cases(
        prof, args.per_set * 3, args.seed
    )
    order = np.random.default_rng(args.seed).permutation(len(cases))  # sets interleaved: any prefix is spread
    previous = None
    indoor_pool: list[np.ndarray] = []
    if prof == "outdoor":
        engines["indoor"] = None  # type: ignore[assignment]
    t_start = time.time()
    with rows_path.open("a") as fh:
        for n, k in enumerate(order):
            if args.max_minutes and time.time() - t_start > 60 * args.max_minutes:
                break
            case = cases[k]
            p = make_pair(prof, case.seed, **case.make)
            M = case.motion
            src = transform_points(M, p.source).astype(np.float32)
            o_src = transform_points(M, np.asarray(p.source_origin, np.float64)[None])[0]
            T_gt = case.T_target_source
            variants = [("full", src, p.target, o_src, p.target_origin, T_gt)]
            for how in ("half", "quarter"):
                variants.append((how, _cut(src, how), p.target, o_src, p.target_origin, T_gt))
            if previous is not None:
                variants.append(("cross-scene", src, previous[0], o_src, previous[1], None))
            if prof == "outdoor":
                if not indoor_pool:
                    q = make_pair("indoor", case.seed + 7)
                    indoor_pool.append(q.source)
                variants.append(
                    (
                        "cross-domain",
                        indoor_pool.pop() + np.array([0.0, 0.0, -1.5], np.float32),
                        p.target,
                        None,
                        p.target_origin,
                        None,
                    )
                )
            previous = (p.target, p.target_origin)
            for variant, s, t, os_, ot, gt in variants:
                key = f"{case.id}/{variant}"
                if key in done:
                    continue
                try:
                    found = candidates_of(pipes[prof], engines[prof], s, t, os_, ot, config, gt)
                except RegistrationError as exc:
                    print(key, "skipped:", exc.code, flush=True)
                    continue
                for solver, T, fit, cues, picked in found:
                    re = te = float("nan")
                    right = False
                    if gt is not None:
                        re, te = rotation_error_deg(T, gt), translation_error_m(T, gt)
                        right = pipes[prof].profile.success(re, te)
                    fh.write(
                        json.dumps(
                            {
                                "pair": key,
                                "profile": prof,
                                "model": digest,
                                "set": case.set,
                                "variant": variant,
                                "solver": solver,
                                "picked": picked,
                                "right": bool(right),
                                "re_deg": re,
                                "te_m": te,
                                "passes_floor": fit >= config.acceptance.min_fitness,
                                "cues": cues.as_dict(),
                                "features": cues.features().tolist(),
                                "features_no_origin": cues.features(free_space=False).tolist(),
                            }
                        )
                        + "\n"
                    )
                fh.flush()
                print(n, key, [(r[0], round(r[2], 2)) for r in found], flush=True)


def model_digest(profile: str) -> str:
    """The first 16 hex digits of the SHA-256 of the profile's shipped model: rows
    remember which model made them, and ``fit`` uses only the current model's."""
    return hashlib.sha256((MODELS / f"{profile}.onnx").read_bytes()).hexdigest()[:16]


def load_rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def design(rows: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(X, y): each row, and again without its free-space cue where it has one."""
    X, y = [], []
    for r in rows:
        X.append(r["features"])
        y.append(r["right"])
        if r["features"] != r["features_no_origin"]:
            X.append(r["features_no_origin"])
            y.append(r["right"])
    return np.asarray(X, np.float64), np.asarray(y, np.float64)


def threshold_for(conf: np.ndarray, right: np.ndarray, keep: float) -> float:
    """The highest threshold that keeps ``keep`` of the right poses (conf >= threshold)."""
    c = np.sort(conf[right])
    if not len(c):
        return 0.5
    return float(c[int(np.floor((1.0 - keep) * len(c)))])


def fit(args: argparse.Namespace) -> None:
    digests = {p: model_digest(p) for p in ("indoor", "outdoor")}
    shipped = dict(digests)
    for item in args.model:  # rows of another model than the shipped one, on purpose
        prof, _, digest = item.partition("=")
        digests[prof] = digest
    rows = [r for path in args.rows for r in load_rows(Path(path)) if r.get("model") == digests[r["profile"]]]
    profiles = {}
    for prof in ("indoor", "outdoor"):
        rs = [r for r in rows if r["profile"] == prof]
        if not rs:
            raise SystemExit(f"no {prof} rows in {args.rows}")
        X, y = design(rs)
        mean, scale, coef, b = fit_logistic(X, y, l2=args.l2, signs=SIGNS)
        model = ProfileModel(FEATURES, mean, scale, coef, b, 0.5, X.min(axis=0), X.max(axis=0))
        # the threshold: keep --keep of today's right answers (the picked candidate, over the floor)
        today = [r for r in rs if r["picked"] and r["passes_floor"]]
        conf = np.array([model.confidence(np.asarray(r["features"])) for r in today])
        right = np.array([r["right"] for r in today], bool)
        thr = threshold_for(conf, right, args.keep)
        profiles[prof] = replace(model, threshold=thr)
        print(
            f"{prof}: {len(rs)} rows ({int(y.sum())} right of {len(y)} design rows), threshold {thr:.3f}; "
            f"today's answers: {right.sum()} right, {(~right).sum()} wrong; kept wrong "
            f"{int(((conf >= thr) & ~right).sum())}, kept right {int(((conf >= thr) & right).sum())}"
        )
        for f, w in zip(FEATURES, coef):
            print(f"  {f:18s} {w:+.3f}")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout
    prov = {
        "command": "python benchmarks/verification_calibrate.py fit " + " ".join(sys.argv[2:]),
        "fitted": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "git_commit": commit.strip(),
        "rows": {p: sum(r["profile"] == p for r in rows) for p in ("indoor", "outdoor")},
        "data": "synthetic pairs (model.data.synthetic_cases, seeds from SEED_BASE), variants full / half / "
        "quarter / cross-scene / cross-domain; dev pairs held out",
        "models": {
            p: f"service/models/{p}.onnx sha256 {d}..."
            + ("" if d == shipped[p] else f" (not the shipped model, sha256 {shipped[p]}...: refit on its rows)")
            for p, d in digests.items()
        },
        "keep": args.keep,
        "l2": args.l2,
    }
    out = Path(args.out)
    Calibration(1, prov, profiles).save(out)
    print("wrote", out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect")
    c.add_argument("--profile", choices=["indoor", "outdoor"], required=True)
    c.add_argument("--per-set", type=int, default=6)
    c.add_argument("--seed", type=int, default=18)
    c.add_argument("--rows", default=str(DEFAULT_ROWS))
    c.add_argument("--max-minutes", type=float, default=0.0, help="stop after this long (0: no limit)")
    f = sub.add_parser("fit")
    f.add_argument("--rows", nargs="+", default=[str(DEFAULT_ROWS)])
    f.add_argument("--keep", type=float, default=0.95)
    f.add_argument("--l2", type=float, default=1.0)
    f.add_argument("--out", default=str(CALIBRATION_PATH))
    f.add_argument(
        "--model",
        action="append",
        default=[],
        metavar="PROFILE=DIGEST",
        help="fit PROFILE on the rows of the model with this digest instead of the shipped one's",
    )
    args = ap.parse_args()
    collect(args) if args.cmd == "collect" else fit(args)


if __name__ == "__main__":
    main()
