"""Command-line tools of the client: ``register``, ``batch`` and ``odometry``.

``add_client_commands(subparsers)`` adds the three sub-commands to the ``equigspr``
console script (service/cli.py); ``main(argv)`` runs them on their own
(``python -m service.client_cli ...``). See docs/client.md for examples. Each command
lives in the module named for it:

- ``register SRC TGT`` (here): one pair, through the service with ``--url``, else
  in-process (``LocalRegistrar`` on the shipped ONNX models); ``--plot`` draws the
  alignment (``client_plots``);
- ``batch MANIFEST --url URL`` (``client_batch``): many pairs, resumable;
- ``odometry SCANS`` (``client_odometry``): a folder of scans or a ROS bag chained into a
  trajectory (``client_scans``, ``client_bags``, ``client_trajectory``).

Their shared options are in ``client_args``. Nothing heavy is imported at module import
(httpx, tqdm, matplotlib, onnxruntime, laspy, rosbags are imported inside the commands),
so adding these commands costs ``equigspr serve`` nothing and needs no extra it does not
use.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .client_args import add_connection_args, add_local_args, add_pipeline_args, err, registrar
from .client_batch import add_batch_command
from .client_odometry import add_odometry_command

__all__ = ["add_client_commands", "build_parser", "main", "format_result", "cmd_register"]

CLOUD_FORMATS = ".ply, .pcd, .npy, KITTI .bin, .las, .laz"


def add_client_commands(subparsers: Any) -> None:
    """Add ``register``, ``batch`` and ``odometry`` to an argparse sub-parser set.

    Each sets ``func`` to a function ``(args) -> int`` (the exit status).
    """
    r = subparsers.add_parser(
        "register",
        help="register one pair (through the service with --url, else in-process)",
        description="Register SRC onto TGT and print T_target_source (maps SRC points into TGT's frame). "
        "A pair in map coordinates (more than 10 km from the origin, as LAS / LAZ surveys are) is "
        "moved near the origin in float64 before it is sent, and the pose moved back.",
    )
    r.add_argument("source", type=Path, help=f"source cloud ({CLOUD_FORMATS})")
    r.add_argument("target", type=Path, help="target cloud (same formats)")
    add_pipeline_args(r, None, "sensor profile (default: inferred from the clouds)")
    r.add_argument("--source-origin", type=float, nargs=3, metavar=("X", "Y", "Z"), help="sensor position in SRC")
    r.add_argument("--target-origin", type=float, nargs=3, metavar=("X", "Y", "Z"), help="sensor position in TGT")
    r.add_argument("--plot", type=Path, help="write a PNG of the alignment (top and side view)")
    r.add_argument("--json", action="store_true", help="print the result as JSON")
    add_connection_args(r, url_required=False)
    add_local_args(r)
    r.set_defaults(func=cmd_register)
    add_batch_command(subparsers)
    add_odometry_command(subparsers)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="equigspr", description="Equi-GSPR registration client")
    add_client_commands(ap.add_subparsers(dest="command", required=True))
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


def format_result(res: Any) -> str:
    """Human-readable lines of a ``RegistrationResponse``."""
    T = np.array2string(res.T_target_source, precision=6, suppress_small=True, floatmode="fixed", max_line_width=120)
    t = np.asarray(res.translation)
    m = res.model
    timing_order = ["decode", "preprocess", "inference", "solve", "refine", "score", "total"]
    keys = [k for k in timing_order if k in res.timings_ms] + [k for k in res.timings_ms if k not in timing_order]
    lines = [
        "T_target_source =",
        T,
        f"fitness      {res.fitness:.4f}    inlier_rmse {res.inlier_rmse:.4f} m",
        f"confidence   {res.confidence:.3f}    winner {res.winner or '?'}",
        f"rotation     {res.rotation_deg:.3f} deg    translation [{t[0]:.4f}, {t[1]:.4f}, {t[2]:.4f}] m",
        f"solver       {res.solver}{' + refine' if res.refined else ''}",
        f"model        {m.get('name', '?')} {m.get('version', '?')} on "
        f"{m.get('execution_provider') or m.get('provider') or '?'}",
        "timings_ms   " + "  ".join(f"{k} {res.timings_ms[k]:.1f}" for k in keys),
    ]
    if res.request_id:
        lines.append(f"request_id   {res.request_id}")
    return "\n".join(lines)


def cmd_register(args: argparse.Namespace) -> int:
    """Run ``register``; 0 with a pose, 1 when the pair is refused or unreadable."""
    from .client_errors import EquiGSPRError
    from .client_points import load_points64, shared_offset, uncentre

    try:
        # read once here, in float64: the plot needs the clouds too, and a pair in map
        # coordinates is re-centred before float32 (the HTTP client does the same)
        src, tgt = load_points64(args.source), load_points64(args.target)
    except (OSError, ValueError) as exc:
        err(str(exc))
        return 1
    offset = shared_offset(src, tgt) if not args.url else None
    src_o, tgt_o = args.source_origin, args.target_origin
    send_src, send_tgt = src, tgt
    if offset is not None:  # in-process: LocalRegistrar takes float32 arrays
        send_src, send_tgt = src - offset, tgt - offset
        src_o, tgt_o = (None if o is None else np.asarray(o) - offset for o in (src_o, tgt_o))
    try:
        with registrar(args) as reg:
            res = reg.register(
                send_src,
                send_tgt,
                profile=args.profile,
                refine=not args.no_refine,
                solver=args.solver,
                source_origin=src_o,
                target_origin=tgt_o,
            )
    except EquiGSPRError as exc:
        err(str(exc))
        return 1
    if offset is not None:
        res.T_target_source = uncentre(res.T_target_source, offset)
        res.translation = res.T_target_source[:3, 3].copy()
    print(json.dumps(res.to_dict(), indent=2) if args.json else format_result(res))
    if args.plot:
        from .client_plots import plot_alignment

        plot_alignment(
            src,
            tgt,
            res.T_target_source,
            args.plot,
            title=f"{args.source.name} -> {args.target.name}  fitness {res.fitness:.3f}",
        )
        if not args.json:
            print(f"plot         {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
