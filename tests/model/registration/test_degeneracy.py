"""Degenerate geometry: a line or a plane is refused, naming the cloud and the free motions."""

from __future__ import annotations

import numpy as np
import pytest

from model.registration import Pipeline
from model.registration.degeneracy import degeneracy
from model.registration.errors import DegenerateGeometryError

from .engines import by_id, load


def line(n: int = 20000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = np.array([1.0, 2.0, 0.5]) / np.linalg.norm([1.0, 2.0, 0.5])
    return (rng.uniform(0, 10, size=(n, 1)) * d + [3.0, -1.0, 2.0]).astype(np.float32)


def plane(n: int = 20000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    uv = rng.uniform(-3, 3, size=(n, 2))
    return np.c_[uv, 0.2 * uv[:, 0] + 0.1 * uv[:, 1] + 1.0].astype(np.float32)


def box_room(seed: int = 0) -> np.ndarray:
    """Floor and two walls: three planes fix a pose."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(0, 4, size=(3, 6000, 2))
    return np.concatenate(
        [np.c_[u[0], np.zeros(6000)], np.c_[u[1][:, 0], np.zeros(6000), u[1][:, 1]], np.c_[np.zeros(6000), u[2]]]
    ).astype(np.float32)


def test_a_20k_point_line_source_is_refused_with_its_free_directions():
    with pytest.raises(DegenerateGeometryError) as exc:
        Pipeline("indoor").prepare(line(), box_room())
    e = exc.value
    assert e.code == "degenerate_geometry" and e.cloud == "source" and e.field == "source"
    kinds = sorted(k for k, _ in e.free_directions)
    assert kinds == ["rotation", "translation"]
    axis = np.array(e.free_directions[0][1])
    d = np.array([1.0, 2.0, 0.5]) / np.linalg.norm([1.0, 2.0, 0.5])
    assert abs(abs(axis @ d) - 1) < 1e-6  # along the line
    assert "source" in e.message and "line" in e.message and "unconstrained" in e.message


def test_a_plane_target_is_refused_naming_the_target_and_its_normal():
    with pytest.raises(DegenerateGeometryError) as exc:
        Pipeline("indoor").prepare(box_room(), plane(), fields=("source.data", "target.data"))
    e = exc.value
    assert e.cloud == "target" and e.field == "target.data"
    kinds = [k for k, _ in e.free_directions]
    assert kinds == ["translation", "translation", "rotation"]
    n = np.array([-0.2, -0.1, 1.0]) / np.linalg.norm([-0.2, -0.1, 1.0])
    assert abs(abs(np.array(e.free_directions[2][1]) @ n) - 1) < 1e-6  # rotation about the normal
    for _, t in e.free_directions[:2]:
        assert abs(np.array(t) @ n) < 1e-6  # translations in the plane


def test_a_noisy_plane_is_still_a_plane_and_a_room_is_not_degenerate():
    rng = np.random.default_rng(5)
    noisy = plane() + rng.normal(scale=0.005, size=(20000, 3)).astype(np.float32)  # 5 mm sensor noise
    assert degeneracy(noisy, 0.05).kind == "planar"
    assert degeneracy(box_room(), 0.05) is None


def test_the_dev_pairs_are_not_degenerate(real_pairs):
    for pid in ("indoor-1-0", "outdoor-5-0"):
        pair = by_id(real_pairs, pid)
        prepared = Pipeline(pair["profile"]).prepare(*load(pair))
        for c in (prepared.pair.source, prepared.pair.target):
            assert degeneracy(c.local_voxels, prepared.pair.profile.voxel_size) is None
