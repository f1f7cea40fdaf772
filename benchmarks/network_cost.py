"""Cost of the Equi-GSPR network per registration pair: parameters, FLOPs, latency.

    .venv/bin/python benchmarks/network_cost.py [--profiles indoor outdoor] [--runs 10]
                                                [--threads T] [--onnxruntime]

For each profile (indoor: ball query r = 0.3 m; outdoor: kNN) it prints a table of the
parameter count and the FLOPs of one pair (batch 1, N = 1024, k = 16) per block, counted
by ``torch.utils.flop_counter.FlopCounterMode`` (matrix products only: elementwise work,
TopK, gathers and the 5x5 / 7x7 determinants are not counted, and they are what makes
the network memory-bound on a CPU), then the forward latency at batch 1 on the current
thread count (median and min of ``--runs``; with ``--onnxruntime`` also of the legacy
ONNX export, opset 17). Latency on a shared machine is noisy: benchmark on an idle one,
ideally with MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=100000000000 (see DESIGN.md).
"""

from __future__ import annotations

import argparse
import io
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.network import EquiGSPR, NetworkConfig, OnnxWrapper, count_parameters  # noqa: E402

# block name -> module-name prefixes (relative to EquiGSPR)
BLOCKS = {
    "graph (kNN / ball)": ["encoder.graph"],
    "descriptor (eq. 1)": ["encoder.descriptor"],
    "graph layers (eqs. 2-6)": ["encoder.layers"],
    "LRFT + similarity": ["lrft", "matcher"],
    "decoder": ["decoder"],
}


def toy_scan(rng: np.random.Generator, n: int, scale: float) -> torch.Tensor:
    """A centred surface-like cloud (floor and two walls), (1, n, 3) float32."""
    a = rng.uniform(-1.5, 1.5, (n, 2))
    sel = rng.integers(0, 3, n)
    p = np.zeros((n, 3))
    p[sel == 0] = np.c_[a[sel == 0], np.zeros((sel == 0).sum())]
    p[sel == 1] = np.c_[a[sel == 1, 0], np.full((sel == 1).sum(), 1.5), a[sel == 1, 1] + 1.5]
    p[sel == 2] = np.c_[np.full((sel == 2).sum(), -1.5), a[sel == 2]]
    p = p * scale + 0.005 * scale * rng.standard_normal(p.shape)
    return torch.from_numpy(p - p.mean(0)).float().unsqueeze(0)


def block_params(model: EquiGSPR) -> dict[str, int]:
    out = {}
    for block, prefixes in BLOCKS.items():
        out[block] = sum(
            p.numel() for name, p in model.named_parameters() if any(name.startswith(pre + ".") for pre in prefixes)
        )
    return out


def block_flops(model: EquiGSPR, src: torch.Tensor, tgt: torch.Tensor) -> tuple[dict[str, int], int]:
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(src, tgt)
    counts = {name: sum(v.values()) for name, v in counter.get_flop_counts().items()}
    root = type(model).__name__

    def flops_of(prefix: str) -> int:
        name = f"{root}.{prefix}"
        if name in counts:
            return counts[name]
        # a container that is never called itself (ModuleList): sum its direct children
        return sum(v for k, v in counts.items() if k.startswith(name + ".") and "." not in k[len(name) + 1 :])

    out = {block: sum(flops_of(pre) for pre in prefixes) for block, prefixes in BLOCKS.items()}
    return out, counts.get("Global", sum(out.values()))


def time_it(fn, runs: int) -> tuple[float, float]:
    for _ in range(3):
        fn()
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e3, min(ts) * 1e3


def onnx_latency(
    model: EquiGSPR, src: torch.Tensor, tgt: torch.Tensor, runs: int, threads: int
) -> tuple[float, float, float]:
    import onnxruntime as ort

    f = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            OnnxWrapper(model).eval(),
            (src, tgt),
            f,
            opset_version=17,
            dynamo=False,
            input_names=["source_points", "target_points"],
            output_names=list(OnnxWrapper.output_names),
        )
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    sess = ort.InferenceSession(f.getvalue(), so, providers=["CPUExecutionProvider"])
    feed = {"source_points": src.numpy(), "target_points": tgt.numpy()}
    with torch.no_grad():
        ref = OnnxWrapper(model)(src, tgt)
    err = max(float(np.abs(o - r.numpy()).max()) for o, r in zip(sess.run(None, feed), ref))
    med, best = time_it(lambda: sess.run(None, feed), runs)
    return med, best, err


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profiles", nargs="+", default=["indoor", "outdoor"], choices=["indoor", "outdoor"])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--threads", type=int, default=None, help="torch / onnxruntime threads (default: torch's)")
    ap.add_argument("--onnxruntime", action="store_true", help="also time the ONNX export in onnxruntime")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    threads = torch.get_num_threads()
    malloc = "on" if os.environ.get("MALLOC_MMAP_MAX_") == "0" else "off"
    print(f"torch {torch.__version__}, {threads} thread(s), malloc settings {malloc}, batch 1, one pair")

    for profile in args.profiles:
        torch.manual_seed(0)
        cfg = NetworkConfig.for_profile(profile)
        model = EquiGSPR(cfg).eval()
        rng = np.random.default_rng(0)
        scale = 1.0 if profile == "indoor" else 10.0
        src, tgt = toy_scan(rng, cfg.n_points, scale), toy_scan(rng, cfg.n_points, scale)
        params = block_params(model)
        flops, total_flops = block_flops(model, src, tgt)
        print(
            f"\n{profile}: graph={cfg.graph}, N={cfg.n_points}, k={cfg.k}, layers={cfg.layers}, "
            f"LRFT {cfg.n_points}/{cfg.rank}/{cfg.n_prime}"
        )
        print(f"{'block':28s} {'params':>10s} {'MFLOP/pair':>12s}")
        for block in BLOCKS:
            print(f"{block:28s} {params[block]:10,d} {flops[block] / 1e6:12.1f}")
        other = total_flops - sum(flops.values())
        if other:
            print(f"{'other (mean neighbour xyz)':28s} {'':10s} {other / 1e6:12.1f}")
        print(f"{'total':28s} {count_parameters(model):10,d} {total_flops / 1e6:12.1f}")
        with torch.no_grad():
            med, best = time_it(lambda: model(src, tgt), args.runs)
        print(f"latency torch eager: median {med:.1f} ms, min {best:.1f} ms")
        if args.onnxruntime:
            med, best, err = onnx_latency(model, src, tgt, args.runs, threads)
            print(f"latency onnxruntime: median {med:.1f} ms, min {best:.1f} ms (max |ort - torch| {err:.1e})")


if __name__ == "__main__":
    main()
