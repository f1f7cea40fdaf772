"""The initial guess's rules: what counts as rigid, how far a pose lies from a guess, the gate."""

from __future__ import annotations

import numpy as np
import pytest

from model.geometry.transforms import make_transform, random_rotation
from model.registration.errors import GuessMismatchError, InvalidGuessError, InvalidOptionError
from model.registration.guess import check_gate, deviation, validate_guess
from model.registration.information import se3_exp


def test_a_rigid_guess_rounded_to_six_decimals_is_taken_and_re_orthonormalised() -> None:
    T = make_transform(random_rotation(np.random.default_rng(0)), [1.0, -2.0, 3.0])
    G = validate_guess(np.round(T, 6).tolist())
    np.testing.assert_allclose(G @ np.linalg.inv(G), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(G, T, atol=1e-5)


@pytest.mark.parametrize(
    ("guess", "words"),
    [
        (np.eye(3), "4x4"),
        ([[1, 0, 0, 0]] * 4, "last row"),
        (np.diag([1.0, 1.0, 1.0, 1.0]) * np.array([1, 1, 1.01, 1]), "not a rotation"),  # 1 % scale
        (np.diag([-1.0, 1.0, 1.0, 1.0]), "not a rotation"),  # reflection: det -1
        (np.full((4, 4), np.nan), "finite"),
        ([["a"] * 4] * 4, "numbers"),
        (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0.1, 0, 0, 1]]), "last row"),
    ],
)
def test_a_guess_that_is_not_a_rigid_transform_is_refused_naming_the_field(guess, words) -> None:
    with pytest.raises(InvalidGuessError) as e:
        validate_guess(guess)
    assert e.value.field == "initial_guess" and e.value.code == "invalid_initial_guess" and words in e.value.message
    assert isinstance(e.value, InvalidOptionError)  # a 422 like any invalid option


def test_the_deviation_is_measured_at_the_source_not_at_the_callers_origin() -> None:
    T = se3_exp(np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.0]))  # a 5.7 deg yaw about the frame's origin
    far = np.array([1.0e5, 0.0, 0.0])  # a scan 100 km from that origin
    rot, dist = deviation(T, np.eye(4), far)
    assert rot == pytest.approx(np.degrees(0.1))
    assert dist == pytest.approx(2 * 1.0e5 * np.sin(0.05), rel=1e-9)  # the yaw moves that scan far
    rot, dist = deviation(T, np.eye(4), np.zeros(3))
    assert dist == pytest.approx(0.0, abs=1e-12)


def test_the_gate_refuses_outside_either_bound_and_says_how_far() -> None:
    check_gate(9.9, 0.99, 10.0, 1.0)
    for rot, dist in ((10.1, 0.0), (0.0, 1.01)):
        with pytest.raises(GuessMismatchError) as e:
            check_gate(rot, dist, 10.0, 1.0)
        assert e.value.code == "guess_mismatch" and e.value.field == "initial_guess"
        assert e.value.rotation_deg == rot and e.value.translation_m == dist
        assert "global_search" in e.value.message
