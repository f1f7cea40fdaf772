"""What the stages of one pair share: built once, used by the solver, ICP and the score.

``PairCache(pair, submit, deadline)``:
- ``target_index``: the voxelised target's KD-tree and lazy normals (``icp.TargetIndex``);
  with ``submit`` its build starts at once in the worker pool, beside the solver
  (the build releases the GIL; the correspondence solver needs no tree);
- ``source_spacing``: the source's sample spacing (at least a voxel), the scale of the
  correspondence solver's inlier threshold and of ICP's first match radius;
- ``submit`` and ``deadline``, for the stages that split work or check the time.
"""

from __future__ import annotations

from concurrent.futures import Future

from scipy.spatial import cKDTree

from model.geometry.correspondence import sample_spacing
from model.geometry.icp import TargetIndex
from model.geometry.preprocess import PreparedPair

from .deadline import Deadline
from .worker_pool import Submit

__all__ = ["PairCache"]


class PairCache:
    """The per-pair state of the pipeline (module docstring).

    Args:
        pair: the prepared pair.
        submit: an executor's submit (``worker_pool.submitter``), or None (all inline).
        deadline: the request's deadline (default: none).
        tree: a KD-tree of the target's voxels already built (evaluation shares one).
    """

    def __init__(
        self,
        pair: PreparedPair,
        submit: Submit | None = None,
        deadline: Deadline | None = None,
        tree: cKDTree | None = None,
    ):
        self.pair = pair
        self.submit = submit
        self.deadline = deadline if deadline is not None else Deadline()
        self._tree = tree
        self._index: TargetIndex | None = None
        self._pending: Future | None = None
        self._spacing: float | None = None
        if submit is not None:
            try:
                self._pending = submit(TargetIndex, pair.target.local_voxels, tree=tree)
            except RuntimeError:  # the executor is shut down: built inline when needed
                self._pending = None

    @property
    def target_index(self) -> TargetIndex:
        """The target's index, built once (taken from the prefetch when one runs)."""
        if self._index is None:
            pending, self._pending = self._pending, None
            if pending is not None and not pending.cancelled():
                self._index = pending.result()
            else:  # none started, or cancelled by a shut-down executor: build it here
                self._index = TargetIndex(self.pair.target.local_voxels, tree=self._tree)
        return self._index

    @property
    def source_spacing(self) -> float:
        """Median nearest-neighbour distance of the source's network points, at least a voxel."""
        if self._spacing is None:
            self._spacing = max(sample_spacing(self.pair.source.local_points), self.pair.profile.voxel_size)
        return self._spacing
