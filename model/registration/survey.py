"""The pipeline's first stage: look at both raw clouds before preparing them.

``survey_pair`` reads each cloud once (``profile_inference.survey_cloud``) and decides
what the later stages need before any voxel grid is built:

- the profile: inferred when the request names none, else checked against the clouds
  (``profile_inference``: ``profile_mismatch`` for a profile that clearly does not fit);
  for an indoor pair of two large clouds, the outdoor scale (``run_profile``), which the
  drivers that hold both models run;
- the local frame (``frames``): the origins both clouds are voxelised and solved in.

Every driver runs it first: ``pipeline.register``, the service's registrar and the
in-process ``LocalRegistrar``; the profile it returns picks the pipeline and the model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InvalidPointsError
from .frames import LocalFrame, frame_from_means
from .profile_inference import (
    CloudSurvey,
    ProfileRule,
    check_profile,
    cloud_profile,
    needs_pattern,
    run_profile,
    survey_cloud,
)

__all__ = ["PairSurvey", "survey_pair"]


@dataclass(frozen=True)
class PairSurvey:
    """What the survey found (read-only)."""

    profile: str  #: the profile to run: the named one, or the inferred one
    inferred: bool  #: whether ``profile`` was inferred (the request named none)
    frame: LocalFrame  #: the local frame of the pair
    source: CloudSurvey
    target: CloudSurvey
    scale: str = ""  #: the profile whose scale (voxels, model) fits the pair (``run_profile``)

    @property
    def coarsened(self) -> bool:
        """Whether an indoor pair is better run at the outdoor scale (``run_profile``);
        drivers that hold both models run it there."""
        return bool(self.scale) and self.scale != self.profile


def survey_pair(
    source: np.ndarray,
    target: np.ndarray,
    profile: str | None = None,
    *,
    fields: tuple[str, str] = ("source", "target"),
    rule: ProfileRule | None = None,
) -> PairSurvey:
    """Survey both clouds; infer or check the profile; fix the local frame.

    Args:
        source, target: (n, 3) / (m, 3) raw clouds in the caller's frames.
        profile: the named profile, or None to infer it.
        fields: the request fields named in errors.

    Raises:
        InvalidPointsError: a cloud that is not a numeric (n, 3) array (the source first).
        ProfileMismatchError: the named profile clearly does not fit, or the clouds are
            clearly of different kinds.
        InvalidOptionError: an unknown profile name.
    """
    rule = rule or ProfileRule()
    surveys = []
    for pts, field in ((source, fields[0]), (target, fields[1])):
        try:
            surveys.append((pts, survey_cloud(pts, rule)))
        except ValueError as exc:
            raise InvalidPointsError(f"{field.split('.')[0]}: {exc}", field) from None
    (sp, s), (tp, t) = surveys
    if needs_pattern(s, t, profile, rule):
        s = survey_cloud(sp, rule, pattern=True)
    if needs_pattern(t, s, profile, rule):
        t = survey_cloud(tp, rule, pattern=True)
    check_profile(profile, s, t, rule)
    name = profile if profile is not None else cloud_profile(t, rule)
    return PairSurvey(name, profile is None, frame_from_means(s.mean, t.mean), s, t, run_profile(name, s, t, rule))
