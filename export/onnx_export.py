"""``equigspr export CHECKPOINT -o FILE.onnx``: checkpoint -> ONNX with a parity gate.

The graph is traced with the legacy TorchScript exporter at opset 17 (kNN by TopK, ball
query padded to k with a mask, gathers, explicit cross products, Det for the submatrix
check: all standard operators, no custom op at run time). N and k are fixed at export;
the batch axis is dynamic. Input and output names follow DESIGN.md:
``source_points``, ``target_points`` (B, N, 3) -> ``quaternion`` (B, 4), ``translation``
(B, 3), ``source_features``, ``target_features`` (B, N, C).

``metadata_props`` carry what the service needs (it reads its settings from here):
model name and version, profile, voxel size, N, k, opset, git commit, training data,
config digest, and the network configuration as JSON.

Parity: onnxruntime (CPU) against PyTorch on random clouds and on every real pair of
``../shared/data`` of the model's profile after the shared preprocessing; quaternion and
translation within ``atol`` absolute, features within ``rtol`` relative error
(``|onnx - torch|_F / |torch|_F`` of each (N, C) feature tensor; element-wise
float32 differences of the order of 1e-4 of the largest feature are normal after four
graph layers and are reported as ``max_feature_abs``). The model is written only if parity holds.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
import torch

from model.geometry.profiles import get_profile
from model.network import EquiGSPR, OnnxWrapper

__all__ = ["ParityReport", "export_model", "export_network", "check_parity", "parity_inputs", "main", "MODEL_NAME"]

MODEL_NAME = "equigspr"
INPUT_NAMES = ["source_points", "target_points"]
OUTPUT_NAMES = ["quaternion", "translation", "source_features", "target_features"]
DEFAULT_PAIRS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pairs.json"


@dataclass
class ParityReport:
    cases: int = 0
    max_quaternion_abs: float = 0.0
    max_translation_abs: float = 0.0
    max_feature_rel: float = 0.0  # relative Frobenius error, the gate
    max_feature_abs: float = 0.0  # largest element difference, for information
    failures: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures

    def __str__(self) -> str:
        return (f"parity over {self.cases} inputs: quaternion {self.max_quaternion_abs:.2e} abs, "
                f"translation {self.max_translation_abs:.2e} abs, features {self.max_feature_rel:.2e} rel "
                f"({self.max_feature_abs:.2e} max abs)"
                + ("" if self.ok else f"; FAILED: {'; '.join(self.failures[:5])}"))


def parity_inputs(profile: str, n_points: int, n_random: int, pairs_json: Path | None, seed: int = 0) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, source (1, N, 3), target (1, N, 3)) canonical inputs: random clouds shaped
    like the profile's scans, plus the real pairs of that profile after preprocessing."""
    rng = np.random.default_rng(seed)
    prof = get_profile(profile)
    extent = 2.0 if profile == "indoor" else 25.0
    out = []
    for k in range(n_random):
        clouds = []
        for _ in range(2):
            # points on a few random planes (like surfaces), centred as preprocessing does
            m = rng.integers(2, 6)
            normals = rng.normal(size=(m, 3))
            which = rng.integers(0, m, n_points)
            p = rng.uniform(-extent, extent, size=(n_points, 3))
            n = normals[which] / np.linalg.norm(normals[which], axis=1, keepdims=True)
            p -= (np.einsum("ij,ij->i", p, n) - rng.uniform(-extent, extent, m)[which])[:, None] * n
            p += rng.normal(scale=prof.voxel_size * 0.2, size=p.shape)
            r = np.linalg.norm(p, axis=1)
            p = p[np.argsort(-r, kind="stable")]
            clouds.append((p - p.mean(0)).astype(np.float32)[None])
        out.append((f"random-{k}", clouds[0], clouds[1]))
    if pairs_json is not None and Path(pairs_json).exists():
        from model.data.datasets import JsonPairs
        from model.geometry.preprocess import prepare_pair

        for s in JsonPairs(pairs_json, profiles=[profile]):
            src, tgt = s.load()
            pair = prepare_pair(src, tgt, prof, n_points)
            out.append((s.id, pair.source.points[None], pair.target.points[None]))
    return out


def check_parity(onnx_path: str | Path, net: EquiGSPR, inputs, atol: float = 1e-4, rtol: float = 1e-4) -> ParityReport:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    sess = ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
    rep = ParityReport()
    wrapper = OnnxWrapper(net).eval()
    for name, src, tgt in inputs:
        with torch.no_grad():
            ref = [t.numpy() for t in wrapper(torch.from_numpy(src), torch.from_numpy(tgt))]
        got = sess.run(OUTPUT_NAMES, {"source_points": src, "target_points": tgt})
        dq = float(np.abs(got[0] - ref[0]).max())
        dt = float(np.abs(got[1] - ref[1]).max())
        # relative error of a feature tensor: |onnx - torch|_F / |torch|_F per cloud
        df = max(float(np.linalg.norm(got[i] - ref[i]) / max(np.linalg.norm(ref[i]), 1e-12)) for i in (2, 3))
        rep.max_feature_abs = max(rep.max_feature_abs, max(float(np.abs(got[i] - ref[i]).max()) for i in (2, 3)))
        rep.cases += 1
        rep.max_quaternion_abs = max(rep.max_quaternion_abs, dq)
        rep.max_translation_abs = max(rep.max_translation_abs, dt)
        rep.max_feature_rel = max(rep.max_feature_rel, df)
        if dq > atol or dt > atol or df > rtol or not all(np.isfinite(g).all() for g in got):
            rep.failures.append(f"{name}: dq={dq:.1e} dt={dt:.1e} df={df:.1e}")
    return rep


def export_model(
    checkpoint: str | Path,
    out_path: str | Path,
    opset: int = 17,
    n_random: int = 50,
    pairs_json: Path | None = DEFAULT_PAIRS,
    version: str | None = None,
) -> ParityReport:
    """Export a training checkpoint; see :func:`export_network`."""
    from model.training.train import load_checkpoint

    net, ckpt = load_checkpoint(checkpoint)
    profile = ckpt.get("profile") or ckpt.get("train_config", {}).get("profile", "indoor")
    tc = ckpt.get("train_config", {})
    meta = {
        "model_version": version or f"{profile}-step{ckpt.get('step', 0)}",
        "git_commit": str(ckpt.get("git_commit", "unknown")),
        "training_data": f"{ckpt.get('data', tc.get('data', 'unknown'))}: {tc.get('train_pairs', '?')} pairs x "
                         f"{tc.get('samples_per_pair', '?')} samples, {ckpt.get('step', 0)} steps of batch {tc.get('batch_size', '?')}",
        "config_digest": str(ckpt.get("config_digest", "unknown")),
        "validation": json.dumps(ckpt.get("metrics", {}), sort_keys=True),
    }
    return export_network(net, profile, out_path, opset, n_random, pairs_json, meta)


def export_network(
    net: EquiGSPR,
    profile: str,
    out_path: str | Path,
    opset: int = 17,
    n_random: int = 50,
    pairs_json: Path | None = DEFAULT_PAIRS,
    metadata: dict[str, str] | None = None,
) -> ParityReport:
    """Trace ``net`` to ONNX, check it, and write ``out_path`` only if parity holds.

    Raises RuntimeError (and writes nothing) when parity fails.
    """
    net = net.eval()
    cfg = net.config
    prof = get_profile(profile)
    wrapper = OnnxWrapper(net).eval()
    n = cfg.n_points
    # a realistic input to trace with (zeros would make every edge degenerate)
    dummy = tuple(torch.from_numpy(x) for x in parity_inputs(profile, n, 1, None, seed=123)[0][1:])
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".onnx", dir=out_path.parent)
    os.close(fd)
    try:
        torch.onnx.export(
            wrapper, dummy, tmp, input_names=INPUT_NAMES, output_names=OUTPUT_NAMES, opset_version=opset,
            dynamic_axes={k: {0: "batch"} for k in INPUT_NAMES + OUTPUT_NAMES}, dynamo=False,
            do_constant_folding=True,
        )
        model = onnx.load(tmp)
        onnx.checker.check_model(model)
        meta = {
            "model_name": MODEL_NAME,
            "model_version": "untrained",
            "profile": profile,
            "voxel_size": str(prof.voxel_size),
            "n_points": str(n),
            "k": str(cfg.k),
            "graph": cfg.graph,
            "radius": str(cfg.radius),
            "feature_dim": str(cfg.feature_dim),
            "opset": str(opset),
            "git_commit": "unknown",
            "training_data": "none",
            "config_digest": "none",
            "network_config": json.dumps(cfg.model_dump(mode="json"), sort_keys=True),
            "pose_convention": "T_target_source maps source points into the target frame; quaternion w x y z; canonical frame",
        }
        meta.update(metadata or {})
        del model.metadata_props[:]
        for k_, v in meta.items():
            model.metadata_props.add(key=k_, value=str(v))
        model.doc_string = "Equi-GSPR registration network (see README)"
        onnx.save(model, tmp)
        rep = check_parity(tmp, net, parity_inputs(profile, n, n_random, pairs_json))
        if not rep.ok:
            raise RuntimeError(f"refusing to write {out_path}: {rep}")
        os.chmod(tmp, 0o644)  # mkstemp makes it private
        os.replace(tmp, out_path)
        return rep
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def main(args: argparse.Namespace) -> int:
    rep = export_model(args.checkpoint, args.output, args.opset, args.random, args.pairs, args.version)
    print(f"wrote {args.output}: {rep}")
    return 0

