"""Refusals say why in the words a mapping engineer acts on: scans that do not overlap are
``no_overlap``, not ``ambiguous`` (the real dev scans of two different places)."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.client_errors import RequestError
from service.local import LocalRegistrar

from .fakes import make_settings, running_app

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
#: KITTI 00 scan 0 and the small_gicp LiDAR pair: two places, no overlap; hybrid's two
#: candidates fit 0.09 and 0.03 (both under the 0.2 floor), which used to read "ambiguous"
ELSEWHERE = ("kitti-00/000000.bin", "lidar-small-gicp/target.ply")


def test_in_process_says_no_overlap() -> None:
    with LocalRegistrar(threads=2) as reg:
        with pytest.raises(RequestError) as exc:
            reg.register(DATA / ELSEWHERE[0], DATA / ELSEWHERE[1], profile="outdoor")
    assert exc.value.code == "no_overlap"
    assert exc.value.message.startswith("no_overlap: "), exc.value.message
    assert "ambiguous" not in exc.value.message


@pytest.mark.anyio
async def test_the_service_says_no_overlap() -> None:
    files = {n: (p.rsplit("/", 1)[1], (DATA / p).read_bytes()) for n, p in zip(("source", "target"), ELSEWHERE)}
    async with running_app(make_settings(), engines=None) as (client, _):
        r = await client.post("/register/upload", files=files, data={"profile": "outdoor"})
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "no_overlap" and err["message"].startswith("no_overlap: "), err


def test_only_an_ambiguity_under_the_floor_reads_as_no_overlap() -> None:
    from model.registration.acceptance import Ambiguity, check_overlap
    from model.registration.errors import LowFitnessError

    low = Ambiguity((0.09, 0.03), ("correspondence", "fpfh"), 124.0, 10.9)
    with pytest.raises(LowFitnessError, match=r"^no_overlap: only 9\.0 % of the source lies within 0\.6 m"):
        check_overlap(low, 0.2, 0.6)
    check_overlap(low, 0.0, 0.6)  # the floor disabled: the ambiguity stands (no exception)
    check_overlap(Ambiguity((0.58, 0.53), ("fpfh", "correspondence"), 147.0, 1.7), 0.2, 0.1)  # two good fits


def test_the_error_table_answers_each_verification_refusal_with_422_and_its_own_code() -> None:
    from model.registration.errors import AmbiguousPoseError, LowFitnessError, NoOverlapError
    from service.error_table import status_of

    for exc, code in (
        (NoOverlapError("no_overlap: confidence 0.02 is under 0.41"), "no_overlap"),
        (LowFitnessError("no_overlap: only 3 %", 0.03, 0.2), "no_overlap"),
        (AmbiguousPoseError(message="ambiguous: confidence 0.10 is under 0.41"), "ambiguous"),
    ):
        assert status_of(exc) == 422 and exc.code == code
