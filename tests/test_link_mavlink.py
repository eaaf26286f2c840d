"""MAVLink out and in: every field of GPS_INPUT, ODOMETRY, VISION_POSITION_ESTIMATE and the
HEARTBEAT decoded by a real pymavlink receiver on 127.0.0.1 and checked against the fix; the
autopilot's ATTITUDE / GLOBAL_POSITION_INT / GPS_RAW_INT read back as frame priors; a receiver
that is gone never stops the sender; an address that cannot be bound or resolved is one line."""

from __future__ import annotations

import math
import socket
import time
from datetime import datetime, timezone

import numpy as np
import pytest
from pyproj import Geod

from mapdb import camera
from mapdb.link.mavlink import (STREAMS, LinkError, MavlinkLink, MavlinkOptions, cdeg_yaw,
                                gps_altitude, gps_time, horizontal_accuracy, mavutil, quaternion)
from mapdb.link.priors import (TelemetryBuffer, autopilot_priors, body_attitude,
                               camera_attitude, fill)
from mapdb.link.sources import LiveFrame
from mapdb.types import Fix, Frame, Position, Status

GEOD = Geod(ellps="WGS84")
CAPTURE = datetime(2024, 6, 1, 10, 0, 3, 250000, tzinfo=timezone.utc).timestamp()


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def a_fix(**kw) -> Fix:
    base = dict(lat=48.8444855, lon=14.3956054, x=455600.0, y=5410300.0, crs="EPSG:32633",
                yaw_deg=267.25, inliers=120, score=120.5, tile=4, alt_m=118.4, roll_deg=1.5,
                pitch_deg=-2.0, position=Position.CAMERA, sigma_e_m=1.2, sigma_n_m=2.5,
                cov_en_m2=0.9, confidence=0.97)
    base.update(kw)
    return Fix("frame_00003.jpg", Status.OK, **base)


class Receiver:
    """A loopback autopilot: pymavlink listening on 127.0.0.1."""

    def __init__(self) -> None:
        self.port = free_port()
        self.conn = mavutil().mavlink_connection(f"udpin:127.0.0.1:{self.port}",
                                                 source_system=1, source_component=1)

    def collect(self, want: set, timeout: float = 5.0) -> dict:
        """The first message of each type in `want` (more of a type are kept in lists)."""
        got: dict = {}
        end = time.time() + timeout
        while time.time() < end and not want <= set(got):
            m = self.conn.recv_match(blocking=True, timeout=0.1)
            if m is not None:
                got.setdefault(m.get_type(), []).append(m)
        assert want <= set(got), (want, sorted(got))
        return got

    def close(self) -> None:
        self.conn.close()


# -- pure pieces -------------------------------------------------------------------------------
def test_gps_time_against_the_calendar():
    # GPS week 2288 began on Sunday 2023-11-12 00:00:00 GPS time (= 23:59:42 UTC the day before)
    start = datetime(2023, 11, 12, tzinfo=timezone.utc).timestamp() - 18
    assert datetime(2023, 11, 12).weekday() == 6
    assert ((datetime(2023, 11, 12) - datetime(1980, 1, 6)).days) == 2288 * 7
    assert gps_time(start) == (2288, 0)
    assert gps_time(start + 3 * 86400 + 12.345) == (2288, 3 * 86400 * 1000 + 12345)
    assert gps_time(start - 0.001) == (2287, 7 * 86400 * 1000 - 1)


def test_accuracy_is_the_major_axis_of_the_covariance():
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    r = np.array([[c, -s], [s, c]])
    cov = r @ np.diag([4.0 ** 2, 1.0 ** 2]) @ r.T  # 4 m along 30 deg, 1 m across
    f = a_fix(sigma_e_m=math.sqrt(cov[0, 0]), sigma_n_m=math.sqrt(cov[1, 1]), cov_en_m2=cov[0, 1])
    assert horizontal_accuracy(f, 25.0) == pytest.approx(4.0)
    assert horizontal_accuracy(a_fix(sigma_e_m=None, sigma_n_m=None, cov_en_m2=None), 25.0) == 25.0


def test_yaw_centidegrees():
    assert cdeg_yaw(None) == 0 and cdeg_yaw(float("nan")) == 0
    assert cdeg_yaw(0.0) == 36000 and cdeg_yaw(359.999) == 36000 and cdeg_yaw(-90.0) == 27000
    assert cdeg_yaw(267.25) == 26725


def test_quaternion_matches_the_rotation_matrix():
    roll, pitch, yaw = 10.0, -20.0, 135.0
    w, x, y, z = quaternion(roll, pitch, yaw)
    rq = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                   [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                   [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    # body -> NED of aerospace Z-Y-X angles: with a camera mount of identity, from_aerospace gives
    # NED_TO_ENU @ body @ I, so body = NED_TO_ENU^T @ from_aerospace(...)
    ned_to_enu = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])
    body = ned_to_enu.T @ camera.from_aerospace(yaw, pitch, roll, mount=np.eye(3))
    assert np.allclose(rq, body, atol=1e-12)


def test_vehicle_and_camera_attitude_conventions():
    # a level vehicle heading 30 deg, image top 90 deg right of the nose: the image faces 120
    assert camera_attitude(0.0, 0.0, 30.0, "fixed", 90.0)["yaw_deg"] == pytest.approx(120.0)
    # nose up 5 deg turns the belly, and a fixed down-looking camera, ahead (its image top): +5
    att = camera_attitude(0.0, 5.0, 0.0, "fixed")
    assert att["pitch_deg"] == pytest.approx(5.0) and abs(att["roll_deg"]) < 1e-9
    # right wing down turns the belly to the left of the image: roll -5
    assert camera_attitude(5.0, 0.0, 0.0, "fixed")["roll_deg"] == pytest.approx(-5.0)
    assert camera_attitude(5.0, 7.0, 200.0, "gimbal") == {"yaw_deg": 200.0}
    for cy in (0.0, 90.0, -45.0):
        a = camera_attitude(3.0, -4.0, 250.0, "fixed", cy)
        assert body_attitude(a["yaw_deg"], a["roll_deg"], a["pitch_deg"], cy) == pytest.approx(
            (3.0, -4.0, 250.0))


def test_autopilot_telemetry_fills_only_what_a_frame_lacks():
    buf = TelemetryBuffer()
    buf.add("attitude", {"roll_deg": 0.0, "pitch_deg": 0.0, "yaw_deg": 45.0}, t=100.0)
    buf.add("attitude", {"roll_deg": 0.0, "pitch_deg": 0.0, "yaw_deg": 50.0}, t=101.0)
    buf.add("altitude", {"relative_alt_m": 95.0, "alt_amsl_m": 400.0}, t=100.9)
    prior = autopilot_priors(buf)
    lf = LiveFrame(Frame("a.jpg", path=None), None, 100.95, 0)
    f = fill(lf.frame, lf, [prior])
    assert (f.yaw_deg, f.alt_agl_m, f.roll_deg) == (50.0, 95.0, None)  # nearest sample, gimbal
    mine = fill(Frame("a.jpg", path=None, yaw_deg=10.0), lf, [prior])
    assert (mine.yaw_deg, mine.alt_agl_m) == (10.0, 95.0)  # the frame's own yaw is kept
    stale = LiveFrame(Frame("a.jpg", path=None), None, 103.0, 0)
    assert fill(stale.frame, stale, [prior]) == stale.frame  # nothing within 0.5 s


# -- over the wire --------------------------------------------------------------------------------
@pytest.fixture
def receiver():
    r = Receiver()
    yield r
    r.close()


def test_every_field_arrives_decoded(receiver):
    m = mavutil().mavlink
    origin = (48.8435, 14.3950, 410.0)  # ~110 m south and ~44 m west of the fix
    opts = MavlinkOptions(f"udpout:127.0.0.1:{receiver.port}",
                          messages=("gps_input", "odometry", "vision_position_estimate"),
                          ground_amsl_m=402.0, origin=origin, mount="fixed", camera_yaw_deg=0.0)
    link = MavlinkLink(opts)
    try:
        fix = a_fix()
        assert link.send(fix, CAPTURE) == ["gps_input", "odometry", "vision_position_estimate"]
        got = receiver.collect({"HEARTBEAT", "GPS_INPUT", "ODOMETRY", "VISION_POSITION_ESTIMATE"})
    finally:
        link.close()
    hb = got["HEARTBEAT"][0]
    assert (hb.type, hb.autopilot, hb.get_srcSystem(), hb.get_srcComponent()) == (
        m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 1, 191)
    g = got["GPS_INPUT"][0]
    week, week_ms = gps_time(CAPTURE)
    assert g.time_usec == int(round(CAPTURE * 1e6)) and (g.time_week, g.time_week_ms) == (week, week_ms)
    assert (g.lat, g.lon) == (int(round(fix.lat * 1e7)), int(round(fix.lon * 1e7)))
    assert g.alt == pytest.approx(402.0 + 118.4, abs=1e-3) and g.fix_type == 3
    assert g.horiz_accuracy == pytest.approx(horizontal_accuracy(fix, 25.0), rel=1e-6)
    assert 2.5 < g.horiz_accuracy < 3.0  # the major axis of (1.2, 2.5, 0.9)
    assert g.hdop == pytest.approx(g.horiz_accuracy / 5.0, rel=1e-6)
    assert g.satellites_visible == 10 and g.gps_id == 0  # nominal: no EKF inflates it
    ignored = (m.GPS_INPUT_IGNORE_FLAG_VDOP | m.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ
               | m.GPS_INPUT_IGNORE_FLAG_VEL_VERT | m.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY
               | m.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY)
    assert g.ignore_flags == ignored  # alt, hdop and horizontal accuracy are given
    roll_b, pitch_b, yaw_b = body_attitude(fix.yaw_deg, fix.roll_deg, fix.pitch_deg)
    assert g.yaw == cdeg_yaw(yaw_b)
    # the local frame: north / east from the origin along the geodesic, down = -(height above it)
    az, _, d = GEOD.inv(origin[1], origin[0], fix.lon, fix.lat)
    n, e = d * math.cos(math.radians(az)), d * math.sin(math.radians(az))
    down = -(402.0 + 118.4 - 410.0)
    o = got["ODOMETRY"][0]
    assert (o.frame_id, o.child_frame_id) == (m.MAV_FRAME_LOCAL_FRD, m.MAV_FRAME_BODY_FRD)
    assert o.time_usec == g.time_usec and o.estimator_type == m.MAV_ESTIMATOR_TYPE_VISION
    assert (o.x, o.y, o.z) == pytest.approx((n, e, down), abs=1e-3) and 100 < o.x < 120
    assert np.allclose(o.q, quaternion(roll_b, pitch_b, yaw_b), atol=1e-6)
    assert all(math.isnan(v) for v in (o.vx, o.vy, o.vz, o.rollspeed, o.pitchspeed, o.yawspeed))
    assert math.isnan(o.velocity_covariance[0]) and o.quality == 97
    cov = o.pose_covariance  # upper triangle of (x=N, y=E, z, roll, pitch, yaw), row-major
    assert cov[0] == pytest.approx(2.5 ** 2, rel=1e-6) and cov[6] == pytest.approx(1.2 ** 2, rel=1e-6)
    assert cov[1] == pytest.approx(0.9, rel=1e-6) and cov[11] == pytest.approx((0.05 * 118.4) ** 2, rel=1e-5)
    assert cov[15] == cov[18] == cov[20] == pytest.approx(math.radians(2.0) ** 2, rel=1e-5)
    assert all(cov[i] == 0 for i in range(21) if i not in (0, 1, 6, 11, 15, 18, 20))
    v = got["VISION_POSITION_ESTIMATE"][0]
    assert v.usec == g.time_usec and (v.x, v.y, v.z) == pytest.approx((o.x, o.y, o.z), abs=1e-4)
    assert (math.degrees(v.roll), math.degrees(v.pitch)) == pytest.approx((roll_b, pitch_b), abs=1e-4)
    assert math.degrees(v.yaw) % 360 == pytest.approx(yaw_b, abs=1e-4)
    assert np.allclose(v.covariance, cov)


def test_a_fix_without_covariance_height_or_yaw(receiver):
    """What is unknown is flagged (alt: 2D fix) or conservative (accuracy); the local frame's
    origin is the first fix, told to the autopilot."""
    m = mavutil().mavlink
    link = MavlinkLink(MavlinkOptions(f"udpout:127.0.0.1:{receiver.port}",
                                      messages=("gps_input", "odometry"), satellites=0))
    try:
        fix = a_fix(sigma_e_m=None, sigma_n_m=None, cov_en_m2=None, alt_m=None, yaw_deg=None,
                    roll_deg=None, pitch_deg=None, confidence=None, position=Position.CENTRE)
        assert link.send(fix, CAPTURE, height_m=100.0) == ["gps_input", "odometry"]
        assert link.send(Fix("x.jpg", Status.NO_MATCH), CAPTURE) == []  # only ok fixes go out
        got = receiver.collect({"GPS_INPUT", "ODOMETRY", "SET_GPS_GLOBAL_ORIGIN"})
    finally:
        link.close()
    g = got["GPS_INPUT"][0]
    assert g.ignore_flags & m.GPS_INPUT_IGNORE_FLAG_ALT and g.fix_type == 2 and g.yaw == 0
    assert g.horiz_accuracy == 25.0 and g.hdop == 5.0 and g.satellites_visible == 0
    o = got["ODOMETRY"][0]
    assert (o.x, o.y, o.z) == pytest.approx((0.0, 0.0, -100.0), abs=1e-3)
    assert math.isnan(o.q[0]) and o.quality == 0
    assert o.pose_covariance[0] == o.pose_covariance[6] == pytest.approx(625.0)
    s = got["SET_GPS_GLOBAL_ORIGIN"][0]
    assert (s.latitude, s.longitude, s.altitude) == (int(round(fix.lat * 1e7)),
                                                     int(round(fix.lon * 1e7)), 0)


def test_autopilot_messages_come_back_as_priors(receiver):
    link = MavlinkLink(MavlinkOptions(f"udpout:127.0.0.1:{receiver.port}"))
    try:
        receiver.collect({"HEARTBEAT"})  # the receiver now knows where we are
        mav, now = receiver.conn.mav, time.time()
        mav.heartbeat_send(2, 3, 0, 0, 4)  # MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA
        mav.attitude_send(1000, math.radians(2.0), math.radians(-3.0), math.radians(-100.0), 0, 0, 0)
        mav.global_position_int_send(1000, 488444855, 143956054, 520000, 118400, 0, 0, 0, 26000)
        mav.gps_raw_int_send(int(now * 1e6), 3, 488445000, 143956054, 520000, 100, 100, 0, 0, 12)
        mav.gps_global_origin_send(488435000, 143950000, 410000)
        end = time.time() + 5
        while time.time() < end and (link.telemetry.latest("gps") is None
                                     or link.autopilot_origin is None or link.autopilot is None):
            time.sleep(0.02)
        lf = LiveFrame(Frame("a.jpg", path=None), None, time.time(), 0)
        f = fill(lf.frame, lf, [autopilot_priors(link.telemetry)])
        assert f.yaw_deg == pytest.approx(260.0) and f.alt_agl_m == pytest.approx(118.4)
        fixed = fill(lf.frame, lf, [autopilot_priors(link.telemetry, mount="fixed")])
        assert (fixed.roll_deg, fixed.pitch_deg) == pytest.approx((-2.0, -3.0), abs=0.01)
        assert f.prior_lat is None  # its position is a prior only when asked for
        near = fill(lf.frame, lf, [autopilot_priors(link.telemetry, position_sigma_m=150.0)])
        assert (near.prior_lat, near.prior_lon, near.prior_sigma_m) == pytest.approx(
            (48.8444855, 14.3956054, 150.0))
        assert link.autopilot == (1, 1)
        assert link.autopilot_origin == pytest.approx((48.8435, 14.395, 410.0))
        d = link.gps_offset_m(a_fix(), time.time())
        assert d == pytest.approx(GEOD.inv(14.3956054, 48.8445, 14.3956054, 48.8444855)[2], abs=0.01)
    finally:
        link.close()


def test_a_receiver_that_is_gone_never_stops_the_sender():
    port = free_port()  # nobody listens: the kernel answers ICMP port unreachable
    link = MavlinkLink(MavlinkOptions(f"udpout:127.0.0.1:{port}", messages=("gps_input", "odometry")))
    try:
        for i in range(20):
            assert link.send(a_fix(), CAPTURE + i) == ["gps_input", "odometry"]
        r = Receiver.__new__(Receiver)
        r.port, r.conn = port, mavutil().mavlink_connection(f"udpin:127.0.0.1:{port}")
        assert link.send(a_fix(), CAPTURE + 30) == ["gps_input", "odometry"]
        assert r.collect({"GPS_INPUT"})["GPS_INPUT"][0].time_usec == int(round((CAPTURE + 30) * 1e6))
        r.close()  # dropped again
        for i in range(5):
            link.send(a_fix(), CAPTURE + 40 + i)
        assert link.sent["gps_input"] == 26
    finally:
        link.close()


@pytest.mark.parametrize("address, why", [
    ("udpin:203.0.113.7:14550", "cannot open or bind"),  # not an address of this machine
    ("udpout:no-such-host.invalid:14550", "cannot resolve host"),
    ("udpout:127.0.0.1", "HOST:PORT"),
    ("udpout:127.0.0.1:99999", "port 1-65535"),
    ("/dev/no-such-tty,57600", "cannot open or bind"),
])
def test_an_address_that_cannot_be_opened_is_one_line(address, why):
    with pytest.raises(LinkError) as e:
        MavlinkLink(MavlinkOptions(address))
    assert why in str(e.value) and address in str(e.value) and "\n" not in str(e.value)


def test_unknown_message_names_are_refused():
    with pytest.raises(LinkError, match="odometr.*choose from gps_input"):
        MavlinkOptions("udpout:127.0.0.1:14550", messages=("odometr",))


def test_telemetry_history_covers_a_backlog():
    """A frame localized long after its capture (a --keep-all backlog) still finds the
    telemetry of its capture time; samples older than twice the history expire."""
    buf = TelemetryBuffer(keep_s=60.0)
    for i in range(4000):  # 200 s at 20 Hz
        buf.add("attitude", {"yaw_deg": float(i)}, t=1000.0 + i * 0.05)
    assert buf.at("attitude", 1150.01)["yaw_deg"] == 3000.0  # 50 s old: kept
    assert buf.at("attitude", 1199.96)["yaw_deg"] == 3999.0
    assert buf.at("attitude", 1010.0) is None  # 190 s before the newest: gone
    assert len(buf._t["attitude"]) <= 2 * 60 * 20 + 2
    assert buf.at("attitude", 1300.0) is None and buf.at("altitude", 1150.0) is None
    buf.add("attitude", {"yaw_deg": -1.0}, t=1199.02)  # a late packet keeps the order
    assert buf.at("attitude", 1199.021)["yaw_deg"] == -1.0
    assert buf.latest("attitude") == (1000.0 + 3999 * 0.05, {"yaw_deg": 3999.0})


def test_gps_altitude_sources_in_order():
    fix, opts = a_fix(), MavlinkOptions("udpout:127.0.0.1:14550", ground_amsl_m=402.0)
    assert gps_altitude(fix, opts, 999.0) == (pytest.approx(520.4), "the map surface + the fix's height")
    bare = MavlinkOptions("udpout:127.0.0.1:14550")
    assert gps_altitude(fix, bare, 515.5) == (515.5, "the autopilot's own altitude")
    assert gps_altitude(a_fix(alt_m=None), opts, 515.5)[0] == 515.5  # the fix has no height
    assert gps_altitude(fix, bare, None) == (None, None)
    assert gps_altitude(fix, bare, float("nan")) == (None, None)
    dem = a_fix(alt_amsl_m=733.2)  # a DEM pack gives the camera's height in its datum
    assert gps_altitude(dem, bare, 515.5) == (733.2, "the fix's height in the pack's DEM datum")
    assert gps_altitude(dem, opts, 515.5)[0] == pytest.approx(520.4)  # --ground-amsl first
    for bad in (dict(satellites=300), dict(position_prior_m=0.0)):
        with pytest.raises(LinkError):
            MavlinkOptions("udpout:127.0.0.1:14550", **bad)


def wait_for(cond, timeout: float = 5.0) -> bool:
    end = time.time() + timeout
    while time.time() < end and not cond():
        time.sleep(0.02)
    return cond()


def test_without_a_ground_height_gps_input_is_3d_from_the_autopilots_altitude(receiver):
    """ArduPilot's EKF3 drops a GPS below a 3D fix: the autopilot's own altitude makes it 3D."""
    m = mavutil().mavlink
    link = MavlinkLink(MavlinkOptions(f"udpout:127.0.0.1:{receiver.port}"))
    try:
        receiver.collect({"HEARTBEAT"})
        receiver.conn.mav.global_position_int_send(1000, 488444855, 143956054, 521500, 118400,
                                                   0, 0, 0, 26000)
        assert wait_for(lambda: link.telemetry.latest("altitude") is not None)
        assert link.send(a_fix(), time.time()) == ["gps_input"]
        g = receiver.collect({"GPS_INPUT"})["GPS_INPUT"][0]
    finally:
        link.close()
    assert g.fix_type == 3 and not g.ignore_flags & m.GPS_INPUT_IGNORE_FLAG_ALT
    assert g.alt == pytest.approx(521.5, abs=1e-3)


def test_the_autopilot_is_asked_for_what_mapdb_reads_back(receiver):
    m = mavutil().mavlink
    link = MavlinkLink(MavlinkOptions(f"udpout:127.0.0.1:{receiver.port}"))
    try:
        receiver.collect({"HEARTBEAT"})
        mav = receiver.conn.mav
        mav.heartbeat_send(m.MAV_TYPE_CAMERA, m.MAV_AUTOPILOT_INVALID, 0, 0, 4)  # not an autopilot
        time.sleep(0.3)
        assert link.autopilot is None
        mav.heartbeat_send(m.MAV_TYPE_FIXED_WING, m.MAV_AUTOPILOT_PX4, 0, 0, 4)
        got = receiver.collect({"COMMAND_LONG"})
        end = time.time() + 2
        while time.time() < end and len(got["COMMAND_LONG"]) < 4:
            msg = receiver.conn.recv_match(type="COMMAND_LONG", blocking=True, timeout=0.1)
            if msg is not None:
                got["COMMAND_LONG"].append(msg)
        asked = {(c.command, int(c.param1), int(c.param2)) for c in got["COMMAND_LONG"]}
        assert all((c.target_system, c.target_component) == (1, 1) for c in got["COMMAND_LONG"])
        want = {(m.MAV_CMD_SET_MESSAGE_INTERVAL, getattr(m, f"MAVLINK_MSG_ID_{name}"), us)
                for name, us in STREAMS.items()}
        assert asked == want | {(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0)}
        assert link.autopilot == (1, 1) and "ATTITUDE" in link.missing_streams()
        mav.attitude_send(1000, 0.0, 0.0, 0.0, 0, 0, 0)
        mav.global_position_int_send(1000, 488444855, 143956054, 520000, 118400, 0, 0, 0, 0)
        mav.gps_raw_int_send(0, 1, 0, 0, 0, 65535, 65535, 0, 0, 0)  # no GPS fix: heard all the same
        mav.gps_global_origin_send(488435000, 143950000, 410000)
        assert wait_for(lambda: link.missing_streams() == [])
    finally:
        link.close()
    quiet = MavlinkLink(MavlinkOptions(f"udpout:127.0.0.1:{receiver.port}", request_streams=False))
    try:
        end = time.time() + 5
        while time.time() < end and quiet.autopilot is None:
            receiver.conn.recv_match(blocking=True, timeout=0.2)  # learns the new link's address
            receiver.conn.mav.heartbeat_send(m.MAV_TYPE_FIXED_WING, m.MAV_AUTOPILOT_PX4, 0, 0, 4)
        assert wait_for(lambda: quiet.autopilot is not None)
        assert quiet.missing_streams() and quiet._requests == 0  # told not to ask
    finally:
        quiet.close()
