"""Training throughput: pairs per second of one optimiser step (forward, loss, backward,
update) for network variants, on random clouds shaped like the profile's scans (a table).

    .venv/bin/python benchmarks/training_speed.py [--threads 1 2] [--batch 8] [--steps 4]

Rows: the shipped v1 network (learned PointNet descriptor, exact-partner InfoNCE), the
dense-descriptor network (supplied keypoint descriptors, radius objective) with 4, 2
and 0 graph layers. The machine is shared: the load average is printed with the table.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from model.geometry.descriptors import DIM
from model.network import EquiGSPR, NetworkConfig
from model.network.losses import registration_loss
from model.training.objectives import feature_matching_loss, radius_matching_loss

VARIANTS = {
    "v1: pointnet, exact": dict(descriptor="pointnet"),
    "dense descriptor, 4 layers, radius": dict(descriptor="supplied", supplied_dim=DIM),
    "dense descriptor, 2 layers, radius": dict(descriptor="supplied", supplied_dim=DIM, layers=2),
    "dense descriptor, 0 layers, radius": dict(descriptor="supplied", supplied_dim=DIM, layers=0),
}


def clouds(rng: np.random.Generator, B: int, n: int, extent: float) -> torch.Tensor:
    """Points on a few random planes per cloud (surfaces), centred."""
    out = []
    for _ in range(B):
        normals = rng.normal(size=(4, 3))
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        which = rng.integers(0, 4, n)
        p = rng.uniform(-extent, extent, size=(n, 3))
        p -= (np.einsum("ij,ij->i", p, normals[which]) - rng.uniform(-extent, extent, 4)[which])[:, None] * normals[
            which
        ]
        out.append(p - p.mean(0))
    return torch.from_numpy(np.stack(out).astype(np.float32))


def step_time(profile: str, overrides: dict, B: int, steps: int) -> float:
    net = EquiGSPR(NetworkConfig.for_profile(profile, **overrides))
    opt = torch.optim.AdamW(net.parameters(), 1e-3)
    rng = np.random.default_rng(0)
    extent = 2.0 if profile == "indoor" else 25.0
    src, tgt = clouds(rng, B, 1024, extent), clouds(rng, B, 1024, extent)
    ds, dt = torch.rand(B, 1024, DIM), torch.rand(B, 1024, DIM)
    T = torch.eye(4).expand(B, 4, 4).contiguous()
    radius = torch.full((B,), 0.15 if profile == "indoor" else 1.5)
    labels = torch.from_numpy(rng.integers(-1, 1024, (B, 1024)))
    supplied = overrides.get("descriptor") == "supplied"
    times = []
    for _ in range(steps + 1):
        t0 = time.perf_counter()
        out = net(src, tgt, ds, dt) if supplied else net(src, tgt)
        loss = registration_loss(out.quaternion, out.translation, T[:, :3, :3], T[:, :3, 3], out.l_reg)["total"]
        if supplied:
            f, _ = radius_matching_loss(out.source_features, out.target_features, src, tgt, T, radius)
        else:
            f, _ = feature_matching_loss(out.source_features, out.target_features, labels)
        opt.zero_grad()
        (loss + f).backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return float(np.median(times[1:]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, nargs="+", default=[1])
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--profiles", nargs="+", default=["indoor", "outdoor"])
    args = ap.parse_args()
    print(
        f"load average {os.getloadavg()[0]:.2f} ({os.cpu_count()} CPUs), batch {args.batch}, "
        f"median of {args.steps} steps\n"
    )
    print("| profile | variant | threads | s per step | pairs per s |")
    print("|---|---|---:|---:|---:|")
    for profile in args.profiles:
        for name, overrides in VARIANTS.items():
            for th in args.threads:
                torch.set_num_threads(th)
                s = step_time(profile, overrides, args.batch, args.steps)
                print(f"| {profile} | {name} | {th} | {s:.2f} | {args.batch / s:.2f} |", flush=True)


if __name__ == "__main__":
    main()
