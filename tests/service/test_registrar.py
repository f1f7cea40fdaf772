"""The registrar's solver pool: its lifecycle, and pairs that reach their solver while
the service shuts down (the work then runs inline instead of failing)."""

from __future__ import annotations

import numpy as np
import pytest

from model.geometry.pointio import read_points
from model.geometry.preprocess import PreparedPair, prepare_cloud
from model.geometry.profiles import PROFILES
from model.geometry.registration import EngineOutput
from service.registrar import Registrar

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
    pair = next(p for p in real_pairs if p["id"].startswith("lidar"))
    prof = PROFILES[pair["profile"]]
    prepared = PreparedPair(prepare_cloud(read_points(pair["source_path"]), prof),
                            prepare_cloud(read_points(pair["target_path"]), prof), prof)
    reg = Registrar(make_settings(warmup=False), oracle_engines())
    await reg.start()
    submit = reg._solver_submit()
    await reg.stop()
    n = len(prepared.source.points)
    no_network = EngineOutput(np.zeros((1, 4)), np.zeros((1, 3)), np.zeros((1, n, 32)), np.zeros((1, n, 32)))
    # fpfh uses the pool for the target's KD-tree and the source's descriptors
    res = Registrar._finish(prepared, no_network, "fpfh", True, 0.2, submit)
    T = np.asarray(res["T_target_source"])
    assert np.linalg.norm(T[:3, 3] - pair["T"][:3, 3]) < prof.max_te_m and res["refined"]
