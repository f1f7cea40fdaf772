"""The verification stage measured: each cue alone, the combined confidence by threshold,
its calibration, and what it returns on the dev pairs (held out from the calibration).

Three parts, printed as markdown tables (docs/verification.md):

1. Synthetic pairs (the calibration rows of ``benchmarks/verification_calibrate.py``
   made with the shipped models, the candidate ``hybrid`` picks): each cue alone as a separator of right from wrong
   poses (ROC AUC), and the combined confidence, 5-fold cross-validated by pair, by
   threshold (precision, recall of today's right answers, wrong poses returned).
2. The dev pairs of ../shared/data, none of which the calibration saw, registered
   in-process (``model.registration.register``, default solver, ICP, the shipped
   models) with the verification reporting but not refusing (``refuse=False``):
   - ``pairs``, ``half``, ``quarter``, ``every 4th``: each pair, its cut source, under
     ``--motions`` rigid motions (the first the identity); LiDAR pairs with and without
     their sensor origins;
   - ``cross-domain``: each 3DMatch fragment against KITTI scan 0 and the small_gicp
     scan (``profile=outdoor``): no right pose exists; also through the stages without
     ``register``'s profile check (``survey_pair``), so that the verification alone is
     measured on them, without and with the scan's sensor origin;
   - ``degenerate``: 20k points on a line, and on a plane, against a dev target.
   Today's answers (every pose returned) against the answers at each threshold.
3. A reliability diagram (``--plot``, PNG): the confidence against the observed share
   of right poses, synthetic (cross-validated) and dev.

    python benchmarks/verification_table.py [--rows /work/wip/cache/verification/*.jsonl] \\
        [--motions 2] [--dev-cache /work/wip/cache/verification/dev.jsonl] [--plot docs/verification_reliability.png]

``--dev-cache`` keeps the dev registrations (rerun with ``--reuse-dev`` to reprint
without registering again; the confidence is recomputed from the stored cues with the
shipped calibration).
"""

from __future__ import annotations

import argparse
import json
import sys
import zlib
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.verification_calibrate import DEFAULT_ROWS, design, load_rows, model_digest  # noqa: E402
from model.registration.verification import FEATURES, SIGNS, ProfileModel, fit_logistic, load_calibration  # noqa: E402

DATA = REPO.parent / "shared" / "data"
THRESHOLDS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95)


def auc(score: np.ndarray, y: np.ndarray) -> float:
    """ROC AUC (ties count half): the chance a right pose scores above a wrong one."""
    pos, neg = score[y], score[~y]
    if not len(pos) or not len(neg):
        return float("nan")
    order = np.argsort(np.r_[pos, neg], kind="stable")
    ranks = np.empty(len(order))
    allv = np.r_[pos, neg][order]
    # average ranks of ties
    _, first, counts = np.unique(allv, return_index=True, return_counts=True)
    r = np.arange(1, len(allv) + 1, dtype=np.float64)
    for f, c in zip(first, counts):
        r[f : f + c] = r[f : f + c].mean()
    ranks[order] = r
    return float((ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def cross_validated(rows: list[dict], folds: int = 5, l2: float = 1.0) -> np.ndarray:
    """Each row's confidence from a model fitted on the other folds (split by pair)."""
    fold = np.array([zlib.crc32(r["pair"].split("/")[0].encode()) % folds for r in rows])
    conf = np.full(len(rows), np.nan)
    for k in range(folds):
        train = [r for r, f in zip(rows, fold) if f != k]
        if not train:
            continue
        X, y = design(train)
        mean, scale, coef, b = fit_logistic(X, y, l2=l2, signs=SIGNS)
        m = ProfileModel(FEATURES, mean, scale, coef, b, 0.5, X.min(axis=0), X.max(axis=0))
        for i in np.flatnonzero(fold == k):
            conf[i] = m.confidence(np.asarray(rows[i]["features"]))
    return conf


def pr_table(conf: np.ndarray, right: np.ndarray, title: str, thresholds=THRESHOLDS, mark: float | None = None) -> None:
    """Precision / recall by threshold over today's answers (``right`` per answer)."""
    print(f"\n{title}\n")
    print("| threshold | returned | right returned | wrong returned | precision | recall of today's right |")
    print("|---:|---:|---:|---:|---:|---:|")
    n_right = int(right.sum())
    ts = sorted(set(thresholds) | ({round(mark, 3)} if mark is not None else set()))
    for t in ts:
        keep = conf >= t
        r, w = int((keep & right).sum()), int((keep & ~right).sum())
        prec = r / (r + w) if r + w else float("nan")
        rec = r / n_right if n_right else float("nan")
        star = " (shipped)" if mark is not None and abs(t - round(mark, 3)) < 1e-9 else ""
        print(f"| {t:.3f}{star} | {r + w} | {r} | {w} | {prec:.3f} | {rec:.3f} |")


def synthetic_part(paths: list[str], models: list[str]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    digests = {p: model_digest(p) for p in ("indoor", "outdoor")}
    digests.update(item.partition("=")[::2] for item in models)  # as verification_calibrate.py fit --model
    rows = [r for p in paths for r in load_rows(Path(p)) if r.get("model") == digests[r["profile"]]]
    confs, rights, profs = [], [], []
    for prof in ("indoor", "outdoor"):
        rs = [r for r in rows if r["profile"] == prof]
        if not rs:
            continue
        conf_all = cross_validated(rs)
        picked = np.array([r["picked"] and r["passes_floor"] for r in rs])
        right = np.array([r["right"] for r in rs])
        n_pairs = len({r["pair"] for r in rs})
        print(
            f"\n### {prof}: {n_pairs} synthetic pair variants, {len(rs)} candidates, "
            f"{int(picked.sum())} answers today ({int((picked & right).sum())} right)\n"
        )
        print(
            "Each cue alone over today's answers (ROC AUC: the chance that a right pose scores above a wrong one; "
            "0.5 is chance, 1 separates perfectly):\n"
        )
        print("| cue | AUC |")
        print("|---|---:|")
        cues = {f: np.array([r["features"][i] for r in rs]) for i, f in enumerate(FEATURES)}
        cues["residual_median"] = -cues["residual_median"]  # lower is better
        cues["free_space"] = np.array(
            [-(r["cues"]["free_space"]) if np.isfinite(r["cues"]["free_space"]) else np.nan for r in rs]
        )
        cues["candidate_margin"] = np.array([r["cues"]["candidate_margin"] for r in rs])
        for f, v in cues.items():
            if f in ("free_space_known", "classical"):
                continue
            ok = picked & np.isfinite(v)
            note = "" if ok.sum() == picked.sum() else f" (on the {int(ok.sum())} with it)"
            print(f"| {f}{' (one-way fitness)' if f == 'fitness' else ''}{note} | {auc(v[ok], right[ok]):.3f} |")
        print(f"| **confidence (all cues, cross-validated)** | **{auc(conf_all[picked], right[picked]):.3f}** |")
        thr = load_calibration().model(prof).threshold
        pr_table(
            conf_all[picked], right[picked], f"Confidence by threshold, {prof} synthetic (cross-validated):", mark=thr
        )
        by = {}
        for r, c, k in zip(rs, conf_all, picked):
            if k:
                by.setdefault(r["variant"], []).append((r["right"], c))
        print(f"\nBy variant at the shipped threshold {thr:.3f} (today -> verified):\n")
        print("| variant | answers | right today | wrong today | right kept | wrong kept |")
        print("|---|---:|---:|---:|---:|---:|")
        for v, xs in sorted(by.items()):
            rr = np.array([a for a, _ in xs])
            cc = np.array([b for _, b in xs])
            print(
                f"| {v} | {len(xs)} | {int(rr.sum())} | {int((~rr).sum())} | {int((rr & (cc >= thr)).sum())} | "
                f"{int((~rr & (cc >= thr)).sum())} |"
            )
        confs.append(conf_all[picked])
        rights.append(right[picked])
        profs += [prof] * int(picked.sum())
    return (
        np.concatenate(confs) if confs else np.zeros(0),
        np.concatenate(rights) if rights else np.zeros(0, bool),
        profs,
    )


def dev_runs(motions: int, seed: int, only: set[str] | None = None) -> list[dict]:
    """Register every dev case (module docstring), or those of the groups ``only``; one
    dict per case (the motions are drawn alike either way)."""
    from model.engine.onnx_engine import OnnxEngine
    from model.geometry.metrics import rotation_error_deg, translation_error_m
    from model.geometry.pointio import read_points
    from model.geometry.profiles import PROFILES
    from model.geometry.transforms import random_transform, transform_points
    from model.registration import Options, Pipeline, RegistrationConfig, register
    from model.registration.config import VerificationConfig
    from model.registration.errors import RegistrationError

    config = RegistrationConfig(verification=VerificationConfig(refuse=False))
    engines = {
        p: OnnxEngine(REPO / "service" / "models" / f"{p}.onnx", providers=["CPUExecutionProvider"])
        for p in ("indoor", "outdoor")
    }
    rng = np.random.default_rng(seed)
    pairs = json.loads((DATA / "pairs.json").read_text())
    out: list[dict] = []

    pipes = {p: Pipeline.for_model(p, e.info, config) for p, e in engines.items()}

    def stages(src, tgt, prof, o_src, o_tgt):
        """The pipeline's stages without ``register``'s survey (its profile check)."""
        pipe = pipes[prof]
        prepared = pipe.prepare(src, tgt, o_src, o_tgt)
        return pipe.finish(prepared, pipe.infer(engines[prof], prepared), Options())

    def run(group, case, prof, src, tgt, T_true, o_src=None, o_tgt=None, survey=True):
        if only and group not in only:
            return
        rec = {"group": group, "case": case, "profile": prof}
        try:
            if survey:
                r = register(src, tgt, engines[prof], prof, config=config, source_origin=o_src, target_origin=o_tgt)
            else:
                r = stages(src, tgt, prof, o_src, o_tgt)
            rec.update(
                returned=True,
                confidence=r.confidence,
                fitness=r.fitness,
                winner=r.winner,
                features=r.cues.features().tolist(),
                verify_ms=r.timings_ms.get("verify"),
                total_ms=r.timings_ms.get("total"),
            )
            if T_true is None:
                rec["right"] = False
            else:
                re, te = rotation_error_deg(r.T_target_source, T_true), translation_error_m(r.T_target_source, T_true)
                rec.update(right=PROFILES[prof].success(re, te), re_deg=re, te_m=te)
        except RegistrationError as exc:
            rec.update(returned=False, code=exc.code, right=False)
        print(json.dumps(rec), flush=True)
        out.append(rec)

    cuts = {
        "pairs": lambda p: p,
        "half": lambda p: p[p[:, 0] > np.median(p[:, 0])],
        "quarter": lambda p: p[(p[:, 0] > np.median(p[:, 0])) & (p[:, 1] > np.median(p[:, 1]))],
        "every 4th": lambda p: p[::4],
    }
    for p in pairs:
        prof = p["profile"]
        src_all, tgt = read_points(DATA / p["source"]), read_points(DATA / p["target"])
        T_gt = np.asarray(p["T_target_source"], np.float64)
        for how, cut in cuts.items():
            src = cut(src_all)
            for m in range(motions):
                M = np.eye(4) if m == 0 else random_transform(rng, 5.0 if prof == "outdoor" else 1.0)
                T_true = T_gt @ np.linalg.inv(M)
                moved = transform_points(M, src).astype(np.float32)
                run(how, f"{p['id']}#{m}", prof, moved, tgt, T_true)
                if prof == "outdoor":  # LiDAR scans in their sensor frames: the origins are known
                    run(how, f"{p['id']}#{m} origins", prof, moved, tgt, T_true, M[:3, 3], np.zeros(3))
    frags = [q for q in pairs if q["source"].startswith("3dmatch")]
    scans = {"kitti-0": "kitti-00/000000.bin", "small-gicp": None}
    for q in pairs:
        if q["source"].startswith("lidar-small-gicp"):
            scans["small-gicp"] = q["target"]
    for name, path in scans.items():
        if path is None or not (DATA / path).exists():
            continue
        tgt = read_points(DATA / path)
        for f in sorted({q["source"] for q in frags} | {q["target"] for q in frags}):
            src = read_points(DATA / f)
            for m in range(motions):
                M = np.eye(4) if m == 0 else random_transform(rng, 5.0)
                moved = transform_points(M, src)
                run("cross-domain", f"{Path(f).stem} on {name}#{m}", "outdoor", moved, tgt, None)
                run(
                    "cross-domain, no profile check",
                    f"{Path(f).stem} on {name}#{m}",
                    "outdoor",
                    moved,
                    tgt,
                    None,
                    survey=False,
                )
                run(  # a LiDAR scan in its sensor frame: its origin is known, the fragment's is not
                    "cross-domain, no profile check, scan origin",
                    f"{Path(f).stem} on {name}#{m}",
                    "outdoor",
                    moved,
                    tgt,
                    None,
                    o_tgt=np.zeros(3),
                    survey=False,
                )
    line = np.c_[np.linspace(0, 20, 20000), np.zeros(20000), np.zeros(20000)].astype(np.float32)
    plane = np.c_[rng.uniform(0, 20, (20000, 2)), np.zeros(20000)].astype(np.float32)
    for p in pairs:
        if p["id"] in ("indoor-1-0", "outdoor-1-0") or p is pairs[-1]:
            tgt = read_points(DATA / p["target"])
            scale = 1.0 if p["profile"] == "outdoor" else 0.15
            for nm, g in (("line", line), ("plane", plane)):
                run("degenerate", f"{nm} vs {p['id']}", p["profile"], g * scale, tgt, None)
    return out


def dev_part(runs: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    cal = load_calibration()
    print("\n### Dev pairs (held out from the calibration)\n")
    groups = list(dict.fromkeys(r["group"] for r in runs))
    print(
        "Today (every pose the pipeline returns without the verification) and with the verification at each "
        "profile's shipped threshold " + ", ".join(f"{p} {cal.model(p).threshold:.3f}" for p in cal.profiles) + ":\n"
    )
    print(
        "| set | cases | right today | wrong today | refused today | right verified | wrong verified | "
        "refused verified | min conf. right | max conf. wrong |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    tot = np.zeros(6, int)
    for g in groups:
        rs = [r for r in runs if r["group"] == g]
        ret = [r for r in rs if r["returned"]]
        ok = [r for r in ret if r["confidence"] >= cal.model(r["profile"]).threshold]
        row = np.array(
            [
                sum(r["right"] for r in ret),
                sum(not r["right"] for r in ret),
                len(rs) - len(ret),
                sum(r["right"] for r in ok),
                sum(not r["right"] for r in ok),
                len(rs) - len(ok),
            ]
        )
        tot += row
        cr = [r["confidence"] for r in ret if r["right"]]
        cw = [r["confidence"] for r in ret if not r["right"]]
        print(
            f"| {g} | {len(rs)} | "
            + " | ".join(map(str, row))
            + f" | {min(cr) if cr else float('nan'):.3f} | {max(cw) if cw else float('nan'):.3f} |"
        )
    print(f"| **all** | {len(runs)} | " + " | ".join(f"**{v}**" for v in tot) + " | | |")
    for prof in ("indoor", "outdoor"):
        v = [r["verify_ms"] for r in runs if r.get("verify_ms") is not None and r["profile"] == prof]
        t = [r["total_ms"] for r in runs if r.get("total_ms") is not None and r["profile"] == prof]
        if v:
            print(
                f"\nverification stage, {prof}: median {np.median(v):.1f} ms, max {np.max(v):.1f} ms "
                f"(median total {np.median(t):.0f} ms; {len(v)} poses)"
            )
    ret = [r for r in runs if r["returned"]]
    conf = np.array([r["confidence"] for r in ret])
    right = np.array([r["right"] for r in ret], bool)
    for prof in ("indoor", "outdoor"):
        k = np.array([r["profile"] == prof for r in ret])
        if k.any():
            pr_table(
                conf[k],
                right[k],
                f"Confidence by threshold, dev {prof} (today's answers):",
                mark=cal.model(prof).threshold,
            )
    return conf, right


def reliability(parts: list[tuple[str, np.ndarray, np.ndarray]], path: Path, bins: int = 10) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect calibration")
    print("\nReliability (confidence bin: mean confidence, observed share right, count):\n")
    print("| set | bin | mean confidence | share right | n |")
    print("|---|---|---:|---:|---:|")
    edges = np.linspace(0, 1, bins + 1)
    for name, conf, right in parts:
        xs, ys, ns = [], [], []
        for lo, hi in zip(edges[:-1], edges[1:]):
            k = (conf >= lo) & ((conf < hi) | (hi == 1.0))
            if k.sum():
                xs.append(conf[k].mean())
                ys.append(right[k].mean())
                ns.append(int(k.sum()))
                print(f"| {name} | {lo:.1f}-{hi:.1f} | {xs[-1]:.3f} | {ys[-1]:.3f} | {ns[-1]} |")
        ax.plot(xs, ys, "o-", label=f"{name} (n={len(conf)})")
        for x, y, n in zip(xs, ys, ns):
            ax.annotate(str(n), (x, y), fontsize=7, textcoords="offset points", xytext=(3, -9))
    ax.set_xlabel("confidence")
    ax.set_ylabel("share of poses that are right")
    ax.set_title("Verification: reliability diagram")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"\nwrote {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--rows",
        nargs="+",
        default=[str(DEFAULT_ROWS.with_name("indoor.jsonl")), str(DEFAULT_ROWS.with_name("outdoor.jsonl"))],
    )
    ap.add_argument("--motions", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dev-cache", default=str(DEFAULT_ROWS.with_name("dev.jsonl")))
    ap.add_argument("--reuse-dev", action="store_true", help="reprint from --dev-cache without registering")
    ap.add_argument("--no-dev", action="store_true")
    ap.add_argument("--only", nargs="+", default=[], help="rerun only these dev groups (the rest from --dev-cache)")
    ap.add_argument("--plot", default="", help="write the reliability diagram here (PNG)")
    ap.add_argument(
        "--model",
        action="append",
        default=[],
        metavar="PROFILE=DIGEST",
        help="the synthetic rows of this model (as the calibration's fit --model)",
    )
    args = ap.parse_args()
    print(f"calibration: {json.dumps(load_calibration().provenance)}")
    s_conf, s_right, _ = synthetic_part(args.rows, args.model)
    parts = [("synthetic, cross-validated", s_conf, s_right)]
    if not args.no_dev:
        cache = Path(args.dev_cache)
        if args.reuse_dev and cache.exists():
            runs = [json.loads(line) for line in cache.read_text().splitlines() if line.strip()]
            cal = load_calibration()
            for r in runs:  # the confidence of the shipped calibration, from the stored cues
                if r["returned"]:
                    r["confidence"] = cal.model(r["profile"]).confidence(np.asarray(r["features"]))
        elif args.only:  # rerun these groups, keep the others' cached records
            old = [json.loads(line) for line in cache.read_text().splitlines() if line.strip()]
            runs = [r for r in old if r["group"] not in args.only] + dev_runs(args.motions, args.seed, set(args.only))
            cache.write_text("".join(json.dumps(r) + "\n" for r in runs))
        else:
            runs = dev_runs(args.motions, args.seed)
            cache.write_text("".join(json.dumps(r) + "\n" for r in runs))
        d_conf, d_right = dev_part(runs)
        parts.append(("dev pairs (held out)", d_conf, d_right))
    if args.plot:
        reliability(parts, Path(args.plot))


if __name__ == "__main__":
    main()
