"""Interleaved A/B latency of exported encoder files on one thread (a table; not a test).

The split engine runs one ``NAME.encoder.onnx`` per cloud on one core, so this is the
number that a change to the exported graph moves. The files are timed round by round
(each round: a few warm-up runs, then ``--runs`` timed runs of every file in turn), so
that the machine's drift (10 - 20 % over minutes here) hits every file alike; the table
gives the median and the range of the per-round medians. Inputs are the real clouds of
the profile in ``../shared/data/pairs.json`` after the shared preprocessing, so that the
neighbour search sees real point distributions. The outputs of every file are compared
with the first file's on the same inputs.

    python benchmarks/encoder_ab.py --profile outdoor A.encoder.onnx B.encoder.onnx [--rounds 30]
    # e.g. the shipped encoder against the one of an earlier commit:
    git show HEAD~3:service/models/outdoor.encoder.onnx > /tmp/old.encoder.onnx
    python benchmarks/encoder_ab.py --profile outdoor /tmp/old.encoder.onnx service/models/outdoor.encoder.onnx
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
from latency import DEFAULT_PAIRS as PAIRS
from latency import real_pairs


def real_clouds(profile: str, pairs_json: Path, n_points: int) -> list[np.ndarray]:
    """The preprocessed source and target clouds of every pair of ``profile``, (1, N, 3)."""
    return [
        c.points[None].astype(np.float32)
        for _, pair, _ in real_pairs(profile, pairs_json, n_points)
        for c in (pair.source, pair.target)
    ]


def session(path: str) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.log_severity_level = 3
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+", help="encoder files (inputs: points (B, N, 3))")
    ap.add_argument("--profile", choices=["indoor", "outdoor"], required=True)
    ap.add_argument("--pairs", type=Path, default=PAIRS)
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--runs", type=int, default=10, help="timed runs per file and round (over the clouds in turn)")
    args = ap.parse_args()

    sessions = [session(f) for f in args.files]
    n = sessions[0].get_inputs()[0].shape[1]
    clouds = real_clouds(args.profile, args.pairs, n)
    ref = [sessions[0].run(None, {"points": c}) for c in clouds]
    for f, s in zip(args.files[1:], sessions[1:]):
        diff = max(
            float(np.abs(a - b).max()) for c, r in zip(clouds, ref) for a, b in zip(s.run(None, {"points": c}), r)
        )
        print(f"{f}: max abs output difference from {args.files[0]}: {diff:.2e}")

    per_round: list[list[float]] = [[] for _ in sessions]
    for _ in range(args.rounds):
        for i, s in enumerate(sessions):
            for c in clouds[:2]:
                s.run(None, {"points": c})  # warm-up: caches and the arena after the other file
            ts = []
            for r in range(args.runs):
                c = clouds[r % len(clouds)]
                t0 = time.perf_counter()
                s.run(None, {"points": c})
                ts.append(time.perf_counter() - t0)
            per_round[i].append(float(np.median(ts)) * 1e3)

    print(f"\n{args.profile}: {len(clouds)} real clouds, 1 thread, {args.rounds} rounds x {args.runs} runs per file\n")
    print("| encoder file | median ms per cloud | range of round medians | vs first |")
    print("|---|---:|---:|---:|")
    base = float(np.median(per_round[0]))
    for f, r in zip(args.files, per_round):
        med = float(np.median(r))
        print(f"| `{f}` | {med:.2f} | {min(r):.2f}-{max(r):.2f} | {base / med:.2f}x |")


if __name__ == "__main__":
    main()
