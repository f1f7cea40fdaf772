"""``equigspr``: the console script.

The serving commands (serve, register, batch) never import torch; the training-side
commands (train, evaluate, export) import their modules lazily, so the service image
works with the serve extra alone.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _train(args: argparse.Namespace) -> int:
    from model.training.config import load_config
    from model.training.train import train

    overrides = {
        "profile": args.profile,
        "out_dir": args.out,
        "steps": args.steps,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "train_pairs": args.train_pairs,
        "threads": args.threads,
        "seed": args.seed,
        "feature_weight": args.feature_weight,
        "data": args.data,
        "data_root": args.data_root,
        "workers": args.workers,
    }
    for kv in args.set or []:
        key, _, value = kv.partition("=")
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    cfg = load_config(args.config, **overrides)
    best = train(cfg, progress=not args.no_progress)
    print(f"best checkpoint: {best}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from model.training.evaluate import main as evaluate_main

    return evaluate_main(args)


def _export(args: argparse.Namespace) -> int:
    from export.onnx_export import main as export_main

    return export_main(args)


def _serve(args: argparse.Namespace) -> int:
    # torch-free: service.app imports onnxruntime, numpy, fastapi only
    import uvicorn
    from pydantic import ValidationError

    from service.app import create_app
    from service.http_protocol import server_options
    from service.settings import Settings

    overrides = {k: v for k, v in (("host", args.host), ("port", args.port)) if v is not None}
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:  # a bad EQUIGSPR_* value: say which, without a traceback
        for err in exc.errors():
            name = str(err["loc"][0]) if err.get("loc") else "?"
            print(f"equigspr serve: EQUIGSPR_{name.upper()}: {err['msg']}", file=sys.stderr)
        return 2
    # one process, concurrency inside (event loop + micro-batching + worker threads): scale
    # out with replicas, not workers, so each process keeps one model copy per profile
    # the protocol's header deadline and limits, the shutdown grace: service/http_protocol.py
    uvicorn.run(create_app(settings), workers=1, **server_options(settings))
    return 0


#: help of the evaluate flags that model/training/evaluate.py declares without one
_EVALUATE_HELP = {
    "indoor_checkpoint": "indoor checkpoint (.pt) to evaluate with PyTorch (needs the train extra)",
    "outdoor_checkpoint": "outdoor checkpoint (.pt) to evaluate with PyTorch (needs the train extra)",
    "indoor_onnx": "indoor ONNX model to evaluate, e.g. service/models/indoor.onnx",
    "outdoor_onnx": "outdoor ONNX model to evaluate, e.g. service/models/outdoor.onnx",
    "pairs": "pairs.json of the real pairs (default ../shared/data/pairs.json)",
    "seed": "seed of the random motions (default 0)",
    "threads": "onnxruntime / torch threads (default 2)",
    "no_progress": "no progress bar",
}


def _fill_help(parser: argparse.ArgumentParser, helps: dict[str, str]) -> None:
    """Give the flags of ``parser`` that have no help text the one in ``helps`` (by dest)."""
    for action in parser._actions:  # argparse has no public iterator over a parser's arguments
        if not action.help and action.dest in helps:
            action.help = helps[action.dest]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="equigspr", description="Equi-GSPR point cloud registration")
    sub = ap.add_subparsers(dest="command", required=True)

    s = sub.add_parser("serve", help="run the HTTP registration service (settings: EQUIGSPR_* environment)")
    s.add_argument("--host", help="bind address (default EQUIGSPR_HOST or 127.0.0.1)")
    s.add_argument("--port", type=int, help="TCP port (default EQUIGSPR_PORT or 8000)")
    s.set_defaults(func=_serve)

    t = sub.add_parser(
        "train",
        help="train a model (needs the train extra)",
        description="Train the network. Flags override the --config file's fields, which "
        "override the defaults (model/training/config.py, TrainConfig).",
    )
    t.add_argument("--config", type=Path, help="JSON or YAML file of TrainConfig fields (e.g. configs/indoor.json)")
    t.add_argument("--profile", choices=["indoor", "outdoor"], help="sensor profile the model is trained for")
    t.add_argument("--out", type=Path, help="run directory (checkpoints, log.csv, curve.png)")
    t.add_argument("--steps", type=int, help="optimiser steps (the run resumes from --out's last.pt)")
    t.add_argument("--batch-size", type=int, help="pairs per optimiser step")
    t.add_argument("--lr", type=float, help="Adam learning rate")
    t.add_argument("--train-pairs", type=int, help="synthetic pairs in the training pool")
    t.add_argument("--threads", type=int, help="torch intra-op threads")
    t.add_argument("--workers", type=int, help="processes generating the pair pool")
    t.add_argument("--seed", type=int, help="seed of the data and the initial weights")
    t.add_argument(
        "--feature-weight", type=float, help="weight of the feature-matching loss (0: the paper's loss alone)"
    )
    t.add_argument(
        "--data",
        choices=["synthetic", "3dmatch", "kitti", "json"],
        help="training data: generated scenes, or a real layout under --data-root",
    )
    t.add_argument("--data-root", type=Path, help="folder of the real data (with --data 3dmatch / kitti / json)")
    t.add_argument("--set", action="append", metavar="KEY=VALUE", help="any other TrainConfig field (JSON value)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.set_defaults(func=_train)

    from service.client_cli import add_client_commands

    add_client_commands(sub)  # register, batch, odometry (torch-free)

    from model.training.evaluate import add_arguments as add_eval_arguments  # torch-free at import

    e = sub.add_parser(
        "evaluate",
        help="RE / TE / RR / F1 per solver on real pairs with random motions",
        description="Evaluate ONNX models or checkpoints on the real pairs (--pairs), each under "
        "--motions random rigid motions: RE / TE / RR / F1 per solver.",
    )
    add_eval_arguments(e)
    _fill_help(e, _EVALUATE_HELP)
    e.set_defaults(func=_evaluate)

    x = sub.add_parser(
        "export",
        help="checkpoint -> ONNX with a parity check (needs the train extra)",
        description="Export a checkpoint to ONNX (main and split encoder / head files) and "
        "write nothing unless the ONNX outputs match PyTorch's.",
    )
    x.add_argument("checkpoint", type=Path, help="a training checkpoint (.pt), e.g. runs/indoor/best.pt")
    x.add_argument("-o", "--output", type=Path, required=True, help="the ONNX file to write")
    x.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    x.add_argument("--random", type=int, default=50, help="random inputs in the parity check (default 50)")
    x.add_argument(
        "--pairs",
        type=Path,
        default=Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pairs.json",
        help="pairs.json whose pairs of the model's profile join the parity check",
    )
    x.add_argument("--version", help="model_version metadata (default: <profile>-step<N>)")
    x.add_argument(
        "--pose-head",
        choices=["regression", "procrustes"],
        help="head whose pose the graph outputs: the paper's decoder or the equivariant Procrustes "
        "head (default: the checkpoint's pose_head)",
    )
    x.set_defaults(func=_export)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
