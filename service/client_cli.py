"""Command-line tools of the client: ``register``, ``batch`` and ``odometry``.

``add_client_commands(subparsers)`` adds the three sub-commands to the ``equigspr``
console script (service/cli.py); ``main(argv)`` runs them on their own
(``python -m service.client_cli ...``). See docs/client.md for examples.

- ``register SRC TGT``: one pair, through the service with ``--url``, else in-process
  (``LocalRegistrar`` on the shipped ONNX models). ``--plot`` draws the alignment.
- ``batch MANIFEST --url URL``: many pairs with ``--concurrency`` requests in flight,
  one JSON line per pair appended to ``--out`` as it completes (flushed), resumable:
  pairs whose id is already in the output are skipped, so an interrupted run is simply
  started again. Failures are recorded with their reason and the run goes on.
- ``odometry SCAN_DIR``: consecutive scans registered (scan k+1 onto scan k), chained
  into poses written in KITTI format, with a trajectory plot and, given ground truth,
  the drift.

Nothing heavy is imported at module import (httpx, tqdm, matplotlib, onnxruntime are
imported inside the commands), so adding these commands costs ``equigspr serve``
nothing and needs no extra it does not use.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import io
import json
import os
import re
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Sequence

import numpy as np

__all__ = [
    "add_client_commands",
    "main",
    "ManifestPair",
    "read_manifest",
    "read_done",
    "run_batch",
    "BatchSummary",
    "plot_alignment",
    "plot_trajectory",
    "chain_poses",
    "write_kitti_poses",
    "trajectory_drift",
]

PROFILE_NAMES = ("indoor", "outdoor")
API_KEY_ENV = "EQUIGSPR_API_KEY"


# ----------------------------------------------------------------------------------
# Argument wiring
# ----------------------------------------------------------------------------------


def _add_connection_args(p: argparse.ArgumentParser, url_required: bool) -> None:
    g = p.add_argument_group("service")
    g.add_argument("--url", required=url_required,
                   help="base URL of the service, e.g. http://127.0.0.1:8000"
                        + ("" if url_required else " (without it: run in-process on the shipped models)"))
    g.add_argument("--api-key", default=os.environ.get(API_KEY_ENV),
                   help=f"API key, sent as a Bearer token (default: ${API_KEY_ENV}; prefer the variable "
                        "over the flag, which other users can see in the process list)")
    g.add_argument("--timeout", type=float, default=60.0, help="read timeout per request, seconds (default 60)")
    g.add_argument("--retries", type=int, default=4,
                   help="attempts per request on 502/503/504 and connection errors (default 4; 1 = no retry)")
    g.add_argument("--compression", choices=["zstd", "lz4", "none"], default="zstd")
    g.add_argument("--dtype", choices=["float32", "float16"], default="float32",
                   help="wire precision (float16 halves the payload, rounds to |x| * 2^-11)")


def _add_local_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("in-process (no --url)")
    g.add_argument("--models-dir", type=Path, default=None, help="folder of indoor.onnx / outdoor.onnx "
                   "(default: the models shipped in service/models)")
    g.add_argument("--threads", type=int, default=None, help="onnxruntime threads")


def _add_pipeline_args(p: argparse.ArgumentParser, profile_default: str, profile_help: str) -> None:
    p.add_argument("--profile", choices=PROFILE_NAMES, default=profile_default, help=profile_help)
    p.add_argument("--solver", default=None, help="solver name (default: the service's default, "
                   "'correspondence'; also 'regression')")
    p.add_argument("--no-refine", action="store_true", help="skip the ICP refinement")


def add_client_commands(subparsers: Any) -> None:
    """Add ``register``, ``batch`` and ``odometry`` to an argparse sub-parser set.

    Each sets ``func`` to a function ``(args) -> int`` (the exit status).
    """
    r = subparsers.add_parser(
        "register", help="register one pair (through the service with --url, else in-process)",
        description="Register SRC onto TGT and print T_target_source (maps SRC points into TGT's frame).")
    r.add_argument("source", type=Path, help="source cloud (.ply, .pcd, .npy, KITTI .bin)")
    r.add_argument("target", type=Path, help="target cloud")
    _add_pipeline_args(r, "indoor", "sensor profile (default indoor)")
    r.add_argument("--source-origin", type=float, nargs=3, metavar=("X", "Y", "Z"), help="sensor position in SRC")
    r.add_argument("--target-origin", type=float, nargs=3, metavar=("X", "Y", "Z"), help="sensor position in TGT")
    r.add_argument("--plot", type=Path, help="write a PNG of the alignment (top and side view)")
    r.add_argument("--json", action="store_true", help="print the result as JSON")
    _add_connection_args(r, url_required=False)
    _add_local_args(r)
    r.set_defaults(func=cmd_register)

    b = subparsers.add_parser(
        "batch", help="register the pairs of a manifest through the service (resumable)",
        description="Register every pair of MANIFEST (CSV with header source,target[,profile][,id], or JSONL "
                    "of {source, target, profile?, id?}; relative paths are relative to the manifest's folder). "
                    "One JSON line per pair is appended to --out as it completes; pairs already there (by id, "
                    "default 'source|target' as written in the manifest) are skipped, so an interrupted run "
                    "resumes where it stopped.")
    b.add_argument("manifest", type=Path)
    b.add_argument("--out", type=Path, default=Path("results.jsonl"), help="JSONL results (default results.jsonl)")
    b.add_argument("--concurrency", type=int, default=4, help="requests in flight (default 4)")
    _add_pipeline_args(b, "indoor", "profile of the pairs whose manifest row names none (default indoor)")
    b.add_argument("--limit", type=int, default=None, help="run at most this many not-yet-done pairs, then stop")
    b.add_argument("--retry-failed", action="store_true",
                   help="run again the pairs recorded as failed (their failure lines are removed first, "
                        "so every pair stays in the output once)")
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_connection_args(b, url_required=True)
    b.set_defaults(func=cmd_batch)

    o = subparsers.add_parser(
        "odometry", help="chain consecutive scans of a folder into a trajectory (KITTI poses)",
        description="Register scan k+1 (source) onto scan k (target) for consecutive scans in name order, "
                    "chain pose_k+1 = pose_k @ T_k_k+1 from pose_0 = identity, and write the poses in KITTI "
                    "format (12 numbers a line, row-major 3x4).")
    o.add_argument("scan_dir", type=Path)
    o.add_argument("--glob", default="*.bin", help="scan file pattern (default '*.bin')")
    _add_pipeline_args(o, "outdoor", "sensor profile (default outdoor)")
    o.add_argument("--out", type=Path, default=Path("poses.txt"), help="KITTI poses file (default poses.txt)")
    o.add_argument("--plot", type=Path, help="write a PNG of the trajectory (x-y top view)")
    o.add_argument("--gt", type=Path, help="ground-truth KITTI poses file: print the drift against it")
    o.add_argument("--calib", type=Path, help="KITTI calib.txt: --gt holds camera-0 poses, converted to the "
                   "LiDAR frame with its Tr (without it --gt is taken to be in the scans' frame)")
    o.add_argument("--max-scans", type=int, default=None, help="use only the first N scans")
    o.add_argument("--concurrency", type=int, default=4, help="requests in flight with --url (default 4)")
    o.add_argument("--no-progress", action="store_true")
    _add_connection_args(o, url_required=False)
    _add_local_args(o)
    o.set_defaults(func=cmd_odometry)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="equigspr", description="Equi-GSPR registration client")
    add_client_commands(ap.add_subparsers(dest="command", required=True))
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


def _client_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    import httpx

    from .client import RetryPolicy

    return dict(
        api_key=args.api_key or None,
        timeout=httpx.Timeout(connect=5.0, read=args.timeout, write=max(30.0, args.timeout / 2), pool=args.timeout),
        retry=RetryPolicy(max_attempts=max(1, args.retries)),
        compression=args.compression, dtype=args.dtype,
    )


def _registrar(args: argparse.Namespace):
    """A ``Client`` for --url, else a ``LocalRegistrar`` (both context managers)."""
    if args.url:
        from .client import Client

        return Client(args.url, **_client_kwargs(args))
    from .local import DEFAULT_MODELS_DIR, LocalRegistrar

    return LocalRegistrar(args.models_dir or DEFAULT_MODELS_DIR, threads=args.threads)


def _err(msg: str) -> None:
    print(f"equigspr: error: {msg}", file=sys.stderr)


# ----------------------------------------------------------------------------------
# register
# ----------------------------------------------------------------------------------


def format_result(res: Any) -> str:
    """Human-readable lines of a ``RegistrationResponse``."""
    T = np.array2string(res.T_target_source, precision=6, suppress_small=True, floatmode="fixed",
                        max_line_width=120)
    t = np.asarray(res.translation)
    m = res.model
    timing_order = ["decode", "preprocess", "inference", "solve", "refine", "score", "total"]
    keys = [k for k in timing_order if k in res.timings_ms] + [k for k in res.timings_ms if k not in timing_order]
    lines = [
        "T_target_source =",
        T,
        f"fitness      {res.fitness:.4f}    inlier_rmse {res.inlier_rmse:.4f} m",
        f"rotation     {res.rotation_deg:.3f} deg    translation [{t[0]:.4f}, {t[1]:.4f}, {t[2]:.4f}] m",
        f"solver       {res.solver}{' + refine' if res.refined else ''}",
        f"model        {m.get('name', '?')} {m.get('version', '?')} on "
        f"{m.get('execution_provider') or m.get('provider') or '?'}",
        "timings_ms   " + "  ".join(f"{k} {res.timings_ms[k]:.1f}" for k in keys),
    ]
    if res.request_id:
        lines.append(f"request_id   {res.request_id}")
    return "\n".join(lines)


def cmd_register(args: argparse.Namespace) -> int:
    from .client import load_points
    from .client_errors import EquiGSPRError

    try:
        # read once here: the plot needs the clouds too
        src, tgt = load_points(args.source), load_points(args.target)
    except (OSError, ValueError) as exc:
        _err(str(exc))
        return 1
    try:
        with _registrar(args) as reg:
            res = reg.register(src, tgt, profile=args.profile, refine=not args.no_refine, solver=args.solver,
                               source_origin=args.source_origin, target_origin=args.target_origin)
    except EquiGSPRError as exc:
        _err(str(exc))
        return 1
    print(json.dumps(res.to_dict(), indent=2) if args.json else format_result(res))
    if args.plot:
        plot_alignment(src, tgt, res.T_target_source, args.plot,
                       title=f"{args.source.name} -> {args.target.name}  fitness {res.fitness:.3f}")
        if not args.json:
            print(f"plot         {args.plot}")
    return 0


def _subsample(points: np.ndarray, max_points: int, seed: int = 0) -> np.ndarray:
    pts = points[np.isfinite(points).all(axis=1)]
    if len(pts) <= max_points:
        return pts
    idx = np.random.default_rng(seed).choice(len(pts), size=max_points, replace=False)
    return pts[np.sort(idx)]


def _figure(figsize: tuple[float, float]):
    # the object-oriented API with the Agg canvas: no pyplot, no global backend switch,
    # so this works headless and does not disturb a caller's own matplotlib state
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def plot_alignment(
    source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray, path: str | Path,
    max_points: int = 20000, title: str | None = None,
) -> Path:
    """PNG of the source moved by T (orange) over the target (blue): top view (x-y) and
    side view (x-z). Each cloud is subsampled to ``max_points`` for speed."""
    from model.geometry.transforms import transform_points

    moved = transform_points(T_target_source, _subsample(np.asarray(source, np.float32), max_points, 1))
    tgt = _subsample(np.asarray(target, np.float32), max_points, 2)
    fig = _figure((13, 6.5))
    axes = fig.subplots(1, 2)
    for ax, (i, j), name in zip(axes, [(0, 1), (0, 2)], ["top view (x-y)", "side view (x-z)"]):
        ax.scatter(tgt[:, i], tgt[:, j], s=0.4, c="tab:blue", alpha=0.6, linewidths=0, label="target", rasterized=True)
        ax.scatter(moved[:, i], moved[:, j], s=0.4, c="tab:orange", alpha=0.6, linewidths=0,
                   label="source (aligned)", rasterized=True)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(name)
        ax.set_xlabel("xyz"[i] + " (m)")
        ax.set_ylabel("xyz"[j] + " (m)")
    axes[0].legend(loc="upper right", markerscale=12)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    return path


# ----------------------------------------------------------------------------------
# batch
# ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class ManifestPair:
    id: str
    source: str  # as written in the manifest
    target: str
    profile: str
    source_path: Path  # resolved against the manifest's folder
    target_path: Path


def _resolve(base: Path, p: str) -> Path:
    q = Path(p).expanduser()
    return q if q.is_absolute() else base / q


def read_manifest(path: str | Path, default_profile: str = "indoor") -> list[ManifestPair]:
    """Pairs of a CSV (header: source,target[,profile][,id]) or JSONL manifest.

    The format is chosen by extension (.csv; .jsonl / .ndjson / .json), else by the first
    non-blank character ('{' means JSONL). The default id is ``source|target`` as written
    (not the resolved paths), so moving the data and the manifest together keeps resume
    working. Duplicate ids are an error: resume counts on each id naming one pair.
    """
    path = Path(path)
    text = path.read_text(encoding="utf-8-sig")
    base = path.parent
    ext = path.suffix.lower()
    jsonl = ext in (".jsonl", ".ndjson", ".json") or (ext != ".csv" and text.lstrip().startswith("{"))
    rows: list[tuple[int, dict]] = []
    if jsonl:
        for n, line in enumerate(text.splitlines(), 1):
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}:{n}: not a JSON object: {exc}") from None
            if not isinstance(obj, dict):
                raise ValueError(f"{path}:{n}: expected a JSON object, got {type(obj).__name__}")
            rows.append((n, obj))
    else:
        reader = csv.DictReader(io.StringIO(text))
        names = [h.strip().lower() for h in (reader.fieldnames or [])]
        if "source" not in names or "target" not in names:
            raise ValueError(f"{path}: the CSV header must name 'source' and 'target' (got {reader.fieldnames})")
        reader.fieldnames = names
        for n, row in enumerate(reader, 2):
            if not any((v or "").strip() for v in row.values() if isinstance(v, str)):
                continue
            rows.append((n, {k: (v.strip() if isinstance(v, str) else v) for k, v in row.items() if k}))
    pairs: list[ManifestPair] = []
    seen: dict[str, int] = {}
    for n, row in rows:
        src, tgt = row.get("source"), row.get("target")
        if not src or not tgt:
            raise ValueError(f"{path}:{n}: 'source' and 'target' are required")
        profile = row.get("profile") or default_profile
        if profile not in PROFILE_NAMES:
            raise ValueError(f"{path}:{n}: unknown profile {profile!r}; expected one of {list(PROFILE_NAMES)}")
        pid = str(row.get("id") or f"{src}|{tgt}")
        if pid in seen:
            raise ValueError(f"{path}:{n}: duplicate id {pid!r} (first on line {seen[pid]})")
        seen[pid] = n
        pairs.append(ManifestPair(pid, str(src), str(tgt), profile, _resolve(base, str(src)), _resolve(base, str(tgt))))
    return pairs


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
    failures: list[tuple[str, str]] = field(default_factory=list)  # (id, reason)
    interrupted: bool = False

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
            lines.append(f"  latency per pair (client side, retries included): p50 {self.percentile(50):.1f} ms   "
                         f"p95 {self.percentile(95):.1f} ms")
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
        return "\n".join(lines)


def _reason(err: dict) -> str:
    head = " ".join(str(x) for x in (err.get("status"), err.get("code")) if x not in (None, ""))
    return f"{head}: {err.get('message')}" if head else str(err.get("message"))


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


async def _batch_async(
    todo: list[ManifestPair], out_fh: Any, summary: BatchSummary, url: str, concurrency: int,
    client_kwargs: dict[str, Any], refine: bool, solver: str | None, progress: Any,
    transport: Any = None,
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
                    res = await client.register(pair.source_path, pair.target_path, profile=pair.profile,
                                                refine=refine, solver=solver)
                    rec = {**base, "ok": True, "attempts": res.attempts, "result": res.to_dict()}
                except EquiGSPRError as exc:
                    rec = {**base, "ok": False, "attempts": exc.attempts, "error": exc.as_dict()}
                except (OSError, ValueError) as exc:  # unreadable file, bad format: this pair only
                    rec = {**base, "ok": False, "attempts": 0,
                           "error": {"type": type(exc).__name__, "status": None, "code": "bad_file",
                                     "message": str(exc), "field": None}}
                except Exception as exc:  # a bug must not take the other pairs down with it
                    rec = {**base, "ok": False, "attempts": 0,
                           "error": {"type": type(exc).__name__, "status": None, "code": "client_error",
                                     "message": str(exc), "field": None}}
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
) -> BatchSummary:
    """The ``batch`` command as a function (see the module doc); returns the summary.

    ``transport`` is passed to the ``AsyncClient`` (tests: an in-process transport).
    """
    if concurrency < 1:
        raise ValueError("concurrency must be at least 1")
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
    summary = BatchSummary(total=len(pairs), skipped=len(pairs) - len([p for p in pairs if p.id not in done]))
    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), unit="pair", desc="batch", file=sys.stderr, dynamic_ncols=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        with open(out, "a", encoding="utf-8") as fh:
            asyncio.run(_batch_async(todo, fh, summary, url, concurrency, client_kwargs or {}, refine, solver,
                                     bar, transport))
    except KeyboardInterrupt:
        summary.interrupted = True
    finally:
        summary.wall_s = time.perf_counter() - t0
        if bar is not None:
            bar.close()
    return summary


def cmd_batch(args: argparse.Namespace) -> int:
    try:
        summary = run_batch(
            args.manifest, args.url, args.out, concurrency=args.concurrency, profile=args.profile,
            refine=not args.no_refine, solver=args.solver, limit=args.limit, retry_failed=args.retry_failed,
            progress=not args.no_progress, client_kwargs=_client_kwargs(args),
        )
    except (OSError, ValueError) as exc:
        _err(str(exc))
        return 2
    print(summary.format())
    if summary.interrupted:
        return 130
    return 1 if summary.failed else 0


# ----------------------------------------------------------------------------------
# odometry
# ----------------------------------------------------------------------------------


def _natural_key(p: Path) -> list:
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", p.name)]


def chain_poses(relative: Sequence[np.ndarray]) -> np.ndarray:
    """(K+1, 4, 4) poses from K relative transforms T_k_k+1: pose_0 = I,
    pose_k+1 = pose_k @ T_k_k+1 (pose_k maps scan k into scan 0's frame)."""
    poses = [np.eye(4)]
    for T in relative:
        poses.append(poses[-1] @ np.asarray(T, dtype=np.float64))
    return np.stack(poses)


def write_kitti_poses(path: str | Path, poses: np.ndarray) -> None:
    """KITTI odometry format: one pose a line, the 12 numbers of its 3x4 row-major."""
    with open(path, "w", encoding="ascii") as fh:
        for P in np.asarray(poses, dtype=np.float64):
            fh.write(" ".join(f"{v:.9e}" for v in P[:3, :4].reshape(-1)) + "\n")


def _rot_err_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def trajectory_drift(est: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Drift of estimated poses against ground truth, both (K, 4, 4) from the same start.

    ``gt`` is re-based on its first pose. Returns the final position error (m, and in %
    of the ground-truth path length), the final rotation error (deg), the RMSE of the
    positions (ATE, m, no further alignment: the start is shared), and per-step relative
    errors (median and max of the translation in m and the rotation in deg).
    """
    est = np.asarray(est, np.float64)
    gt = np.asarray(gt, np.float64)
    gt = np.linalg.inv(gt[0]) @ gt
    pos_err = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    path_len = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
    rel_t, rel_r = [], []
    for k in range(len(est) - 1):
        E = np.linalg.inv(np.linalg.inv(gt[k]) @ gt[k + 1]) @ (np.linalg.inv(est[k]) @ est[k + 1])
        rel_t.append(float(np.linalg.norm(E[:3, 3])))
        rel_r.append(_rot_err_deg(E[:3, :3]))
    final = np.linalg.inv(gt[-1]) @ est[-1]
    return {
        "final_translation_m": float(pos_err[-1]),
        "final_translation_pct": float(100.0 * pos_err[-1] / path_len) if path_len > 0 else float("nan"),
        "final_rotation_deg": _rot_err_deg(final[:3, :3]),
        "ate_rmse_m": float(np.sqrt(np.mean(pos_err ** 2))),
        "path_length_m": path_len,
        "step_translation_median_m": float(np.median(rel_t)) if rel_t else float("nan"),
        "step_translation_max_m": float(np.max(rel_t)) if rel_t else float("nan"),
        "step_rotation_median_deg": float(np.median(rel_r)) if rel_r else float("nan"),
        "step_rotation_max_deg": float(np.max(rel_r)) if rel_r else float("nan"),
    }


def plot_trajectory(poses: np.ndarray, path: str | Path, gt: np.ndarray | None = None, title: str | None = None) -> Path:
    """PNG of the trajectory, x-y top view (and the ground truth, when given)."""
    fig = _figure((7.5, 7))
    ax = fig.subplots()
    xy = np.asarray(poses)[:, :2, 3]
    if gt is not None:
        g = np.asarray(gt)[:, :2, 3]
        ax.plot(g[:, 0], g[:, 1], "-", color="tab:gray", lw=1.5, label="ground truth")
    ax.plot(xy[:, 0], xy[:, 1], ".-", color="tab:red", lw=1.2, ms=3, label="estimate")
    ax.plot(xy[:1, 0], xy[:1, 1], "o", color="black", ms=6, label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    ax.set_title(title or f"trajectory, {len(xy)} poses (top view)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    return path


def _gt_for_scans(scans: list[Path], gt_path: Path, calib: Path | None) -> np.ndarray:
    """Ground-truth poses of the scans: by frame number when every scan's stem is one
    (KITTI's 000123.bin, so a subset of frames works), else in order."""
    from model.data.datasets import read_kitti_calib, read_kitti_poses

    gt = read_kitti_poses(gt_path)
    if calib is not None:
        Tr = read_kitti_calib(calib)  # velodyne -> camera 0
        gt = np.linalg.inv(Tr) @ gt @ Tr
    stems = [s.stem for s in scans]
    if all(s.isdigit() for s in stems) and max(int(s) for s in stems) < len(gt):
        return gt[[int(s) for s in stems]]
    if len(gt) < len(scans):
        raise ValueError(f"{gt_path} has {len(gt)} poses for {len(scans)} scans")
    return gt[: len(scans)]


async def _odometry_async(scans: list[Path], args: argparse.Namespace, bar: Any) -> list[Any]:
    import httpx

    from .client import AsyncClient
    from .client_errors import EquiGSPRError

    sem = asyncio.Semaphore(max(1, args.concurrency))
    kw = _client_kwargs(args)
    limits = httpx.Limits(max_connections=args.concurrency, max_keepalive_connections=args.concurrency)
    async with AsyncClient(args.url, limits=limits, **kw) as client:

        async def step(k: int) -> Any:
            async with sem:
                try:
                    # scan k+1 is the source, scan k the target: the answer is T_k_k+1
                    return await client.register(scans[k + 1], scans[k], profile=args.profile,
                                                 refine=not args.no_refine, solver=args.solver)
                except (EquiGSPRError, OSError, ValueError) as exc:
                    return exc
                finally:
                    if bar is not None:
                        bar.update(1)

        return list(await asyncio.gather(*(step(k) for k in range(len(scans) - 1))))


def cmd_odometry(args: argparse.Namespace) -> int:
    scans = sorted((p for p in args.scan_dir.glob(args.glob) if p.is_file()), key=_natural_key)
    if args.max_scans is not None:
        scans = scans[: args.max_scans]
    if len(scans) < 2:
        _err(f"odometry needs at least 2 scans matching {args.glob!r} in {args.scan_dir} (found {len(scans)})")
        return 2
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=len(scans) - 1, unit="pair", desc="odometry", file=sys.stderr, dynamic_ncols=True)
    t0 = time.perf_counter()
    try:
        if args.url:
            results = asyncio.run(_odometry_async(scans, args, bar))
        else:
            from .client_errors import EquiGSPRError

            results = []
            with _registrar(args) as reg:
                for k in range(len(scans) - 1):
                    try:
                        results.append(reg.register(scans[k + 1], scans[k], profile=args.profile,
                                                    refine=not args.no_refine, solver=args.solver))
                    except (EquiGSPRError, OSError, ValueError) as exc:
                        results.append(exc)
                    if bar is not None:
                        bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0

    # a failed step keeps the previous step's motion (constant velocity; identity for
    # the first): the chain goes on, and the step is reported so it is not mistaken
    # for a measured one
    relative: list[np.ndarray] = []
    failed: list[tuple[int, str]] = []
    for k, r in enumerate(results):
        if isinstance(r, Exception):
            failed.append((k, str(r)))
            relative.append(relative[-1] if relative else np.eye(4))
        else:
            relative.append(r.T_target_source)
    poses = chain_poses(relative)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_kitti_poses(args.out, poses)
    ok = [r for r in results if not isinstance(r, Exception)]
    fit = [r.fitness for r in ok]
    steps = np.linalg.norm(np.stack(relative)[:, :3, 3], axis=1)
    print(f"odometry: {len(scans)} scans, {len(results)} pairs in {wall:.1f} s "
          f"({len(results) / wall:.2f} pairs/s), {'service ' + args.url if args.url else 'in-process'}")
    print(f"  poses        {args.out} (KITTI format, pose_0 = identity)")
    print(f"  path length  {steps.sum():.2f} m; final position [{', '.join(f'{v:.2f}' for v in poses[-1, :3, 3])}] m")
    if fit:
        print(f"  fitness      median {np.median(fit):.3f}, min {np.min(fit):.3f}")
    for k, why in failed:
        print(f"  step {k} ({scans[k + 1].name} -> {scans[k].name}) failed, kept the previous motion: {why}")
    gt = None
    if args.gt:
        try:
            gt_raw = _gt_for_scans(scans, args.gt, args.calib)
        except (OSError, ValueError) as exc:
            _err(f"ground truth: {exc}")
            return 2
        gt = np.linalg.inv(gt_raw[0]) @ gt_raw
        d = trajectory_drift(poses, gt)
        print(f"  drift vs {args.gt.name}: final {d['final_translation_m']:.3f} m "
              f"({d['final_translation_pct']:.2f} % of {d['path_length_m']:.1f} m), "
              f"{d['final_rotation_deg']:.3f} deg; ATE RMSE {d['ate_rmse_m']:.3f} m")
        print(f"  per step: translation median {d['step_translation_median_m']:.3f} m "
              f"(max {d['step_translation_max_m']:.3f}), rotation median {d['step_rotation_median_deg']:.3f} deg "
              f"(max {d['step_rotation_max_deg']:.3f})")
    if args.plot:
        plot_trajectory(poses, args.plot, gt=gt)
        print(f"  plot         {args.plot}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
