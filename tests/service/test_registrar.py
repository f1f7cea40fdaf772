"""The registrar's solver pool: its lifecycle, and pairs that reach their solver while
the service shuts down (the work then runs inline instead of failing); models that
take descriptors are prepared and batched with them."""

from __future__ import annotations

import numpy as np
import pytest

from model.engine.contract import EngineOutput
from model.geometry.profiles import PROFILES
from model.registration import Options
from model.registration.solvers import SOLVER_NAMES
from service.registrar import Registrar
from service.settings import Settings

from .fakes import make_settings, oracle_engines

pytestmark = pytest.mark.anyio


async def test_solver_pool_follows_start_and_stop():
    reg = Registrar(make_settings(warmup=False), oracle_engines())
    assert reg._solver_submit() is None  # not started
    for _ in range(2):  # a second start gets a fresh pool
        await reg.start()
        submit = reg._solver_submit()
        assert submit is not None and submit(sum, [1, 2, 3]).result() == 6
        await reg.stop()
        assert reg._solver_submit() is None
        # a submit taken before the stop runs its work inline now, results and errors alike
        assert submit(sum, [4, 5]).result() == 9
        with pytest.raises(ZeroDivisionError):
            submit(lambda: 1 / 0).result()


async def test_a_pair_whose_pool_shut_down_still_gets_its_pose(real_pairs):
    from model.geometry.pointio import read_points

    pair = next(p for p in real_pairs if p["id"].startswith("lidar"))
    prof = PROFILES[pair["profile"]]
    reg = Registrar(make_settings(warmup=False), oracle_engines())
    await reg.start()
    submit = reg._solver_submit()
    pipe = reg.pipelines[prof.name]
    await reg.stop()
    prepared = pipe.prepare(read_points(pair["source_path"]), read_points(pair["target_path"]))
    n = pipe.n_points
    no_network = EngineOutput(np.zeros((1, 4)), np.zeros((1, 3)), np.zeros((1, n, 32)), np.zeros((1, n, 32)))
    # fpfh uses the pool for the target's KD-tree and the source's descriptors
    res = pipe.finish(prepared, no_network, Options("fpfh"), submit)
    assert np.linalg.norm(res.T_target_source[:3, 3] - pair["T"][:3, 3]) < prof.max_te_m and res.refined


async def test_the_registrar_serves_each_model_with_its_metadata(tmp_path):
    from tests.tiny_onnx import write_model

    settings = make_settings(
        indoor_model=write_model(tmp_path / "d.onnx", "indoor", descriptors=True),
        outdoor_model=write_model(tmp_path / "p.onnx", "outdoor", descriptors=False),
    )
    reg = Registrar(settings)
    await reg.start()
    try:
        await reg.wait_ready(60)
        assert reg.pipelines["indoor"].descriptors and not reg.pipelines["outdoor"].descriptors
        assert reg.models()["indoor"]["needs_descriptors"] is True
    finally:
        await reg.stop()


def test_the_solver_settings_are_the_registry():
    assert set(Settings.model_fields["default_solver"].annotation.__args__[0].__args__) == set(SOLVER_NAMES)


async def test_a_request_whose_caller_goes_away_stops_at_its_next_check():
    """A cancelled registration (the client went away) cancels its deadline, so the worker
    thread that runs its stages stops at the next check instead of finishing the work."""
    import asyncio

    from model.registration import Deadline
    from service.registrar import PairInput

    from .fakes import GateEngine, box_scene

    gate = GateEngine("indoor", block_warmup=True)
    reg = Registrar(make_settings(warmup=False), {"indoor": gate})
    await reg.start()
    try:
        scene = box_scene(np.random.default_rng(0), 3000)
        deadline = Deadline(60.0)
        task = asyncio.create_task(reg.register(PairInput(scene, scene.copy()), "indoor", "hybrid", True, deadline))
        for _ in range(1000):  # until the pair is in the network
            if gate.entered.is_set():
                break
            await asyncio.sleep(0.01)
        assert gate.entered.is_set() and not deadline.cancelled
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert deadline.cancelled
    finally:
        gate.release()
        await reg.stop()
