"""The verification policy alone, on hand-made candidates: no models, no pack."""

from __future__ import annotations

from mapdb.query.conf import QueryConf
from mapdb.query.verify import Candidate, Policy
from mapdb.types import Status


def cand(tile, inliers, xy, factor=1.0, retrieval=0.5):
    return Candidate(tile, retrieval, inliers=inliers, score=inliers + retrieval, factor=factor,
                     xy=xy)


def test_best_needs_its_own_bar():
    p = Policy(QueryConf(min_inliers=15, sweep_factor=2.0))
    swept = cand(1, 25, (0.0, 0.0), factor=2.0)  # one try among many: needs 30
    plain = cand(2, 16, (100.0, 0.0))
    assert not p.passes(swept) and p.passes(plain)
    assert p.best([swept, plain]) is plain
    assert p.decide([swept]).status is Status.NO_MATCH


def test_no_match_reports_the_strongest_try():
    d = Policy(QueryConf()).decide([cand(3, 9, (0, 0)), cand(4, 12, (50, 0))])
    assert d.status is Status.NO_MATCH and d.best.tile == 4 and "12 plausible inliers" in d.message
    assert Policy(QueryConf()).decide([]).status is Status.NO_MATCH


def test_ambiguous_when_another_place_is_almost_as_good():
    p = Policy(QueryConf(distinct_ratio=0.7, distinct_m=15.0))
    best, far = cand(1, 50, (0.0, 0.0)), cand(2, 40, (200.0, 0.0))
    d = p.decide([best, far])
    assert d.status is Status.AMBIGUOUS and d.best is best and d.rival is far
    assert "50 inliers at tile 1 but 40 at tile 2" in d.message
    # the same place seen through an overlapping tile is no rival
    near = cand(3, 48, (10.0, 0.0))
    assert p.decide([best, near]).status is Status.OK
    # a rival far below the ratio leaves the fix standing
    assert p.decide([best, cand(4, 30, (200.0, 0.0))]).status is Status.OK


def test_another_place_scales_with_the_frames_footprint():
    """A 1.5 km-wide frame's overlapping tiles verify it tens of metres apart: one place."""
    p = Policy(QueryConf(distinct_ratio=0.7, distinct_m=15.0, distinct_frac=0.1))
    assert p.distinct(None) == 15.0 and p.distinct(100.0) == 15.0  # low frames: the metre floor
    assert p.distinct(1500.0) == 150.0
    best, other_tile = cand(2, 62, (0.0, 0.0)), cand(1, 50, (18.0, 7.0))
    assert p.decide([best, other_tile]).status is Status.AMBIGUOUS  # the fixed 15 m radius
    assert p.decide([best, other_tile], p.distinct(1500.0)).status is Status.OK
    alias = cand(3, 50, (430.0, 0.0))  # a wrong tile lies a good share of the footprint away
    assert p.decide([best, alias], p.distinct(1500.0)).status is Status.AMBIGUOUS
    assert p.seen((18.0, 7.0), [cand(4, 45, (0.0, 0.0))], p.distinct(1500.0))
    assert not p.seen((18.0, 7.0), [cand(4, 45, (0.0, 0.0))])


def test_a_swept_rival_counts_at_its_own_bar():
    p = Policy(QueryConf(distinct_ratio=0.7))
    best = cand(1, 50, (0.0, 0.0))
    swept = cand(2, 40, (300.0, 0.0), factor=2.0)  # evidence 20 < 0.7 x 50
    d = p.decide([best, swept])
    assert d.status is Status.OK and d.best is best
    # at its raw count (40 > 0.7 x 50) the same rival would have made the fix ambiguous
    assert p.decide([best, cand(2, 40, (300.0, 0.0))]).status is Status.AMBIGUOUS
    # a stronger swept fix elsewhere wins on inliers, but the likely one still contradicts it
    strong = cand(3, 60, (300.0, 0.0), factor=2.0)
    assert p.decide([best, strong]).status is Status.AMBIGUOUS


def test_settled_and_seen():
    p = Policy(QueryConf(accept_inliers=40, distinct_m=15.0))
    good = cand(1, 45, (0.0, 0.0))
    assert p.settled(good) and not p.settled(cand(2, 39, (0, 0))) and not p.settled(None)
    assert p.seen((5.0, 5.0), [good]) and not p.seen((50.0, 0.0), [good])
    assert not p.seen((0.0, 0.0), [cand(3, 20, (0.0, 0.0))])  # not well verified: look again


def test_retrieval_only_takes_the_retrieved_tile():
    p = Policy(QueryConf(retrieval_only=True))
    top = Candidate(7, 0.9, score=0.9, xy=(1.0, 2.0))
    d = p.decide([top, Candidate(8, 0.8, score=0.8, xy=(500.0, 0.0))])
    assert d.status is Status.OK and d.best is top and d.rival is None
    assert p.settled(top)
