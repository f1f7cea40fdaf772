"""``equigspr batch``: the pairs of a manifest (``client_manifest``) through the service, resumable.

- ``read_manifest``: CSV (header source,target[,profile][,id]) or JSONL; a cloud is a
  file path, or a message of a ROS bag written ``BAG:TOPIC@N`` (the N-th message on
  TOPIC, 0-based) or ``BAG:TOPIC@tSECONDS`` (the message stamped SECONDS), see
  ``service.client_bags``; or a bag itself (``bag_pairs``: its messages in a time range and
  stride, each against the one ``gap`` before it);
- ``run_batch``: ``concurrency`` requests in flight, one JSON line per pair appended to
  the output as it completes (flushed);
- resume: pairs whose id is already in the output are skipped, so an interrupted run is
  simply started again; failures are recorded with their reason, the run goes on, and
  the exit status stays non-zero while the output still holds failures of the manifest's
  pairs (``--retry-failed`` runs them again).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .client_manifest import ManifestPair, bag_pairs, read_manifest

__all__ = [
    "ManifestPair",
    "read_manifest",
    "bag_pairs",
    "read_done",
    "run_batch",
    "BatchSummary",
    "add_batch_command",
    "cmd_batch",
]


def read_done(out_path: str | Path, repair: bool = True) -> dict[str, dict]:
    """Records already in a results file, by id (the last record of an id wins).

    An interrupted write can leave a last line without its newline; with ``repair`` that
    incomplete line is cut off the file (its pair runs again) so that the next appended
    record starts on a line of its own. Unparseable lines are ignored.
    """
    path = Path(out_path)
    if not path.exists():
        return {}
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        cut = data.rfind(b"\n") + 1
        if repair:
            with open(path, "r+b") as fh:
                fh.truncate(cut)
            print(f"equigspr: dropped an incomplete last line of {path} ({len(data) - cut} bytes)", file=sys.stderr)
        data = data[:cut]
    done: dict[str, dict] = {}
    for line in data.decode("utf-8", errors="replace").splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and "id" in rec:
            done[str(rec["id"])] = rec
    return done


def _drop_failures(out_path: Path, ids: set[str]) -> None:
    """Rewrite the results without the failure lines of ``ids`` (atomically: a crash
    leaves either the old file or the new one)."""
    keep = []
    for line in out_path.read_text(encoding="utf-8").splitlines(keepends=True):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if not (isinstance(rec, dict) and str(rec.get("id")) in ids and not rec.get("ok")):
            keep.append(line)
    tmp = out_path.with_name(out_path.name + ".tmp")
    tmp.write_text("".join(keep), encoding="utf-8")
    os.replace(tmp, out_path)


@dataclass
class BatchSummary:
    total: int  # pairs in the manifest
    skipped: int  # already in the output
    succeeded: int = 0
    failed: int = 0
    wall_s: float = 0.0
    latencies_ms: list[float] = field(default_factory=list)
    failures: list[tuple[str, str]] = field(default_factory=list)  # (id, reason), of this run
    interrupted: bool = False
    earlier_failures: list[tuple[str, str]] = field(default_factory=list)  # skipped: failed in an earlier run

    @property
    def failures_left(self) -> int:
        """Pairs of the manifest whose record in the output is a failure, after this run."""
        return self.failed + len(self.earlier_failures)

    @property
    def done(self) -> int:
        return self.succeeded + self.failed

    def percentile(self, q: float) -> float:
        return float(np.percentile(self.latencies_ms, q)) if self.latencies_ms else float("nan")

    def format(self) -> str:
        rate = self.done / self.wall_s if self.wall_s > 0 else float("nan")
        lines = [
            f"batch: {self.total} pairs in the manifest, {self.skipped} already done, "
            f"{self.done} run now in {self.wall_s:.1f} s ({rate:.2f} pairs/s)"
            + ("  [interrupted: run the same command again to resume]" if self.interrupted else ""),
            f"  succeeded {self.succeeded}   failed {self.failed}",
        ]
        if self.latencies_ms:
            lines.append(
                f"  latency per pair (client side, retries included): p50 {self.percentile(50):.1f} ms   "
                f"p95 {self.percentile(95):.1f} ms"
            )
        if self.failures:
            reasons: dict[str, int] = {}
            for _, why in self.failures:
                reasons[why] = reasons.get(why, 0) + 1
            lines.append("  failures by reason:")
            lines += [f"    {n} x {why}" for why, n in sorted(reasons.items(), key=lambda kv: -kv[1])]
            lines.append("  failed pairs:")
            lines += [f"    {pid}: {why}" for pid, why in self.failures[:20]]
            if len(self.failures) > 20:
                lines.append(f"    ... and {len(self.failures) - 20} more (see the output file)")
        if self.earlier_failures:
            lines.append(f"  {len(self.earlier_failures)} pair(s) skipped as done had failed in an earlier run:")
            lines += [f"    {pid}: {why}" for pid, why in self.earlier_failures[:20]]
            if len(self.earlier_failures) > 20:
                lines.append(f"    ... and {len(self.earlier_failures) - 20} more (see the output file)")
        if self.failures_left:
            lines.append(
                f"  {self.failures_left} pair(s) of the manifest have no result, only a failure: "
                "run the same command with --retry-failed to run them again"
            )
        return "\n".join(lines)


def _reason(err: dict) -> str:
    head = " ".join(str(x) for x in (err.get("status"), err.get("code")) if x not in (None, ""))
    return f"{head}: {err.get('message')}" if head else str(err.get("message"))


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def _local_error(exc: BaseException, code: str) -> dict[str, Any]:
    """The ``error`` record of a pair that failed on this side, before any answer."""
    return {"type": type(exc).__name__, "status": None, "code": code, "message": str(exc), "field": None}


async def _batch_async(
    todo: list[ManifestPair],
    out_fh: Any,
    summary: BatchSummary,
    url: str,
    concurrency: int,
    client_kwargs: dict[str, Any],
    refine: bool,
    solver: str | None,
    progress: Any,
    transport: Any = None,
    local: Callable[[Path], Path] = lambda p: p,
) -> None:
    import httpx

    from .client import AsyncClient
    from .client_errors import EquiGSPRError

    sem = asyncio.Semaphore(concurrency)
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with AsyncClient(url, limits=limits, transport=transport, **client_kwargs) as client:

        async def one(pair: ManifestPair) -> None:
            try:
                base = {"id": pair.id, "source": pair.source, "target": pair.target, "profile": pair.profile}
                t0 = time.perf_counter()
                try:
                    res = await client.register(
                        local(pair.source_path),
                        local(pair.target_path),
                        profile=pair.profile,
                        refine=refine,
                        solver=solver,
                    )
                    rec = {**base, "ok": True, "attempts": res.attempts, "result": res.to_dict()}
                except EquiGSPRError as exc:
                    rec = {**base, "ok": False, "attempts": exc.attempts, "error": exc.as_dict()}
                except (OSError, ValueError) as exc:  # unreadable file, bad format: this pair only
                    rec = {**base, "ok": False, "attempts": 0, "error": _local_error(exc, "invalid_file")}
                except Exception as exc:  # a bug must not take the other pairs down with it
                    rec = {**base, "ok": False, "attempts": 0, "error": _local_error(exc, "client_error")}
                latency = (time.perf_counter() - t0) * 1e3
                rec["latency_ms"] = round(latency, 3)
                rec["finished_at"] = _now()
                # one writer (this event loop), one line per pair, flushed at once: a
                # killed run loses only the pairs still in flight
                out_fh.write(json.dumps(rec, separators=(",", ":")) + "\n")
                out_fh.flush()
                if rec["ok"]:
                    summary.succeeded += 1
                    summary.latencies_ms.append(latency)
                else:
                    summary.failed += 1
                    summary.failures.append((pair.id, _reason(rec["error"])))
                if progress is not None:
                    progress.update(1)
                    progress.set_postfix(ok=summary.succeeded, failed=summary.failed, refresh=False)
            finally:
                sem.release()

        tasks: set[asyncio.Task] = set()
        for pair in todo:
            await sem.acquire()  # at most `concurrency` pairs read, encoded or in flight
            task = asyncio.create_task(one(pair))
            tasks.add(task)
            task.add_done_callback(tasks.discard)
        if tasks:
            await asyncio.gather(*tasks)


def run_batch(
    manifest: str | Path,
    url: str,
    out: str | Path,
    *,
    concurrency: int = 4,
    profile: str = "indoor",
    refine: bool = True,
    solver: str | None = None,
    limit: int | None = None,
    retry_failed: bool = False,
    progress: bool = True,
    client_kwargs: dict[str, Any] | None = None,
    transport: Any = None,
    bag: dict[str, Any] | None = None,
) -> BatchSummary:
    """The ``batch`` command as a function (see the module doc); returns the summary.

    ``manifest`` may be a ROS bag: its pairs are then ``bag_pairs(manifest, **bag)``.
    ``transport`` is passed to the ``AsyncClient`` (tests: an in-process transport).
    """
    from .client_bags import is_bag

    if concurrency < 1:
        raise ValueError("concurrency must be at least 1")
    if is_bag(manifest):
        pairs = bag_pairs(manifest, profile=profile, **(bag or {}))
    else:
        pairs = read_manifest(manifest, profile)
    out = Path(out)
    done = read_done(out)
    if retry_failed:
        failed = {pid for pid, rec in done.items() if not rec.get("ok")}
        if failed:
            _drop_failures(out, failed)
            done = {pid: rec for pid, rec in done.items() if pid not in failed}
    todo = [p for p in pairs if p.id not in done]
    if limit is not None:
        todo = todo[: max(0, limit)]
    summary = BatchSummary(
        total=len(pairs),
        skipped=len(pairs) - len([p for p in pairs if p.id not in done]),
        earlier_failures=[
            (p.id, _reason(done[p.id].get("error") or {})) for p in pairs if p.id in done and not done[p.id].get("ok")
        ],
    )
    with tempfile.TemporaryDirectory(prefix="equigspr-bag-") as scratch:
        local = _bag_scans_as_files(todo, Path(scratch))
        _run(todo, out, summary, url, concurrency, client_kwargs, refine, solver, progress, transport, local)
    return summary


def _bag_scans_as_files(todo: list[ManifestPair], scratch: Path) -> Callable[[Path], Path]:
    """Every bag message the pairs name, read in one pass per bag into ``scratch`` (.npy),
    and a function from a manifest path to the file to send. A message that cannot be
    read fails its pairs only (the function raises its error for them)."""
    from .client_bags import BagRef, extract_messages

    refs = {str(p): BagRef.parse(str(p)) for pair in todo for p in (pair.source_path, pair.target_path)}
    refs = {k: r for k, r in refs.items() if r is not None}
    if not refs:
        return lambda p: p
    files = extract_messages(list(refs.values()), scratch)

    def local(path: Path) -> Path:
        ref = refs.get(str(path))
        if ref is None:
            return path
        got = files[ref]
        if isinstance(got, Exception):
            raise got
        return got

    return local


def _run(
    todo: list[ManifestPair],
    out: Path,
    summary: BatchSummary,
    url: str,
    concurrency: int,
    client_kwargs: dict[str, Any] | None,
    refine: bool,
    solver: str | None,
    progress: bool,
    transport: Any,
    local: Callable[[Path], Path],
) -> None:
    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), unit="pair", desc="batch", file=sys.stderr, dynamic_ncols=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        with open(out, "a", encoding="utf-8") as fh:
            asyncio.run(
                _batch_async(
                    todo, fh, summary, url, concurrency, client_kwargs or {}, refine, solver, bar, transport, local
                )
            )
    except KeyboardInterrupt:
        summary.interrupted = True
    finally:
        summary.wall_s = time.perf_counter() - t0
        if bar is not None:
            bar.close()


def add_batch_command(subparsers: Any) -> None:
    """``batch``: its arguments and ``func``."""
    from .client_args import add_connection_args, add_pipeline_args

    b = subparsers.add_parser(
        "batch",
        help="register the pairs of a manifest through the service (resumable)",
        description="Register every pair of MANIFEST (CSV with header source,target[,profile][,id], or JSONL "
        "of {source, target, profile?, id?}; relative paths are relative to the manifest's folder; "
        "a cloud may be a ROS bag message, BAG:TOPIC@N for the N-th message on TOPIC or "
        "BAG:TOPIC@tSECONDS for the one stamped SECONDS). One JSON line per pair is appended to "
        "--out as it completes; pairs already there (by id, default 'source|target' as written in "
        "the manifest) are skipped, so an interrupted run resumes where it stopped. The exit status "
        "is 1 while the output holds failures of the manifest's pairs, earlier ones included. "
        "MANIFEST may also be a ROS bag (rosbag2 folder, .db3, .mcap or ROS 1 .bag): its messages on "
        "--topic within --start/--end, every --stride-th, each against the one --gap before it.",
    )
    b.add_argument("manifest", type=Path, help="CSV or JSONL manifest of the pairs, or a ROS bag")
    g = b.add_argument_group("a bag as the manifest")
    g.add_argument("--topic", default=None, help="PointCloud2 topic (default: the bag's only one)")
    g.add_argument("--start", type=float, default=None, help="seconds from the bag's first message")
    g.add_argument("--end", type=float, default=None, help="seconds from the bag's first message")
    g.add_argument("--stride", type=int, default=1, help="keep every N-th message of the range (default 1)")
    g.add_argument("--gap", type=int, default=1, help="pair each kept message with the one N before it (default 1)")
    b.add_argument("--out", type=Path, default=Path("results.jsonl"), help="JSONL results (default results.jsonl)")
    b.add_argument("--concurrency", type=int, default=4, help="requests in flight (default 4)")
    add_pipeline_args(b, "indoor", "profile of the pairs whose manifest row names none (default indoor)")
    b.add_argument("--limit", type=int, default=None, help="run at most this many not-yet-done pairs, then stop")
    b.add_argument(
        "--retry-failed",
        action="store_true",
        help="run again the pairs recorded as failed (their failure lines are removed first, "
        "so every pair stays in the output once)",
    )
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_connection_args(b, url_required=True)
    b.set_defaults(func=cmd_batch)


def cmd_batch(args: argparse.Namespace) -> int:
    """Run ``batch``; 0 when every pair of the manifest has a result, 1 while failures remain,
    2 for a bad manifest, 130 when interrupted."""
    from .client_args import client_kwargs, err

    try:
        summary = run_batch(
            args.manifest,
            args.url,
            args.out,
            concurrency=args.concurrency,
            profile=args.profile,
            refine=not args.no_refine,
            solver=args.solver,
            limit=args.limit,
            retry_failed=args.retry_failed,
            progress=not args.no_progress,
            client_kwargs=client_kwargs(args),
            bag={"topic": args.topic, "start": args.start, "end": args.end, "stride": args.stride, "gap": args.gap},
        )
    except (OSError, ValueError) as exc:
        err(str(exc))
        return 2
    print(summary.format())
    if summary.interrupted:
        return 130
    return 1 if summary.failures_left else 0
