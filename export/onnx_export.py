"""``equigspr export CHECKPOINT -o FILE.onnx``: checkpoint -> ONNX with a parity gate.

The graph is traced with the legacy TorchScript exporter at opset 17 (kNN by TopK, ball
query padded to k with a mask, gathers, explicit cross products, Det for the submatrix
check: all standard operators, no custom op at run time). N and k are fixed at export;
the batch axis is dynamic. Input and output names follow DESIGN.md:
``source_points``, ``target_points`` (B, N, 3) -> ``quaternion`` (B, 4), ``translation``
(B, 3), ``source_features``, ``target_features`` (B, N, C). A network with supplied
descriptors also takes ``source_descriptors``, ``target_descriptors`` (B, N, D), the
keypoint descriptors of ``model.geometry.descriptors`` (metadata ``descriptor``). The
pose outputs come from the head named by the network's ``pose_head`` (metadata
``pose_head``: ``regression``, the paper's decoder, or ``procrustes``).

``metadata_props`` carry what the service needs (it reads its settings from here):
model name and version, profile, voxel size, N, k, opset, git commit, training data,
config digest, and the network configuration as JSON.

Parity: onnxruntime (CPU) against PyTorch on random clouds and on every real pair of
``../shared/data`` of the model's profile after the shared preprocessing; quaternion and
translation within ``atol`` absolute (translation in units of the network's
``coord_scale``: 1 m indoor, 10 m outdoor; 10 x ``atol`` for the Procrustes head, whose
argmax / top-k selection of matches may break a near-tie the other way after float32
rounding: a tenth of a millimetre indoors), features within ``rtol`` relative error
(``|onnx - torch|_F / |torch|_F`` of each (N, C) feature tensor; element-wise
float32 differences of the order of 1e-4 of the largest feature are normal after four
graph layers and are reported as ``max_feature_abs``). The model is written only if parity holds.

Split files (speed, CPU). Beside ``NAME.onnx`` the export writes ``NAME.encoder.onnx``
(``points`` (B, N, 3)[, ``descriptors`` (B, N, D)] -> ``features`` (B, N, C), ``H``
(B, N, C + 3): the encoder of one cloud) and ``NAME.head.onnx`` (regression head:
``source_H``, ``target_H``; Procrustes head: ``source_points``, ``target_points``,
``source_features``, ``target_features``; -> ``quaternion``, ``translation``): the same
network cut after the encoder, so that
``model.engine.onnx_engine.OnnxEngine`` can run the source and target encoders (most of the work)
as two concurrent onnxruntime calls, one per core, which onnxruntime does not do for
one graph on CPU (ORT_PARALLEL ran every node on one thread, measured). All three files
carry the same ``metadata_props`` plus ``split_id`` (a fresh id per export; the engine
uses the split files only when their id matches the main file's) and ``split_role``.
The split files pass the same parity gate (both encoders and the head run in
onnxruntime, against PyTorch) or nothing is written. ``NAME.onnx`` alone is the
contract and is complete: without the split files the engine runs it as before.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
import torch

from model.geometry.profiles import get_profile
from model.geometry.transforms import quaternion_to_matrix
from model.network import EquiGSPR, OnnxEncoderWrapper, OnnxHeadWrapper, OnnxWrapper

__all__ = [
    "ParityReport",
    "export_model",
    "export_network",
    "check_parity",
    "check_split_parity",
    "parity_inputs",
    "split_paths",
    "main",
    "MODEL_NAME",
]

MODEL_NAME = "equigspr"
INPUT_NAMES = ["source_points", "target_points"]
DESCRIPTOR_INPUTS = ["source_descriptors", "target_descriptors"]
OUTPUT_NAMES = ["quaternion", "translation", "source_features", "target_features"]
ENCODER_OUTPUTS = ["features", "H"]
HEAD_OUTPUTS = ["quaternion", "translation"]
DEFAULT_PAIRS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pairs.json"


@dataclass
class ParityReport:
    cases: int = 0
    max_quaternion_abs: float = 0.0
    max_translation_abs: float = 0.0
    max_feature_rel: float = 0.0  # relative Frobenius error, the gate
    max_feature_abs: float = 0.0  # largest element difference, for information
    failures: list[str] = field(default_factory=list)
    split: "ParityReport | None" = None  # the split files (encoder + head), when written

    @property
    def ok(self) -> bool:
        return not self.failures and (self.split is None or self.split.ok)

    def _line(self) -> str:
        return (
            f"parity over {self.cases} inputs: quaternion {self.max_quaternion_abs:.2e} abs, "
            f"translation {self.max_translation_abs:.2e} abs, features {self.max_feature_rel:.2e} rel "
            f"({self.max_feature_abs:.2e} max abs)"
            + ("" if not self.failures else f"; FAILED: {'; '.join(self.failures[:5])}")
        )

    def __str__(self) -> str:
        return self._line() + ("" if self.split is None else f"; split encoder + head: {self.split._line()}")


def parity_inputs(
    profile: str,
    n_points: int,
    n_random: int,
    pairs_json: Path | None,
    seed: int = 0,
) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """(name, source (1, N, 3), target (1, N, 3), source descriptors (1, N, D), target
    descriptors (1, N, D)) canonical inputs: random clouds shaped like the profile's
    scans (described on themselves), plus the real pairs of that profile after
    preprocessing (described on their voxels)."""
    from model.geometry.descriptors import keypoint_descriptors

    rng = np.random.default_rng(seed)
    prof = get_profile(profile)
    extent = 2.0 if profile == "indoor" else 25.0
    out = []
    for k in range(n_random):
        # points on a few random planes (like surfaces); the target is the same surfaces
        # under a random rotation with fresh noise, so the pose is determined (two unrelated
        # clouds have none: the Procrustes head's top-k would then choose among near-ties)
        m = rng.integers(2, 6)
        normals = rng.normal(size=(m, 3))
        which = rng.integers(0, m, n_points)
        base = rng.uniform(-extent, extent, size=(n_points, 3))
        n = normals[which] / np.linalg.norm(normals[which], axis=1, keepdims=True)
        base -= (np.einsum("ij,ij->i", base, n) - rng.uniform(-extent, extent, m)[which])[:, None] * n
        q = rng.normal(size=4)
        clouds = []
        for p in (base, base @ quaternion_to_matrix(q / np.linalg.norm(q)).T):
            p = p + rng.normal(scale=prof.voxel_size * 0.2, size=p.shape)
            r = np.linalg.norm(p - p.mean(0), axis=1)
            p = p[np.argsort(-r, kind="stable")]  # centred as preprocessing does
            clouds.append((p - p.mean(0)).astype(np.float32)[None])
        desc = [keypoint_descriptors(c[0], c[0], prof.voxel_size)[None] for c in clouds]
        out.append((f"random-{k}", clouds[0], clouds[1], desc[0], desc[1]))
    if pairs_json is not None and Path(pairs_json).exists():
        from model.data.datasets import JsonPairs
        from model.geometry.preprocess import prepare_pair

        for s in JsonPairs(pairs_json, profiles=[profile]):
            src, tgt = s.load()
            pair = prepare_pair(src, tgt, prof, n_points)
            desc = [
                keypoint_descriptors(c.caller_points, c.voxels, prof.voxel_size)[None]
                for c in (pair.source, pair.target)
            ]
            out.append((s.id, pair.source.points[None], pair.target.points[None], desc[0], desc[1]))
    return out


def _session(path: str | Path):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def split_paths(onnx_path: str | Path) -> dict[str, Path]:
    """The split files that belong to ``NAME.onnx``: {"encoder": NAME.encoder.onnx, "head": NAME.head.onnx}."""
    p = Path(onnx_path)
    return {role: p.with_name(f"{p.stem}.{role}.onnx") for role in ("encoder", "head")}


def _supplied(net: EquiGSPR) -> bool:
    return net.config.descriptor == "supplied"


def check_parity(onnx_path: str | Path, net: EquiGSPR, inputs, atol: float = 1e-4, rtol: float = 1e-4) -> ParityReport:
    sess = _session(onnx_path)

    def run(src, tgt, ds, dt):
        feed = {"source_points": src, "target_points": tgt}
        if _supplied(net):
            feed.update(source_descriptors=ds, target_descriptors=dt)
        return sess.run(OUTPUT_NAMES, feed)

    return _parity(run, net, inputs, atol, rtol)


def check_split_parity(
    encoder_path: str | Path, head_path: str | Path, net: EquiGSPR, inputs, atol: float = 1e-4, rtol: float = 1e-4
) -> ParityReport:
    """Parity of the split files run as the engine runs them: the encoder on each cloud,
    then the head on the two H (regression) or on the points and features (Procrustes)."""
    enc, head = _session(encoder_path), _session(head_path)

    def run(src, tgt, ds, dt):
        fs, hs = enc.run(ENCODER_OUTPUTS, {"points": src, **({"descriptors": ds} if _supplied(net) else {})})
        ft, ht = enc.run(ENCODER_OUTPUTS, {"points": tgt, **({"descriptors": dt} if _supplied(net) else {})})
        if net.config.pose_head == "procrustes":
            feed = {"source_points": src, "target_points": tgt, "source_features": fs, "target_features": ft}
        else:
            feed = {"source_H": hs, "target_H": ht}
        q, t = head.run(HEAD_OUTPUTS, feed)
        return [q, t, fs, ft]

    return _parity(run, net, inputs, atol, rtol)


def _parity(run, net: EquiGSPR, inputs, atol: float, rtol: float) -> ParityReport:
    rep = ParityReport()
    wrapper = OnnxWrapper(net).eval()
    for name, src, tgt, ds, dt in inputs:
        args = [torch.from_numpy(src), torch.from_numpy(tgt)]
        if _supplied(net):
            args += [torch.from_numpy(ds), torch.from_numpy(dt)]
        with torch.no_grad():
            ref = [t.numpy() for t in wrapper(*args)]
        got = run(src, tgt, ds, dt)
        dq = float(np.abs(got[0] - ref[0]).max())
        dt = float(np.abs(got[1] - ref[1]).max())
        # relative error of a feature tensor: |onnx - torch|_F / |torch|_F per cloud
        df = max(float(np.linalg.norm(got[i] - ref[i]) / max(np.linalg.norm(ref[i]), 1e-12)) for i in (2, 3))
        rep.max_feature_abs = max(rep.max_feature_abs, max(float(np.abs(got[i] - ref[i]).max()) for i in (2, 3)))
        rep.cases += 1
        rep.max_quaternion_abs = max(rep.max_quaternion_abs, dq)
        rep.max_translation_abs = max(rep.max_translation_abs, dt)
        rep.max_feature_rel = max(rep.max_feature_rel, df)
        # translations are gated in the network's own unit (coord_scale metres: 1 indoor, 10 outdoor); the
        # Procrustes head selects matches by argmax / top-k, where rounding can break a near-tie the other way
        pose_tol = atol * (10.0 if net.config.pose_head == "procrustes" else 1.0)
        if (
            dq > pose_tol
            or dt > pose_tol * net.config.coord_scale
            or df > rtol
            or not all(np.isfinite(g).all() for g in got)
        ):
            rep.failures.append(f"{name}: dq={dq:.1e} dt={dt:.1e} df={df:.1e}")
    return rep


def export_model(
    checkpoint: str | Path,
    out_path: str | Path,
    opset: int = 17,
    n_random: int = 50,
    pairs_json: Path | None = DEFAULT_PAIRS,
    version: str | None = None,
    split: bool = True,
    pose_head: str | None = None,
) -> ParityReport:
    """Export a training checkpoint; see :func:`export_network`. ``pose_head`` replaces
    the checkpoint's (the Procrustes head has no weights, so any checkpoint can use it)."""
    from model.training.train import load_checkpoint

    net, ckpt = load_checkpoint(checkpoint)
    if pose_head is not None and pose_head != net.config.pose_head:
        state = net.state_dict()
        net = EquiGSPR(net.config.model_copy(update={"pose_head": pose_head}))
        net.load_state_dict(state)
        net.eval()
    profile = ckpt.get("profile") or ckpt.get("train_config", {}).get("profile", "indoor")
    tc = ckpt.get("train_config", {})
    meta = {
        "model_version": version or f"{profile}-step{ckpt.get('step', 0)}",
        "git_commit": str(ckpt.get("git_commit", "unknown")),
        "training_data": (
            f"synthetic pool {tc['pool_dir']}: {ckpt.get('pool_size', '?')} entries, "
            f"{ckpt.get('step', 0)} steps of batch {tc.get('batch_size', '?')}"
        )
        if tc.get("pool_dir")
        else (
            f"{ckpt.get('data', tc.get('data', 'unknown'))}: {tc.get('train_pairs', '?')} pairs x "
            f"{tc.get('samples_per_pair', '?')} samples, {ckpt.get('step', 0)} steps of batch {tc.get('batch_size', '?')}"
        ),
        "config_digest": str(ckpt.get("config_digest", "unknown")),
        "validation": json.dumps(ckpt.get("metrics", {}), sort_keys=True),
    }
    return export_network(net, profile, out_path, opset, n_random, pairs_json, meta, split=split)


def export_network(
    net: EquiGSPR,
    profile: str,
    out_path: str | Path,
    opset: int = 17,
    n_random: int = 50,
    pairs_json: Path | None = DEFAULT_PAIRS,
    metadata: dict[str, str] | None = None,
    split: bool = True,
) -> ParityReport:
    """Trace ``net`` to ONNX, check it, and write ``out_path`` only if parity holds.

    ``split`` also writes the encoder and head files of
    :func:`split_paths` (module docstring), under the same gate; without it, stale split
    files of an earlier export are removed. Raises RuntimeError (and writes nothing)
    when parity fails.
    """
    net = net.eval()
    cfg = net.config
    prof = get_profile(profile)
    wrapper = OnnxWrapper(net).eval()
    n = cfg.n_points
    # a realistic input to trace with (zeros would make every edge degenerate)
    dummy = tuple(torch.from_numpy(x) for x in parity_inputs(profile, n, 1, None, seed=123)[0][1:])
    supplied = _supplied(net)
    inputs_main = INPUT_NAMES + (DESCRIPTOR_INPUTS if supplied else [])
    if not supplied:
        dummy = dummy[:2]
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    targets = {"main": out_path, **(split_paths(out_path) if split else {})}
    tmps: dict[str, str] = {}
    for role in targets:
        fd, tmps[role] = tempfile.mkstemp(suffix=".onnx", dir=out_path.parent)
        os.close(fd)
    tmp = tmps["main"]
    try:
        dyn = lambda names: {k: {0: "batch"} for k in names}  # noqa: E731
        torch.onnx.export(
            wrapper,
            dummy,
            tmp,
            input_names=inputs_main,
            output_names=OUTPUT_NAMES,
            opset_version=opset,
            dynamic_axes=dyn(inputs_main + OUTPUT_NAMES),
            dynamo=False,
            do_constant_folding=True,
        )
        if split:
            enc_args = (dummy[0], dummy[2]) if supplied else (dummy[0],)
            enc_inputs = ["points", "descriptors"] if supplied else ["points"]
            with torch.no_grad():
                enc = net.encoder(*enc_args)
            torch.onnx.export(
                OnnxEncoderWrapper(net).eval(),
                enc_args,
                tmps["encoder"],
                input_names=enc_inputs,
                output_names=ENCODER_OUTPUTS,
                opset_version=opset,
                dynamic_axes=dyn(enc_inputs + ENCODER_OUTPUTS),
                dynamo=False,
                do_constant_folding=True,
            )
            head = OnnxHeadWrapper(net).eval()
            head_args = (
                (dummy[0], dummy[1], enc.features, enc.features) if cfg.pose_head == "procrustes" else (enc.H, enc.H)
            )
            torch.onnx.export(
                head,
                head_args,
                tmps["head"],
                input_names=list(head.input_names),
                output_names=HEAD_OUTPUTS,
                opset_version=opset,
                dynamic_axes=dyn(list(head.input_names) + HEAD_OUTPUTS),
                dynamo=False,
                do_constant_folding=True,
            )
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
            "descriptor": "keypoint-v1" if supplied else "none",
            "descriptor_dim": str(cfg.supplied_dim if supplied else 0),
            "pose_head": cfg.pose_head,
            "opset": str(opset),
            "git_commit": "unknown",
            "training_data": "none",
            "config_digest": "none",
            "network_config": json.dumps(cfg.model_dump(mode="json"), sort_keys=True),
            "pose_convention": "T_target_source maps source points into the target frame; quaternion w x y z; canonical frame",
        }
        meta.update(metadata or {})
        if split:
            meta["split_id"] = uuid.uuid4().hex
        for role, path in tmps.items():
            model = onnx.load(path)
            onnx.checker.check_model(model)
            del model.metadata_props[:]
            for k_, v in {**meta, **({} if role == "main" else {"split_role": role})}.items():
                model.metadata_props.add(key=k_, value=str(v))
            model.doc_string = "Equi-GSPR registration network (see README)" + (
                "" if role == "main" else f": {role} part of {out_path.name} (see export/onnx_export.py)"
            )
            onnx.save(model, path)
        inputs = parity_inputs(profile, n, n_random, pairs_json)
        rep = check_parity(tmp, net, inputs)
        if split and not rep.failures:
            rep.split = check_split_parity(tmps["encoder"], tmps["head"], net, inputs)
        if not rep.ok:
            raise RuntimeError(f"refusing to write {out_path}: {rep}")
        for role in ("encoder", "head", "main"):  # main last: a reader never pairs it with older split files
            if role in tmps:
                os.chmod(tmps[role], 0o644)  # mkstemp makes it private
                os.replace(tmps[role], targets[role])
        if not split:
            for stale in split_paths(out_path).values():
                stale.unlink(missing_ok=True)
        return rep
    finally:
        for path in tmps.values():
            if os.path.exists(path):
                os.unlink(path)


def main(args: argparse.Namespace) -> int:
    rep = export_model(
        args.checkpoint,
        args.output,
        args.opset,
        args.random,
        args.pairs,
        args.version,
        pose_head=getattr(args, "pose_head", None),
    )
    print(f"wrote {args.output}: {rep}")
    return 0
