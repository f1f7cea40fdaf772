"""numpy's BLAS threads for the small products of the solvers: 1 thread vs the default,
on an idle machine and with busy processes on one or on every core (a table).

The product is the correspondence solver's feature similarity, (1024, 32) x (32, 1024)
float32. "busy" starts CPU-bound Python loops in subprocesses for the measurement, as
other requests or onnxruntime would be on a loaded server.

    .venv/bin/python benchmarks/blas_threads.py [--repeats 50]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np
from threadpoolctl import threadpool_info, threadpool_limits


def median_ms(a: np.ndarray, b: np.ndarray, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        ts.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(ts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    a = rng.standard_normal((1024, 32)).astype(np.float32)
    b = rng.standard_normal((32, 1024)).astype(np.float32)
    default = min(p["num_threads"] for p in threadpool_info() if p.get("user_api") == "blas")
    print(
        f"{os.cpu_count()} CPUs, BLAS default {default} threads, load average {os.getloadavg()[0]:.2f}; "
        f"median of {args.repeats}\n"
    )
    print("| machine | BLAS threads | (1024, 32) x (32, 1024) ms |")
    print("|---|---:|---:|")
    cpus = os.cpu_count() or 1
    for busy, label in ((0, "idle"), (1, "one core busy"), (cpus, "every core busy")):
        procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(busy)]
        try:
            if busy:
                time.sleep(0.5)
            for n in (default, 1):
                with threadpool_limits(limits=n, user_api="blas"):
                    median_ms(a, b, 5)  # warm up
                    print(f"| {label} | {n} | {median_ms(a, b, args.repeats):.2f} |")
        finally:
            for p in procs:
                p.kill()
                p.wait()


if __name__ == "__main__":
    main()
