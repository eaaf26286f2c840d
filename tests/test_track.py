"""The track filter alone: Kalman prediction and update, lock, gate, resets, time order, priors."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from mapdb.errors import InputError
from mapdb.query.conf import QueryConf
from mapdb.query.track import (CHI2_2D, StartPrior, Track, TrackState, parse_time, time_order)
from mapdb.query.verify import Policy
from mapdb.types import Frame, Status


def straight(n=30, v=(8.0, -3.0), noise=2.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n, dtype=float)
    truth = np.column_stack([1000 + v[0] * t, 2000 + v[1] * t])
    return t, truth, truth + rng.normal(0, noise, truth.shape)


def test_filter_follows_a_straight_flight_better_than_its_fixes():
    t, truth, meas = straight()
    tr = Track(accel=0.5)
    cov = 4.0 * np.eye(2)
    est = []
    for ti, z in zip(t, meas):
        tr.offer(ti, z, cov)
        est.append(tr.x[:2].copy())
    assert tr.locked and np.allclose(tr.x[2:], (8.0, -3.0), atol=0.7)
    raw = np.linalg.norm(meas[5:] - truth[5:], axis=1).mean()
    filt = np.linalg.norm(np.array(est)[5:] - truth[5:], axis=1).mean()
    assert filt < 0.8 * raw
    pred = tr.predict(t[-1] + 3)
    ahead = truth[-1] + 3 * np.array([8.0, -3.0])
    assert np.linalg.norm(pred.xy - ahead) < pred.radius(3.0)  # inside its own 3-sigma
    assert pred.cov[0, 0] > tr.p[0, 0]  # uncertainty grows ahead of the last fix
    assert pred.radius(3.0) == pytest.approx(3 * np.sqrt(np.linalg.eigvalsh(pred.cov).max()))


def test_lock_needs_two_consistent_fixes():
    tr = Track(max_speed=20.0)
    tr.offer(0.0, (0.0, 0.0), np.eye(2))
    assert tr.state is TrackState.TENTATIVE and not tr.locked
    tr.offer(1.0, (500.0, 0.0), np.eye(2))  # 500 m/s: one of the two is wrong; the newer wins
    assert tr.state is TrackState.TENTATIVE and np.allclose(tr.x[:2], (500.0, 0.0))
    tr.offer(2.0, (515.0, 2.0), np.eye(2))
    assert tr.locked


def test_gate_rejects_a_jump_and_policy_decides():
    t, truth, meas = straight(n=10, noise=1.0)
    tr = Track()
    for ti, z in zip(t, meas):
        tr.offer(ti, z, np.eye(2))
    pred = tr.predict(10.0)
    near = truth[-1] + (8.0, -3.0)
    assert tr.consistent(pred, near, np.eye(2))
    far = near + (300.0, 0.0)
    d2 = tr.distance2(pred, far, np.eye(2))
    assert d2 > CHI2_2D[0.999] and not tr.consistent(pred, far, np.eye(2))
    pol = Policy(QueryConf(track_reset_inliers=120))
    assert pol.gate(d2, 60) is Status.INCONSISTENT
    assert pol.gate(d2, 150) is Status.OK  # verified far better than a track frame
    assert pol.gate(1.0, 20) is Status.OK


def test_gaps_reversals_and_misses_drop_the_track():
    tr = Track(max_gap_s=10.0, max_misses=3)
    tr.offer(0.0, (0, 0), np.eye(2))
    tr.offer(1.0, (5, 0), np.eye(2))
    assert tr.locked and tr.predict(30.0) is None and tr.state is TrackState.EMPTY
    tr.offer(0.0, (0, 0), np.eye(2))
    tr.offer(1.0, (5, 0), np.eye(2))
    assert tr.predict(0.5) is None and tr.state is TrackState.EMPTY  # time ran backwards
    tr.offer(0.0, (0, 0), np.eye(2))
    tr.offer(1.0, (5, 0), np.eye(2))
    tr.miss()
    tr.miss()
    assert tr.locked
    tr.miss()
    assert tr.state is TrackState.EMPTY


def test_times_and_order(caplog):
    assert parse_time("2024-06-01T10:00:01Z") - parse_time("2024-06-01T10:00:00+00:00") == 1.0
    assert parse_time("2024-06-01T12:00:00+02:00") == parse_time("2024-06-01T10:00:00Z")
    assert parse_time("2024-06-01T10:00:00") == parse_time("2024-06-01T10:00:00Z")  # naive: UTC
    assert parse_time("yesterday") is None and parse_time(None) is None

    def fr(name, ts):
        return Frame(name=name, path=Path(name), timestamp=ts)

    frames = [fr("a", "2024-06-01T10:00:02Z"), fr("b", "2024-06-01T10:00:01Z"),
              fr("c", "2024-06-01T10:00:01Z")]
    with caplog.at_level(logging.WARNING):
        ordered = time_order(frames, "f.csv")
    assert [f.name for f in ordered] == ["b", "c", "a"]
    assert "not in time order" in caplog.text and "share a timestamp" in caplog.text
    mixed = [fr("a", None), fr("b", "2024-06-01T10:00:01Z")]
    assert [f.name for f in time_order(mixed)] == ["a", "b"]  # some without time: file order


@pytest.mark.parametrize("text,words", [
    ("46.8,-91.9", "LAT,LON,RADIUS_M"), ("46.8,-91.9,0", "positive"),
    ("46.8,-91.9,-5", "positive"), ("-191.9,46.8,100", "LAT comes first"),
    ("a,b,c", "LAT,LON,RADIUS_M")])
def test_bad_start_priors(text, words):
    with pytest.raises(InputError, match=words):
        StartPrior.parse(text)
    assert StartPrior.parse("46.8,-91.9,300").radius_m == 300.0


def _flight_fix(name, xy, sigma=5.0, inliers=60):
    from mapdb.types import Fix

    return Fix(name, Status.OK, x=float(xy[0]), y=float(xy[1]), inliers=inliers,
               sigma_e_m=sigma, sigma_n_m=sigma, cov_en_m2=0.0)


def _fly(points, conf=None, yaws=None):
    """Localize fixes at `points` (one per second; `yaws` logged) through a Flight: the
    statuses it gives."""
    from mapdb.query.track import Flight

    conf = conf or QueryConf()
    fl, pol, out = Flight(conf), Policy(conf), []
    for i, xy in enumerate(points):
        frame = Frame(f"f{i}", Path(f"f{i}.jpg"), timestamp=f"2024-01-01T00:00:{i:02d}Z",
                      yaw_deg=None if yaws is None else yaws[i])
        fix = _flight_fix(frame.name, xy)
        fl.gate(frame, fix, fl.prediction(fl.time_of(frame.timestamp), frame.yaw_deg), pol)
        fl.observe(frame, fix)
        out.append(fix.status)
    return out


def test_a_turn_restarts_the_track_on_two_agreeing_fixes_and_a_lone_jump_stays_refused():
    east = [(30.0 * i, 0.0) for i in range(8)]  # 30 m/s east, then a sharp turn north
    turn = [(210.0, 30.0 * k) for k in range(1, 5)]
    st = _fly(east + turn)
    assert st[:8] == [Status.OK] * 8
    assert st[8] is Status.INCONSISTENT  # one fix off the straight line: maybe false
    assert st[9:] == [Status.OK] * 3  # the second agrees with it: the track follows the turn
    jump = east + [(240.0 + 400.0, 300.0)] + [(270.0 + 30.0 * k, 0.0) for k in range(3)]
    st = _fly(jump)
    assert st[8] is Status.INCONSISTENT and st[9:] == [Status.OK] * 3  # a lone false fix


def test_a_turn_the_log_reports_widens_the_gate_along_the_turn_only():
    east = [(30.0 * i, 0.0) for i in range(8)]
    turn = [(210.0, 30.0 * k) for k in range(1, 5)]  # north: heading 90 -> 0
    assert _fly(east + turn, yaws=[90.0] * 8 + [0.0] * 4) == [Status.OK] * 12
    # the log says it turned north, the fix jumped east-south-east: still refused
    jump = east + [(240.0 + 150.0, -60.0)]
    assert _fly(jump, yaws=[90.0] * 8 + [0.0])[8] is Status.INCONSISTENT
    # a yaw without a turn (a multirotor rotating its camera) keeps the straight prediction
    assert _fly(east + [(240.0, 0.0)], yaws=[90.0] * 8 + [0.0])[8] is Status.OK


def test_turn_shift_and_noise_lie_along_the_swing_and_vanish_without_a_turn():
    tr = Track()
    tr.x = np.array([0.0, 0.0, 0.0, 30.0])  # north at 30 m/s
    for none in (None, 0.0):
        shift, q = tr._turn(4.0, none)
        assert not shift.any() and not q.any()
    shift, q = tr._turn(4.0, 180.0)  # a U-turn: the velocity swings by -60 m/s north
    assert shift == pytest.approx([0.0, -120.0, 0.0, -30.0], abs=1e-9)
    assert q[1, 1] == pytest.approx(120.0 ** 2) and q[0, 0] == pytest.approx(0.0, abs=1e-9)
    shift, q = tr._turn(4.0, 90.0)  # north -> east: the swing is (30, -30) m/s
    assert shift[:2] == pytest.approx([60.0, -60.0])
    assert q[0, 0] == pytest.approx(q[1, 1]) and q[0, 1] == pytest.approx(-q[0, 0])
