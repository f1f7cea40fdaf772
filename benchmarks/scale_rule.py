"""At which size should an indoor pair run at the outdoor scale? Indoor pairs registered
by the network alone (``correspondence`` + ICP) at each profile's scale, by cloud extent (a table).

For the indoor generalisation sets of ``model.data.synthetic_cases`` (``--sets``, rooms,
offices, scanned halls, held-out cameras, low overlap) and the dev indoor pairs: each
pair is prepared, run through the network and refined at the indoor scale (5 cm voxels,
the indoor model) and at the outdoor scale (30 cm, the outdoor model), scored by the
indoor success thresholds. ``extent`` is ``profile_inference.survey_cloud``'s (90th
percentile distance from the median point), the smaller of the two clouds'. The rule
it informs is ``profile_inference.run_profile`` (``coarse_extent_m``).

    .venv/bin/python benchmarks/scale_rule.py [--per-set 6] [--seed 7] [--models service/models]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from model.data.cases import real_cases
from model.data.synthetic_cases import generalisation_sets, synthetic_cases
from model.engine.onnx_engine import OnnxEngine
from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.profiles import get_profile
from model.registration.errors import RegistrationError
from model.registration.pipeline import Options, Pipeline
from model.registration.profile_inference import survey_cloud
from model.runtime.blas import limit_blas_threads

ROOT = Path(__file__).resolve().parents[1]
BINS = [(0.0, 2.0), (2.0, 3.5), (3.5, 5.0), (5.0, 7.0), (7.0, float("inf"))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--per-set", type=int, default=6)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--sets", nargs="*", default=None, help="default: every indoor generalisation set")
    ap.add_argument("--models", type=Path, default=ROOT / "service" / "models")
    args = ap.parse_args()
    limit_blas_threads(1)
    indoor = get_profile("indoor")
    engines = {
        p: OnnxEngine(args.models / f"{p}.onnx", providers=["CPUExecutionProvider"]) for p in ("indoor", "outdoor")
    }
    pipes = {p: Pipeline.for_model(p, e.info) for p, e in engines.items()}
    sets = args.sets or sorted(generalisation_sets("indoor"))
    cases = synthetic_cases("indoor", args.per_set, args.seed, sets=sets)
    cases += [c for c in real_cases(ROOT.parent / "shared" / "data" / "pairs.json", 2) if c.profile == "indoor"]
    rows = []
    print("| case | extent source / target (m) | indoor scale | outdoor scale |")
    print("|---|---|---|---|")
    for case in cases:
        src, tgt, origin = case.load()
        extent = (survey_cloud(src, pattern=False).extent_m, survey_cloud(tgt, pattern=False).extent_m)
        ok = {}
        for scale, pipe in pipes.items():
            try:
                prepared = pipe.prepare(src, tgt, origin)
                res = pipe.finish(
                    prepared, pipe.infer(engines[scale], prepared), Options("correspondence", True, min_fitness=0.0)
                )
                T = res.T_target_source
                ok[scale] = bool(
                    indoor.success(
                        rotation_error_deg(T, case.T_target_source), translation_error_m(T, case.T_target_source)
                    )
                )
            except RegistrationError:  # e.g. too few voxels at 30 cm
                ok[scale] = False
        rows.append((min(extent), ok))
        mark = {True: "right", False: "wrong"}
        print(
            f"| {case.id} | {extent[0]:.1f} / {extent[1]:.1f} | {mark[ok['indoor']]} | {mark[ok['outdoor']]} |",
            flush=True,
        )
    print("\n| smaller extent (m) | pairs | RR indoor scale | RR outdoor scale |")
    print("|---|---:|---:|---:|")
    for lo, hi in BINS:
        sel = [ok for e, ok in rows if lo <= e < hi]
        if sel:
            rr = {s: 100 * np.mean([o[s] for o in sel]) for s in ("indoor", "outdoor")}
            print(f"| {lo:.1f}-{hi:.1f} | {len(sel)} | {rr['indoor']:.0f} % | {rr['outdoor']:.0f} % |")


if __name__ == "__main__":
    main()
