"""Does the network add to its input descriptor? The training's validation set, scored
with the raw dense descriptor as the features (no network) and with checkpoints' features.

Same held-out synthetic pairs, rotations and metrics as the ``val`` rows of a training
log (``model.training.train.validate``): correspondence solver without ICP, RR by the
profile's success thresholds, median share of mutual matches within the positive radius.

    .venv/bin/python benchmarks/validation_features.py --config configs/indoor.json \
        --checkpoint runs/indoor/best.pt [--checkpoint ...]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from model.geometry.correspondence import correspondence_pose, mutual_matches
from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.profiles import get_profile
from model.training.config import load_config
from model.training.train import forward, load_checkpoint, load_pools


def score(batches, features, profile: str) -> dict[str, float]:
    """RR, RE / TE medians and the median inlier share for per-batch (fs, ft) features."""
    prof = get_profile(profile)
    rows, inliers = [], []
    for batch, (fs, ft) in zip(batches, features):
        for b in range(len(batch.source)):
            src, tgt, T = batch.source[b], batch.target[b], batch.T[b]
            T_cor, _ = correspondence_pose(src, tgt, fs[b], ft[b], prof.voxel_size)
            re, te = rotation_error_deg(T_cor, T), translation_error_m(T_cor, T)
            rows.append((re, te, prof.success(re, te)))
            i, j, _ = mutual_matches(fs[b], ft[b])
            moved = src[i].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
            ok = np.linalg.norm(moved - tgt[j], axis=1) < batch.radius[b]
            inliers.append(float(ok.mean()) if len(i) else 0.0)
    a = np.array(rows, dtype=np.float64)
    return {
        "cases": len(a),
        "rr": 100 * a[:, 2].mean(),
        "re_med": float(np.median(a[:, 0])),
        "te_med": float(np.median(a[:, 1])),
        "inliers": 100 * float(np.median(inliers)),
        "inliers_mean": 100 * float(np.mean(inliers)),
    }


@torch.no_grad()
def network_features(path: str, batches):
    net, ckpt = load_checkpoint(path)
    net.eval()
    feats = []
    for batch in batches:
        out = forward(net, batch)
        feats.append((out.source_features.numpy(), out.target_features.numpy()))
    return feats, ckpt.get("step")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--checkpoint", action="append", default=[])
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(args.config)
    _, batches = load_pools(cfg)
    rows = [
        (
            "raw descriptor (no network)",
            "-",
            score(batches, [(b.source_desc, b.target_desc) for b in batches], cfg.profile),
        )
    ]
    for path in args.checkpoint:
        feats, step = network_features(path, batches)
        rows.append((Path(path).as_posix(), step, score(batches, feats, cfg.profile)))
    print(f"\nvalidation set of {args.config} ({cfg.profile}, {rows[0][2]['cases']} pairs)\n")
    print("| features | step | RR (%) | RE med (deg) | TE med (m) | inliers median (%) | inliers mean (%) |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, step, m in rows:
        print(
            f"| {name} | {step} | {m['rr']:.1f} | {m['re_med']:.2f} | {m['te_med']:.3f} | {m['inliers']:.1f} "
            f"| {m['inliers_mean']:.1f} |"
        )


if __name__ == "__main__":
    main()
