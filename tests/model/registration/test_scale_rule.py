"""The scale rule (``profile_inference.run_profile``): an indoor pair of two large clouds
is run at the outdoor scale; room-sized and scan-to-map pairs keep the indoor one."""

from __future__ import annotations

import numpy as np
import pytest

from model.data.synthetic import make_pair
from model.registration.profile_inference import CloudSurvey, ProfileRule, run_profile
from model.registration.survey import survey_pair

from .engines import by_id, load


def _survey(extent: float) -> CloudSurvey:
    return CloudSurvey(1000, extent, float("nan"), np.zeros(3))


@pytest.mark.parametrize(
    ("profile", "source_m", "target_m", "expected"),
    [
        ("indoor", 1.5, 1.5, "indoor"),  # an RGB-D fragment pair
        ("indoor", 5.0, 5.0, "outdoor"),  # both at the threshold
        ("indoor", 9.0, 7.0, "outdoor"),  # a hall
        ("indoor", 1.5, 9.0, "indoor"),  # a fragment against a map: the fragment needs 5 cm voxels
        ("indoor", 9.0, 1.5, "indoor"),
        ("outdoor", 1.5, 1.5, "outdoor"),  # the rule only ever coarsens indoor pairs
        ("outdoor", 30.0, 30.0, "outdoor"),
    ],
)
def test_run_profile(profile, source_m, target_m, expected):
    assert run_profile(profile, _survey(source_m), _survey(target_m)) == expected


def test_the_rule_can_be_switched_off():
    never = ProfileRule(coarse_extent_m=float("inf"))
    assert run_profile("indoor", _survey(50.0), _survey(50.0), never) == "indoor"


def test_dev_pairs_keep_their_scale(real_pairs):
    for pid in ("indoor-1-0", "indoor-4-1", "outdoor-1-0"):
        pair = by_id(real_pairs, pid)
        s = survey_pair(*load(pair), pair["profile"])
        assert s.scale == pair["profile"] and not s.coarsened


def test_a_scanned_hall_named_indoor_is_coarsened_but_keeps_its_name():
    p = make_pair("indoor", 1_000_123, scene="hall")
    s = survey_pair(p.source, p.target, "indoor")
    assert s.profile == "indoor" and s.scale == "outdoor" and s.coarsened
    assert min(s.source.extent_m, s.target.extent_m) >= ProfileRule().coarse_extent_m
