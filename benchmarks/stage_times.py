"""Where one registration's time goes: ``register()`` per dev pair with the shipped models,
its stage timings (the third of three calls), and the dense keypoint descriptors of one
cloud alone (a table).

    .venv/bin/python benchmarks/stage_times.py [--threads 2]

The load average is printed with the table; compare runs only at equal load.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from model.data.cases import real_cases
from model.engine.onnx_engine import OnnxEngine
from model.geometry.descriptors import keypoint_descriptors
from model.geometry.preprocess import prepare_cloud
from model.geometry.profiles import get_profile
from model.registration.pipeline import register
from model.registration.survey import survey_pair

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("preprocess", "inference", "solve", "refine", "verify", "information", "total")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime threads (default 2)")
    args = ap.parse_args()
    engines = {
        p: OnnxEngine(
            ROOT / "service" / "models" / f"{p}.onnx", providers=["CPUExecutionProvider"], threads=args.threads
        )
        for p in ("indoor", "outdoor")
    }
    print(f"load average {os.getloadavg()[0]:.2f} ({os.cpu_count()} CPUs), onnxruntime threads {args.threads}\n")
    print("| case | " + " | ".join(f"{s} (ms)" for s in STAGES) + " | descriptors of the target (ms) |")
    print("|---|" + "---:|" * (len(STAGES) + 1))
    for case in real_cases(ROOT.parent / "shared" / "data" / "pairs.json", 1):
        src, tgt, origin = case.load()
        for _ in range(3):
            res = register(src, tgt, engines[case.profile], case.profile, source_origin=origin)
        frame = survey_pair(src, tgt, case.profile).frame
        cloud = prepare_cloud(tgt, case.profile, frame_origin=frame.target_origin)
        vs = get_profile(case.profile).voxel_size
        t0 = time.perf_counter()
        for _ in range(3):
            keypoint_descriptors(cloud.local_points, cloud.local_voxels, vs)
        desc_ms = (time.perf_counter() - t0) / 3 * 1e3
        cells = " | ".join(f"{res.timings_ms.get(s, float('nan')):.1f}" for s in STAGES)
        print(f"| {case.id} | {cells} | {desc_ms:.1f} |", flush=True)


if __name__ == "__main__":
    main()
