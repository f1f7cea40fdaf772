"""End-to-end benchmark of the HTTP service (prints Markdown tables; not a test).

Starts ``equigspr serve`` (the shipped models, or EQUIGSPR_* settings from the
environment) as a subprocess on 127.0.0.1, then measures against it over loopback:

1. latency p50 / p95 and throughput (pairs per second) at concurrency 1, 8 and 32, with
   and without ICP refinement, plus the mean micro-batch size (from /metrics);
2. the server's stage breakdown (mean of the responses' ``timings_ms``);
3. peak memory of the server process (VmHWM) and its RSS after start-up;
4. payload bytes per codec (none / zstd / lz4 x float32 / float16) for one 120k-point
   KITTI scan (../shared/data/kitti-00/000000.bin), with encode and server-side
   decode times.

Bodies are encoded and serialised once, before timing, so the numbers are the
server's (plus loopback HTTP), not the client's JSON encoder. Client and server share
the machine: on a 2-core box run it idle, or read the numbers as an upper bound.

    python benchmarks/service_bench.py                   # outdoor KITTI pair 1 -> 0
    python benchmarks/service_bench.py --profile indoor  # 3DMatch pair
    python benchmarks/service_bench.py --requests 2      # quicker (x2 per level)
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from model.geometry.pointio import read_points  # noqa: E402
from service.codecs import decode_point_array, encode_point_array  # noqa: E402

DATA = REPO.parent / "shared" / "data"
PAIRS = {
    "outdoor": ("kitti-00/000001.bin", "kitti-00/000000.bin"),
    "indoor": ("3dmatch-redkitchen/cloud_bin_1.ply", "3dmatch-redkitchen/cloud_bin_0.ply"),
}
STAGES = ("decode", "preprocess", "inference", "solve", "refine", "total")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proc_status(pid: int) -> dict[str, int]:
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(("VmRSS", "VmHWM")):
            key, val = line.split(":")
            out[key] = int(val.split()[0]) * 1024
    return out


def start_server(port: int) -> subprocess.Popen:
    env = dict(os.environ)
    env.setdefault("EQUIGSPR_LOG_LEVEL", "WARNING")
    env.setdefault("EQUIGSPR_MAX_IN_FLIGHT", "64")
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(port)],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"server exited: {proc.stderr.read()[-2000:]}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise SystemExit("server did not become ready")


def batch_stats(metrics: str, profile: str) -> tuple[float, float, float]:
    """(session runs, pairs run, seconds in session runs) so far, from /metrics."""

    def value(name: str) -> float:
        m = re.search(rf'{name}\{{profile="{profile}"\}} (\S+)', metrics)
        return float(m.group(1)) if m else 0.0

    return (
        value("equigspr_microbatch_size_count"),
        value("equigspr_microbatch_size_sum"),
        value("equigspr_microbatch_run_seconds_sum"),
    )


async def run_level(url: str, body: bytes, concurrency: int, n_requests: int, profile: str) -> dict:
    limits = httpx.Limits(max_connections=concurrency + 4, max_keepalive_connections=concurrency + 4)
    async with httpx.AsyncClient(base_url=url, timeout=600, limits=limits) as client:
        c0, s0, r0 = batch_stats((await client.get("/metrics")).text, profile)
        queue: asyncio.Queue[int] = asyncio.Queue()
        for i in range(n_requests):
            queue.put_nowait(i)
        lat: list[float] = []
        timings: list[dict] = []
        errors = 0

        async def worker() -> None:
            nonlocal errors
            while True:
                try:
                    queue.get_nowait()
                except asyncio.QueueEmpty:
                    return
                t0 = time.perf_counter()
                r = await client.post("/register", content=body, headers={"content-type": "application/json"})
                lat.append((time.perf_counter() - t0) * 1e3)
                if r.status_code == 200:
                    timings.append(r.json()["timings_ms"])
                else:
                    errors += 1

        t0 = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(concurrency)))
        wall = time.perf_counter() - t0
        c1, s1, r1 = batch_stats((await client.get("/metrics")).text, profile)
    lat.sort()
    return {
        "p50": float(np.percentile(lat, 50)),
        "p95": float(np.percentile(lat, 95)),
        "throughput": n_requests / wall,
        "errors": errors,
        "batch": (s1 - s0) / (c1 - c0) if c1 > c0 else float("nan"),
        "run_ms_per_pair": (r1 - r0) / (s1 - s0) * 1e3 if s1 > s0 else float("nan"),
        "stages": {k: statistics.fmean(t[k] for t in timings) if timings else float("nan") for k in STAGES},
    }


def payload_table(path: Path, repeats: int = 5) -> list[str]:
    pts = read_points(path)
    raw = pts.size * 4
    rows = [
        f"Payload for one cloud: `{path.relative_to(DATA.parent)}`, {len(pts)} points (raw float32 {raw / 1e6:.2f} MB)",
        "",
        "| dtype | compression | base64 bytes | vs raw float32 | encode ms | server decode ms |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for dtype in ("float32", "float16"):
        for comp in ("none", "zstd", "lz4"):
            t0 = time.perf_counter()
            for _ in range(repeats):
                arr = encode_point_array(pts, dtype=dtype, compression=comp)  # type: ignore[arg-type]
            enc = (time.perf_counter() - t0) / repeats * 1e3
            t0 = time.perf_counter()
            for _ in range(repeats):
                decode_point_array(arr["data"], arr["count"], dtype, comp)
            dec = (time.perf_counter() - t0) / repeats * 1e3
            n = len(arr["data"])
            rows.append(f"| {dtype} | {comp} | {n:,} | {n / raw:.2f} | {enc:.1f} | {dec:.1f} |")
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", choices=sorted(PAIRS), default="outdoor")
    ap.add_argument("--requests", type=float, default=1.0, help="scale of the request counts per level")
    ap.add_argument("--levels", default="1,8,32")
    ap.add_argument("--compression", default="zstd", choices=["none", "zstd", "lz4"])
    ap.add_argument(
        "--dtype",
        default="float32",
        choices=["float32", "float16"],
        help="payload dtype (float16: half the bytes; benchmarks/payload_precision.py for its poses)",
    )
    args = ap.parse_args()

    src_path, tgt_path = (DATA / p for p in PAIRS[args.profile])
    src, tgt = read_points(src_path), read_points(tgt_path)
    base = {
        "source": encode_point_array(src, dtype=args.dtype, compression=args.compression),
        "target": encode_point_array(tgt, dtype=args.dtype, compression=args.compression),
        "profile": args.profile,
    }
    bodies = {refine: json.dumps({**base, "refine": refine}).encode() for refine in (False, True)}

    load_before = os.getloadavg()[0]
    port = free_port()
    proc = start_server(port)
    url = f"http://127.0.0.1:{port}"
    try:
        mem_start = proc_status(proc.pid)
        models = httpx.get(f"{url}/v1/models").json()["models"][args.profile]
        # warm the path: the first requests pay lazy allocations (the heap grows to its
        # working size once: the service keeps freed memory), both bodies, both solvers' paths
        for refine in (False, True):
            asyncio.run(run_level(url, bodies[refine], 1, 4, args.profile))
            asyncio.run(run_level(url, bodies[refine], 2, 4, args.profile))
        levels = [int(x) for x in args.levels.split(",")]
        counts = {1: 8, 8: 32, 32: 64}
        results = {}
        for refine in (False, True):
            for c in levels:
                n = max(c, int(round(counts.get(c, 4 * c) * args.requests)))
                res = asyncio.run(run_level(url, bodies[refine], c, n, args.profile))
                res["n"] = n
                results[(refine, c)] = res
                print(f"# refine={refine} concurrency={c}: p50 {res['p50']:.0f} ms", file=sys.stderr)
        mem_end = proc_status(proc.pid)
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()

    print(
        f"## Service benchmark ({args.profile}: `{src_path.relative_to(DATA)}` -> `{tgt_path.relative_to(DATA)}`, "
        f"{len(src)} / {len(tgt)} points, {args.compression} {args.dtype} JSON)\n"
    )
    print(
        f"Model `{models['name']}` {models['version']} on {models['execution_provider']}; "
        f"{os.cpu_count()} CPUs, load average before / after the run {load_before:.1f} / {os.getloadavg()[0]:.1f} "
        "(client and server share the machine); server settings from the environment (defaults otherwise).\n"
    )
    print(
        "| refine | concurrency | requests | p50 ms | p95 ms | pairs/s | mean micro-batch | session ms/pair | errors |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for (refine, c), r in results.items():
        print(
            f"| {'yes' if refine else 'no'} | {c} | {r['n']} | {r['p50']:.0f} | {r['p95']:.0f} | "
            f"{r['throughput']:.2f} | {r['batch']:.1f} | {r['run_ms_per_pair']:.0f} | {r['errors']} |"
        )
    print("\nServer stage breakdown (mean `timings_ms`; `inference` includes the wait for the micro-batch):\n")
    print("| refine | concurrency | " + " | ".join(STAGES) + " |")
    print("|---|---:|" + "---:|" * len(STAGES))
    for (refine, c), r in results.items():
        print(f"| {'yes' if refine else 'no'} | {c} | " + " | ".join(f"{r['stages'][k]:.1f}" for k in STAGES) + " |")
    print(
        f"\nServer memory: RSS after start-up {mem_start['VmRSS'] / 2**20:.0f} MiB, "
        f"peak RSS (VmHWM) over the run {mem_end['VmHWM'] / 2**20:.0f} MiB.\n"
    )
    print("\n".join(payload_table(DATA / "kitti-00" / "000000.bin")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
