"""Which profile a pair's clouds fit: inferred when a request names none, checked when it does.

A profile fixes the voxel size and the model (``model.geometry.profiles``). Run on the
wrong one, a KITTI sweep at 5 cm voxels costs seconds and hundreds of MiB, and an RGB-D
fragment at 30 cm voxels has a few hundred voxels. The rule reads two statistics of each
cloud's valid points (``survey_cloud``), both independent of the caller's frame:

- ``extent_m``: the 90th percentile of the distance from the cloud's median point
  (both read on an even stride of at most ``SURVEY_ROWS`` rows: a bounded cost). RGB-D
  fragments and rooms measure 1-4 m, a terrestrial scanner in a hall up to about 10 m,
  LiDAR sweeps 8-40 m (a handheld LiDAR in a park at the low end).
- ``points_per_cell``: valid points per occupied 30 cm cell (the point pattern): fused
  RGB-D fragments and terrestrial scans are dense (about 25-150), spinning and Livox
  LiDAR sweeps sparse (about 1-10). Only computed where the extent does not decide.

Rule (``infer_profile``), per cloud: ``indoor`` when ``extent_m <= indoor_extent_m``,
``outdoor`` when ``extent_m >= outdoor_extent_m``, between them ``indoor`` when
``points_per_cell >= dense_points_per_cell``, else ``outdoor``. The pair's profile is the
target's (the target of a scan-to-map request is the map; its extent decides the
voxel size the service can afford).

Mismatch (``check_profile``): a named profile is refused (``ProfileMismatchError``,
``profile_mismatch``) only when a cloud is clearly of the other kind: ``indoor`` named
for a cloud with ``extent_m >= mismatch_outdoor_extent_m`` and a sparse pattern (a LiDAR
sweep), ``outdoor`` named for a cloud with ``extent_m <= mismatch_indoor_extent_m`` (a
room-sized fragment), or the two clouds clearly of different kinds (a fragment against
a LiDAR sweep) whatever is named. The margins between the inference thresholds and the
mismatch ones leave the borderline cases (halls, handheld LiDAR in small places) to the
caller. The thresholds and their measurements are in ``docs/decisions.md``.

Scale (``run_profile``): an indoor pair whose two clouds both measure at least
``coarse_extent_m`` (halls, large rooms from a terrestrial scanner) runs at the outdoor
profile's scale: its voxel size, model and ICP. At 5 cm voxels the network's 1024 points
lie metres apart in such a scene and its 0.9 m descriptors no longer overlap between
the scans; at 30 cm they do (measured in ``docs/decisions.md``). A room-sized source
against a large map keeps the indoor scale (the source decides as much as the target).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.geometry.preprocess import clean_points, voxel_downsample

from .errors import InvalidOptionError, ProfileMismatchError

__all__ = [
    "ProfileRule",
    "CloudSurvey",
    "survey_cloud",
    "needs_pattern",
    "cloud_profile",
    "infer_profile",
    "check_profile",
    "run_profile",
]

#: the cell of the point-pattern statistic (m)
PATTERN_CELL_M = 0.3
#: the statistics read an even stride of at most this many valid rows
SURVEY_ROWS = 65536


@dataclass(frozen=True)
class ProfileRule:
    """The thresholds of the rule (module docstring); values from docs/decisions.md."""

    indoor_extent_m: float = 6.0  #: at or below: indoor
    outdoor_extent_m: float = 15.0  #: at or above: outdoor
    dense_points_per_cell: float = 15.0  #: between them, at or above: indoor
    mismatch_outdoor_extent_m: float = 15.0  #: indoor named, at or above and sparse: mismatch
    mismatch_indoor_extent_m: float = 4.0  #: outdoor named, at or below: mismatch
    coarse_extent_m: float = 5.0  #: indoor, both clouds at or above: run at the outdoor scale (inf: never)


@dataclass(frozen=True)
class CloudSurvey:
    """A cloud's statistics for the rule (read-only)."""

    n_valid: int  #: valid points (finite, not (0, 0, 0))
    extent_m: float  #: 90th percentile of the distance from the median point
    points_per_cell: float  #: valid points per occupied 30 cm cell (NaN: not computed)
    mean: np.ndarray  #: (3,) float64 mean of the valid points (the local frame's origin)

    def describe(self) -> str:
        dens = "" if np.isnan(self.points_per_cell) else f", {self.points_per_cell:.0f} points per 30 cm cell"
        return f"extent {self.extent_m:.1f} m{dens}"


def survey_cloud(points: np.ndarray, rule: ProfileRule | None = None, pattern: bool | None = None) -> CloudSurvey:
    """The statistics of one cloud (module docstring).

    Args:
        points: (n, 3) in any frame (float64 read as float64).
        pattern: compute the point pattern (None: only where the extent alone decides
            neither profile; it costs a 30 cm voxel grid).

    Raises:
        ValueError: not an (n, 3) numeric array.
    """
    rule = rule or ProfileRule()
    valid = clean_points(points, keep_float64=True)
    if len(valid) == 0:
        return CloudSurvey(0, 0.0, float("nan"), np.zeros(3))
    mean = np.array([valid[:, k].mean(dtype=np.float64) for k in range(3)])  # all rows: the frame's origin
    # the statistics on an even stride of at most SURVEY_ROWS rows: a bounded cost per cloud
    sub = valid[:: -(-len(valid) // SURVEY_ROWS)]
    med = np.array([np.median(sub[:, k]) for k in range(3)])
    # squared distances from the median, a column at a time (no (n, 3) float64 copy)
    d2 = np.zeros(len(sub))
    for k in range(3):
        col = sub[:, k].astype(np.float64) - med[k]
        d2 += col * col
    del col
    q = min(int(0.9 * (len(d2) - 1)), len(d2) - 1)
    d2.partition(q)
    extent = float(np.sqrt(d2[q]))
    del d2
    ppc = float("nan")
    if pattern or (pattern is None and rule.indoor_extent_m < extent < rule.outdoor_extent_m):
        # the cell grid anchored at the median: independent of the caller's frame; all
        # valid points (a stride would miss cells of a sparse cloud and read it denser)
        cells, _ = voxel_downsample(valid, PATTERN_CELL_M, origin=med)
        ppc = len(valid) / max(len(cells), 1)
    return CloudSurvey(len(valid), extent, ppc, mean)


def needs_pattern(s: CloudSurvey, other: CloudSurvey, profile: str | None, rule: ProfileRule | None = None) -> bool:
    """Whether ``check_profile`` needs cloud ``s``'s point pattern: a large cloud where
    ``indoor`` is named or where the other cloud is room-sized (a dense indoor map is
    then not a mismatch; a LiDAR sweep is)."""
    rule = rule or ProfileRule()
    large = s.extent_m >= rule.mismatch_outdoor_extent_m and np.isnan(s.points_per_cell)
    return large and (profile == "indoor" or other.extent_m <= rule.mismatch_indoor_extent_m)


def cloud_profile(s: CloudSurvey, rule: ProfileRule | None = None) -> str:
    """The profile one cloud fits (module docstring)."""
    rule = rule or ProfileRule()
    if s.extent_m <= rule.indoor_extent_m:
        return "indoor"
    if s.extent_m >= rule.outdoor_extent_m:
        return "outdoor"
    return "indoor" if s.points_per_cell >= rule.dense_points_per_cell else "outdoor"


def _clearly(s: CloudSurvey, rule: ProfileRule) -> str | None:
    """The profile a cloud is clearly of, or None when it could be either."""
    if s.extent_m <= rule.mismatch_indoor_extent_m:
        return "indoor"
    if s.extent_m >= rule.mismatch_outdoor_extent_m and not s.points_per_cell >= rule.dense_points_per_cell:
        return "outdoor"  # sparse, or its pattern not computed (needs_pattern says when it must be)
    return None


def infer_profile(source: CloudSurvey, target: CloudSurvey, rule: ProfileRule | None = None) -> str:
    """The profile of a pair that names none: the target's (module docstring).

    Raises:
        ProfileMismatchError: the two clouds are clearly of different kinds.
    """
    rule = rule or ProfileRule()
    check_profile(None, source, target, rule)
    return cloud_profile(target, rule)


def check_profile(
    profile: str | None, source: CloudSurvey, target: CloudSurvey, rule: ProfileRule | None = None
) -> None:
    """Refuse a named profile that clearly does not fit the clouds (module docstring).

    Args:
        profile: the named profile (None: only the clouds' agreement is checked).

    Raises:
        ProfileMismatchError: field ``profile`` (or ``source`` / ``target`` where the
            clouds disagree); the message gives the statistics.
        InvalidOptionError: an unknown profile name.
    """
    rule = rule or ProfileRule()
    if profile not in (None, "indoor", "outdoor"):
        raise InvalidOptionError(f"unknown profile {profile!r}; expected one of ['indoor', 'outdoor']", "profile")
    kinds = {name: _clearly(s, rule) for name, s in (("source", source), ("target", target))}
    if kinds["source"] and kinds["target"] and kinds["source"] != kinds["target"]:
        raise ProfileMismatchError(
            f"the source looks {kinds['source']} ({source.describe()}) and the target {kinds['target']} "
            f"({target.describe()}): the clouds are of different kinds of scan",
            "source",
        )
    for name, kind in kinds.items():
        if profile is not None and kind is not None and kind != profile:
            s = source if name == "source" else target
            raise ProfileMismatchError(
                f"profile {profile!r} does not fit the {name} ({s.describe()}: an {kind} scan); "
                f"send profile={kind!r} or omit profile to infer it",
                "profile",
            )


def run_profile(profile: str, source: CloudSurvey, target: CloudSurvey, rule: ProfileRule | None = None) -> str:
    """The profile a pair of ``profile`` runs at: ``outdoor`` for an indoor pair of two
    clouds of at least ``coarse_extent_m`` (module docstring), else ``profile``."""
    rule = rule or ProfileRule()
    if profile == "indoor" and min(source.extent_m, target.extent_m) >= rule.coarse_extent_m:
        return "outdoor"
    return profile
