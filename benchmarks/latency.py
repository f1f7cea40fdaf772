"""Latency of the Equi-GSPR network on CPU: PyTorch eager vs ONNX Runtime (issue #4).

    .venv/bin/python benchmarks/latency.py [--profiles indoor outdoor]
        [--onnx FILE ...] [--checkpoint FILE ...] [--reexport]
        [--batches 1 4 16] [--threads 1 2] [--variants fp32 int8 fp16]
        [--runs 30] [--no-eager] [--spinning default|on|off] [--no-split]
        [--repeats 1] [--wait-idle 0] [--out FILE.md]

Prints markdown tables (it is a benchmark, not a test: nothing fails on a slow machine).

Models. ``--onnx`` files (default ``service/models/{indoor,outdoor}.onnx``) and
``--checkpoint`` files are matched to profiles by their metadata (ONNX
``metadata_props['profile']``, the checkpoint's ``profile``). PyTorch eager runs the
checkpoint; without one it builds ``EquiGSPR`` from the ONNX file's ``network_config``
metadata with random weights (seed 0) and says so: latency does not depend on the
weights. ``--reexport`` (implied by ``--checkpoint`` without ``--onnx``) exports the eager
model with the current network code (``export.onnx_export.export_network``, parity-gated)
and times that file, so that both runtimes run the same code and weights; without it the
ONNX file is timed as it is (a file exported by older code keeps that code's graph).

Method.
- Every configuration (runtime, variant, batch B, threads T) runs in a fresh subprocess,
  so its peak memory is the honest high-water mark (``VmHWM``, what ``ru_maxrss``
  reports for a process that did not inherit its parent's) of a process that loaded one model
  (ONNX Runtime workers import numpy and onnxruntime only, no torch). The subprocesses
  get ``MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=100000000000`` (DESIGN.md: without them
  eager PyTorch loses its time to page faults at larger batches) and OMP/MKL thread
  counts equal to T; onnxruntime gets ``intra_op_num_threads = T``, one inter-op thread,
  sequential execution, ORT_ENABLE_ALL.
- Inputs are the real pairs of ``../shared/data/pairs.json`` of the profile after the
  shared preprocessing (``model.geometry.preprocess.prepare_pair``), repeated to fill a
  batch. Each worker warms up 3 times, then times ``--runs`` runs at batch 1 and
  ``max(5, runs // B)`` at batch B: wall-clock p50 / p95 per batch and per pair, and the
  process CPU time per pair (median), which is the robust number on a shared machine
  (with T = 2 and a busy machine, wall time measures the scheduler, see DESIGN.md).
- FLOPs per pair: matrix products of one forward at batch 1 as counted by
  ``torch.utils.flop_counter.FlopCounterMode`` (as ``benchmarks/network_cost.py``;
  elementwise work, TopK and gathers are not counted). Achieved GFLOP/s = FLOPs per pair
  x pairs per second (p50), shown against this machine's fp32 matrix-multiply peak,
  measured here: the best of a few 2048 x 2048 x 2048 sgemm (torch.mm) at each T.
- ``onnxruntime split`` rows (T >= 2, unless ``--no-split``): the service's engine
  (``model.engine.onnx_engine.OnnxEngine``) running the model's split files (``NAME.encoder.onnx``,
  ``NAME.head.onnx``, written by the export beside ``NAME.onnx``): the source and target
  encoders as two concurrent onnxruntime calls with T / 2 threads each, then the head.
  The plain ``onnxruntime`` rows run ``NAME.onnx`` in one session with T intra-op
  threads (onnxruntime's ORT_PARALLEL mode does not run independent branches of one
  graph concurrently on CPU; measured, see docs/latency.md).
- Shared machine: ``--repeats R`` runs every configuration R times, round-robin over
  the configurations (each time in a fresh subprocess), and reports the median over the
  repeats of each statistic, with the range of the p50 over the repeats;
  ``--wait-idle S`` waits (at most S seconds) before each run until the machine's other
  CPU use drops below 10 % of one core, sampled over 0.5 s.
- Variants of the ONNX model: ``fp32``; ``int8``: ``onnxruntime.quantization.
  quantize_dynamic`` (weights int8, activations quantised per call); ``fp16``: float32
  weight initializers (16 elements or more) stored as float16 and cast back to float32
  on load, inputs, outputs and small constants (eps guards) stay float32 (ORT folds the
  casts, so this is a size and precision change, not a compute-type change: ONNX
  Runtime's CPU kernels for the network's ops are float32).
- Accuracy of each variant against fp32 (ONNX Runtime, one thread) on every real pair:
  max |dq|, max |dt|, relative feature error, and the correspondence solver
  (``model.geometry.correspondence.correspondence_pose``, no ICP) run on each variant's
  features: its pose against fp32's pose (dR, dt) and success against the ground truth
  (profile thresholds). A variant is kept only if accuracy on the real pairs is
  unchanged: the same success on every pair and, on the pairs that fp32 registers, a
  pose within a tenth of the profile's success thresholds of fp32's (indoor 1.5 deg /
  3 cm, outdoor 0.5 deg / 6 cm); on a pair that fails either way the pose is arbitrary
  and only reported. The eager row shows the float32 noise floor between the runtimes.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.append(str(ROOT))  # appended: a PYTHONPATH checkout (e.g. an older tree) wins

DEFAULT_PAIRS = ROOT.parent / "shared" / "data" / "pairs.json"
MALLOC_ENV = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": "100000000000"}
OUTPUT_NAMES = ["quaternion", "translation", "source_features", "target_features"]
WARMUP = 3


# --------------------------------------------------------------------------- workers


def _rss_mb() -> float:
    """Peak resident set of this process in MB: VmHWM (ru_maxrss survives exec on Linux and
    would report the parent's size in a freshly spawned worker)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _time_runs(fn, runs: int) -> tuple[list[float], list[float]]:
    for _ in range(WARMUP):
        fn()
    wall, cpu = [], []
    for _ in range(runs):
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return wall, cpu


def worker(spec: dict) -> dict:
    """One configuration, in its own process. Prints nothing but the JSON result."""
    kind, threads = spec["kind"], spec["threads"]
    if kind == "sgemm":
        import torch

        torch.set_num_threads(threads)
        n = spec.get("n", 2048)
        a, b = torch.randn(n, n), torch.randn(n, n)
        wall, _ = _time_runs(lambda: torch.mm(a, b), spec.get("runs", 5))
        return {"gflops": 2.0 * n**3 / min(wall) / 1e9}
    data = np.load(spec["inputs"])
    src, tgt = data["source"], data["target"]
    rss_import = _rss_mb()
    if kind == "ort":
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.log_severity_level = 3
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if spec.get("spinning") in ("on", "off"):
            so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spec["spinning"] == "on" else "0")
        rss_import = _rss_mb()
        sess = ort.InferenceSession(spec["model"], so, providers=["CPUExecutionProvider"])
        feed = {"source_points": src, "target_points": tgt}
        fn = lambda: sess.run(OUTPUT_NAMES, feed)  # noqa: E731
    elif kind == "ort-split":
        from model.engine.onnx_engine import OnnxEngine

        spin = {"on": True, "off": False}.get(spec.get("spinning"))
        rss_import = _rss_mb()
        eng = OnnxEngine(
            spec["model"], providers=["CPUExecutionProvider"], threads=threads, split=True, allow_spinning=spin
        )
        if not eng.split:
            raise RuntimeError(f"{spec['model']}: no usable split files")
        fn = lambda: eng(src, tgt)  # noqa: E731
    elif kind == "torch":
        import torch

        torch.set_num_threads(threads)
        try:
            torch.set_num_interop_threads(1)
        except RuntimeError:
            pass
        rss_import = _rss_mb()
        net = _build_eager(spec["model"], spec.get("config"))
        s, t = torch.from_numpy(src), torch.from_numpy(tgt)

        def fn():
            with torch.inference_mode():
                net(s, t)
    else:
        raise ValueError(kind)
    wall, cpu = _time_runs(fn, spec["runs"])
    return {"wall": wall, "cpu": cpu, "rss_mb": _rss_mb(), "rss_import_mb": rss_import}


def _build_eager(checkpoint: str | None, config: dict | None):
    """The eager network: from a checkpoint, or from a configuration with random weights."""
    import torch

    if checkpoint:
        from model.training.train import load_checkpoint

        net, _ = load_checkpoint(checkpoint)
        return net.eval()
    from model.network import EquiGSPR, NetworkConfig

    torch.manual_seed(0)
    return EquiGSPR(NetworkConfig(**config)).eval()


def busy_fraction(dt: float = 0.5) -> float:
    """Share of all CPUs busy over ``dt`` seconds (from /proc/stat; 0 where unreadable)."""

    def read():
        v = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
        return sum(v), v[3] + v[4]  # total, idle + iowait

    try:
        t0, i0 = read()
        time.sleep(dt)
        t1, i1 = read()
    except (OSError, ValueError, IndexError):
        return 0.0
    return 1.0 - (i1 - i0) / max(t1 - t0, 1)


def wait_idle(limit_s: float) -> float:
    """Wait (at most limit_s) until other processes use < 10 % of one CPU; returns the last busy share."""
    t0, busy = time.time(), busy_fraction()
    while busy > 0.1 / (os.cpu_count() or 1) and time.time() - t0 < limit_s:
        busy = busy_fraction()
    return busy


def run_worker(spec: dict, threads: int) -> dict:
    env = dict(os.environ, **MALLOC_ENV)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[var] = str(threads)
    out = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(spec)],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode != 0:
        raise RuntimeError(f"worker {spec['kind']} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------- models


def split_files(path: Path) -> dict[str, Path]:
    """The split files of an exported model (export.onnx_export.split_paths)."""
    return {role: path.with_name(f"{path.stem}.{role}.onnx") for role in ("encoder", "head")}


def onnx_meta(path: Path) -> dict:
    import onnx

    m = onnx.load(str(path), load_external_data=False)
    return {p.key: p.value for p in m.metadata_props}


def fp16_weights(src: Path, dst: Path, min_size: int = 16) -> int:
    """Store float32 initializers with >= min_size elements as float16, each followed by a
    Cast back to float32 (inputs, outputs and small constants stay float32). Returns the
    number of converted initializers."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    m = onnx.load(str(src))
    g = m.graph
    casts, converted = [], 0
    for init in g.initializer:
        if init.data_type != TensorProto.FLOAT:
            continue
        arr = numpy_helper.to_array(init)
        if arr.size < min_size:
            continue
        name = init.name
        init.CopyFrom(numpy_helper.from_array(arr.astype(np.float16), name + "__fp16"))
        casts.append(helper.make_node("Cast", [name + "__fp16"], [name], to=TensorProto.FLOAT, name=name + "__cast"))
        converted += 1
    for inp in list(g.input):  # initializers listed as graph inputs (old exporters)
        if any(c.output[0] == inp.name for c in casts):
            g.input.remove(inp)
    nodes = list(g.node)
    del g.node[:]
    g.node.extend(casts + nodes)
    onnx.save(m, str(dst))
    return converted


def int8_dynamic(src: Path, dst: Path) -> None:
    import logging

    from onnxruntime.quantization import QuantType, quantize_dynamic

    logging.getLogger().setLevel(logging.ERROR)
    quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8)


def flops_per_pair(net, src: np.ndarray, tgt: np.ndarray) -> float:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        net(torch.from_numpy(src[:1]), torch.from_numpy(tgt[:1]))
    return float(counter.get_total_flops())


# --------------------------------------------------------------------------- accuracy


def real_pairs(profile: str, pairs_json: Path, n_points: int):
    from model.data.datasets import JsonPairs
    from model.geometry.preprocess import prepare_pair

    out = []
    for s in JsonPairs(pairs_json, profiles=[profile]):
        a, b = s.load()
        out.append((s.id, prepare_pair(a, b, profile, n_points), s.T_target_source))
    return out


def ort_outputs(path: Path, pairs) -> list[list[np.ndarray]]:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    return [
        sess.run(OUTPUT_NAMES, {"source_points": p.source.points[None], "target_points": p.target.points[None]})
        for _, p, _ in pairs
    ]


def eager_outputs(net, pairs) -> list[list[np.ndarray]]:
    import torch

    res = []
    with torch.no_grad():
        for _, p, _ in pairs:
            o = net(torch.from_numpy(p.source.points[None]), torch.from_numpy(p.target.points[None]))
            res.append(
                [o.quaternion.numpy(), o.translation.numpy(), o.source_features.numpy(), o.target_features.numpy()]
            )
    return res


def solver_poses(pairs, outs) -> list[np.ndarray]:
    from model.geometry.correspondence import correspondence_pose

    return [
        correspondence_pose(p.source.caller_points, p.target.caller_points, o[2][0], o[3][0], p.profile.voxel_size)[0]
        for (_, p, _), o in zip(pairs, outs)
    ]


def accuracy(pairs, ref_outs, ref_poses, outs) -> dict:
    """Differences against the reference outputs and solver poses (see module docstring)."""
    from model.geometry.metrics import rotation_error_deg, translation_error_m

    poses = solver_poses(pairs, outs)
    prof = pairs[0][1].profile
    dq = max(float(np.abs(o[0] - r[0]).max()) for o, r in zip(outs, ref_outs))
    dt = max(float(np.abs(o[1] - r[1]).max()) for o, r in zip(outs, ref_outs))
    df = max(
        float(np.linalg.norm(o[i] - r[i]) / max(np.linalg.norm(r[i]), 1e-12))
        for o, r in zip(outs, ref_outs)
        for i in (2, 3)
    )
    dR = [rotation_error_deg(T, T0) for T, T0 in zip(poses, ref_poses)]
    dT = [translation_error_m(T, T0) for T, T0 in zip(poses, ref_poses)]
    succ = [prof.success(rotation_error_deg(T, gt), translation_error_m(T, gt)) for T, (_, _, gt) in zip(poses, pairs)]
    ref_succ = [
        prof.success(rotation_error_deg(T, gt), translation_error_m(T, gt)) for T, (_, _, gt) in zip(ref_poses, pairs)
    ]
    ok = [i for i, s_ in enumerate(ref_succ) if s_]  # pairs that fp32 registers
    dR_ok = max((dR[i] for i in ok), default=0.0)
    dT_ok = max((dT[i] for i in ok), default=0.0)
    same = succ == ref_succ and dR_ok < 0.1 * prof.max_re_deg and dT_ok < 0.1 * prof.max_te_m
    return {
        "dq": dq,
        "dt": dt,
        "df": df,
        "dR": max(dR),
        "dT": max(dT),
        "dR_ok": dR_ok,
        "dT_ok": dT_ok,
        "succ": sum(succ),
        "ref_succ": sum(ref_succ),
        "n": len(pairs),
        "unchanged": same,
    }


# --------------------------------------------------------------------------- main


def _match(paths: list[str] | None, key, profiles: list[str]) -> dict[str, Path]:
    out = {}
    for p in paths or []:
        prof = key(Path(p))
        if prof in profiles:
            out[prof] = Path(p)
    return out


def _ckpt_profile(path: Path) -> str:
    import torch

    ck = torch.load(path, map_location="cpu", weights_only=False)
    return ck.get("profile") or ck.get("train_config", {}).get("profile", "indoor")


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--profiles", nargs="+", default=["indoor", "outdoor"], choices=["indoor", "outdoor"])
    ap.add_argument("--onnx", nargs="+", help="ONNX files (default service/models/{profile}.onnx)")
    ap.add_argument("--checkpoint", nargs="+", help="training checkpoints for PyTorch eager (and --reexport)")
    ap.add_argument("--reexport", action="store_true", help="time the eager model exported with the current code")
    ap.add_argument("--batches", nargs="+", type=int, default=[1, 4, 16])
    ap.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--variants", nargs="+", default=["fp32", "int8", "fp16"], choices=["fp32", "int8", "fp16"])
    ap.add_argument(
        "--variant-batches",
        nargs="+",
        type=int,
        default=None,
        help="batches at which int8/fp16 are timed (default: all)",
    )
    ap.add_argument("--runs", type=int, default=30, help="timed runs at batch 1 (batch B: max(5, runs // B))")
    ap.add_argument("--no-eager", action="store_true")
    ap.add_argument(
        "--spinning",
        default="default",
        choices=["default", "on", "off"],
        help="onnxruntime intra-op spin-waiting (default: onnxruntime's, on)",
    )
    ap.add_argument("--no-split", action="store_true", help="no 'onnxruntime split' rows (the engine's split files)")
    ap.add_argument(
        "--repeats", type=int, default=1, help="runs of every configuration (round-robin); medians reported"
    )
    ap.add_argument(
        "--wait-idle",
        type=float,
        default=0.0,
        metavar="S",
        help="before each run wait at most S seconds for the machine to be idle",
    )
    ap.add_argument("--pairs", type=Path, default=DEFAULT_PAIRS)
    ap.add_argument("--out", type=Path, help="also write the report here")
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0

    import onnxruntime as ort
    import torch

    from model.geometry.metrics import rotation_error_deg, translation_error_m

    lines: list[str] = []

    def emit(s: str = "") -> None:
        print(s, flush=True)
        lines.append(s)

    load0, t_start = os.getloadavg(), time.time()
    onnx_files = _match(args.onnx, lambda p: onnx_meta(p).get("profile"), args.profiles)
    ckpts = _match(args.checkpoint, _ckpt_profile, args.profiles)
    for prof in args.profiles:
        if prof not in onnx_files and not (prof in ckpts and (args.reexport or not args.onnx)):
            onnx_files[prof] = ROOT / "service" / "models" / f"{prof}.onnx"
    peak = {t: run_worker({"kind": "sgemm", "threads": t}, t)["gflops"] for t in args.threads}

    cpu_name = (
        next(
            (
                ln.split(":", 1)[1].strip()
                for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")
            ),
            platform.processor(),
        )
        if Path("/proc/cpuinfo").exists()
        else platform.processor()
    )
    emit("# Equi-GSPR latency, PyTorch eager vs ONNX Runtime (CPU)")
    emit()
    emit(f"- command: `{' '.join([Path(sys.executable).name, 'benchmarks/latency.py', *sys.argv[1:]])}`")
    emit(
        f"- machine: {cpu_name}, {os.cpu_count()} logical CPUs; torch {torch.__version__}, onnxruntime {ort.__version__}"
    )
    emit(
        f"- subprocess per configuration, {' '.join(f'{k}={v}' for k, v in MALLOC_ENV.items())}; "
        f"onnxruntime spinning: {args.spinning}; {WARMUP} warm-up runs, {args.runs} timed runs at batch 1 "
        f"(max(5, {args.runs} // B) at batch B); {args.repeats} repeat(s) of every configuration, round-robin"
        + (f", each after waiting up to {args.wait_idle:.0f} s for an idle machine" if args.wait_idle else "")
    )
    emit(
        "- fp32 sgemm peak (torch.mm 2048^3, best of 5): "
        + ", ".join(f"{t} thread{'s' if t > 1 else ''} {g:.0f} GFLOP/s" for t, g in peak.items())
    )

    acc_rows: list[str] = []
    with tempfile.TemporaryDirectory(prefix="equigspr-latency-") as tmp:
        tmp = Path(tmp)
        for prof in args.profiles:
            # --- models -------------------------------------------------------------
            ckpt = ckpts.get(prof)
            meta = onnx_meta(onnx_files[prof]) if prof in onnx_files and onnx_files[prof].exists() else {}
            if ckpt is not None:
                net = _build_eager(str(ckpt), None)
                config, weights = None, f"checkpoint `{ckpt}`"
            else:
                if not meta:
                    raise SystemExit(f"{prof}: no ONNX file ({onnx_files.get(prof)}) and no checkpoint")
                config = json.loads(meta["network_config"])
                net = _build_eager(None, config)
                weights = "random weights (seed 0) built from the ONNX file's network_config: latency does not depend on the weights"
            n_points = net.config.n_points
            if args.reexport or prof not in onnx_files:
                from export.onnx_export import export_network

                fp32 = tmp / f"{prof}-fp32.onnx"
                rep = export_network(net, prof, fp32, n_random=2, pairs_json=args.pairs)
                onnx_desc = f"the eager model exported now with the current code, {rep}"
            else:
                fp32 = onnx_files[prof]
                onnx_desc = f"`{fp32}` as given (version {meta.get('model_version', '?')}, git {meta.get('git_commit', '?')[:12]})"
            files = {"fp32": fp32}
            if "int8" in args.variants:
                files["int8"] = tmp / f"{prof}-int8.onnx"
                int8_dynamic(fp32, files["int8"])
            if "fp16" in args.variants:
                files["fp16"] = tmp / f"{prof}-fp16.onnx"
                fp16_weights(fp32, files["fp16"])

            # --- inputs, FLOPs, accuracy ---------------------------------------------
            pairs = real_pairs(prof, args.pairs, n_points)
            prof_obj = pairs[0][1].profile
            src_all = np.stack([p.source.points for _, p, _ in pairs])
            tgt_all = np.stack([p.target.points for _, p, _ in pairs])
            inputs = {}
            for b in args.batches:
                sel = np.arange(b) % len(pairs)
                inputs[b] = tmp / f"{prof}-b{b}.npz"
                np.savez(inputs[b], source=src_all[sel], target=tgt_all[sel])
            flops = flops_per_pair(net, src_all, tgt_all)
            emit()
            emit(
                f"## {prof}: N={n_points}, k={net.config.k}, graph={net.config.graph}, "
                f"{flops / 1e9:.2f} GFLOP per pair (matrix products)"
            )
            emit(f"- eager: {weights}")
            emit(f"- ONNX: {onnx_desc}")
            emit(
                f"- inputs: the {len(pairs)} real {prof} pairs of `{args.pairs.name}`, preprocessed, repeated to fill a batch"
            )

            ref = ort_outputs(files["fp32"], pairs)
            ref_poses = solver_poses(pairs, ref)
            ref_succ = sum(
                prof_obj.success(rotation_error_deg(T, gt), translation_error_m(T, gt))
                for T, (_, _, gt) in zip(ref_poses, pairs)
            )
            kept = {"fp32": True}
            acc = {}
            if ckpt is not None or args.reexport:
                acc["eager (torch)"] = accuracy(pairs, ref, ref_poses, eager_outputs(net, pairs))
            for v in args.variants:
                if v != "fp32":
                    acc[v] = accuracy(pairs, ref, ref_poses, ort_outputs(files[v], pairs))
                    kept[v] = acc[v]["unchanged"]
            for name, a in acc.items():
                size = f"{files[name].stat().st_size / 1e6:.2f} MB" if name in files else "-"
                verdict = ("kept" if a["unchanged"] else "dropped") if name in files else "reference"
                acc_rows.append(
                    f"| {prof} | {name} | {a['dq']:.1e} | {a['dt']:.1e} | {a['df']:.1e} | "
                    f"{a['dR_ok']:.2f} / {a['dT_ok'] * 100:.2f} | {a['dR']:.2f} / {a['dT'] * 100:.2f} | "
                    f"{a['succ']}/{a['n']} (fp32 {a['ref_succ']}/{a['n']}) | {size} | {verdict} |"
                )
            acc_rows.append(
                f"| {prof} | fp32 | - | - | - | - | - | {ref_succ}/{len(pairs)} | "
                f"{files['fp32'].stat().st_size / 1e6:.2f} MB | baseline |"
            )

            # --- latency --------------------------------------------------------------
            rows = []
            eager_p50: dict[tuple[int, int], float] = {}
            configs = []
            for b in args.batches:
                for t in args.threads:
                    if not args.no_eager:
                        configs.append(("torch eager", "fp32", b, t))
                    for v in args.variants:
                        if v == "fp32" or args.variant_batches is None or b in args.variant_batches:
                            configs.append(("onnxruntime", v, b, t))
            split_ok = (
                not args.no_split
                and "fp32" in args.variants
                and all(p.exists() for p in split_files(files["fp32"]).values())
            )
            if split_ok:
                configs = [
                    c
                    for b in args.batches
                    for t in args.threads
                    for c in [x for x in configs if x[2] == b and x[3] == t]
                    + ([("onnxruntime split", "fp32", b, t)] if t >= 2 else [])
                ]
            results: dict[tuple, list[dict]] = {c: [] for c in configs}
            for rep_i in range(args.repeats):
                for runtime, v, b, t in configs:
                    runs = args.runs if b == 1 else max(5, args.runs // b)
                    spec = {"threads": t, "runs": runs, "inputs": str(inputs[b])}
                    if runtime == "torch eager":
                        spec.update(kind="torch", model=str(ckpt) if ckpt else None, config=config)
                    else:
                        spec.update(
                            kind="ort-split" if runtime == "onnxruntime split" else "ort",
                            model=str(files[v]),
                            spinning=args.spinning,
                        )
                    if args.wait_idle:
                        wait_idle(args.wait_idle)
                    r = run_worker(spec, t)
                    results[(runtime, v, b, t)].append(r)
                    wall = [w * 1e3 for w in r["wall"]]
                    print(
                        f"  [{prof}] repeat {rep_i + 1}/{args.repeats} {runtime} {v} B={b} T={t}: "
                        f"p50 {_pct(wall, 50) / b:.1f} ms/pair, load {os.getloadavg()[0]:.2f}",
                        file=sys.stderr,
                        flush=True,
                    )
            for (runtime, v, b, t), rs in results.items():
                p50s = [_pct([w * 1e3 for w in r["wall"]], 50) for r in rs]
                p50 = float(np.median(p50s))
                p95 = float(np.median([_pct([w * 1e3 for w in r["wall"]], 95) for r in rs]))
                cpu = float(np.median([_pct([c * 1e3 for c in r["cpu"]], 50) for r in rs])) / b
                rss = max(r["rss_mb"] for r in rs)
                rss_add = max(r["rss_mb"] - r["rss_import_mb"] for r in rs)
                if runtime == "torch eager":
                    eager_p50[(b, t)] = p50
                speedup = f"{eager_p50[(b, t)] / p50:.2f}x" if runtime != "torch eager" and (b, t) in eager_p50 else "-"
                gflops = flops * b / (p50 / 1e3) / 1e9
                spread = f" ({min(p50s) / b:.1f}-{max(p50s) / b:.1f})" if len(rs) > 1 else ""
                rows.append(
                    f"| {runtime} | {v}{'' if kept.get(v, True) else ' (dropped)'} | {b} | {t} | {p50:.1f} | {p95:.1f} | "
                    f"{p50 / b:.1f}{spread} | {p95 / b:.1f} | {cpu:.1f} | {speedup} | {gflops:.1f} | "
                    f"{100 * gflops / peak[t]:.0f} % | {rss:.0f} ({rss_add:+.0f}) |"
                )
            emit()
            emit(
                "| runtime | variant | batch | threads | p50 ms/batch | p95 ms/batch | p50 ms/pair"
                + (" (range over repeats)" if args.repeats > 1 else "")
                + " | p95 ms/pair | "
                "CPU ms/pair (median) | speed-up vs eager (p50) | GFLOP/s (p50) | of sgemm peak | peak RSS MB (model + run) |"
            )
            emit("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
            for row in rows:
                emit(row)

    emit()
    emit("## Variants: accuracy on the real pairs against ONNX Runtime fp32")
    emit()
    emit(
        "dq, dt: max abs difference of the regressed quaternion and translation (m); features: max relative "
        "Frobenius error; solver dR / dt: max difference (deg / cm) of the correspondence-solver pose from fp32's, "
        "over the pairs that fp32 registers and over all pairs (on a pair that neither registers the pose is "
        "arbitrary); success: solver poses within the profile's RE / TE thresholds of the ground truth. Kept only "
        "if every pair's success is the same and, on the pairs fp32 registers, the pose is within a tenth of the "
        "thresholds of fp32's."
    )
    emit()
    emit(
        "| profile | variant | dq | dt (m) | features (rel) | solver dR / dt, registered pairs | solver dR / dt, all pairs "
        "| success | file | verdict |"
    )
    emit("|---|---|---:|---:|---:|---:|---:|---|---:|---|")
    for row in acc_rows:
        emit(row)
    load1 = os.getloadavg()
    emit()
    emit(
        f"Load average (1, 5, 15 min) at start {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, "
        f"at end {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}; {os.cpu_count()} logical CPUs; "
        f"{(time.time() - t_start) / 60:.1f} min."
    )
    if args.out:
        args.out.write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
