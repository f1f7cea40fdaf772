"""A request's deadline stops the pipeline between and inside its stages; a cancelled
request stops at the next check."""

from __future__ import annotations

import pytest

from model.registration import Deadline, DeadlineExceeded, Options, Pipeline, RequestCancelled

from .engines import NoNetwork, by_id, load


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_a_deadline_passes_with_its_clock_and_a_cancel_wins():
    clock = Clock()
    d = Deadline(2.0, clock)
    d.check("a")
    clock.t = 1.5
    assert d.remaining() == pytest.approx(0.5)
    clock.t = 2.5
    with pytest.raises(DeadlineExceeded, match="deadline of 2 s \\(stopped in b\\)") as exc:
        d.check("b")
    assert exc.value.code == "deadline_exceeded" and exc.value.stage == "b"
    d.cancel()
    with pytest.raises(RequestCancelled, match="cancelled \\(stopped in c\\)"):
        d.check("c")
    free = Deadline()
    free.check("x")
    assert free.remaining() == float("inf")


class Recording(Deadline):
    """Records every stage checked; expires at the ``expire_at``-th check of ``stage``."""

    def __init__(self, stage: str | None = None, expire_at: int = 1):
        super().__init__()
        self.stages: list[str] = []
        self.stage, self.expire_at = stage, expire_at

    def check(self, stage: str) -> None:
        self.stages.append(stage)
        if stage == self.stage and self.stages.count(stage) >= self.expire_at:
            raise DeadlineExceeded(stage, 1.0)
        super().check(stage)


@pytest.fixture(scope="module")
def indoor(real_pairs):
    pipe = Pipeline("indoor")
    prepared = pipe.prepare(*load(by_id(real_pairs, "indoor-1-0")))
    out = NoNetwork()(prepared.inputs.source_points, prepared.inputs.target_points)
    return pipe, prepared, out


def test_the_pipeline_checks_between_and_inside_its_stages(indoor):
    pipe, prepared, out = indoor
    rec = Recording()
    pipe.finish(prepared, out, Options("hybrid", deadline=rec))  # random features: both candidates run
    seen = set(rec.stages)
    assert {
        "solve",
        "solve (correspondence)",
        "solve (fpfh)",
        "solve (FPFH)",
        "refine (ICP)",
        "refine",
        "score",
    } <= seen
    assert rec.stages.count("refine (ICP)") > 10  # every ICP iteration
    for stage, nth in (("solve (FPFH)", 2), ("refine (ICP)", 5), ("solve (fpfh)", 1), ("score", 1)):
        with pytest.raises(DeadlineExceeded) as exc:
            pipe.finish(prepared, out, Options("hybrid", deadline=Recording(stage, nth)))
        assert exc.value.stage == stage


def test_an_expired_or_cancelled_request_stops_in_prepare(real_pairs):
    src, tgt = load(by_id(real_pairs, "indoor-1-0"))
    with pytest.raises(DeadlineExceeded) as exc:
        Pipeline("indoor").prepare(src, tgt, deadline=Deadline(-1.0))
    assert exc.value.stage == "prepare (source)"  # both expired: the source is reported first
    d = Deadline(60.0)
    d.cancel()
    with pytest.raises(RequestCancelled):
        Pipeline("indoor", descriptors=True).prepare_cloud(src, deadline=d)
