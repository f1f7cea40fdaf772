"""Hostile clients against a real ``equigspr serve`` (issue 15); prints Markdown tables.

Starts ``equigspr serve`` (shipped models; ``EQUIGSPR_*`` from the environment, plus
``EQUIGSPR_MEMORY_LIMIT_BYTES`` = ``--memory-limit``, the Kubernetes manifest's 2 GiB, so
that the budget is derived as in a pod, and the image's ``MALLOC_ARENA_MAX=2``,
``--malloc-arena-max``) on 127.0.0.1 and measures, per scenario:

- ``uploads``: one hostile or large body at a time (PCD LZF bomb, PLY list before vertex,
  ascii over the point limit, JSON with millions of keys, 2 x 2M scattered points, 64 MiB
  JSON / multipart uploads of real scans, ...): status, seconds, the server's peak RSS growth over its
  steady state (VmHWM reset through ``/proc/PID/clear_refs`` before each body), and the
  slowest ``/healthz`` answer while the body was handled;
- ``slow``: 40 clients trickling request bodies at 1 byte/s and 10 trickling headers,
  while a normal outdoor pair is registered every 2 s: the normal requests' status and
  latency, and how long the slow clients were kept;
- ``overload``: 64 concurrent normal requests against ``max_in_flight`` 32: how fast a
  refusal comes, and how many are refused;
- ``bigburst``: 32 concurrent large bodies (``--big-points`` per cloud): statuses and the
  server's peak RSS; meanwhile requests sent with ``Expect: 100-continue``: whether they
  are refused before sending their bodies;
- ``scattered``: two requests of 2 x 250k points scattered over +-1e5 m, and a normal
  request sent 0.5 s after them (``--rounds`` times, one after the other), each round
  after the same normal request alone (the loaded machine's pace to compare with);
- ``load``: concurrency-32 normal requests for ``--minutes``; RSS every 10 s against the
  limit.

    nice -n 5 python benchmarks/hostile_clients.py                        # every scenario but load
    nice -n 5 python benchmarks/hostile_clients.py --scenarios load --minutes 30

Client and server share the machine: the numbers are the server's plus loopback HTTP,
on whatever else the machine runs (the load average is printed beside them).
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import os
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from model.geometry.pointio import read_points, write_ply  # noqa: E402
from service.codecs import encode_point_array  # noqa: E402
from tests.service import hostile_payloads as hp  # noqa: E402

DATA = REPO.parent / "shared" / "data"
MiB = 2**20
NORMAL = ("kitti-00/000001.bin", "kitti-00/000000.bin")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``equigspr serve`` as a subprocess, with its memory read from /proc."""

    def __init__(self, env: dict[str, str]):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        full = dict(os.environ)
        full.setdefault("EQUIGSPR_LOG_LEVEL", "WARNING")
        full.update(env)
        full = {k: v for k, v in full.items() if v != ""}  # an empty value: leave it unset
        self.stderr = open(Path(os.environ.get("TMPDIR", "/tmp")) / f"hostile-server-{self.port}.log", "w+")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port)],
            cwd=REPO,
            env=full,
            stdout=subprocess.DEVNULL,
            stderr=self.stderr,
        )
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise SystemExit(f"server exited: {self.log()[-2000:]}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.stop()
        raise SystemExit("server did not become ready")

    def status(self) -> dict[str, int]:
        out = {}
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith(("VmRSS", "VmHWM")):
                key, val = line.split(":")
                out[key] = int(val.split()[0]) * 1024
        return out

    def reset_peak(self) -> None:
        Path(f"/proc/{self.proc.pid}/clear_refs").write_text("5")

    def log(self) -> str:
        self.stderr.flush()
        self.stderr.seek(0)
        return self.stderr.read()

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.stderr.close()


def normal_body() -> bytes:
    src, tgt = (read_points(DATA / p) for p in NORMAL)
    return json.dumps(
        {
            "source": encode_point_array(src, compression="zstd"),
            "target": encode_point_array(tgt, compression="zstd"),
            "profile": "outdoor",
        }
    ).encode()


async def poll_health(url: str, stop: asyncio.Event, worst: list[float]) -> None:
    """/healthz every 50 ms on a fresh connection until ``stop``; keeps the slowest answer
    (or timeout). The polls run in a thread of their own: on the caller's event loop they
    would also wait for the client's own work (sending a 64 MB body), not only the server's."""
    done = threading.Event()

    def run() -> None:
        with httpx.Client(base_url=url, timeout=30, limits=httpx.Limits(max_keepalive_connections=0)) as c:
            while not done.is_set():
                t0 = time.perf_counter()
                try:
                    c.get("/healthz")
                except httpx.HTTPError:
                    pass
                worst[0] = max(worst[0], time.perf_counter() - t0)
                done.wait(0.05)

    poller = threading.Thread(target=run, daemon=True)
    poller.start()
    await stop.wait()
    done.set()
    await asyncio.to_thread(poller.join)


# ------------------------------------------------------------------------------------
# uploads
# ------------------------------------------------------------------------------------


def tiled_scan(n: int, seed: int) -> np.ndarray:
    """A real KITTI scan repeated with centimetre jitter up to ``n`` points (a denser
    scan of the same street: it voxelises to the scan's own size)."""
    base = read_points(DATA / NORMAL[1])
    rng = np.random.default_rng(seed)
    reps = -(-n // len(base))
    pts = np.concatenate([base + rng.normal(0, 0.01, base.shape).astype(np.float32) for _ in range(reps)])
    return pts[:n]


def ply_bytes(pts: np.ndarray, extra_floats: int = 0) -> bytes:
    buf = io.BytesIO()
    if extra_floats == 0:
        path = Path(os.environ.get("TMPDIR", "/tmp")) / f"hostile-{os.getpid()}.ply"
        write_ply(path, pts)
        data = path.read_bytes()
        path.unlink()
        return data
    names = ["x", "y", "z"] + [f"f{i}" for i in range(extra_floats)]
    rec = np.zeros(len(pts), dtype=[(k, "<f4") for k in names])
    rec["x"], rec["y"], rec["z"] = pts.T
    head = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pts)}\n"
        + "".join(f"property float {k}\n" for k in names)
        + "end_header\n"
    ).encode()
    buf.write(head)
    buf.write(rec.tobytes())
    return buf.getvalue()


def multipart(files: dict[str, tuple[str, bytes]], fields: dict[str, str]) -> tuple[bytes, str]:
    boundary = "hostileboundary7d1f"
    parts = []
    for name, value in fields.items():
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}\r\n'.encode())
    for name, (filename, data) in files.items():
        parts.append(
            f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; filename="{filename}"\r\n'
            f"Content-Type: application/octet-stream\r\n\r\n".encode()
            + data
            + b"\r\n"
        )
    parts.append(f"--{boundary}--\r\n".encode())
    return b"".join(parts), f"multipart/form-data; boundary={boundary}"


def scattered_body(n: int, profile: str, seeds: tuple[int, int]) -> bytes:
    """JSON of two clouds of ``n`` scattered points; ``profile`` "none" leaves it out (inferred)."""
    req = {
        "source": encode_point_array(hp.scattered_cloud(n, seed=seeds[0])),
        "target": encode_point_array(hp.scattered_cloud(n, seed=seeds[1])),
    }
    if profile != "none":
        req["profile"] = profile
    return json.dumps(req).encode()


def upload_cases(max_points: int, scattered_profile: str = "indoor") -> list[tuple[str, bytes, str]]:
    """(name, body, content type), built one at a time by the caller's loop."""
    small = hp.small_request()
    cases: list[tuple[str, object]] = [
        (
            "PCD binary_compressed LZF bomb, POINTS 1e8",
            lambda: multipart(
                {"source": ("bomb.pcd", hp.pcd_lzf_bomb(10**8)), "target": ("t.pcd", hp.pcd_lzf_bomb(1000))}, {}
            ),
        ),
        (
            "PLY binary, 3M list rows before vertex",
            lambda: multipart(
                {
                    "source": ("l.ply", hp.ply_list_before_vertex(3_000_000)),
                    "target": ("t.ply", hp.ply_ascii_rows(100)),
                },
                {},
            ),
        ),
        (
            "PLY ascii, 3M list rows before vertex",
            lambda: multipart(
                {
                    "source": ("l.ply", hp.ply_list_before_vertex(3_000_000, text=True)),
                    "target": ("t.ply", hp.ply_ascii_rows(100)),
                },
                {},
            ),
        ),
        (
            "PLY ascii, 10M rows (limit 2M)",
            lambda: multipart(
                {"source": ("a.ply", hp.ply_ascii_rows(10_000_000)), "target": ("t.ply", hp.ply_ascii_rows(100))}, {}
            ),
        ),
        (
            "PCD ascii, 10M rows (limit 2M)",
            lambda: multipart(
                {"source": ("a.pcd", hp.pcd_ascii_rows(10_000_000)), "target": ("t.ply", hp.ply_ascii_rows(100))}, {}
            ),
        ),
        ("JSON, 1.5M unknown keys", lambda: (hp.json_unknown_keys(1_500_000, small), "application/json")),
        ("JSON, 3M unknown keys", lambda: (hp.json_unknown_keys(3_000_000, small), "application/json")),
        ("JSON, arrays nested 1M deep", lambda: (hp.json_deep_nesting(1_000_000), "application/json")),
        (
            "JSON, origin of 2M numbers",
            lambda: (
                json.dumps({**small, "source": {**small["source"], "origin": [1.0] * 2_000_000}}).encode(),
                "application/json",
            ),
        ),
        (
            f"JSON: 2 x {max_points // 10**6}M scattered points (+-1e5 m), profile {scattered_profile}",
            lambda: (scattered_body(max_points, scattered_profile, (3, 4)), "application/json"),
        ),
        (
            f"JSON 64 MB: 2 x {max_points // 10**6}M points of a real scan, float32",
            lambda: (
                json.dumps(
                    {
                        "source": encode_point_array(tiled_scan(max_points, 1)),
                        "target": encode_point_array(tiled_scan(max_points, 2)),
                        "profile": "outdoor",
                    }
                ).encode(),
                "application/json",
            ),
        ),
        (
            "multipart 64 MB: 2 PLY of 1.2M points x 7 floats",
            lambda: multipart(
                {
                    "source": ("s.ply", ply_bytes(tiled_scan(1_190_000, 3), 4)),
                    "target": ("t.ply", ply_bytes(tiled_scan(1_190_000, 4), 4)),
                },
                {"profile": "outdoor"},
            ),
        ),
    ]
    return cases  # type: ignore[return-value]


async def one_upload(server: Server, body: bytes, ctype: str) -> tuple[int, str, float, float]:
    stop = asyncio.Event()
    worst = [0.0]
    poller = asyncio.create_task(poll_health(server.url, stop, worst))
    await asyncio.sleep(0.2)
    t0 = time.perf_counter()
    async with httpx.AsyncClient(base_url=server.url, timeout=900) as c:
        try:
            r = await c.post("/register", content=body, headers={"content-type": ctype})
            status = r.status_code
            try:
                code = r.json()["error"]["code"] if status != 200 else "ok"
                if status == 504:  # which stage the deadline stopped
                    code += f" ({r.json()['error']['message'][:80]})".replace("|", "/")
            except (ValueError, KeyError, TypeError):
                code = r.text[:40].replace("|", "/").replace("\n", " ")
        except httpx.HTTPError as exc:
            status, code = 0, type(exc).__name__
    seconds = time.perf_counter() - t0
    await asyncio.sleep(0.3)
    stop.set()
    await poller
    return status, code, seconds, worst[0]


def scenario_uploads(
    server: Server, steady: int, max_points: int, only: str | None = None, scattered_profile: str = "indoor"
) -> list[str]:
    rows = [
        "| body | MiB | status | code | seconds | peak RSS growth MiB | RSS after growth MiB | slowest /healthz ms |",
        "|---|---:|---:|---|---:|---:|---:|---:|",
    ]
    for name, build in upload_cases(max_points, scattered_profile):
        if only and not re.search(only, name):
            continue
        body, ctype = build()
        server.reset_peak()
        status, code, seconds, worst = asyncio.run(one_upload(server, body, ctype))
        mem = server.status()
        rows.append(
            f"| {name} | {len(body) / MiB:.1f} | {status} | {code} | {seconds:.2f} | "
            f"{(mem['VmHWM'] - steady) / MiB:.0f} | {(mem['VmRSS'] - steady) / MiB:.0f} | {worst * 1e3:.0f} |"
        )
        print(rows[-1], file=sys.stderr)
        del body
    return rows


# ------------------------------------------------------------------------------------
# slow clients
# ------------------------------------------------------------------------------------


async def trickle(port: int, head: bytes, body: bytes, rate_s: float, results: list, limit_s: float) -> None:
    """Send ``head`` at once, then ``body`` one byte every ``rate_s`` seconds; record what
    ended it (the server's status line, a close, or the time limit)."""
    t0 = time.perf_counter()
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
    except OSError as exc:
        results.append(("connect failed: " + type(exc).__name__, 0.0))
        return
    outcome = "still open"
    try:
        writer.write(head)
        data = body
        i = 0
        while time.perf_counter() - t0 < limit_s and i < len(data):
            writer.write(data[i : i + 1])
            i += 1
            await writer.drain()
            try:
                line = await asyncio.wait_for(reader.readline(), rate_s)
            except asyncio.TimeoutError:
                continue
            outcome = line.decode("latin-1").strip() or "closed"
            break
    except (ConnectionError, OSError):
        outcome = "reset"
    finally:
        writer.close()
    results.append((outcome, time.perf_counter() - t0))


async def slow_run(server: Server, body: bytes, clients: int, header_clients: int, seconds: float) -> dict:
    head = (
        f"POST /register HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n"
    ).encode()
    results: list = []
    header_results: list = []
    stop = asyncio.Event()
    worst = [0.0]
    poller = asyncio.create_task(poll_health(server.url, stop, worst))
    tasks = [asyncio.create_task(trickle(server.port, head, body, 1.0, results, seconds)) for _ in range(clients)]
    tasks += [
        asyncio.create_task(trickle(server.port, b"", head, 1.0, header_results, seconds))
        for _ in range(header_clients)
    ]
    await asyncio.sleep(3)
    normal: list[tuple[int, float]] = []
    async with httpx.AsyncClient(base_url=server.url, timeout=120) as c:
        t_end = time.perf_counter() + seconds - 3
        while time.perf_counter() < t_end:
            t0 = time.perf_counter()
            try:
                r = await c.post("/register", content=body, headers={"content-type": "application/json"})
                normal.append((r.status_code, time.perf_counter() - t0))
            except httpx.HTTPError:
                normal.append((0, time.perf_counter() - t0))
            await asyncio.sleep(2)
    await asyncio.gather(*tasks)
    stop.set()
    await poller
    return {"normal": normal, "slow": results, "headers": header_results, "health": worst[0]}


def summarise_outcomes(res: list[tuple[str, float]]) -> str:
    counts: dict[str, list[float]] = {}
    for outcome, t in res:
        counts.setdefault(outcome, []).append(t)
    return "; ".join(f"{len(ts)} x `{o}` after {min(ts):.0f}-{max(ts):.0f} s" for o, ts in sorted(counts.items()))


def scenario_slow(server: Server, body: bytes, seconds: float) -> list[str]:
    res = asyncio.run(slow_run(server, body, 40, 10, seconds))
    statuses = [s for s, _ in res["normal"]]
    lat = sorted(t for _, t in res["normal"])
    rows = [
        "| what | result |",
        "|---|---|",
        f"| normal requests during the run | {len(statuses)}: {statuses.count(200)} x 200, "
        f"{sum(1 for s in statuses if s != 200)} other ({sorted(set(statuses))}) |",
        f"| normal latency p50 / max | {np.percentile(lat, 50) * 1e3:.0f} / {lat[-1] * 1e3:.0f} ms |",
        f"| 40 body tricklers (1 byte/s) | {summarise_outcomes(res['slow'])} |",
        f"| 10 header tricklers (1 byte/s) | {summarise_outcomes(res['headers'])} |",
        f"| slowest /healthz meanwhile | {res['health'] * 1e3:.0f} ms |",
    ]
    return rows


# ------------------------------------------------------------------------------------
# overload, scattered points, load
# ------------------------------------------------------------------------------------


async def burst(url: str, body: bytes, n: int, failures: list[str] | None = None) -> list[tuple[int, float]]:
    """``n`` concurrent POSTs of ``body``: (status, seconds) each; status 0 for a transport
    error, whose exception name goes to ``failures``."""
    limits = httpx.Limits(max_connections=n + 4, max_keepalive_connections=n + 4)
    async with httpx.AsyncClient(base_url=url, timeout=300, limits=limits) as c:

        async def one() -> tuple[int, float]:
            t0 = time.perf_counter()
            try:
                r = await c.post("/register", content=body, headers={"content-type": "application/json"})
                return r.status_code, time.perf_counter() - t0
            except httpx.HTTPError as exc:
                if failures is not None:
                    failures.append(f"{type(exc).__name__}: {exc}"[:120])
                return 0, time.perf_counter() - t0

        return await asyncio.gather(*(one() for _ in range(n)))


def status_rows(res: list[tuple[int, float]]) -> list[str]:
    rows = ["| status | count | latency p50 ms | latency max ms |", "|---:|---:|---:|---:|"]
    for status in sorted({s for s, _ in res}):
        lat = [t * 1e3 for s, t in res if s == status]
        rows.append(f"| {status} | {len(lat)} | {np.percentile(lat, 50):.0f} | {max(lat):.0f} |")
    return rows


def scenario_overload(server: Server, body: bytes) -> list[str]:
    failures: list[str] = []
    rows = status_rows(asyncio.run(burst(server.url, body, 64, failures)))
    return rows + ([f"\nTransport errors: {failures}"] if failures else [])


async def expect_probe(port: int, body: bytes) -> tuple[int, float, bool]:
    """One request sent as curl sends a large body (``Expect: 100-continue``): (final
    status, seconds from its headers to the first answer, whether its body was sent)."""
    head = (
        f"POST /register HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(body)}\r\nExpect: 100-continue\r\n\r\n"
    ).encode()
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        t0 = time.perf_counter()
        writer.write(head)
        await writer.drain()
        line = await asyncio.wait_for(reader.readline(), 300)
        first = time.perf_counter() - t0
        sent = False
        if line.split()[1:2] == [b"100"]:
            await reader.readline()  # the blank line after 100 Continue
            writer.write(body)
            await writer.drain()
            sent = True
            line = await asyncio.wait_for(reader.readline(), 300)
        return int(line.split()[1]), first, sent
    finally:
        writer.close()


async def bigburst_run(url: str, port: int, body: bytes, failures: list[str]) -> tuple[list, list]:
    async def probes() -> list:
        await asyncio.sleep(2)  # the burst's first bodies hold the budget
        out = []
        for _ in range(8):
            out.append(await expect_probe(port, body))
            await asyncio.sleep(0.5)
        return out

    return await asyncio.gather(burst(url, body, 32, failures), probes())


def big_body(points: int) -> bytes:
    """JSON of two real scans tiled to ``points`` each, float32 uncompressed."""
    return json.dumps(
        {
            "source": encode_point_array(tiled_scan(points, 5)),
            "target": encode_point_array(tiled_scan(points, 6)),
            "profile": "outdoor",
        }
    ).encode()


def scenario_bigburst(server: Server, steady: int, points: int) -> list[str]:
    """32 concurrent large bodies (issue 15 measured 3.1 GiB, kept, for 32 x 31 MiB), and
    meanwhile requests that send ``Expect: 100-continue``, as curl does for large bodies."""
    body = big_body(points)
    server.reset_peak()
    failures: list[str] = []
    res, probes = asyncio.run(bigburst_run(server.url, server.port, body, failures))
    time.sleep(1.0)
    mem = server.status()
    rows = [
        f"32 clients at once, each a {len(body) / MiB:.1f} MiB JSON body (2 x {points:,} points of a real "
        f"scan, float32): server peak RSS {mem['VmHWM'] / MiB:.0f} MiB ({(mem['VmHWM'] - steady) / MiB:.0f} "
        f"over the steady state), {mem['VmRSS'] / MiB:.0f} MiB a second after the last answer.",
        "",
        *status_rows(res),
        *([f"\nTransport errors: {failures}"] if failures else []),
        "",
        "Meanwhile, 8 of the same requests sent with `Expect: 100-continue`, one every 0.5 s from 2 s after the "
        "burst began:",
        "",
        "| final status | count | headers to first answer ms (p50 / max) | bodies sent |",
        "|---:|---:|---:|---:|",
    ]
    for status in sorted({s for s, _, _ in probes}):
        first = [t * 1e3 for s, t, _ in probes if s == status]
        sent = sum(1 for s, _, b in probes if s == status and b)
        rows.append(f"| {status} | {len(first)} | {np.percentile(first, 50):.0f} / {max(first):.0f} | {sent} |")
    return rows


async def scattered_run(url: str, hostile: bytes, normal: bytes) -> list[tuple[str, int, float, str]]:
    async with httpx.AsyncClient(base_url=url, timeout=900) as c:

        async def one(name: str, body: bytes, delay: float) -> tuple[str, int, float, str]:
            await asyncio.sleep(delay)
            t0 = time.perf_counter()
            try:
                r = await c.post("/register", content=body, headers={"content-type": "application/json"})
                code = r.status_code if r.status_code == 200 else f"{r.status_code} {r.json()['error']['code']}"
                stages = ", ".join(f"{k} {v:.0f}" for k, v in r.json().get("timings_ms", {}).items())
                return name, code, time.perf_counter() - t0, stages
            except httpx.HTTPError as exc:
                return name, type(exc).__name__, time.perf_counter() - t0, ""

        alone = await one("normal alone, just before (the machine's pace)", normal, 0)
        stop = asyncio.Event()
        worst = [0.0]
        poller = asyncio.create_task(poll_health(url, stop, worst))
        res = await asyncio.gather(
            one("hostile 1", hostile, 0), one("hostile 2", hostile, 0), one("normal (sent 0.5 s later)", normal, 0.5)
        )
        stop.set()
        await poller
        return [alone, *res, ("slowest /healthz meanwhile", "", worst[0], "")]


def scenario_scattered(server: Server, normal: bytes, profile: str = "indoor", rounds: int = 1) -> list[str]:
    hostile = scattered_body(250_000, profile, (1, 2))
    rows = ["| round | load average | request | status | seconds | server stages ms |", "|---:|---:|---|---|---:|---|"]
    for k in range(rounds):
        load = os.getloadavg()[0]
        res = asyncio.run(scattered_run(server.url, hostile, normal))
        rows += [f"| {k + 1} | {load:.1f} | {n} | {s} | {t:.2f} | {st} |" for n, s, t, st in res]
    return rows


async def load_run(server: Server, body: bytes, minutes: float, limit: int) -> list[str]:
    limits = httpx.Limits(max_connections=40, max_keepalive_connections=40)
    stop = time.perf_counter() + minutes * 60
    counts: dict[int, int] = {}
    samples: list[tuple[float, int, int]] = []
    async with httpx.AsyncClient(base_url=server.url, timeout=300, limits=limits) as c:

        async def worker() -> None:
            while time.perf_counter() < stop:
                try:
                    r = await c.post("/register", content=body, headers={"content-type": "application/json"})
                    counts[r.status_code] = counts.get(r.status_code, 0) + 1
                except httpx.HTTPError:
                    counts[0] = counts.get(0, 0) + 1

        async def sampler() -> None:
            t0 = time.perf_counter()
            while time.perf_counter() < stop:
                samples.append((time.perf_counter() - t0, server.status()["VmRSS"], sum(counts.values())))
                await asyncio.sleep(10)

        await asyncio.gather(sampler(), *(worker() for _ in range(32)))
    rows = ["| minutes | RSS max MiB in the window | requests so far |", "|---:|---:|---:|"]
    window = max(1.0, minutes / 6) * 60
    edges = np.arange(0, minutes * 60 + window, window)
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = [(rss, n) for t, rss, n in samples if lo <= t < hi]
        if inside:
            rows.append(f"| {lo / 60:.0f}-{hi / 60:.0f} | {max(r for r, _ in inside) / MiB:.0f} | {inside[-1][1]} |")
    peak = server.status()["VmHWM"]
    rows.append(
        f"\nRequests by status: {dict(sorted(counts.items()))}; peak RSS (VmHWM) {peak / MiB:.0f} MiB "
        f"against the limit of {limit / MiB:.0f} MiB."
    )
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--scenarios",
        default="uploads,slow,overload,scattered",
        help="comma-separated: uploads, slow, overload, bigburst, scattered, load",
    )
    ap.add_argument(
        "--memory-limit",
        type=int,
        default=2 * 1024**3,
        help="the container memory limit the server is told (EQUIGSPR_MEMORY_LIMIT_BYTES)",
    )
    ap.add_argument("--slow-seconds", type=float, default=40.0)
    ap.add_argument(
        "--scattered-profile",
        default="indoor",
        choices=["indoor", "outdoor", "none"],
        help="profile of the scattered-point requests (none: left out, the server infers it)",
    )
    ap.add_argument(
        "--big-points",
        type=int,
        default=1_000_000,
        help="bigburst: points per cloud of each body (1M: a 30.5 MiB body)",
    )
    ap.add_argument("--minutes", type=float, default=30.0, help="length of the load scenario")
    ap.add_argument("--rounds", type=int, default=1, help="scattered: how many times the three requests are sent")
    ap.add_argument("--only", help="uploads: only the bodies whose name matches this regular expression")
    ap.add_argument(
        "--malloc-arena-max",
        default="2",
        help="MALLOC_ARENA_MAX of the server (the image's 2; '' leaves glibc's default)",
    )
    args = ap.parse_args()
    scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]

    env = {"EQUIGSPR_MEMORY_LIMIT_BYTES": str(args.memory_limit), "MALLOC_ARENA_MAX": args.malloc_arena_max}
    max_points = int(os.environ.get("EQUIGSPR_MAX_POINTS", 2_000_000))
    body = normal_body()
    load_before = os.getloadavg()
    server = Server(env)
    out: list[str] = []
    try:
        asyncio.run(burst(server.url, body, 4))  # warm: the heap grows to its working size
        asyncio.run(burst(server.url, body, 4))
        steady = server.status()["VmRSS"]
        out.append(
            f"Server RSS in steady state (after 8 normal requests): {steady / MiB:.0f} MiB; "
            f"memory limit told: {args.memory_limit / MiB:.0f} MiB; MALLOC_ARENA_MAX "
            f"{args.malloc_arena_max or 'unset'}.\n"
        )
        for name in scenarios:
            t0 = time.perf_counter()
            if name == "uploads":
                out += ["### Hostile and large uploads (one at a time)", ""] + scenario_uploads(
                    server, steady, max_points, args.only, args.scattered_profile
                )
            elif name == "slow":
                out += ["### 40 slow bodies and 10 slow headers, normal requests meanwhile", ""]
                out += scenario_slow(server, body, args.slow_seconds)
            elif name == "bigburst":
                out += ["### 32 concurrent large bodies", ""] + scenario_bigburst(server, steady, args.big_points)
            elif name == "overload":
                out += ["### 64 concurrent normal requests", ""] + scenario_overload(server, body)
            elif name == "scattered":
                out += [
                    f"### Two scattered-point requests (2 x 250k points, +-1e5 m, profile "
                    f"{args.scattered_profile}) and a normal one",
                    "",
                ]
                out += scenario_scattered(server, body, args.scattered_profile, args.rounds)
            elif name == "load":
                out += [f"### Concurrency 32, normal pairs, {args.minutes:g} minutes", ""]
                out += asyncio.run(load_run(server, body, args.minutes, args.memory_limit))
            else:
                raise SystemExit(f"unknown scenario {name!r}")
            out.append(f"\n({name}: {time.perf_counter() - t0:.0f} s; load average now {os.getloadavg()[0]:.1f})\n")
            print("\n".join(out[-3:]), file=sys.stderr)
        log = server.log()
    finally:
        server.stop()
    tracebacks = log.count("Traceback")
    print(
        f"## Hostile clients ({os.cpu_count()} CPUs, load average before {load_before[0]:.1f} / "
        f"{load_before[1]:.1f} / {load_before[2]:.1f}, after {os.getloadavg()[0]:.1f}; shared machine)\n"
    )
    print("\n".join(out))
    print(
        f"Server log: {tracebacks} tracebacks, {log.count('unhandled error')} 'unhandled error', "
        f"{log.count('Exception in ASGI application')} 'Exception in ASGI application'."
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
