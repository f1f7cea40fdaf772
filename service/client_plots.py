"""PNG pictures for the command-line tools: an aligned pair, a trajectory (matplotlib, no pyplot).

The object-oriented API with the Agg canvas: no global backend switch, so the plots work
headless and leave a caller's own matplotlib state alone. matplotlib is imported only
when a plot is drawn.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_alignment", "plot_trajectory"]


def _subsample(points: np.ndarray, max_points: int, seed: int = 0) -> np.ndarray:
    pts = points[np.isfinite(points).all(axis=1)]
    if len(pts) <= max_points:
        return pts
    idx = np.random.default_rng(seed).choice(len(pts), size=max_points, replace=False)
    return pts[np.sort(idx)]


def _figure(figsize: tuple[float, float]):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def plot_alignment(
    source: np.ndarray,
    target: np.ndarray,
    T_target_source: np.ndarray,
    path: str | Path,
    max_points: int = 20000,
    title: str | None = None,
) -> Path:
    """PNG of the source moved by T (orange) over the target (blue): top view (x-y) and
    side view (x-z). Each cloud is subsampled to ``max_points`` for speed."""
    from model.geometry.transforms import transform_points

    moved = transform_points(T_target_source, _subsample(np.asarray(source, np.float32), max_points, 1))
    tgt = _subsample(np.asarray(target, np.float32), max_points, 2)
    fig = _figure((13, 6.5))
    axes = fig.subplots(1, 2)
    for ax, (i, j), name in zip(axes, [(0, 1), (0, 2)], ["top view (x-y)", "side view (x-z)"]):
        ax.scatter(tgt[:, i], tgt[:, j], s=0.4, c="tab:blue", alpha=0.6, linewidths=0, label="target", rasterized=True)
        ax.scatter(
            moved[:, i],
            moved[:, j],
            s=0.4,
            c="tab:orange",
            alpha=0.6,
            linewidths=0,
            label="source (aligned)",
            rasterized=True,
        )
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(name)
        ax.set_xlabel("xyz"[i] + " (m)")
        ax.set_ylabel("xyz"[j] + " (m)")
    axes[0].legend(loc="upper right", markerscale=12)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    return path


def plot_trajectory(
    poses: np.ndarray, path: str | Path, gt: np.ndarray | None = None, title: str | None = None
) -> Path:
    """PNG of the trajectory, x-y top view (and the ground truth, when given)."""
    fig = _figure((7.5, 7))
    ax = fig.subplots()
    xy = np.asarray(poses)[:, :2, 3]
    if gt is not None:
        g = np.asarray(gt)[:, :2, 3]
        ax.plot(g[:, 0], g[:, 1], "-", color="tab:gray", lw=1.5, label="ground truth")
    ax.plot(xy[:, 0], xy[:, 1], ".-", color="tab:red", lw=1.2, ms=3, label="estimate")
    ax.plot(xy[:1, 0], xy[:1, 1], "o", color="black", ms=6, label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    ax.set_title(title or f"trajectory, {len(xy)} poses (top view)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    return path
