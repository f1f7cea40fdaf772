"""``equigspr train``: the training loop.

Loss = the paper's L_rot + L_trans + beta L_reg (``model.network.losses``) plus, when
``feature_weight > 0``, the feature-matching term of ``objectives``. Every
``checkpoint_every`` steps ``last.pt`` is written (model, optimiser, step, RNG state),
so a run killed with the session resumes where it stopped; ``best.pt`` keeps the best
validation registration recall. ``log.csv``, ``curve.png`` and the effective
``config.json`` sit beside the checkpoints.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import time
from pathlib import Path

import numpy as np
import torch

from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.profiles import get_profile
from model.geometry.registration import correspondence_pose
from model.geometry.transforms import make_transform, quaternion_to_matrix
from model.network import EquiGSPR, NetworkConfig
from model.network.losses import registration_loss

from .config import TrainConfig
from .data import PairPool, augment_batch, build_pool
from .objectives import feature_matching_loss

__all__ = ["train", "load_checkpoint", "validate", "git_commit"]

VAL_SEED_OFFSET = 1_000_000


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parents[2], timeout=5).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> tuple[EquiGSPR, dict]:
    """(model in eval mode, the checkpoint dict) from a .pt written by ``train``."""
    ckpt = torch.load(path, map_location=map_location, weights_only=False)
    net = EquiGSPR(NetworkConfig(**ckpt["network_config"]))
    net.load_state_dict(ckpt["model"])
    net.eval()
    return net, ckpt


def _pools(cfg: TrainConfig) -> tuple[PairPool, PairPool]:
    if cfg.data != "synthetic":
        from model.data.datasets import JsonPairs, KittiOdometryPairs, ThreeDMatchPairs
        from .data import RawPair

        if cfg.data_root is None:
            raise ValueError(f"data={cfg.data} needs data_root")
        if cfg.data == "3dmatch":
            ds = ThreeDMatchPairs(cfg.data_root)
        elif cfg.data == "kitti":
            ds = KittiOdometryPairs(cfg.data_root, [f"{s:02d}" for s in range(6)],
                                    cache_file=cfg.cache_dir / "kitti-refined.json")
        else:
            ds = JsonPairs(cfg.data_root, profiles=[cfg.profile])

        def loader(k: int) -> RawPair:
            s = ds[k]
            src, tgt = s.load()
            return RawPair(src, tgt, s.T_target_source)

        n = len(ds)
        n_val = max(1, min(cfg.val_pairs, n // 10))
        order = np.random.default_rng(cfg.seed).permutation(n)
        val_idx, train_idx = sorted(order[:n_val].tolist()), sorted(order[n_val:].tolist()) or sorted(order.tolist())
        train = build_pool(cfg.profile, train_idx, cfg.samples_per_pair, cfg.match_radius_factor,
                           cfg.cache_dir, loader=loader, tag=cfg.data)
        val = build_pool(cfg.profile, val_idx, 1, cfg.match_radius_factor, cfg.cache_dir, loader=loader,
                         tag=cfg.data + "-val")
        return train, val
    train = build_pool(cfg.profile, list(range(cfg.train_pairs)), cfg.samples_per_pair,
                       cfg.match_radius_factor, cfg.cache_dir, cfg.workers)
    val = build_pool(cfg.profile, list(range(VAL_SEED_OFFSET, VAL_SEED_OFFSET + cfg.val_pairs)), 1,
                     cfg.match_radius_factor, cfg.cache_dir, cfg.workers)
    return train, val


@torch.no_grad()
def validate(net: EquiGSPR, batches: list[tuple], profile: str) -> dict[str, float]:
    """RE / TE / RR of the regression head and of the correspondence solver (no ICP)."""
    prof = get_profile(profile)
    net.eval()
    res: dict[str, list] = {"regression": [], "correspondence": []}
    for src, tgt, T, _ in batches:
        out = net(torch.from_numpy(src), torch.from_numpy(tgt))
        q = out.quaternion.double().numpy()
        t = out.translation.double().numpy()
        fs, ft = out.source_features.numpy(), out.target_features.numpy()
        for b in range(len(src)):
            T_reg = make_transform(quaternion_to_matrix(q[b]), t[b])
            T_cor, _ = correspondence_pose(src[b], tgt[b], fs[b], ft[b], prof.voxel_size)
            for name, Tp in (("regression", T_reg), ("correspondence", T_cor)):
                re, te = rotation_error_deg(Tp, T[b]), translation_error_m(Tp, T[b])
                res[name].append((re, te, prof.success(re, te)))
    out_m: dict[str, float] = {}
    for name, rows in res.items():
        a = np.array(rows, dtype=np.float64)
        out_m[f"{name}_rr"] = float(a[:, 2].mean())
        out_m[f"{name}_re_med"] = float(np.median(a[:, 0]))
        out_m[f"{name}_te_med"] = float(np.median(a[:, 1]))
    net.train()
    return out_m


def _plot(log_path: Path, png: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        return
    rows = list(csv.DictReader(log_path.open()))
    if not rows:
        return
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    step = [int(r["step"]) for r in rows if r["kind"] == "train"]
    for key in ("total", "rot", "trans", "reg", "feature"):
        ys = [float(r[key]) for r in rows if r["kind"] == "train"]
        if any(math.isfinite(y) for y in ys):
            axes[0].plot(step, ys, label=key)
    axes[0].set_yscale("log")
    axes[0].set_xlabel("step")
    axes[0].legend()
    axes[0].set_title("training loss")
    vrows = [r for r in rows if r["kind"] == "val"]
    if vrows:
        vs = [int(r["step"]) for r in vrows]
        for key in ("regression_rr", "correspondence_rr"):
            axes[1].plot(vs, [float(r[key]) for r in vrows], marker="o", label=key)
        axes[1].set_ylim(0, 1)
        axes[1].set_xlabel("step")
        axes[1].legend()
        axes[1].set_title("validation registration recall (synthetic, no ICP)")
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)


LOG_FIELDS = ["kind", "step", "time_s", "lr", "total", "rot", "trans", "reg", "feature", "feature_acc",
              "regression_rr", "regression_re_med", "regression_te_med",
              "correspondence_rr", "correspondence_re_med", "correspondence_te_med"]


def train(cfg: TrainConfig, progress: bool = True) -> Path:
    """Run (or resume) training; returns the path of the best checkpoint."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(
        {"train": cfg.model_dump(mode="json"), "network": cfg.network_config().model_dump(mode="json"),
         "digest": cfg.digest(), "git_commit": git_commit()}, indent=2))
    net_cfg = cfg.network_config()
    net = EquiGSPR(net_cfg)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    mode = cfg.rotation or ("full" if cfg.profile == "indoor" else "yaw")

    def lr_at(step: int) -> float:
        if step < cfg.warmup_steps:
            return cfg.lr * (step + 1) / cfg.warmup_steps
        p = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
        return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))

    step, best = 0, -1.0
    rng = np.random.default_rng(cfg.seed)
    last = out / "last.pt"
    if cfg.resume and last.exists():
        ckpt = torch.load(last, map_location="cpu", weights_only=False)
        net.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        step, best = ckpt["step"], ckpt.get("best", -1.0)
        rng.bit_generator.state = ckpt["rng"]
        torch.set_rng_state(ckpt["torch_rng"])
        print(f"resumed from {last} at step {step} (best {best:.3f})", flush=True)

    train_pool, val_pool = _pools(cfg)
    print(f"pool: {len(train_pool)} train entries, {len(val_pool)} val entries", flush=True)
    vrng = np.random.default_rng(12345)
    val_batches = [augment_batch(val_pool, np.arange(i, min(i + 16, len(val_pool))), vrng, mode, cfg.max_tilt_deg)
                   for i in range(0, len(val_pool), 16)]

    log_path = out / "log.csv"
    new_log = not log_path.exists() or step == 0
    log_f = log_path.open("w" if new_log else "a", newline="")
    writer = csv.DictWriter(log_f, fieldnames=LOG_FIELDS)
    if new_log:
        writer.writeheader()

    def save(path: Path, metrics: dict | None = None) -> None:
        tmp = path.with_suffix(".tmp")
        torch.save({
            "model": net.state_dict(), "optimizer": opt.state_dict(), "step": step, "best": best,
            "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
            "network_config": net_cfg.model_dump(mode="json"), "train_config": cfg.model_dump(mode="json"),
            "config_digest": cfg.digest(), "git_commit": git_commit(), "metrics": metrics or {},
            "profile": cfg.profile, "data": cfg.data,
        }, tmp)
        os.replace(tmp, path)

    try:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step, disable=not progress, desc=f"train {cfg.profile}")
    except ImportError:  # pragma: no cover
        bar = None
    net.train()
    t_start = time.time()
    while step < cfg.steps:
        for g in opt.param_groups:
            g["lr"] = lr_at(step)
        idx = rng.integers(0, len(train_pool), cfg.batch_size)
        src, tgt, T, labels = augment_batch(train_pool, idx, rng, mode, cfg.max_tilt_deg, cfg.jitter_m)
        out_net = net(torch.from_numpy(src), torch.from_numpy(tgt))
        R_gt = torch.from_numpy(T[:, :3, :3]).float()
        t_gt = torch.from_numpy(T[:, :3, 3]).float()
        losses = registration_loss(out_net.quaternion, out_net.translation, R_gt, t_gt, out_net.l_reg, beta=cfg.beta)
        total = losses["rot"] + cfg.trans_weight * losses["trans"] + cfg.beta * losses["reg"]
        f_loss, f_acc = torch.zeros(()), torch.zeros(())
        if cfg.feature_weight > 0:
            f_loss, f_acc = feature_matching_loss(out_net.source_features, out_net.target_features,
                                                  torch.from_numpy(labels.astype(np.int64)), cfg.feature_temperature)
            total = total + cfg.feature_weight * f_loss
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
        opt.step()
        step += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{float(total.detach()):.3f}", rot=f"{float(losses['rot'].detach()):.2f}", facc=f"{float(f_acc):.2f}")
        if step % cfg.log_every == 0:
            vals = {k: float(v.detach()) for k, v in
                    (("total", total), ("rot", losses["rot"]), ("trans", losses["trans"]), ("reg", losses["reg"]),
                     ("feature", f_loss), ("feature_acc", f_acc))}
            writer.writerow({"kind": "train", "step": step, "time_s": round(time.time() - t_start, 1),
                             "lr": lr_at(step), **vals})
            log_f.flush()
        if step % cfg.val_every == 0 or step == cfg.steps:
            m = validate(net, val_batches, cfg.profile)
            score = max(m["regression_rr"], m["correspondence_rr"])
            writer.writerow({"kind": "val", "step": step, "time_s": round(time.time() - t_start, 1), **m})
            log_f.flush()
            print(f"step {step}: " + ", ".join(f"{k}={v:.3f}" for k, v in m.items()), flush=True)
            if score > best:
                best = score
                save(out / "best.pt", m)
            _plot(log_path, out / "curve.png")
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            save(last)
    log_f.close()
    if bar is not None:
        bar.close()
    if not (out / "best.pt").exists():
        save(out / "best.pt")
    return out / "best.pt"
