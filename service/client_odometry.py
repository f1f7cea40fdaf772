"""``equigspr odometry``: consecutive scans registered and chained into a trajectory.

Steps of ``cmd_odometry``:

1. ``client_scans.open_scans``: the scans of a folder, or of a ROS bag topic (time range,
   stride), each with its time stamp;
2. ``register_steps``: scan k+1 (source) onto scan k (target) gives ``T_k_k+1``, with the
   previous step's motion as ``initial_guess`` (constant velocity; a guess that verifies
   takes the service's fast ICP-only path, and ``global_search`` keeps a step whose motion
   changed), through the service or in-process, in order; ``--no-guess`` sends none, and
   then the service gets ``--concurrency`` pairs in flight (they are independent);
3. ``relative_motions``: a failed step keeps the previous step's motion (constant
   velocity; identity for the first), and is reported so it is not taken for a measured
   one;
4. ``client_trajectory``: ``pose_k+1 = pose_k @ T_k_k+1`` from ``pose_0 = I``, written in
   KITTI format and in TUM format with the scans' stamps; with ground truth, the drift;
5. ``client_plots.plot_trajectory``: the x-y trajectory;
6. with ``--loop-closures`` (``close_loops``): loop proposals registered with their chained
   pose as the guess (a refusal drops one), a GTSAM pose graph of every answer with its
   covariance, the optimised trajectory and the merged map (PLY)
   (``client_pose_graph``).
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .client_scans import ScanSequence, open_scans
from .client_trajectory import chain_poses, ground_truth_for, trajectory_drift, write_kitti_poses, write_tum_poses

__all__ = ["add_odometry_command", "cmd_odometry", "register_steps", "relative_motions"]


def add_odometry_command(subparsers: Any) -> None:
    """``odometry``: its arguments and ``func``."""
    from .client_args import add_connection_args, add_local_args, add_pipeline_args

    o = subparsers.add_parser(
        "odometry",
        help="chain consecutive scans (a folder or a ROS bag) into a trajectory (KITTI and TUM poses)",
        description="Register scan k+1 (source) onto scan k (target) for consecutive scans, chain "
        "pose_k+1 = pose_k @ T_k_k+1 from pose_0 = identity, and write the poses in KITTI format "
        "(12 numbers a line, row-major 3x4) and in TUM format (timestamp tx ty tz qx qy qz qw). "
        "SCANS is a folder of scan files (in natural name order) or a ROS bag: a rosbag2 folder "
        "(sqlite3 or mcap), a .mcap / .db3 file or a ROS 1 .bag, read without a ROS install.",
    )
    o.add_argument("scans", type=Path, metavar="SCANS", help="folder of scans, or a ROS bag")
    o.add_argument("--glob", default="*.bin", help="folder: scan file pattern (default '*.bin'; e.g. '*.laz')")
    o.add_argument("--topic", help="bag: the sensor_msgs/PointCloud2 topic (default: the bag's only one)")
    o.add_argument("--start", type=float, help="bag: first message time, s from the bag's start")
    o.add_argument("--end", type=float, help="bag: last message time, s from the bag's start")
    o.add_argument("--stride", type=int, default=1, help="use every k-th scan / message (default 1)")
    o.add_argument(
        "--times",
        type=Path,
        help="folder: a file of one time stamp (s) per scan, by frame number "
        "when the scan names are numbers (default: times.txt in or beside the folder, as KITTI "
        "lays it out; else the scan index)",
    )
    add_pipeline_args(o, "outdoor", "sensor profile (default outdoor)")
    o.add_argument("--out", type=Path, default=Path("poses.txt"), help="KITTI poses file (default poses.txt)")
    o.add_argument("--tum", type=Path, help="TUM poses file with the scans' stamps (default: --out with .tum)")
    o.add_argument("--plot", type=Path, help="write a PNG of the trajectory (x-y top view)")
    o.add_argument("--gt", type=Path, help="ground-truth KITTI poses file: print the drift against it")
    o.add_argument(
        "--calib",
        type=Path,
        help="KITTI calib.txt: --gt holds camera-0 poses, converted to the "
        "LiDAR frame with its Tr (without it --gt is taken to be in the scans' frame)",
    )
    o.add_argument("--max-scans", type=int, default=None, help="use only the first N scans (after --stride)")
    o.add_argument(
        "--concurrency",
        type=int,
        default=4,
        help="requests in flight with --url and --no-guess (default 4); with the guess the steps run in order",
    )
    o.add_argument(
        "--no-guess",
        action="store_true",
        help="do not send the previous step's motion as each "
        "step's initial_guess (the guess lets a step that verifies skip the network)",
    )
    g = o.add_argument_group("loop closures (a GTSAM pose graph)")
    g.add_argument(
        "--loop-closures",
        action="store_true",
        help="propose loops between scans at least "
        "--loop-min-gap apart whose odometry poses lie within --loop-radius, register each with its "
        "chained pose as the guess (refused ones are dropped), optimise the pose graph of all answers "
        "with their covariances, and write the optimised poses and a merged map",
    )
    g.add_argument("--loop-min-gap", type=int, default=50, help="fewest scans between the two of a loop (default 50)")
    g.add_argument(
        "--loop-radius",
        type=float,
        default=10.0,
        help="m, farthest apart (by odometry) the two scans of a loop proposal may be (default 10)",
    )
    g.add_argument(
        "--optimised",
        type=Path,
        help="optimised KITTI poses (default: --out with .optimised.txt; a TUM file beside it with .tum)",
    )
    g.add_argument("--map", type=Path, help="merged map PLY at the profile's voxel size (default: --out with .ply)")
    o.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_connection_args(o, url_required=False)
    add_local_args(o)
    o.set_defaults(func=cmd_odometry)


def _step_options(args: argparse.Namespace, guess: np.ndarray | None) -> dict[str, Any]:
    """The register() options of one odometry step, remote or in-process alike."""
    return {
        "profile": args.profile,
        "refine": not args.no_refine,
        "solver": args.solver,
        "initial_guess": guess,
        "global_search": guess is not None,
    }


async def _steps_remote(files: Sequence[Path], args: argparse.Namespace, bar: Any) -> list[Any]:
    import httpx

    from .client import AsyncClient
    from .client_args import client_kwargs
    from .client_errors import EquiGSPRError

    sem = asyncio.Semaphore(max(1, args.concurrency))
    limits = httpx.Limits(max_connections=args.concurrency, max_keepalive_connections=args.concurrency)
    async with AsyncClient(args.url, limits=limits, **client_kwargs(args)) as client:

        async def step(k: int, guess: np.ndarray | None = None) -> Any:
            async with sem:
                try:
                    # scan k+1 is the source, scan k the target: the answer is T_k_k+1
                    return await client.register(files[k + 1], files[k], **_step_options(args, guess))
                except (EquiGSPRError, OSError, ValueError) as exc:
                    return exc
                finally:
                    if bar is not None:
                        bar.update(1)

        if getattr(args, "no_guess", False):
            return list(await asyncio.gather(*(step(k) for k in range(len(files) - 1))))
        results: list[Any] = []
        for k in range(len(files) - 1):
            results.append(await step(k, previous_motion(results)))
        return results


def register_steps(files: Sequence[Path], args: argparse.Namespace, bar: Any = None) -> list[Any]:
    """``T_k_k+1`` for k = 0 .. K-2: a ``RegistrationResponse``, or the step's exception."""
    if args.url:
        return asyncio.run(_steps_remote(files, args, bar))
    from .client_args import registrar
    from .client_errors import EquiGSPRError

    results: list[Any] = []
    with registrar(args) as reg:
        for k in range(len(files) - 1):
            guess = None if getattr(args, "no_guess", False) else previous_motion(results)
            try:
                results.append(reg.register(files[k + 1], files[k], **_step_options(args, guess)))
            except (EquiGSPRError, OSError, ValueError) as exc:
                results.append(exc)
            if bar is not None:
                bar.update(1)
    return results


def previous_motion(results: Sequence[Any]) -> np.ndarray | None:
    """The last step's measured motion (the constant-velocity guess of the next), or None."""
    if results and not isinstance(results[-1], Exception):
        return np.asarray(results[-1].T_target_source, np.float64)
    return None


def relative_motions(results: Sequence[Any]) -> tuple[list[np.ndarray], list[tuple[int, str]]]:
    """(T_k_k+1 per step, [(k, why) of the failed steps]); a failed step repeats the
    previous motion (identity for the first)."""
    relative: list[np.ndarray] = []
    failed: list[tuple[int, str]] = []
    for k, r in enumerate(results):
        if isinstance(r, Exception):
            failed.append((k, str(r)))
            relative.append(relative[-1] if relative else np.eye(4))
        else:
            relative.append(np.asarray(r.T_target_source, np.float64))
    return relative, failed


def cmd_odometry(args: argparse.Namespace) -> int:
    """Run ``odometry``; 0 when every step registered, 1 when some failed, 2 for bad input."""
    from .client_args import err

    with tempfile.TemporaryDirectory(prefix="equigspr-odometry-") as scratch:
        try:
            seq = open_scans(
                args.scans,
                glob=args.glob,
                max_scans=args.max_scans,
                topic=args.topic,
                start=args.start,
                end=args.end,
                stride=args.stride,
                times=args.times,
                scratch=Path(scratch),
            )
        except (OSError, ValueError) as exc:
            err(str(exc))
            return 2
        if len(seq) < 2:
            err(f"odometry needs at least 2 scans in {seq.label} (found {len(seq)})")
            return 2
        bar = None
        if not args.no_progress:
            from tqdm import tqdm

            bar = tqdm(total=len(seq) - 1, unit="pair", desc="odometry", file=sys.stderr, dynamic_ncols=True)
        t0 = time.perf_counter()
        try:
            results = register_steps(seq.files, args, bar)
        finally:
            if bar is not None:
                bar.close()
        wall = time.perf_counter() - t0
        code = _report(seq, results, wall, args)
        if code != 2 and args.loop_closures:
            code = max(code, close_loops(seq, results, args))
    return code


def _report(seq: ScanSequence, results: list[Any], wall: float, args: argparse.Namespace) -> int:
    from .client_args import err

    relative, failed = relative_motions(results)
    poses = chain_poses(relative)
    tum = args.tum or args.out.with_suffix(".tum")
    for p in (args.out, tum):
        p.parent.mkdir(parents=True, exist_ok=True)
    write_kitti_poses(args.out, poses)
    write_tum_poses(tum, seq.stamps, poses)
    fit = [r.fitness for r in results if not isinstance(r, Exception)]
    steps = np.linalg.norm(np.stack(relative)[:, :3, 3], axis=1)
    span = seq.stamps[-1] - seq.stamps[0]
    print(
        f"odometry: {len(seq)} scans, {len(results)} pairs in {wall:.1f} s "
        f"({len(results) / wall:.2f} pairs/s), {'service ' + args.url if args.url else 'in-process'}"
    )
    print(f"  scans        {seq.label}; stamps from {seq.stamp_source}, {span:.3f} s")
    print(f"  poses        {args.out} (KITTI format, pose_0 = identity), {tum} (TUM format)")
    print(f"  path length  {steps.sum():.2f} m; final position [{', '.join(f'{v:.2f}' for v in poses[-1, :3, 3])}] m")
    if fit:
        print(f"  fitness      median {np.median(fit):.3f}, min {np.min(fit):.3f}")
    for k, why in failed:
        print(f"  step {k} ({seq.names[k + 1]} -> {seq.names[k]}) failed, kept the previous motion: {why}")
    gt = None
    if args.gt:
        try:
            gt_raw = ground_truth_for(seq.names, args.gt, args.calib)
        except (OSError, ValueError) as exc:
            err(f"ground truth: {exc}")
            return 2
        gt = np.linalg.inv(gt_raw[0]) @ gt_raw
        d = trajectory_drift(poses, gt)
        print(
            f"  drift vs {args.gt.name}: final {d['final_translation_m']:.3f} m "
            f"({d['final_translation_pct']:.2f} % of {d['path_length_m']:.1f} m), "
            f"{d['final_rotation_deg']:.3f} deg; ATE RMSE {d['ate_rmse_m']:.3f} m"
        )
        print(
            f"  per step: translation median {d['step_translation_median_m']:.3f} m "
            f"(max {d['step_translation_max_m']:.3f}), rotation median {d['step_rotation_median_deg']:.3f} deg "
            f"(max {d['step_rotation_max_deg']:.3f})"
        )
    if args.plot:
        from .client_plots import plot_trajectory

        plot_trajectory(poses, args.plot, gt=gt)
        print(f"  plot         {args.plot}")
    return 1 if failed else 0


def close_loops(seq: ScanSequence, results: list[Any], args: argparse.Namespace) -> int:
    """``--loop-closures`` (module docstring, step 6); 0, or 2 when gtsam is missing."""
    from model.geometry.profiles import PROFILES

    from .client import load_points
    from .client_args import err, registrar
    from .client_errors import EquiGSPRError
    from .client_pose_graph import WEAK_COVARIANCE, Edge, edge_of, loop_candidates, merged_map, optimise

    try:
        import gtsam  # noqa: F401
    except ImportError:
        err("--loop-closures needs gtsam (pip install 'equigspr[client]')")
        return 2
    relative, _ = relative_motions(results)
    chained = chain_poses(relative)
    edges = [
        edge_of(k, k + 1, r) if not isinstance(r, Exception) else Edge(k, k + 1, relative[k], WEAK_COVARIANCE)
        for k, r in enumerate(results)
    ]
    proposals = loop_candidates(chained, args.loop_min_gap, args.loop_radius)
    accepted, refused = 0, []
    t0 = time.perf_counter()
    with registrar(args) as reg:
        for i, j in proposals:
            guess = np.linalg.inv(chained[i]) @ chained[j]
            try:
                r = reg.register(
                    seq.files[j],
                    seq.files[i],
                    profile=args.profile,
                    refine=not args.no_refine,
                    solver=args.solver,
                    initial_guess=guess,
                )
            except (EquiGSPRError, OSError, ValueError) as exc:
                refused.append((i, j, getattr(exc, "code", None) or type(exc).__name__))
                continue
            edges.append(edge_of(i, j, r, loop=True))
            accepted += 1
    poses, error = optimise(chained, edges)
    out = args.optimised or args.out.with_name(args.out.stem + ".optimised.txt")
    tum = out.with_suffix(".tum")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_kitti_poses(out, poses)
    write_tum_poses(tum, seq.stamps, poses)
    voxel = PROFILES[args.profile].voxel_size
    cloud = merged_map([load_points(f) for f in seq.files], poses, voxel)
    map_path = args.map or args.out.with_suffix(".ply")
    map_path.parent.mkdir(parents=True, exist_ok=True)
    from model.geometry.pointio import write_ply

    write_ply(map_path, cloud)
    moved = np.linalg.norm(poses[:, :3, 3] - chained[:, :3, 3], axis=1)
    print(
        f"loop closures: {len(proposals)} proposed (gap >= {args.loop_min_gap} scans, within "
        f"{args.loop_radius:g} m), {accepted} accepted, {len(refused)} refused in {time.perf_counter() - t0:.1f} s"
    )
    for i, j, code in refused:
        print(f"  loop {seq.names[j]} -> {seq.names[i]} refused: {code}")
    print(
        f"  pose graph   {len(poses)} poses, {len(edges)} edges (GTSAM, covariance noise), final error "
        f"{error:.3g}; poses moved by up to {moved.max():.3f} m"
    )
    print(f"  optimised    {out} (KITTI), {tum} (TUM)")
    print(f"  map          {map_path} ({len(cloud)} points at {voxel:g} m)")
    if args.gt:
        gt_raw = ground_truth_for(seq.names, args.gt, args.calib)
        gt = np.linalg.inv(gt_raw[0]) @ gt_raw
        for name, P in (("odometry", chained), ("optimised", poses)):
            d = trajectory_drift(P, gt)
            print(f"  {name:<12} ATE RMSE {d['ate_rmse_m']:.3f} m, final {d['final_translation_m']:.3f} m")
    return 0
