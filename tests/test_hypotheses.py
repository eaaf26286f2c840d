"""Scale and yaw hypotheses of a frame, and what a flight's fixes teach about its yaw."""

from __future__ import annotations

from pathlib import Path

import pytest

from mapdb.errors import FrameError
from mapdb.query.conf import QueryConf
from mapdb.query.hypotheses import YawMemory, scale_plans, yaw_plan
from mapdb.types import Frame, Status


def frame(**kw):
    return Frame(name="f.jpg", path=Path("f.jpg"), width=640, height=480, **kw)


def test_known_scale_picks_the_nearest_level():
    f = frame(alt_agl_m=100.0, hfov_deg=60.0)  # ~0.18 m/px
    (p,) = scale_plans(f, QueryConf(), [0.25, 0.5, 1.0], 512, 640)
    assert p.level == 0 and p.known and p.frame_gsd == pytest.approx(f.gsd())
    assert p.scale_range == pytest.approx((1 / 1.6, 1.6))
    (g,) = scale_plans(f, QueryConf(gsd=0.9), [0.25, 0.5, 1.0], 512, 640)
    assert g.level == 2 and g.frame_gsd == 0.9


def test_unknown_scale_tries_every_level():
    plans = scale_plans(frame(), QueryConf(), [0.5, 2.0], 512, 640)
    assert [p.level for p in plans] == [0, 1] and not any(p.known for p in plans)
    assert plans[0].frame_gsd == pytest.approx(0.5 * 0.75 * 512 / 640)


def test_a_frame_far_from_every_level_has_no_scale():
    with pytest.raises(FrameError) as e:
        scale_plans(frame(alt_agl_m=100.0, hfov_deg=60.0), QueryConf(), [50.0], 512, 640)
    assert e.value.status is Status.NO_SCALE and "far from every pack level" in str(e.value)


def test_yaw_plan_order_and_long_shots():
    c = QueryConf(rotations=8, top_k=5, sweep_top_k=2, sweep_factor=2.0)
    plan = yaw_plan(30.0, c, YawMemory())
    assert [round(h.yaw) for h in plan[:2]] == [30, 210]
    assert not plan[0].swept and not plan[1].swept and plan[0].top_k == 5
    assert all(h.swept and h.top_k == 2 and h.factor == 2.0 for h in plan[2:])
    assert len(plan) == 8
    free = yaw_plan(None, c, YawMemory())  # no prior: the sweep alone, none a long shot
    assert len(free) == 8 and not any(h.swept for h in free)


def test_a_verified_offset_is_tried_first_and_ends_the_sweep():
    mem = YawMemory()
    mem.learn(30.0, 120.0)  # the compass was 90 deg off
    assert mem.offset == pytest.approx(90.0) and not mem.sweep_needed("auto")
    assert mem.sweep_needed("always") and not mem.sweep_needed("never")
    plan = yaw_plan(40.0, QueryConf(), mem)
    assert [round(h.yaw) for h in plan] == [130, 40, 220]
    small = YawMemory(offset=4.0)  # estimate noise: the log itself is the better prior
    assert [round(h.yaw) for h in yaw_plan(40.0, QueryConf(), small)] == [40, 220]
    never = yaw_plan(40.0, QueryConf(sweep="never"), YawMemory())
    assert [round(h.yaw) for h in never] == [40, 220]
