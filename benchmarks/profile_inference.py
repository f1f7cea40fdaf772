"""Profile inference and the local frame, measured (issue 18 part A).

1. The profile rule (``model.registration.profile_inference``) on synthetic clouds of
   every sensor preset and scene type it scans (``--seeds`` pairs each, both clouds) and
   on the dev pairs (``../shared/data``): how often the inferred profile is the
   generator's, and how often naming the right profile would be refused (it must never).
2. Frame independence: a dev pair moved by common shifts up to 1e6 m, FPFH + ICP in the
   local frame; the pose's change (deg, cm) against the unshifted pair.
3. How long a KITTI pair named ``indoor`` takes to be refused (``profile_mismatch``).

    .venv/bin/python benchmarks/profile_inference.py --seeds 2
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from model.data.synthetic import make_pair
from model.data.synthetic.sensors import SENSORS
from model.geometry.metrics import rotation_error_deg
from model.geometry.pointio import read_points
from model.geometry.transforms import make_transform
from model.registration import Pipeline
from model.registration.errors import ProfileMismatchError
from model.registration.pair_cache import PairCache
from model.registration.profile_inference import cloud_profile, survey_cloud
from model.registration.solvers import get_solver
from model.registration.survey import survey_pair

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def judge(src, tgt, profile: str) -> tuple[str, bool, float, float, float]:
    """(inferred, refused when the right profile is named, source extent, target extent, ms)."""
    t0 = time.perf_counter()
    inferred = survey_pair(src, tgt).profile
    ms = (time.perf_counter() - t0) * 1e3
    try:
        survey_pair(src, tgt, profile)
        refused = False
    except ProfileMismatchError:
        refused = True
    return inferred, refused, survey_cloud(src).extent_m, survey_cloud(tgt).extent_m, ms


def profiles(seeds: int) -> None:
    rows = defaultdict(lambda: [0, 0, 0, [], []])  # (profile, sensor, scene) -> n, right, refused, extents, ms
    cloud_right = defaultdict(lambda: [0, 0])
    for name, pre in SENSORS.items():
        for scene in pre.scenes:
            for seed in range(seeds):
                p = make_pair(pre.profile, 100 + seed, sensor=name, scene=scene, split=None)
                inferred, refused, es, et, ms = judge(p.source, p.target, pre.profile)
                r = rows[(pre.profile, name, scene)]
                r[0] += 1
                r[1] += inferred == pre.profile
                r[2] += refused
                r[3] += [es, et]
                r[4].append(ms)
                for c in (p.source, p.target):
                    cloud_right[pre.profile][0] += 1
                    cloud_right[pre.profile][1] += cloud_profile(survey_cloud(c)) == pre.profile
    pairs = json.loads((DATA / "pairs.json").read_text())
    for p in pairs:
        src, tgt = read_points(DATA / p["source"]), read_points(DATA / p["target"])
        inferred, refused, es, et, ms = judge(src, tgt, p["profile"])
        rows[(p["profile"], "dev:" + p["id"], "real")] = [
            1,
            int(inferred == p["profile"]),
            int(refused),
            [es, et],
            [ms],
        ]
    print(
        "| profile | sensor | scene | pairs | inferred right | right name refused | extent m (min-max) | survey ms (median) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    tot = [0, 0, 0]
    for (prof, sensor, scene), (n, right, refused, ext, ms) in sorted(rows.items()):
        tot = [tot[0] + n, tot[1] + right, tot[2] + refused]
        print(
            f"| {prof} | {sensor} | {scene} | {n} | {right} | {refused} | {min(ext):.1f}-{max(ext):.1f} | "
            f"{np.median(ms):.0f} |"
        )
    print(
        f"\npairs: {tot[0]}, profile inferred right: {tot[1]} ({100 * tot[1] / tot[0]:.1f} %), "
        f"right profile refused: {tot[2]}"
    )
    for prof, (n, right) in sorted(cloud_right.items()):
        print(f"synthetic {prof} clouds one by one: {right}/{n} right")


def frame_shift(pair_id: str) -> None:
    pairs = {p["id"]: p for p in json.loads((DATA / "pairs.json").read_text())}
    p = pairs[pair_id]
    src = read_points(DATA / p["source"]).astype(np.float64)
    tgt = read_points(DATA / p["target"]).astype(np.float64)

    def pose(v):
        pipe = Pipeline(p["profile"])
        prepared = pipe.prepare(src + v, tgt + v)
        cache = PairCache(prepared.pair)
        cand = pipe.solve(prepared.pair, None, get_solver("fpfh"), cache)
        T, _ = pipe.refine(prepared.pair, pipe.verify(cand, "fpfh"), cand, cache)
        return prepared.pair.from_local(T)

    T0 = pose(np.zeros(3))
    print(f"\n| {pair_id}: common shift (m) | rotation change (deg) | translation change at the source (cm) |")
    print("|---|---|---|")
    for v in ([1e3, -700, 50], [5e3, 0, 0], [1e5, 1e5, 10], [1e6, -1e6, 1e3], [-1e6, 7.5e5, -3e2]):
        v = np.asarray(v, np.float64)
        T = pose(v)
        exp = make_transform(np.eye(3), v) @ T0 @ make_transform(np.eye(3), -v)
        at = src.mean(axis=0) + v
        d = np.linalg.norm((T[:3, :3] - exp[:3, :3]) @ at + T[:3, 3] - exp[:3, 3])
        print(f"| ({v[0]:g}, {v[1]:g}, {v[2]:g}) | {rotation_error_deg(T[:3, :3], exp[:3, :3]):.2g} | {100 * d:.2g} |")


def refusal(pair_id: str = "outdoor-5-0", repeats: int = 5) -> None:
    """How long a KITTI pair named ``indoor`` takes to be refused (the survey alone)."""
    pairs = {p["id"]: p for p in json.loads((DATA / "pairs.json").read_text())}
    p = pairs[pair_id]
    src, tgt = read_points(DATA / p["source"]), read_points(DATA / p["target"])
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        try:
            survey_pair(src, tgt, "indoor")
        except ProfileMismatchError:
            times.append((time.perf_counter() - t0) * 1e3)
    print(f"\n{pair_id} named indoor: refused {len(times)}/{repeats} times, median {np.median(times):.0f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=2, help="synthetic pairs per sensor and scene")
    ap.add_argument("--shift-pair", default="indoor-1-0")
    args = ap.parse_args()
    profiles(args.seeds)
    frame_shift(args.shift_pair)
    refusal()


if __name__ == "__main__":
    main()
