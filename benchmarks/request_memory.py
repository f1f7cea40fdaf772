"""What one registration request holds at its peak, against what the memory budget
charges it (``service/budget.py``); prints a Markdown table.

Runs the app in-process (shipped models, httpx's ASGI transport) and traces every
allocation (``tracemalloc``: Python objects and numpy arrays) for one request at a time:
JSON bodies (float32 and float16, none and zstd) and multipart PLY files of a real KITTI
scan tiled to 124k-2M points per cloud. The budget's price of a request is the larger
of what admission reserves for its declared body and what it holds once its point counts
are known; the price must be at least the traced peak (``price / peak`` >= 1).

    python benchmarks/request_memory.py            # 124k, 500k, 1M, 2M points per cloud
    python benchmarks/request_memory.py --sizes 124000,2000000
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import tempfile
import tracemalloc
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from model.geometry.pointio import read_points, write_ply  # noqa: E402
from service.budget import admission_cost, body_cost, points_cost  # noqa: E402
from service.codecs import encode_point_array  # noqa: E402
from tests.service.fakes import make_settings, running_app  # noqa: E402

DATA = REPO.parent / "shared" / "data"
MiB = 2**20


def tiled(base: np.ndarray, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    reps = -(-n // len(base))
    return np.concatenate([base + rng.normal(0, 0.01, base.shape).astype(np.float32) for _ in range(reps)])[:n]


def bodies(n: int) -> list[tuple[str, bytes, str]]:
    src_base, tgt_base = (read_points(DATA / "kitti-00" / f) for f in ("000001.bin", "000000.bin"))
    src, tgt = tiled(src_base, n, 1), tiled(tgt_base, n, 2)
    out = []
    for dtype, comp in (("float32", "none"), ("float32", "zstd"), ("float16", "zstd")):
        body = json.dumps(
            {
                "source": encode_point_array(src, dtype=dtype, compression=comp),
                "target": encode_point_array(tgt, dtype=dtype, compression=comp),
                "profile": "outdoor",
            }
        ).encode()
        out.append((f"JSON {dtype} {comp}", body, "application/json"))
    files = {}
    for name, pts in (("source", src), ("target", tgt)):
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / f"{name}.ply"
            write_ply(path, pts)
            files[name] = (f"{name}.ply", path.read_bytes())
    req = httpx.Request("POST", "http://x/register", files=files, data={"profile": "outdoor"})
    out.append(("multipart PLY", req.read(), req.headers["content-type"]))
    return out


async def run(sizes: list[int]) -> list[str]:
    rows = [
        "| body | points per cloud | body MiB | traced peak MiB | budget price MiB | price / peak | status |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    async with running_app(make_settings(log_level="WARNING"), engines=None) as (client, _app):
        for n in sizes:
            for name, body, ctype in bodies(n):
                await client.post("/register", content=body, headers={"content-type": ctype})  # warm
                tracemalloc.start()
                r = await client.post("/register", content=body, headers={"content-type": ctype})
                _, peak = tracemalloc.get_traced_memory()
                tracemalloc.stop()
                price = max(admission_cost(len(body)), body_cost(len(body)) + points_cost(2 * n))
                rows.append(
                    f"| {name} | {n:,} | {len(body) / MiB:.1f} | {peak / MiB:.0f} | {price / MiB:.0f} | "
                    f"{price / peak:.2f} | {r.status_code} |"
                )
                print(rows[-1], file=sys.stderr)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="124000,500000,1000000,2000000", help="points per cloud")
    args = ap.parse_args()
    load = os.getloadavg()[0]
    rows = asyncio.run(run([int(x) for x in args.sizes.split(",")]))
    print(
        f"## Memory of one request (traced peak) vs its budget price ({os.cpu_count()} CPUs, load average "
        f"{load:.1f} before / {os.getloadavg()[0]:.1f} after; shared machine)\n"
    )
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
