"""Does a float16 payload change the pose? (a table; not a test)

Every real pair of ../shared/data is registered in-process with the shipped models
(``model.registration.register``, default solver, ICP) twice: from the clouds
as float32, and from the same clouds rounded to float16 as a client sending
``dtype=float16`` would (1 / 2048 relative precision: 2 - 4 cm at 40 - 80 m). RE / TE
are against the ground truth.

    python benchmarks/payload_precision.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from model.engine.onnx_engine import OnnxEngine
from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.pointio import read_points
from model.registration import NoPoseError, register

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"


def main() -> None:
    engines = {
        p: OnnxEngine(REPO / "service" / "models" / f"{p}.onnx", providers=["CPUExecutionProvider"])
        for p in ("indoor", "outdoor")
    }
    print("| pair | max abs coordinate (m) | float32: RE deg / TE cm / fitness | float16: RE deg / TE cm / fitness |")
    print("|---|---:|---|---|")
    for p in json.loads((DATA / "pairs.json").read_text()):
        src, tgt = read_points(DATA / p["source"]), read_points(DATA / p["target"])
        T_gt = np.asarray(p["T_target_source"], np.float64)
        cells = []
        for dtype in (np.float32, np.float16):
            try:
                r = register(
                    src.astype(dtype).astype(np.float32),
                    tgt.astype(dtype).astype(np.float32),
                    engines[p["profile"]],
                    p["profile"],
                    min_fitness=0.0,
                )
            except NoPoseError as exc:
                cells.append(f"no pose ({exc.message.split(':')[0]})")
                continue
            cells.append(
                f"{rotation_error_deg(r.T_target_source, T_gt):.3f} / "
                f"{100 * translation_error_m(r.T_target_source, T_gt):.2f} / {r.fitness:.3f}"
            )
        print(f"| {p['id']} | {np.abs(src).max():.1f} | {cells[0]} | {cells[1]} |")


if __name__ == "__main__":
    main()
