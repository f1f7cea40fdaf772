"""Where an exported encoder spends its time: onnxruntime's profiler, per op type (a table).

Runs ``NAME.encoder.onnx`` on one thread over the real clouds of the profile (after the
shared preprocessing) with ``SessionOptions.enable_profiling`` and aggregates the
kernel times of the profile's ``Node`` events per op type, and optionally per node.
Profiling adds a timestamp per kernel (about 4 us each here), so small kernels look
slower than they are: compare files with each other, not with ``encoder_ab.py``.

    python benchmarks/encoder_profile.py --profile outdoor service/models/outdoor.encoder.onnx [--nodes 15]
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import onnxruntime as ort
from encoder_ab import PAIRS, real_clouds


def profile_file(path: str, clouds: list[np.ndarray], runs: int, warmup: int = 5) -> tuple[dict, dict, float]:
    """(per op type: (ms per run, kernels per run), per node: ms per run, ms per run),
    over ``runs`` runs after ``warmup`` runs whose events are left out."""
    so = ort.SessionOptions()
    so.log_severity_level = 3
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.enable_profiling = True
    so.profile_file_prefix = str(Path(tempfile.gettempdir()) / "equigspr_encoder_profile")
    sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    for i in range(warmup + runs):
        sess.run(None, {"points": clouds[i % len(clouds)]})
    trace = sess.end_profiling()
    events = json.loads(Path(trace).read_text())
    os.remove(trace)
    starts = sorted(e["ts"] for e in events if e.get("cat") == "Session" and e["name"] == "model_run")
    t0 = starts[warmup]
    events = [e for e in events if e["ts"] >= t0]
    by_op: dict[str, float] = collections.Counter()
    count: dict[str, int] = collections.Counter()
    by_node: dict[str, float] = collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            by_op[e["args"]["op_name"]] += e["dur"]
            count[e["args"]["op_name"]] += 1
            by_node[e["name"][: -len("_kernel_time")]] += e["dur"]
    runs_ms = [e["dur"] / 1e3 for e in events if e.get("cat") == "Session" and e["name"] == "model_run"]
    ops = {op: (us / runs / 1e3, count[op] / runs) for op, us in by_op.items()}
    nodes = {n: us / runs / 1e3 for n, us in by_node.items()}
    return ops, nodes, float(np.median(runs_ms))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+")
    ap.add_argument("--profile", choices=["indoor", "outdoor"], required=True)
    ap.add_argument("--pairs", type=Path, default=PAIRS)
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--nodes", type=int, default=0, help="also list this many slowest nodes per file")
    args = ap.parse_args()

    n = ort.InferenceSession(args.files[0], providers=["CPUExecutionProvider"]).get_inputs()[0].shape[1]
    clouds = real_clouds(args.profile, args.pairs, n)
    results = [profile_file(f, clouds, args.runs) for f in args.files]

    ops = sorted({op for r in results for op in r[0]}, key=lambda op: -max(r[0].get(op, (0, 0))[0] for r in results))
    print(
        f"\n{args.profile}: {len(clouds)} real clouds, 1 thread, {args.runs} profiled runs; "
        "kernel ms per run (kernels per run)\n"
    )
    print("| op | " + " | ".join(f"`{f}`" for f in args.files) + " |")
    print("|---|" + "---:|" * len(args.files))
    for op in ops:
        cells = [f"{r[0][op][0]:.3f} ({r[0][op][1]:.0f})" if op in r[0] else "-" for r in results]
        print(f"| {op} | " + " | ".join(cells) + " |")
    print(
        "| all kernels | "
        + " | ".join(
            f"{sum(v[0] for v in r[0].values()):.2f} ({sum(v[1] for v in r[0].values()):.0f})" for r in results
        )
        + " |"
    )
    print("| run (profiled) | " + " | ".join(f"{r[2]:.2f}" for r in results) + " |")
    for f, r in zip(args.files, results):
        if args.nodes:
            print(f"\nslowest nodes of `{f}` (ms per run):")
            for name, ms in sorted(r[1].items(), key=lambda kv: -kv[1])[: args.nodes]:
                print(f"  {ms:7.3f}  {name}")


if __name__ == "__main__":
    main()
