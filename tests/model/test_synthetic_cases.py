"""Generalisation sets: named, deterministic, from heldout sensors where named, with a
ground truth that maps the moved source onto the target."""

import numpy as np
from scipy.spatial import cKDTree

from model.data.synthetic import SENSORS
from model.data.synthetic_cases import SEED_BASE, generalisation_sets, synthetic_cases
from model.geometry.transforms import transform_points


def test_every_heldout_sensor_has_a_set_and_seeds_are_far_from_training():
    for profile in ("indoor", "outdoor"):
        sets = generalisation_sets(profile)
        heldout = {n for n, p in SENSORS.items() if p.profile == profile and p.split == "heldout"}
        assert {f"heldout-{n}" for n in heldout} <= set(sets)
        cases = synthetic_cases(profile, per_set=2)
        assert len(cases) == 2 * len(sets) and len({c.id for c in cases}) == len(cases)
        assert all(c.seed >= SEED_BASE for c in cases)


def test_case_ground_truth_aligns_the_moved_source():
    case = next(c for c in synthetic_cases("outdoor", per_set=1) if c.set == "heldout-vlp16")
    src, tgt, origin = case.load()
    assert case.info["sensor"] == "vlp16"
    assert not np.allclose(case.motion, np.eye(4))
    d, _ = cKDTree(tgt).query(transform_points(case.T_target_source, src[::20]))
    assert np.median(d) < 0.3  # the aligned source lies on the target's surfaces
    d_wrong, _ = cKDTree(tgt).query(src[::20])
    assert np.median(d_wrong) > np.median(d)
    src2, tgt2, _ = synthetic_cases("outdoor", per_set=1)[
        [c.id for c in synthetic_cases("outdoor", 1)].index(case.id)
    ].load()
    np.testing.assert_array_equal(src, src2)
