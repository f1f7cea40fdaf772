"""What the client's commands share: argument groups, the client they build, error lines.

``register``, ``batch`` and ``odometry`` (``client_cli``, ``client_batch``,
``client_odometry``) take the same service options (``add_connection_args``), the same
pipeline options (``add_pipeline_args``) and, where they can run without a service, the
same in-process options (``add_local_args``).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

__all__ = [
    "PROFILE_NAMES",
    "API_KEY_ENV",
    "add_connection_args",
    "add_local_args",
    "add_pipeline_args",
    "client_kwargs",
    "registrar",
    "err",
]

PROFILE_NAMES = ("indoor", "outdoor")
API_KEY_ENV = "EQUIGSPR_API_KEY"


def add_connection_args(p: argparse.ArgumentParser, url_required: bool) -> None:
    g = p.add_argument_group("service")
    g.add_argument(
        "--url",
        required=url_required,
        help="base URL of the service, e.g. http://127.0.0.1:8000"
        + ("" if url_required else " (without it: run in-process on the shipped models)"),
    )
    g.add_argument(
        "--api-key",
        default=os.environ.get(API_KEY_ENV),
        help=f"API key, sent as a Bearer token (default: ${API_KEY_ENV}; prefer the variable "
        "over the flag, which other users can see in the process list)",
    )
    g.add_argument("--timeout", type=float, default=60.0, help="read timeout per request, seconds (default 60)")
    g.add_argument(
        "--retries",
        type=int,
        default=4,
        help="attempts per request on 502/503/504 and connection errors (default 4; 1 = no retry)",
    )
    g.add_argument(
        "--compression",
        choices=["zstd", "lz4", "none"],
        default="zstd",
        help="compression of the clouds on the wire (default zstd)",
    )
    g.add_argument(
        "--dtype",
        choices=["float32", "float16"],
        default="float32",
        help="wire precision (float16 halves the payload, rounds to |x| * 2^-11)",
    )


def add_local_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("in-process (no --url)")
    g.add_argument(
        "--models-dir",
        type=Path,
        default=None,
        help="folder of indoor.onnx / outdoor.onnx (default: the models shipped in service/models)",
    )
    g.add_argument("--threads", type=int, default=None, help="onnxruntime threads (default: onnxruntime's)")


def add_pipeline_args(p: argparse.ArgumentParser, profile_default: str | None, profile_help: str) -> None:
    # the defaults named in the help are the pipeline's own, so the help cannot drift from them
    from model.registration.solvers import SOLVER_NAMES, default_solver

    defaults = sorted({default_solver(name) for name in PROFILE_NAMES})
    p.add_argument("--profile", choices=PROFILE_NAMES, default=profile_default, help=profile_help)
    p.add_argument(
        "--solver",
        choices=list(SOLVER_NAMES),
        default=None,
        help=f"pose solver (default: the service's, else the profile's: {' / '.join(defaults)})",
    )
    p.add_argument("--no-refine", action="store_true", help="skip the ICP refinement")


def client_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The ``Client`` / ``AsyncClient`` arguments of the service options."""
    import httpx

    from .client_retry import RetryPolicy

    return dict(
        api_key=args.api_key or None,
        timeout=httpx.Timeout(connect=5.0, read=args.timeout, write=max(30.0, args.timeout / 2), pool=args.timeout),
        retry=RetryPolicy(max_attempts=max(1, args.retries)),
        compression=args.compression,
        dtype=args.dtype,
    )


def registrar(args: argparse.Namespace):
    """A ``Client`` for --url, else a ``LocalRegistrar`` (both context managers)."""
    if args.url:
        from .client import Client

        return Client(args.url, **client_kwargs(args))
    from .local import DEFAULT_MODELS_DIR, LocalRegistrar

    return LocalRegistrar(args.models_dir or DEFAULT_MODELS_DIR, threads=args.threads)


def err(msg: str) -> None:
    print(f"equigspr: error: {msg}", file=sys.stderr)
