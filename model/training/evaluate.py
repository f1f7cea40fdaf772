"""``equigspr evaluate``: the paper's metrics over real and synthetic pairs, per solver.

Cases: the real pairs of a pairs.json (``../shared/data``), each under ``--motions``
known random rigid motions of the source (``model.data.cases``), and optionally
``--synthetic`` held-out synthetic pairs. Methods: the regression head and the
correspondence solver, each with and without ICP, all from one network pass per case.
Columns as in the paper's tables: RE (deg) and TE (cm) averaged over successful cases
(PointDSC convention), RR, F1 (mean; definition in ``model.geometry.metrics``) and the
median time per pair (preprocess + network + solver (+ ICP)).
The engine is a PyTorch checkpoint (``--checkpoint``) or an ONNX file (``--onnx``).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from model.data.cases import Case, real_cases
from model.engine.contract import EngineOutput, ModelInfo, needs_descriptors
from model.geometry.metrics import PairMetrics, evaluate_pair
from model.geometry.profiles import get_profile
from model.registration import NoPoseError, Options, Pipeline
from model.registration.errors import RegistrationError
from model.registration.pair_cache import PairCache
from model.registration.solvers import SOLVER_NAMES
from model.registration.survey import survey_pair
from model.registration.worker_pool import geometry_pool, submitter
from model.runtime.blas import limit_blas_threads

__all__ = ["TorchEngine", "evaluate_cases", "summarise", "markdown_table", "main"]

#: every solver, without and with ICP
METHODS = tuple(m for name in SOLVER_NAMES for m in (name, f"{name}+icp"))
NOTES_MARKER = "<!-- notes: kept when the tables above are regenerated -->"
DEFAULT_PAIRS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "pairs.json"


class TorchEngine:
    """A PyTorch EquiGSPR as an ``Engine`` (numpy in, numpy out).

    ``needs_descriptors``: the network takes supplied per-point descriptors
    (``config.descriptor == "supplied"``), as a descriptor ONNX model does.
    """

    def __init__(self, net, threads: int | None = None):
        import torch

        self.torch = torch
        self.net = net.eval()
        self.needs_descriptors = getattr(net.config, "descriptor", "pointnet") == "supplied"
        if threads:
            torch.set_num_threads(threads)

    def __call__(
        self,
        source_points: np.ndarray,
        target_points: np.ndarray,
        source_descriptors: np.ndarray | None = None,
        target_descriptors: np.ndarray | None = None,
    ) -> EngineOutput:
        t = lambda a: None if a is None else self.torch.from_numpy(np.ascontiguousarray(a, np.float32))  # noqa: E731
        with self.torch.no_grad():
            o = self.net(t(source_points), t(target_points), t(source_descriptors), t(target_descriptors))
        return EngineOutput(
            o.quaternion.numpy(), o.translation.numpy(), o.source_features.numpy(), o.target_features.numpy()
        )


def pipeline_for(profile: str, engine) -> Pipeline:
    """The pipeline an engine is served with: its model's metadata where it has some."""
    info = getattr(engine, "info", None)
    if isinstance(info, ModelInfo):
        return Pipeline.for_model(profile, info)
    return Pipeline(profile, descriptors=needs_descriptors(engine))


def evaluate_cases(cases: list[Case], engines: dict, methods=METHODS, progress: bool = True) -> list[dict]:
    """One row per (case, method): metrics and time. ``engines`` maps profile -> Engine.

    Every method runs the service's pipeline (``Pipeline.finish``) on one shared
    preparation and network pass, without the fitness floor (the metrics say whether the
    pose is right); a refusal (no pose) counts as a failure.
    """
    rows = []
    try:
        from tqdm import tqdm

        it = tqdm(cases, desc="evaluate", disable=not progress)
    except ImportError:  # pragma: no cover
        it = cases
    pipes = {p: pipeline_for(p, e) for p, e in engines.items()}
    submit = submitter(geometry_pool())  # the pool as in the service
    for case in it:
        src, tgt, origin = case.load()
        t0 = time.perf_counter()  # the survey counts as preprocessing, as in the service
        scale = _scale(case.profile, src, tgt, engines)
        pipe = pipes[scale]
        prof = get_profile(case.profile)  # success and F1 by the case's own profile
        try:
            prepared = pipe.prepare(src, tgt, origin, submit=submit)
        except RegistrationError as exc:  # refused before the network (e.g. degenerate_geometry): no method answers
            ms = (time.perf_counter() - t0) * 1e3
            nan = float("nan")
            rows += [
                {
                    "case": case.id,
                    "profile": case.profile,
                    "method": method,
                    "re_deg": nan,
                    "te_m": nan,
                    "success": False,
                    "rmse_m": nan,
                    "precision": 0.0,
                    "recall": 0.0,
                    "f1": 0.0,
                    "n_gt_correspondences": 0,
                    "fitness": nan,
                    "time_ms": ms,
                    "network_ms": 0.0,
                    "solve_ms": 0.0,
                    "icp_ms": 0.0,
                    "candidate": "",
                    "scale": scale,
                    "refused": exc.code,
                }
                for method in methods
            ]
            continue
        t1 = time.perf_counter()
        out = pipe.infer(engines[scale], prepared)
        t2 = time.perf_counter()
        pair = prepared.pair
        tree = cKDTree(pair.target.voxels)  # the metrics' (caller's frame)
        local_tree = tree if not pair.target.frame_origin.any() else cKDTree(pair.target.local_voxels)
        for method in methods:
            solver, _, icp = method.partition("+")
            # each method computes its own target normals (timed); the pipeline's tree (local frame) is shared
            cache = PairCache(pair, submit, tree=local_tree)
            t3 = time.perf_counter()
            try:
                res = pipe.finish(prepared, out, Options(solver, bool(icp), min_fitness=0.0), cache=cache)
            except NoPoseError:  # no pose (e.g. hybrid's ambiguity refusal): a failure, as the service answers 422
                m, fit = _refused(case.T_target_source, pair, prof, tree), float("nan")
                solve_ms, icp_ms, candidate = (time.perf_counter() - t3) * 1e3, 0.0, ""
            else:
                m = evaluate_pair(
                    res.T_target_source, case.T_target_source, pair.source.voxels, pair.target.voxels, prof, tree
                )
                fit = res.fitness  # the service's fitness (<= 5000 source voxels)
                # ICP inside a solver (hybrid) counts as ICP, not as solving
                solve_ms, icp_ms = res.timings_ms["solve"], res.timings_ms["refine"]
                candidate = res.candidate
            rows.append(
                {
                    "case": case.id,
                    "profile": case.profile,
                    "method": method,
                    **m.as_dict(),
                    "fitness": fit,
                    "time_ms": (t2 - t0) * 1e3 + solve_ms + icp_ms,
                    "network_ms": (t2 - t1) * 1e3,
                    "solve_ms": solve_ms,
                    "icp_ms": icp_ms,
                    "candidate": candidate,
                    "scale": scale,
                }
            )
    return rows


def _scale(profile: str, source: np.ndarray, target: np.ndarray, engines: dict) -> str:
    """The profile a case runs at: the survey's scale (``profile_inference.run_profile``)
    where its model is loaded, as the service runs it, else the case's profile."""
    try:
        scale = survey_pair(source, target, profile).scale
    except RegistrationError:  # a case the service would refuse is still scored at its own profile
        return profile
    return scale if scale in engines else profile


def _refused(T_gt: np.ndarray, pair, prof, tree: cKDTree) -> PairMetrics:
    """The metrics of a case answered with no pose: a failure with no correspondences
    (F1 0), and the case's ground-truth correspondence count."""
    n_gt = evaluate_pair(T_gt, T_gt, pair.source.voxels, pair.target.voxels, prof, tree).n_gt_correspondences
    nan = float("nan")
    return PairMetrics(
        re_deg=nan, te_m=nan, success=False, rmse_m=nan, precision=0.0, recall=0.0, f1=0.0, n_gt_correspondences=n_gt
    )


def summarise(rows: list[dict], group: str = "") -> list[dict]:
    by = defaultdict(list)
    for r in rows:
        by[(r["profile"], r["method"])].append(r)
    out = []
    for (profile, method), rs in sorted(by.items()):
        ok = [r for r in rs if r["success"]]
        out.append(
            {
                "set": group,
                "profile": profile,
                "method": method,
                "cases": len(rs),
                "RE_deg": float(np.mean([r["re_deg"] for r in ok])) if ok else float("nan"),
                "TE_cm": float(np.mean([r["te_m"] for r in ok]) * 100) if ok else float("nan"),
                "RR": float(np.mean([r["success"] for r in rs])),
                "F1": float(np.mean([r["f1"] for r in rs])),
                "time_ms": float(np.median([r["time_ms"] for r in rs])),
                "time_p90_ms": float(np.percentile([r["time_ms"] for r in rs], 90)),
                # the budget: network plus solver (preprocessing and ICP excluded)
                **_net_solve(rs),
                # share of the cases answered by the classical candidate (hybrid's fallback)
                "fpfh_share": (
                    float(np.mean([r.get("candidate") == "fpfh" for r in rs]))
                    if all("candidate" in r for r in rs)
                    else float("nan")
                ),
            }
        )
    return out


def _net_solve(rs: list[dict]) -> dict:
    """Median and 90th percentile of network + solver time (NaN for peer rows, which have no network)."""
    if not all("network_ms" in r for r in rs):
        return {"net_solve_ms": float("nan"), "net_solve_p90_ms": float("nan")}
    v = [r["network_ms"] + r["solve_ms"] for r in rs]
    return {"net_solve_ms": float(np.median(v)), "net_solve_p90_ms": float(np.percentile(v, 90))}


def fitness_separation(rows: list[dict]) -> list[dict]:
    """Per (profile, method): the fitness (what the service returns) of successes and
    failures, to tell whether a fitness threshold can reject wrong poses."""
    by = defaultdict(list)
    for r in rows:
        if "fitness" in r:
            by[(r["profile"], r["method"])].append(r)
    out = []
    for (profile, method), rs in sorted(by.items()):
        ok = [r["fitness"] for r in rs if r["success"]]
        bad = [r["fitness"] for r in rs if not r["success"] and np.isfinite(r["fitness"])]
        refused = sum(not np.isfinite(r["fitness"]) for r in rs)  # no pose returned: nothing to score
        out.append(
            {
                "profile": profile,
                "method": method,
                "successes": len(ok),
                "failures": len(bad),
                "refused": refused,
                "min_fitness_success": min(ok) if ok else float("nan"),
                "max_fitness_failure": max(bad) if bad else float("nan"),
            }
        )
    return out


def markdown_table(summary: list[dict]) -> str:
    def ms(v: float | None) -> str:
        return "-" if v is None or v != v else f"{v:.0f}"

    lines = [
        "| set | profile | method | cases | RE (deg) | TE (cm) | RR (%) | F1 (%) | time p50 / p90 (ms) "
        "| network + solver p50 / p90 (ms) | FPFH pose (%) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summary:
        lines.append(
            f"| {s['set']} | {s['profile']} | {s['method']} | {s['cases']} | {s['RE_deg']:.2f} | "
            f"{s['TE_cm']:.1f} | {100 * s['RR']:.1f} | {100 * s['F1']:.1f} | "
            f"{ms(s['time_ms'])} / {ms(s.get('time_p90_ms'))} | "
            f"{ms(s.get('net_solve_ms'))} / {ms(s.get('net_solve_p90_ms'))} | "
            f"{ms(100 * s.get('fpfh_share', float('nan')))} |"
        )
    return "\n".join(lines)


def _engine_for(args: argparse.Namespace, profile: str):
    ckpt = getattr(args, f"{profile}_checkpoint", None)
    onnx = getattr(args, f"{profile}_onnx", None)
    if onnx:
        from model.engine.onnx_engine import OnnxEngine

        return OnnxEngine(onnx, providers=["CPUExecutionProvider"], threads=args.threads)
    if ckpt:
        from .train import load_checkpoint

        net, _ = load_checkpoint(ckpt)
        return TorchEngine(net, args.threads)
    return None


def main(args: argparse.Namespace) -> int:
    limit_blas_threads(1)  # as the service runs the geometric stages
    engines = {p: e for p in ("indoor", "outdoor") if (e := _engine_for(args, p)) is not None}
    if not engines:
        raise SystemExit("give --indoor-checkpoint/--outdoor-checkpoint or --indoor-onnx/--outdoor-onnx")
    cases = real_cases(args.pairs, args.motions, args.seed, profiles=sorted(engines))
    methods = tuple(getattr(args, "methods", None) or METHODS)
    rows = evaluate_cases(cases, engines, methods=methods, progress=not args.no_progress)
    summary = summarise(rows, "real")
    synthetic_summary: list[dict] = []
    if getattr(args, "synthetic", 0):
        from model.data.synthetic_cases import synthetic_cases

        syn = [c for p in sorted(engines) for c in synthetic_cases(p, args.synthetic, args.seed)]
        syn_rows = evaluate_cases(syn, engines, methods=methods, progress=not args.no_progress)
        for r in syn_rows:
            r["set"] = r["case"].partition("#")[0]
        for name in sorted({r["set"] for r in syn_rows}):
            synthetic_summary += summarise([r for r in syn_rows if r["set"] == name], name)
        rows += syn_rows
    for peer in args.peer or []:
        summary += json.loads(Path(peer).read_text())["summary"]
    table = markdown_table(summary)
    print(table)
    synthetic_table = ""
    if synthetic_summary:
        synthetic_table = markdown_table(synthetic_summary)
        print("\n" + synthetic_table)
    if args.markdown:
        import shlex
        import sys

        cmd = "equigspr evaluate " + " ".join(shlex.quote(a) for a in sys.argv[2:])
        md = Path(args.markdown)
        # hand-written notes below the marker survive a regeneration of the tables
        notes = md.read_text().partition(NOTES_MARKER)[2] if md.exists() else ""
        md.write_text(
            f"# Registration results\n\nMade by `{cmd}` on {len(cases)} cases (the real pairs of "
            f"`{args.pairs.name}`, each under {args.motions} known random rigid motions of the source, the first "
            "being the identity; `model.data.cases`). RE and TE are averaged over the successful cases, F1 over all "
            "(definitions in `model/geometry/metrics.py`); time is the median per pair: preprocessing, network, "
            "solver and ICP where named, on this machine's CPU.\n\n"
            + table
            + "\n"
            + "\n## Fitness of successes and failures\n\nThe service returns `fitness` (share of source voxels, at most 5000 of them evenly strided, "
            "with a target voxel within tau after alignment). Where the lowest fitness of a success is above the "
            "highest fitness of a failure, a threshold between them rejects every wrong pose here.\n\n"
            "Refused: cases answered with no pose (`hybrid`'s ambiguity check). The RR table above counts them as "
            "failures; here they are not among the failures, which all returned a pose.\n\n"
            "| profile | method | successes | failures | refused | min fitness of a success | max fitness of a failure |\n"
            "|---|---|---|---|---|---|---|\n"
            + "".join(
                f"| {f['profile']} | {f['method']} | {f['successes']} | {f['failures']} | {f['refused']} | "
                f"{f['min_fitness_success']:.3f} | {f['max_fitness_failure']:.3f} |\n"
                for f in fitness_separation(rows)
            )
            + (
                ""
                if not synthetic_table
                else f"\n## Generalisation: synthetic cases the training never saw\n\n{args.synthetic} cases per set "
                "(`model/data/synthetic_cases.py`): sensors of the heldout split (never drawn in training), indoor "
                "fragments overlapping by 25-40 %, outdoor scans 10-15 m apart with any heading change, and each "
                "scene type, each pair under a random rigid motion. Seeds start at 50,000,000, far from every "
                "training seed.\n\n" + synthetic_table + "\n"
            )
            + f"\nLoad average when the run ended: {os.getloadavg()[0]:.2f} ({os.cpu_count()} CPUs).\n"
            + (f"\n{NOTES_MARKER}{notes}" if notes else "")
        )
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(
            json.dumps(
                {
                    "args": {k: str(v) for k, v in vars(args).items() if k != "func"},
                    "summary": summary,
                    "synthetic_summary": synthetic_summary,
                    "rows": rows,
                },
                indent=1,
            )
        )
    return 0


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--indoor-checkpoint", type=Path)
    ap.add_argument("--outdoor-checkpoint", type=Path)
    ap.add_argument("--indoor-onnx", type=Path)
    ap.add_argument("--outdoor-onnx", type=Path)
    ap.add_argument("--pairs", type=Path, default=DEFAULT_PAIRS)
    ap.add_argument("--motions", type=int, default=10, help="random rigid motions per real pair")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, help="JSON with every row and the summary")
    ap.add_argument("--markdown", type=Path, help="write the table and the command to this markdown file")
    ap.add_argument("--peer", type=Path, action="append", help="JSON of benchmarks/open3d_peer.py to add to the table")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument(
        "--synthetic",
        type=int,
        default=0,
        metavar="N",
        help="also N cases of every generalisation set (model.data.synthetic_cases: heldout sensors, "
        "low overlap, long baselines, each scene type), in their own table",
    )
    ap.add_argument(
        "--methods", nargs="+", choices=METHODS, default=list(METHODS), help="methods to run (default: all)"
    )
