"""Profile inference and profile_mismatch on the dev pairs and synthetic clouds."""

from __future__ import annotations

import numpy as np
import pytest

from model.data.synthetic import make_pair
from model.registration.errors import ProfileMismatchError
from model.registration.survey import survey_pair

from .engines import by_id, load


@pytest.mark.parametrize("pid", ["indoor-1-0", "indoor-4-1", "outdoor-1-0", "outdoor-5-1", "lidar-small-gicp"])
def test_the_dev_pairs_get_their_profile_when_none_is_named(real_pairs, pid):
    pair = by_id(real_pairs, pid)
    s = survey_pair(*load(pair))
    assert s.inferred and s.profile == pair["profile"]


def test_a_kitti_pair_named_indoor_is_refused_before_any_voxel_grid(real_pairs):
    src, tgt = load(by_id(real_pairs, "outdoor-5-0"))
    with pytest.raises(ProfileMismatchError) as exc:
        survey_pair(src, tgt, "indoor")
    e = exc.value
    assert e.code == "profile_mismatch" and e.field == "profile"
    assert "profile='outdoor'" in e.message and "extent" in e.message


def test_an_indoor_fragment_named_outdoor_is_refused(real_pairs):
    with pytest.raises(ProfileMismatchError, match="does not fit"):
        survey_pair(*load(by_id(real_pairs, "indoor-1-0")), "outdoor")


def test_a_fragment_against_a_lidar_sweep_is_refused_whatever_is_named(real_pairs):
    frag, _ = load(by_id(real_pairs, "indoor-1-0"))
    kitti, _ = load(by_id(real_pairs, "outdoor-1-0"))
    for profile in (None, "outdoor"):
        with pytest.raises(ProfileMismatchError, match="different kinds") as exc:
            survey_pair(frag, kitti, profile)
        assert exc.value.field == "source"


def test_a_profile_that_fits_is_kept_and_the_frame_is_the_targets_mean(real_pairs):
    src, tgt = load(by_id(real_pairs, "outdoor-1-0"))
    s = survey_pair(src, tgt, "outdoor")
    assert s.profile == "outdoor" and not s.inferred
    assert s.frame.shared and np.allclose(
        s.frame.target_origin, tgt[np.abs(tgt).sum(axis=1) > 0].mean(axis=0), atol=1e-3
    )


@pytest.mark.parametrize(
    "profile,sensor,scene",
    [
        ("indoor", "kinect", "room"),
        ("indoor", "tls", "office"),
        ("outdoor", "hdl64", "street"),
        ("outdoor", "livox-rosette", "park"),
    ],
)
def test_synthetic_scans_of_both_profiles_get_theirs(profile, sensor, scene):
    p = make_pair(profile, 3, sensor=sensor, scene=scene, split=None)
    assert survey_pair(p.source, p.target).profile == profile
    survey_pair(p.source, p.target, profile)  # the right name is never a mismatch


def test_a_dense_indoor_map_is_no_mismatch_for_a_fragment_in_it():
    """Scan-to-map indoors: a 2 m fragment against a 40 m dense map (many points per
    cell) stays indoor; only a sparse LiDAR-like large cloud would be of another kind."""
    rng = np.random.default_rng(0)
    frag = rng.uniform(-1, 1, size=(30000, 3))
    u = rng.uniform(-20, 20, size=(400000, 2))
    walls = np.c_[u[:, 0], np.round(u[:, 1] / 4) * 4 + rng.normal(scale=0.01, size=len(u)), rng.uniform(0, 3, len(u))]
    s = survey_pair(frag, walls, "indoor")
    assert s.profile == "indoor" and s.target.points_per_cell >= 15
