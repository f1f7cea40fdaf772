"""How much of each training step is the pose regression, how much the feature term?
Gradient norms on the encoder of one batch of the grown pool, per loss term (a table).

    .venv/bin/python benchmarks/gradient_balance.py --checkpoint runs/indoor/last.pt --config configs/indoor.json

Reported: the norm of the gradient of each term with respect to the encoder's
parameters, and the norm of the whole step's gradient on the encoder and on the pose
head (LRFT, similarity, decoder) against ``grad_clip`` (each group is clipped to it:
above it, that group's step is scaled down). With ``detach_regression`` the pose terms'
encoder gradient is zero by construction.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from model.training.config import load_config
from model.training.data import augment_batch
from model.training.pool import load_pool
from model.training.train import forward, load_checkpoint, losses_of, rotation_mode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--batches", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(args.config)
    net, ckpt = load_checkpoint(args.checkpoint)
    net.train()
    pool = load_pool(cfg.pool_dir, cfg.profile)
    rng = np.random.default_rng(0)
    enc = [p for p in net.encoder.parameters()]
    rows = []
    for _ in range(args.batches):
        batch = augment_batch(
            pool, rng.integers(0, len(pool), cfg.batch_size), rng, rotation_mode(cfg), cfg.max_tilt_deg
        )
        terms = losses_of(cfg, forward(net, batch, cfg.detach_regression), batch)
        pose = terms["rot"] + cfg.trans_weight * terms["trans"] + cfg.beta * terms["reg"]

        def norm(loss: torch.Tensor, params) -> float:
            g = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
            return float(sum(float((x * x).sum()) for x in g if x is not None) ** 0.5)

        head = [p for n, p in net.named_parameters() if not n.startswith("encoder.")]
        rows.append(
            (
                norm(cfg.feature_weight * terms["feature"], enc),
                norm(terms["rot"], enc),
                norm(cfg.trans_weight * terms["trans"], enc),
                norm(pose, enc),
                norm(terms["total"], enc),
                norm(terms["total"], head),
            )
        )
    a = np.array(rows)
    print(
        f"{args.checkpoint} (step {ckpt['step']}), {cfg.profile}, detach_regression={cfg.detach_regression}, "
        f"mean of {args.batches} batches of {cfg.batch_size}\n"
    )
    print(
        "| encoder grad norm: feature | rotation | translation | all pose terms | whole step: encoder | "
        "whole step: pose head | grad_clip |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|")
    m = a.mean(axis=0)
    print(f"| {m[0]:.2f} | {m[1]:.2f} | {m[2]:.2f} | {m[3]:.2f} | {m[4]:.2f} | {m[5]:.2f} | {cfg.grad_clip} |")


if __name__ == "__main__":
    main()
