"""``equigspr train``: the training loop, as a sequence of named steps.

Loss = the paper's L_rot + L_trans + beta L_reg (``model.network.losses``) plus, when
``feature_weight > 0``, a feature-matching term of ``objectives`` (exact partner or
positive radius). ``train`` reads as the algorithm:

1. ``prepare_run``: output folder, effective ``config.json``, threads and seeds.
2. ``build_model``: network and optimiser; ``resume`` restores ``last.pt`` if present.
3. ``load_pools``: the training pool (grown shards in ``pool_dir`` or a built pool) and
   the fixed validation batches.
4. per step: ``lr_at``, a batch (``augment_batch``), ``train_step`` (forward, loss,
   backward, clip, update), then ``log``, ``validate`` + ``best.pt`` every
   ``val_every`` steps, ``last.pt`` every ``checkpoint_every`` steps (model, optimiser,
   step, RNG state: a run killed with the session resumes where it stopped), and a
   reread of ``pool_dir`` every ``pool_reload_every`` steps.

``log.csv``, ``curve.png`` and ``config.json`` sit beside the checkpoints.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model.geometry.correspondence import correspondence_pose, mutual_matches
from model.geometry.metrics import rotation_error_deg, translation_error_m
from model.geometry.profiles import get_profile
from model.geometry.transforms import make_transform, quaternion_to_matrix
from model.network import EquiGSPR, NetworkConfig
from model.network.losses import registration_loss

from .config import TrainConfig
from .data import Batch, PairPool, RawPair, augment_batch, build_pool
from .objectives import feature_matching_loss, radius_matching_loss
from .pool import load_pool

__all__ = ["train", "load_checkpoint", "validate", "git_commit", "LOG_FIELDS"]

VAL_SEED_OFFSET = 1_000_000

LOG_FIELDS = [
    "kind",
    "step",
    "time_s",
    "lr",
    "total",
    "rot",
    "trans",
    "reg",
    "feature",
    "feature_acc",
    "regression_rr",
    "regression_re_med",
    "regression_te_med",
    "correspondence_rr",
    "correspondence_re_med",
    "correspondence_te_med",
    "procrustes_rr",
    "procrustes_re_med",
    "procrustes_te_med",
    "inlier_ratio",
    "pool_size",
]


def git_commit() -> str:
    try:
        return (
            subprocess.run(
                ["git", "rev-parse", "--short", "HEAD"],
                capture_output=True,
                text=True,
                cwd=Path(__file__).resolve().parents[2],
                timeout=5,
            ).stdout.strip()
            or "unknown"
        )
    except Exception:
        return "unknown"


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> tuple[EquiGSPR, dict]:
    """(model in eval mode, the checkpoint dict) from a .pt written by ``train``."""
    ckpt = torch.load(path, map_location=map_location, weights_only=False)
    net = EquiGSPR(NetworkConfig(**ckpt["network_config"]))
    net.load_state_dict(ckpt["model"])
    net.eval()
    return net, ckpt


def forward(net: EquiGSPR, batch: Batch, detach_head: bool = False):
    """The network on a batch (with its descriptors when the network takes them)."""
    src, tgt = torch.from_numpy(batch.source), torch.from_numpy(batch.target)
    if net.config.descriptor == "supplied":
        return net(
            src, tgt, torch.from_numpy(batch.source_desc), torch.from_numpy(batch.target_desc), detach_head=detach_head
        )
    return net(src, tgt, detach_head=detach_head)


# --- 1. the run ---------------------------------------------------------------------


def prepare_run(cfg: TrainConfig) -> Path:
    """Output folder with the effective configuration; threads and seeds set."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(
        json.dumps(
            {
                "train": cfg.model_dump(mode="json"),
                "network": cfg.network_config().model_dump(mode="json"),
                "digest": cfg.digest(),
                "git_commit": git_commit(),
            },
            indent=2,
        )
    )
    return out


# --- 2. model, optimiser, resume ----------------------------------------------------


@dataclass
class State:
    """What a checkpoint restores besides the weights."""

    step: int
    best: float
    rng: np.random.Generator
    pool_size: int = 0
    elapsed_s: float = 0.0  #: training wall time over every resumed segment (the log's time_s)


def build_model(cfg: TrainConfig) -> tuple[EquiGSPR, torch.optim.Optimizer]:
    net = EquiGSPR(cfg.network_config())
    return net, torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)


def resume(cfg: TrainConfig, net: EquiGSPR, opt: torch.optim.Optimizer, last: Path) -> State:
    """The state of ``last`` if resuming and it exists, else a fresh one."""
    state = State(0, -1.0, np.random.default_rng(cfg.seed))
    if cfg.resume and last.exists():
        ckpt = torch.load(last, map_location="cpu", weights_only=False)
        net.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        state.step, state.best = ckpt["step"], ckpt.get("best", -1.0)
        state.elapsed_s = float(ckpt.get("elapsed_s", 0.0))
        state.rng.bit_generator.state = ckpt["rng"]
        torch.set_rng_state(ckpt["torch_rng"])
        print(f"resumed from {last} at step {state.step} (best {state.best:.3f})", flush=True)
    return state


def save_checkpoint(
    path: Path, net: EquiGSPR, opt: torch.optim.Optimizer, cfg: TrainConfig, state: State, metrics: dict | None = None
) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(
        {
            "model": net.state_dict(),
            "optimizer": opt.state_dict(),
            "step": state.step,
            "best": state.best,
            "rng": state.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "network_config": net.config.model_dump(mode="json"),
            "train_config": cfg.model_dump(mode="json"),
            "config_digest": cfg.digest(),
            "git_commit": git_commit(),
            "metrics": metrics or {},
            "profile": cfg.profile,
            "data": cfg.data,
            "pool_size": state.pool_size,
            "elapsed_s": state.elapsed_s,
        },
        tmp,
    )
    os.replace(tmp, path)


# --- 3. data ------------------------------------------------------------------------


def _real_pools(cfg: TrainConfig) -> tuple[PairPool, PairPool]:
    from model.data.datasets import JsonPairs, KittiOdometryPairs, ThreeDMatchPairs

    if cfg.data_root is None:
        raise ValueError(f"data={cfg.data} needs data_root")
    if cfg.data == "3dmatch":
        ds = ThreeDMatchPairs(cfg.data_root)
    elif cfg.data == "kitti":
        ds = KittiOdometryPairs(
            cfg.data_root, [f"{s:02d}" for s in range(6)], cache_file=cfg.cache_dir / "kitti-refined.json"
        )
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
    train = build_pool(
        cfg.profile,
        train_idx,
        cfg.samples_per_pair,
        cfg.match_radius_factor,
        cfg.cache_dir,
        loader=loader,
        tag=cfg.data,
    )
    val = build_pool(
        cfg.profile, val_idx, 1, cfg.match_radius_factor, cfg.cache_dir, loader=loader, tag=cfg.data + "-val"
    )
    return train, val


def train_pool(cfg: TrainConfig) -> PairPool:
    """The synthetic training pool: every shard in ``pool_dir``, or ``train_pairs`` built here."""
    if cfg.pool_dir is not None:
        pool = load_pool(cfg.pool_dir, cfg.profile, "train")
        if pool is None:
            raise FileNotFoundError(
                f"no training shards for {cfg.profile} in {cfg.pool_dir} (grow them with python -m model.training.pool)"
            )
        return pool
    return build_pool(
        cfg.profile,
        list(range(cfg.train_pairs)),
        cfg.samples_per_pair,
        cfg.match_radius_factor,
        cfg.cache_dir,
        cfg.workers,
    )


def load_pools(cfg: TrainConfig) -> tuple[PairPool, list[Batch]]:
    """(training pool, fixed validation batches: held-out seeds, fixed rotations)."""
    if cfg.data != "synthetic":
        train, val = _real_pools(cfg)
    else:
        train = train_pool(cfg)
        val = build_pool(
            cfg.profile,
            list(range(VAL_SEED_OFFSET, VAL_SEED_OFFSET + cfg.val_pairs)),
            1,
            cfg.match_radius_factor,
            cfg.cache_dir,
            cfg.workers,
        )
    vrng = np.random.default_rng(12345)
    batches = [
        augment_batch(val, np.arange(i, min(i + 16, len(val))), vrng, rotation_mode(cfg), cfg.max_tilt_deg)
        for i in range(0, len(val), 16)
    ]
    print(f"pool: {len(train)} train entries, {len(val)} val entries", flush=True)
    return train, batches


def rotation_mode(cfg: TrainConfig) -> str:
    return cfg.rotation or ("full" if cfg.profile == "indoor" else "yaw")


# --- 4. the step --------------------------------------------------------------------


def lr_at(cfg: TrainConfig, step: int) -> float:
    """Linear warm-up, then cosine decay to 5 % of ``lr``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    p = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))


def losses_of(cfg: TrainConfig, out, batch: Batch) -> dict[str, torch.Tensor]:
    """Every loss term of one forward pass, and their weighted ``total``."""
    R_gt = torch.from_numpy(batch.T[:, :3, :3]).float()
    t_gt = torch.from_numpy(batch.T[:, :3, 3]).float()
    terms = registration_loss(out.quaternion, out.translation, R_gt, t_gt, out.l_reg, beta=cfg.beta)
    total = terms["rot"] + cfg.trans_weight * terms["trans"] + cfg.beta * terms["reg"]
    f_loss, f_acc = torch.zeros(()), torch.zeros(())
    if cfg.feature_weight > 0:
        if cfg.objective == "radius":
            f_loss, f_acc = radius_matching_loss(
                out.source_features,
                out.target_features,
                torch.from_numpy(batch.source),
                torch.from_numpy(batch.target),
                torch.from_numpy(batch.T).float(),
                torch.from_numpy(batch.radius),
                cfg.feature_temperature,
                cfg.safe_factor,
            )
        else:
            f_loss, f_acc = feature_matching_loss(
                out.source_features,
                out.target_features,
                torch.from_numpy(batch.labels.astype(np.int64)),
                cfg.feature_temperature,
            )
        total = total + cfg.feature_weight * f_loss
    return {
        "total": total,
        "rot": terms["rot"],
        "trans": terms["trans"],
        "reg": terms["reg"],
        "feature": f_loss,
        "feature_acc": f_acc,
    }


def train_step(cfg: TrainConfig, net: EquiGSPR, opt: torch.optim.Optimizer, batch: Batch) -> dict[str, float]:
    """Forward, loss, backward, gradient clipping and one optimiser update.

    The encoder and the pose head (LRFT, similarity, decoder) are clipped separately,
    each to ``grad_clip``: the decoder's translation gradients are large, and one
    global norm would scale the encoder's step down with them."""
    terms = losses_of(cfg, forward(net, batch, cfg.detach_regression), batch)
    opt.zero_grad(set_to_none=True)
    terms["total"].backward()
    encoder = [p for n, p in net.named_parameters() if n.startswith("encoder.")]
    head = [p for n, p in net.named_parameters() if not n.startswith("encoder.")]
    torch.nn.utils.clip_grad_norm_(encoder, cfg.grad_clip)
    torch.nn.utils.clip_grad_norm_(head, cfg.grad_clip)
    opt.step()
    return {k: float(v.detach()) for k, v in terms.items()}


@torch.no_grad()
def validate(net: EquiGSPR, batches: list[Batch], profile: str) -> dict[str, float]:
    """RE / TE / RR of the regression head, the in-graph Procrustes head and the numpy
    correspondence solver (no ICP), and the median ground-truth inlier share of the
    mutual feature matches."""
    prof = get_profile(profile)
    net.eval()
    res: dict[str, list] = {"regression": [], "correspondence": [], "procrustes": []}
    inliers = []
    for batch in batches:
        out = forward(net, batch)
        q = out.quaternion.double().numpy()
        t = out.translation.double().numpy()
        qp, tp = net.procrustes(
            torch.from_numpy(batch.source), torch.from_numpy(batch.target), out.source_features, out.target_features
        )
        qp, tp = qp.double().numpy(), tp.double().numpy()
        fs, ft = out.source_features.numpy(), out.target_features.numpy()
        for b in range(len(batch.source)):
            src, tgt, T = batch.source[b], batch.target[b], batch.T[b]
            T_reg = make_transform(quaternion_to_matrix(q[b]), t[b])
            T_pro = make_transform(quaternion_to_matrix(qp[b]), tp[b])
            T_cor, _ = correspondence_pose(src, tgt, fs[b], ft[b], prof.voxel_size)
            for name, Tp in (("regression", T_reg), ("correspondence", T_cor), ("procrustes", T_pro)):
                re, te = rotation_error_deg(Tp, T), translation_error_m(Tp, T)
                res[name].append((re, te, prof.success(re, te)))
            i, j, _ = mutual_matches(fs[b], ft[b])
            moved = src[i].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
            inliers.append(float(np.mean(np.linalg.norm(moved - tgt[j], axis=1) < batch.radius[b])) if len(i) else 0.0)
    metrics: dict[str, float] = {}
    for name, rows in res.items():
        a = np.array(rows, dtype=np.float64)
        metrics[f"{name}_rr"] = float(a[:, 2].mean())
        metrics[f"{name}_re_med"] = float(np.median(a[:, 0]))
        metrics[f"{name}_te_med"] = float(np.median(a[:, 1]))
    metrics["inlier_ratio"] = float(np.median(inliers))
    net.train()
    return metrics


def plot_log(log_path: Path, png: Path) -> None:
    """Training losses and validation recall of ``log.csv`` as a picture."""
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
        ys = [float(r[key]) if r.get(key) not in (None, "") else math.nan for r in rows if r["kind"] == "train"]
        if any(math.isfinite(y) and y > 0 for y in ys):
            axes[0].plot(step, ys, label=key)
    axes[0].set_yscale("log")
    axes[0].set_xlabel("step")
    axes[0].legend()
    axes[0].set_title("training loss")
    vrows = [r for r in rows if r["kind"] == "val"]
    if vrows:
        vs = [int(r["step"]) for r in vrows]
        for key in ("regression_rr", "correspondence_rr", "procrustes_rr", "inlier_ratio"):
            ys = [float(r[key]) if r.get(key) not in (None, "") else math.nan for r in vrows]
            axes[1].plot(vs, ys, marker="o", label=key)
        axes[1].set_ylim(0, 1)
        axes[1].set_xlabel("step")
        axes[1].legend()
        axes[1].set_title("validation (synthetic, no ICP)")
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)


def _open_log(path: Path, fresh: bool):
    """(file, writer) of ``log.csv``; an older log with fewer columns is rewritten with
    the current ones."""
    if not fresh and path.exists():
        with path.open() as f:
            header = f.readline().strip().split(",")
        if header != LOG_FIELDS:
            rows = list(csv.DictReader(path.open()))
            with path.open("w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=LOG_FIELDS, extrasaction="ignore")
                w.writeheader()
                w.writerows(rows)
    log_f = path.open("w" if fresh or not path.exists() else "a", newline="")
    writer = csv.DictWriter(log_f, fieldnames=LOG_FIELDS, extrasaction="ignore")
    if fresh or log_f.tell() == 0:
        writer.writeheader()
    return log_f, writer


# --- 5. the loop ---------------------------------------------------------------------


class Run:
    """One training run's output folder, log and clock: what the loop's steps write to."""

    def __init__(self, cfg: TrainConfig, out: Path, state: State, progress: bool):
        self.cfg, self.out, self.state = cfg, out, state
        self.last, self.best_path, self.log_path = out / "last.pt", out / "best.pt", out / "log.csv"
        self.log_f, self.writer = _open_log(self.log_path, fresh=state.step == 0)
        self._t0, self._elapsed0 = time.time(), state.elapsed_s
        self.bar = None
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=cfg.steps, initial=state.step, desc=f"train {cfg.profile}")

    def tick(self) -> float:
        """Seconds of training so far, over every resumed segment."""
        self.state.elapsed_s = self._elapsed0 + time.time() - self._t0
        return round(self.state.elapsed_s, 1)

    def log(self, row: dict) -> None:
        self.writer.writerow({"time_s": self.tick(), **row})
        self.log_f.flush()

    def close(self) -> None:
        self.log_f.close()
        if self.bar is not None:
            self.bar.close()


def log_train(run: Run, step: int, terms: dict[str, float], pool_size: int) -> None:
    """Progress bar, and every ``log_every`` steps a ``train`` row."""
    if run.bar is not None:
        run.bar.update(1)
        run.bar.set_postfix(loss=f"{terms['total']:.3f}", facc=f"{terms['feature_acc']:.2f}")
    if step % run.cfg.log_every == 0:
        run.log({"kind": "train", "step": step, "lr": lr_at(run.cfg, step), "pool_size": pool_size, **terms})


def validate_and_keep_best(run: Run, net: EquiGSPR, opt: torch.optim.Optimizer, val_batches: list[Batch]) -> None:
    """A ``val`` row; ``best.pt`` when the best of the three pose paths' recall (ties
    broken by the inlier share) beats every earlier validation; the curves redrawn."""
    state = run.state
    m = validate(net, val_batches, run.cfg.profile)
    run.log({"kind": "val", "step": state.step, **m})
    print(f"step {state.step}: " + ", ".join(f"{k}={v:.3f}" for k, v in m.items()), flush=True)
    score = max(m["regression_rr"], m["correspondence_rr"], m["procrustes_rr"]) + 1e-3 * m["inlier_ratio"]
    if score > state.best:
        state.best = score
        save_checkpoint(run.best_path, net, opt, run.cfg, state, m)
    plot_log(run.log_path, run.out / "curve.png")


def train(cfg: TrainConfig, progress: bool = True) -> Path:
    """Run (or resume) training; returns the path of the best checkpoint."""
    out = prepare_run(cfg)
    net, opt = build_model(cfg)
    state = resume(cfg, net, opt, out / "last.pt")
    pool, val_batches = load_pools(cfg)
    state.pool_size = len(pool)
    run = Run(cfg, out, state, progress)
    net.train()
    mode = rotation_mode(cfg)
    while state.step < cfg.steps:
        for g in opt.param_groups:
            g["lr"] = lr_at(cfg, state.step)
        idx = state.rng.integers(0, len(pool), cfg.batch_size)
        terms = train_step(cfg, net, opt, augment_batch(pool, idx, state.rng, mode, cfg.max_tilt_deg, cfg.jitter_m))
        state.step += 1
        step, final = state.step, state.step == cfg.steps
        log_train(run, step, terms, len(pool))
        if step % cfg.val_every == 0 or final:
            validate_and_keep_best(run, net, opt, val_batches)
        if step % cfg.checkpoint_every == 0 or final:
            run.tick()
            save_checkpoint(run.last, net, opt, cfg, state)
        if cfg.pool_dir is not None and step % cfg.pool_reload_every == 0:
            pool = train_pool(cfg)
            state.pool_size = len(pool)
    run.close()
    if not run.best_path.exists():
        save_checkpoint(run.best_path, net, opt, cfg, state)
    return run.best_path
