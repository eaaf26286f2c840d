"""Camera pose from correspondences with a known answer: synthetic cameras over a plane and over
relief, tilts 0-45 deg, both solvers, the focal estimate, and the attitude conventions."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from mapdb import camera
from mapdb.camera import Intrinsics
from mapdb.query import pose

CRS = "EPSG:32633"
X0, Y0 = 455000.0, 5411000.0


def scene(rng, yaw, roll, pitch, alt, k: Intrinsics, n=200, relief=0.0, noise=0.3):
    """Ground points seen by a camera at (dx, dy, alt) of a local frame, their pixels (+noise),
    their working-CRS coordinates, and the true camera centre."""
    frame = pose.LocalFrame.at(CRS, X0, Y0)
    c = np.array([rng.uniform(-30, 30), rng.uniform(-30, 30), alt])
    r_ce = camera.camera_to_enu(yaw, roll, pitch)
    # rays through random pixels, intersected with the ground (iterated for relief)
    px = np.column_stack([rng.uniform(0, k.width - 1, n), rng.uniform(0, k.height - 1, n)])
    rays = np.column_stack([(px - [k.cx, k.cy]) / k.focal_px, np.ones(n)]) @ r_ce.T
    z = np.zeros(n)
    for _ in range(30):
        t = (c[2] - z) / -rays[:, 2]
        pts = c + t[:, None] * rays
        z = relief * np.sin(pts[:, 0] / 37.0) * np.cos(pts[:, 1] / 23.0) if relief else z
    obj = np.column_stack([pts[:, :2], z])
    r_wc = r_ce.T
    img, _ = cv2.projectPoints(obj, cv2.Rodrigues(r_wc)[0], -r_wc @ c, k.K(), k.dist())
    img = img.reshape(-1, 2) + rng.normal(0, noise, (n, 2))
    world = np.column_stack([frame.to_grid(obj[:, :2]), obj[:, 2]])
    return img, world, frame, c


@pytest.mark.parametrize("tilt", [0.0, 0.5, 5.0, 15.0, 30.0, 45.0])
@pytest.mark.parametrize("relief", [0.0, 20.0])
def test_pnp_recovers_the_camera(tilt, relief):
    rng = np.random.default_rng(int(tilt * 10 + relief))
    k = Intrinsics.centred(1280, 960, 1100.0)
    for yaw in (0.0, 137.0, 290.0):
        az = math.radians(rng.uniform(0, 360))
        roll, pitch = tilt * math.sin(az), tilt * math.cos(az)
        img, world, frame, c = scene(rng, yaw, roll, pitch, 300.0, k, relief=relief)
        p = pose.solve(img, world, k, frame)
        gx, gy = frame.to_grid(c[:2])
        assert math.hypot(p.x - gx, p.y - gy) < 0.5, (tilt, relief, yaw)
        assert p.height_m == pytest.approx(300.0, rel=0.003)
        assert abs((p.yaw_deg - yaw + 180) % 360 - 180) < 0.2
        assert (p.roll_deg, p.pitch_deg) == pytest.approx((roll, pitch), abs=0.1)
        assert p.rms_px < 1.0 and p.n == len(img) and not p.focal_estimated
        # 0.3 px noise over 200 points: a decimetre-level 1-sigma, never zero or absurd
        assert 0.005 < math.sqrt(p.cov_en[0, 0]) < 1.0


@pytest.mark.parametrize("tilt", [0.0, 10.0, 30.0])
def test_homography_decomposition_agrees_on_a_plane(tilt):
    rng = np.random.default_rng(7)
    k = Intrinsics.centred(1000, 750, 900.0)
    img, world, frame, c = scene(rng, 60.0, 0.0, tilt, 200.0, k)
    h = pose.solve(img, world, k, frame, method="homography")
    p = pose.solve(img, world, k, frame, method="pnp")
    gx, gy = frame.to_grid(c[:2])
    for q in (h, p):
        assert math.hypot(q.x - gx, q.y - gy) < 1.5 and q.height_m == pytest.approx(200, rel=0.01)
    assert p.rms_px <= h.rms_px * 1.01  # (robust) LM: no worse than the decomposition


def test_distortion_is_modelled():
    rng = np.random.default_rng(3)
    k = Intrinsics.centred(1200, 900, 1000.0, distortion=(-0.12, 0.03, 0.0, 0.0, 0.0))
    img, world, frame, c = scene(rng, 10.0, 3.0, -4.0, 120.0, k)
    p = pose.solve(img, world, k, frame)
    gx, gy = frame.to_grid(c[:2])
    assert math.hypot(p.x - gx, p.y - gy) < 0.3 and p.rms_px < 1.0
    plain = pose.solve(img, world, Intrinsics.centred(1200, 900, 1000.0), frame)
    assert plain.rms_px > 3 * p.rms_px  # ignoring the lens shows in the residuals


@pytest.mark.parametrize("tilt", [20.0, 35.0])
def test_focal_estimated_from_a_tilted_view(tilt):
    rng = np.random.default_rng(11)
    k = Intrinsics.centred(1280, 720, 1400.0)
    img, world, frame, c = scene(rng, 200.0, 5.0, tilt, 150.0, k, noise=0.2)
    p = pose.solve_unknown_focal(img, world, (1280, 720), frame)
    assert p is not None and p.focal_estimated
    assert p.focal_px == pytest.approx(1400.0, rel=0.05)
    gx, gy = frame.to_grid(c[:2])
    assert math.hypot(p.x - gx, p.y - gy) < 3.0


def test_a_nadir_view_does_not_pretend_to_know_its_focal():
    rng = np.random.default_rng(5)
    k = Intrinsics.centred(1280, 720, 1400.0)
    img, world, frame, _ = scene(rng, 30.0, 0.0, 0.0, 150.0, k)
    assert pose.solve_unknown_focal(img, world, (1280, 720), frame) is None


def test_too_few_or_degenerate_points():
    k = Intrinsics.centred(640, 480, 500.0)
    frame = pose.LocalFrame.at(CRS, X0, Y0)
    world = np.column_stack([np.full(5, X0), np.full(5, Y0), np.zeros(5)])
    assert pose.solve(np.zeros((5, 2)), world, k, frame) is None


def test_local_frame_carries_convergence_and_scale():
    frame = pose.LocalFrame.at(CRS, 700000.0, 5411000.0)  # far east of the central meridian
    en = np.array([[0.0, 100.0]])  # 100 m true north
    g = frame.to_grid(en)[0] - frame.origin
    assert 99.9 < math.hypot(*g) < 100.1  # UTM scale near 1
    assert math.degrees(math.atan2(g[0], g[1])) < -1.0  # grid north is east of true north here
    assert np.allclose(frame.to_local(frame.to_grid(en)), en)


def _flight(rng, tilt_max, n_frames=12, noise=2.0, n=50):
    k = Intrinsics.centred(640, 480, 554.0)
    out = []
    for i in range(n_frames):
        tilt = rng.uniform(0.6, 1.0) * tilt_max
        az = math.radians(rng.uniform(0, 360))
        roll, pitch = tilt * math.sin(az), tilt * math.cos(az)
        img, world, frame, c = scene(rng, rng.uniform(0, 360), roll, pitch, 150.0, k, n=n,
                                     noise=noise)
        out.append((img, world, frame, c, k))
    return out


def _errors(flight, solve):
    errs = []
    for img, world, frame, c, k in flight:
        p = solve(img, world, k, frame)
        gx, gy = frame.to_grid(c[:2])
        errs.append(math.hypot(p.x - gx, p.y - gy))
    return np.array(errs)


KAPPA = 6.1  # the query's residual inflation: a single frame's tilt is then uncertain by degrees


@pytest.mark.parametrize("tilt_max, regime", [(10.0, 10.0), (0.5, 3.0)])
def test_tilt_regimes_learn_the_flight(tilt_max, regime):
    """Without a logged attitude the flight's fixes pick its tilt regime: a banking fixed wing
    ends with the wide prior (and beats the single 3-degree nadir prior), a gimbal flight with
    the nadir one (and is no worse)."""

    rng = np.random.default_rng(7 + int(tilt_max))
    flight = _flight(rng, tilt_max)
    memory = pose.TiltMemory((3.0, 10.0))  # the regimes of a flight that may bank

    def regimes(img, world, k, frame):
        p, log_z = pose.solve_regimes(img, world, k, frame, memory, KAPPA)
        memory.learn(log_z)
        assert p.method == "pnp+tilt regimes" and p.cov_tilt.shape == (2, 2)
        return p

    nadir3 = _errors(flight, lambda i, w, k, f: pose.solve(i, w, k, f, prior=pose.AttitudePrior(),
                                                            inflation=KAPPA))
    mixed = _errors(flight, regimes)
    belief = memory.belief()
    assert max(belief, key=belief.get) == regime and belief[regime] > 0.9, belief
    if regime == 10.0:
        assert np.median(mixed) < 0.7 * np.median(nadir3), (mixed, nadir3)
    else:
        assert np.median(mixed) <= 1.15 * np.median(nadir3), (mixed, nadir3)


def test_one_frame_cannot_swing_the_flight():
    memory = pose.TiltMemory((1.0, 3.0, 10.0))
    for _ in range(5):
        memory.learn(np.array([0.0, -1.0, -4.0]))
    memory.learn(np.array([-500.0, -400.0, 0.0]))  # one (false) frame, overwhelming evidence
    assert max(memory.belief(), key=memory.belief().get) == 1.0
    w = memory.weights(np.array([0.0, np.nan, -np.inf]))  # a degenerate fit: no evidence
    assert np.isfinite(w).all() and w.sum() == pytest.approx(1.0)
    memory.reset()
    assert memory.belief() == pytest.approx({1.0: 1 / 3, 3.0: 1 / 3, 10.0: 1 / 3})


def test_mixture_covariance_holds_the_spread():
    a = pose._Fit(np.array([10.0, 0, 0, 0, 0, 100]), 0.0, np.eye(6))
    b = pose._Fit(np.array([370.0, 0, 0, 4, 0, 100]), 0.0, np.eye(6))
    mean, cov = pose.mixture([a, b], np.array([0.5, 0.5]))
    assert mean[0] == pytest.approx(10.0) and mean[3] == pytest.approx(2.0)  # yaw wraps
    assert cov[3, 3] == pytest.approx(1.0 + 4.0) and cov[4, 4] == pytest.approx(1.0)


def test_the_solver_learns_only_from_ok_fixes():
    from types import SimpleNamespace

    from mapdb.query.conf import QueryConf

    solver = pose.CameraSolver(SimpleNamespace(levels=[0.5], tile_px=512), None,
                               QueryConf.from_dict({"free_tilt_sigmas_deg": [3, 10]}))
    solver._pending = ("a.jpg", np.array([0.0, -3.0]))
    solver.observe("a.jpg", ok=False)  # refused or inconsistent: maybe a false match
    assert solver.tilt.belief()[3.0] == pytest.approx(1 / 2)
    solver._pending = ("b.jpg", np.array([0.0, -3.0]))
    solver.observe("c.jpg", ok=True)  # a resumed row of another frame
    assert solver.tilt.belief()[3.0] == pytest.approx(1 / 2)
    solver._pending = ("d.jpg", np.array([0.0, -3.0]))
    solver.observe("d.jpg", ok=True)
    assert solver.tilt.belief()[3.0] > 0.9
    solver.new_flight()
    assert solver.tilt.belief()[3.0] == pytest.approx(1 / 2)


def test_what_the_solver_learned_relearns_to_the_same_state():
    import json
    from types import SimpleNamespace

    from mapdb.query.conf import QueryConf

    conf = QueryConf.from_dict({"free_tilt_sigmas_deg": [3, 10]})
    live, again = (pose.CameraSolver(SimpleNamespace(levels=[0.5], tile_px=512), None, conf)
                   for _ in range(2))
    saved = []
    for i, z in enumerate(([0.0, -2.5], [-np.inf, 0.0], [0.0, -9.0])):  # regime evidence
        live._pending = (f"{i}.jpg", np.array(z))
        live._pending_tilt = (f"{i}.jpg", np.array([0.3 * i, -0.1]),
                              np.array([[0.02, 0.001], [0.001, 0.03]]), 0.5)
        saved.append(json.loads(json.dumps(live.observe(f"{i}.jpg", ok=True))))
    assert all(set(s) == {"tilt", "kappa"} for s in saved)
    for s in saved:  # a resumed query: the kept rows' lines, through JSON
        again.relearn(s)
    assert np.array_equal(again.tilt.log_belief, live.tilt.log_belief)
    assert np.array_equal(again.kappa.loglik, live.kappa.loglik) and again.kappa.n == 3
    assert live.observe("3.jpg", ok=True) is None  # nothing pending: nothing learned


def test_a_log_that_states_its_attitude_accuracy_is_trusted_that_much():
    from pathlib import Path
    from types import SimpleNamespace

    from mapdb.query.conf import QueryConf
    from mapdb.types import Frame

    rng = np.random.default_rng(5)
    k = Intrinsics.centred(640, 480, 554.0)
    img, world, _, _ = scene(rng, 30.0, 0.0, 0.0, 1200.0, k, noise=1.0)
    solver = pose.CameraSolver(SimpleNamespace(levels=[5.0], tile_px=512, crs=CRS), None,
                               QueryConf())
    solver.correspondences = lambda cand: (img, world)
    sigmas = {}
    for stated in (None, 0.1):
        frame = Frame("a.jpg", Path("a.jpg"), roll_deg=0.0, pitch_deg=0.0,
                      attitude_sigma_deg=stated)
        cp, why = solver.solve(SimpleNamespace(frame=frame, k=k, size=(640, 480)), None)
        assert cp is not None, why
        assert cp.ground_xy == pytest.approx(tuple(np.mean(world[:, :2], axis=0)))
        sigmas[stated] = math.sqrt(cp.cov_en[0, 0])
    # at 1200 m the default 1 deg dominates what 200 points tell of the tilt; 0.1 deg does not
    assert sigmas[None] > 5.0 and sigmas[0.1] < 0.5 * sigmas[None]


def test_a_disputed_height_widens_the_ellipse_along_the_lever_arm():
    assert not pose.disputed_scale_cov(1288.0, None, (0, 0), (100, 0)).any()
    agree = pose.disputed_scale_cov(1010.0, 1000.0, (0.0, 0.0), (200.0, 0.0))
    assert math.sqrt(agree[0, 0]) == pytest.approx(2.0) and agree[1, 1] == 0.0
    # 29 % off, matched 260 m east of the camera: ~75 m east-west, nothing north-south
    c = pose.disputed_scale_cov(1290.0, 1000.0, (500.0, 0.0), (760.0, 0.0))
    assert math.sqrt(c[0, 0]) == pytest.approx(0.29 * 260.0) and c[1, 1] == pytest.approx(0.0)
    assert np.all(np.linalg.eigvalsh(pose.disputed_scale_cov(900.0, 1000.0, (0, 0), (30, 40)))
                  >= -1e-9)


@pytest.mark.parametrize("kappa_true", [1.0, 10.0])
def test_the_flights_kappa_comes_from_its_tilts_against_the_log(kappa_true):
    """d ~ N(0, kappa^2 C + s^2 I): image-only tilts that stray from the log by what their own
    residuals say (a map of the flight's date) bring kappa down from the calibrated 6.1, tilts
    that stray ten times more (a misregistered map) take it up; a few fixes move it little."""
    rng = np.random.default_rng(int(kappa_true))
    memory = pose.KappaMemory(6.1)
    assert memory.kappa() == 6.1
    cov = np.diag([0.15, 0.1]) ** 2  # the image-only tilt's own covariance, deg^2
    s = 0.5  # the log's attitude noise
    for i in range(40):
        d = rng.multivariate_normal(np.zeros(2), kappa_true ** 2 * cov + s ** 2 * np.eye(2))
        memory.add(d, cov, s)
        if i == 1:
            assert 1.0 < memory.kappa() < 12.0  # two fixes: on the way
    if kappa_true == 1.0:
        assert memory.kappa() < 2.5
    else:
        assert 7.0 < memory.kappa() < 14.0
    memory.add(np.array([np.nan, 0.0]), cov, s)  # a degenerate fit adds nothing
    assert memory.n == 40
    memory.reset()
    assert memory.kappa() == 6.1


def test_a_flight_over_its_own_date_learns_to_trust_its_images_over_a_noisy_log():
    """1200 m up, the log's attitude noisy by 0.5 deg (10 m on the ground), 50 matches with
    independent 2 px errors (the image's own tilt good to ~0.25 deg): with learn_inflation the
    flight's fixes find kappa about 1 and the camera lands closer than with the calibrated 6.1;
    the memory learns only from ok fixes and forgets at a new flight."""
    from pathlib import Path
    from types import SimpleNamespace

    from mapdb.query.conf import QueryConf
    from mapdb.types import Frame

    rng = np.random.default_rng(11)
    k = Intrinsics.centred(640, 480, 554.0)
    shots = []
    for i in range(30):
        roll, pitch = rng.uniform(-4, 4, 2)
        img, world, _, c = scene(rng, rng.uniform(0, 360), roll, pitch, 1200.0, k, n=50,
                                 noise=2.0)
        logged = (roll + rng.normal(0, 0.5), pitch + rng.normal(0, 0.5))
        shots.append((img, world, c, Frame(f"f{i}.jpg", Path(f"f{i}.jpg"), roll_deg=logged[0],
                                           pitch_deg=logged[1], attitude_sigma_deg=0.5)))
    errs = {}
    for learn in (False, True):
        solver = pose.CameraSolver(SimpleNamespace(levels=[5.0], tile_px=512, crs=CRS), None,
                                   QueryConf.from_dict({"learn_inflation": learn}))
        e = []
        for i, (img, world, c, frame) in enumerate(shots):
            solver.correspondences = lambda cand, img=img, world=world: (img, world)
            cp, why = solver.solve(SimpleNamespace(frame=frame, k=k, size=(640, 480)), None)
            assert cp is not None, why
            solver.observe(frame.name, ok=(i != 3))  # frame 3 was refused: not learned from
            gx, gy = pose.LocalFrame.at(CRS, X0, Y0).to_grid(c[:2])
            e.append(math.hypot(cp.x - gx, cp.y - gy))
        errs[learn] = np.array(e)[6:]  # once a few fixes have spoken
        if learn:
            assert solver.kappa.n == 29 and solver.kappa.kappa() < 2.0
            solver.new_flight()
            assert solver.kappa.kappa() == pytest.approx(6.1)
        else:
            assert solver.kappa.n == 0
    assert np.median(errs[True]) < 0.75 * np.median(errs[False]), errs
