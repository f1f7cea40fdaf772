"""Over HTTP, a pair whose target is scattered points (issue 15's finding 3, at a CI size)
is refused with 422 ``no_surface`` naming that cloud, with or without a named profile; the
source, a street over ``max_described`` voxels, is looked at first and passes."""

from __future__ import annotations

import numpy as np
import pytest

from service.codecs import encode_point_array

from .fakes import make_settings, running_app
from .hostile_payloads import scattered_cloud


def body(source: np.ndarray, target: np.ndarray, profile: str | None) -> dict:
    req = {"source": encode_point_array(source), "target": encode_point_array(target)}
    if profile is not None:
        req["profile"] = profile
    return req


def street(n: int, seed: int) -> np.ndarray:
    """A flat street 200 m x 200 m with walls: a surface that merges when coarsened."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-100, 100, (n // 2, 2)), rng.normal(0, 0.02, n // 2)]
    wall = np.c_[rng.uniform(-100, 100, n - n // 2), rng.choice([-8.0, 8.0], n - n // 2), rng.uniform(0, 6, n - n // 2)]
    return np.r_[ground, wall].astype(np.float32)


@pytest.mark.anyio
@pytest.mark.parametrize("profile", ["outdoor", None])
async def test_scattered_target_is_422_no_surface_naming_it(profile: str | None) -> None:
    source = street(150_000, 0)
    target = scattered_cloud(70_000, seed=1)  # every point its own voxel, over max_described (60,000)
    async with running_app(make_settings()) as (client, _):
        r = await client.post("/register", json=body(source, target, profile))
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert (err["code"], err["field"]) == ("no_surface", "target"), err
    assert "target cloud's 70000 voxels" in err["message"], err
