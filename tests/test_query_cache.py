"""The query's caches: bounded, least recently used first out, each value made once."""

from __future__ import annotations

import numpy as np
import pytest

from mapdb.query.cache import LRU, TileCache


def test_lru_evicts_the_least_recently_used():
    made = []
    c = LRU(2)

    def get(k):
        return c.get(k, lambda: made.append(k) or k * 10)

    assert [get(1), get(2), get(1), get(3)] == [10, 20, 10, 30]
    assert 1 in c and 2 not in c and 3 in c and len(c) == 2
    assert made == [1, 2, 3] and (c.hits, c.misses) == (1, 3)
    with pytest.raises(ValueError):
        LRU(0)


class FakePack:
    """Counts reads; the cache must not repeat them."""

    def __init__(self):
        self.reads = []

    def tile(self, i):
        self.reads.append(("tile", i))
        return type("T", (), {"array": np.zeros((8, 8, 3), np.uint8), "mask": np.ones((8, 8), bool)})

    def dense(self, ids):
        self.reads.append(("dense", tuple(ids)))
        return np.ones((len(ids), 2, 2, 4), np.float32)


def test_tile_cache_reads_each_tile_once_per_scale():
    pack = FakePack()
    tc = TileCache(pack, tiles=4, dense=4)
    calls = []

    def detect(img, mask, f):
        calls.append(f)
        return {"keypoints": np.zeros((0, 2))}

    for _ in range(3):
        tc.fine(5, 2.0, detect)
        assert tc.dense(5).dtype == np.float16
    tc.fine(5, 1.0, detect)
    assert calls == [2.0, 1.0]
    assert pack.reads == [("tile", 5), ("dense", (5,))]


def test_fine_scale_sticks_while_the_altitude_drifts():
    from mapdb.query.conf import QueryConf
    from mapdb.query.match import fine_factor

    c = QueryConf()
    # a 480 px short side at 0.2 m/px against a 0.5 m/px level: 192 px at the level -> f ~ 1.67
    f = fine_factor(c, 480, 0.2, 0.5)
    assert f == 2 ** 0.5  # quarter-octave steps, rounded down
    drift = fine_factor(c, 480, 0.25, 0.5)  # 25 % higher: a step down, within a quarter octave
    assert drift != f and fine_factor(c, 480, 0.25, 0.5, prefer=f) == f
    far = fine_factor(c, 480, 0.4, 0.5, prefer=f)  # twice as high: a new scale
    assert far != f and far == fine_factor(c, 480, 0.4, 0.5)
    assert fine_factor(c, 480, 0.45, 0.5, prefer=2.0) <= 0.5 / 0.45  # never finer than the frame


def test_fine_scale_reuses_a_finer_cached_scale_but_not_a_much_coarser_one():
    from mapdb.query.conf import QueryConf
    from mapdb.query.match import fine_factor

    c = QueryConf()
    ideal = fine_factor(c, 480, 0.2, 0.5)  # 2 ** 0.5 (ideal 1.67)
    # a scale cached half an octave above is reused; one more than that is not
    assert fine_factor(c, 480, 0.2, 0.5, prefer=[None, 2.0]) == 2.0
    assert fine_factor(c, 480, 0.2, 0.5, prefer=[2.5]) == ideal
    # among several, the one nearest the ideal
    assert fine_factor(c, 480, 0.2, 0.5, prefer=[2.0, 2 ** 0.75]) == 2 ** 0.75
    # coarser than ideal: only within fine_reuse_down (a quarter octave)
    assert fine_factor(c, 480, 0.2, 0.5, prefer=[1.5]) == 1.5
    assert fine_factor(c, 480, 0.2, 0.5, prefer=[1.2]) == ideal
    strict = QueryConf(fine_reuse_up=0.25)
    assert fine_factor(strict, 480, 0.2, 0.5, prefer=[2.0]) == ideal
