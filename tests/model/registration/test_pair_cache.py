"""The per-pair cache: the target index is built once, prefetched in a pool when one is
given, and built inline when the pool cannot run it."""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from model.registration import Pipeline, RegistrationConfig
from model.registration.pair_cache import PairCache
from model.registration.refinement import refine

from .engines import load


def kitti(real_pairs):
    pair = next(p for p in real_pairs if p["profile"] == "outdoor" and "kitti" in p["source"])
    return pair, Pipeline("outdoor").prepare(*load(pair)).pair


def test_the_prefetched_target_index_is_the_one_the_stages_use(real_pairs):
    pair, prepared = kitti(real_pairs)
    started: list[Future] = []
    with ThreadPoolExecutor(1) as pool:

        def submit(fn, *a, **k):
            started.append(pool.submit(fn, *a, **k))
            return started[-1]

        cache = PairCache(prepared, submit)
        assert len(started) == 1
        index = cache.target_index
        assert index is started[0].result() and cache.target_index is index and len(started) == 1
        T_pre = refine(prepared, pair["T"], cache, RegistrationConfig().icp).T
    T_plain = refine(prepared, pair["T"], PairCache(prepared), RegistrationConfig().icp).T
    np.testing.assert_allclose(T_pre, T_plain, atol=1e-12)
    assert cache.source_spacing >= prepared.profile.voxel_size


def test_a_cancelled_or_refused_prefetch_is_built_inline(real_pairs):
    _, prepared = kitti(real_pairs)
    cancelled: Future = Future()
    cancelled.cancel()
    assert len(PairCache(prepared, lambda *a, **k: cancelled).target_index.points) == len(prepared.target.voxels)
    pool = ThreadPoolExecutor(1)
    pool.shutdown()
    cache = PairCache(prepared, pool.submit)  # no error: nothing was started
    assert len(cache.target_index.points) == len(prepared.target.voxels)
