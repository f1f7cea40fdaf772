"""Training configuration: one pydantic-settings model, from a JSON/YAML file, flags and
``EQUIGSPR_TRAIN_*`` environment variables. The effective configuration is written
beside every checkpoint (``config.json``) so a result can always be traced back.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from model.network.config import NetworkConfig

__all__ = ["TrainConfig", "load_config"]


class TrainConfig(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="EQUIGSPR_TRAIN_", extra="forbid")

    profile: Literal["indoor", "outdoor"] = "indoor"
    out_dir: Path = Path("runs/indoor")
    # data: "synthetic" draws pairs from model.data.synthetic; "3dmatch" / "kitti" /
    # "json" read the real layouts under data_root (see model.data.datasets)
    data: Literal["synthetic", "3dmatch", "kitti", "json"] = "synthetic"
    data_root: Path | None = None
    cache_dir: Path = Path("runs/cache")
    pool_dir: Path | None = Field(
        None,
        description="directory of grown synthetic shards (python -m model.training.pool); "
        "when set, training reads every 'train' shard there instead of building train_pairs",
    )
    pool_reload_every: int = Field(500, ge=1, description="steps between rereads of pool_dir (new shards join)")
    train_pairs: int = Field(2000, ge=1, description="synthetic pairs in the training pool")
    val_pairs: int = Field(64, ge=1, description="synthetic pairs held out (other seeds)")
    samples_per_pair: int = Field(2, ge=1, description="sampling seeds per pair in the pool")
    workers: int = Field(1, ge=1, description="processes generating the pool")

    steps: int = Field(4000, ge=1)
    batch_size: int = Field(8, ge=1)
    lr: float = 1e-3
    weight_decay: float = 1e-5
    grad_clip: float = 5.0
    warmup_steps: int = 100
    seed: int = 0
    threads: int = Field(2, ge=1, description="torch intra-op threads")

    # loss: the paper's L_rot + L_trans + beta L_reg, plus an optional feature-matching
    # term on the per-point invariant features (InfoNCE over ground-truth partners)
    beta: float = 0.05
    trans_weight: float = Field(
        1.0,
        description="weight of L_trans; outdoor uses 0.01, i.e. the squared error in units of 10 m, so metres-scale offsets do not drown the other terms",
    )
    feature_weight: float = Field(1.0, ge=0, description="0 trains the paper's loss alone")
    detach_regression: bool = Field(
        False,
        description="train the paper's pose decoder on the encoder's output without letting its loss "
        "flow back into the encoder (the feature term alone shapes the features)",
    )
    feature_temperature: float = 0.07
    match_radius_factor: float = Field(1.5, description="partners within factor * max(voxel, spacing)")
    objective: Literal["exact", "radius"] = Field(
        "exact",
        description="feature term: InfoNCE on the nearest partner ('exact') or multi-positive "
        "InfoNCE with every target point within the partner radius ('radius')",
    )
    safe_factor: float = Field(2.0, ge=1.0, description="radius objective: negatives lie beyond this x the radius")

    # augmentation (applied on the fly in the canonical frame)
    rotation: Literal["full", "yaw"] | None = None  # None: "full" indoor, "yaw" outdoor
    max_tilt_deg: float = 5.0
    jitter_m: float = 0.0

    val_every: int = 250
    checkpoint_every: int = 100
    log_every: int = 10
    resume: bool = True

    network: dict[str, Any] = Field(default_factory=dict, description="NetworkConfig overrides")

    def network_config(self) -> NetworkConfig:
        return NetworkConfig.for_profile(self.profile, **self.network)

    def digest(self) -> str:
        """Short hash of the effective configuration (recorded in ONNX metadata)."""
        blob = json.dumps(self.model_dump(mode="json"), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def load_config(path: str | Path | None = None, **overrides: Any) -> TrainConfig:
    """File (JSON, or YAML when PyYAML is installed) < environment < explicit overrides."""
    values: dict[str, Any] = {}
    if path is not None:
        text = Path(path).read_text()
        if str(path).endswith((".yaml", ".yml")):
            import yaml  # optional

            values = yaml.safe_load(text) or {}
        else:
            values = json.loads(text)
    values.update({k: v for k, v in overrides.items() if v is not None})
    return TrainConfig(**values)
