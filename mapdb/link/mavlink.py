"""Fixes to an autopilot over MAVLink 2 (pymavlink), its telemetry back as frame priors.

Out, per `ok` fix (`send`), the messages named in `MavlinkOptions.messages`:
- GPS_INPUT: the fix as a GPS (ArduPilot GPS type 14). time_usec = the frame's capture time
  (UNIX us), GPS week / week ms from it; lat/lon; alt = `ground_amsl_m` + the fix's height
  above the map when both are known, else the camera's height in a DEM pack's datum
  (`alt_amsl_m`), else the autopilot's own altitude (GLOBAL_POSITION_INT.alt)
  at the capture time (fix_type 3 either way: ArduPilot's EKF3 and PX4's EKF2 drop a GPS below
  a 3D fix; with height from the barometer, `EK3_SRC1_POSZ` = 1, the echoed altitude is not
  fused), else ignored (fix_type 2, said once in the log); horiz_accuracy = 1-sigma of the covariance's major axis
  (`unknown_accuracy_m` when the fix has none), hdop = that / HDOP_UERE_M; satellites_visible =
  `satellites`, a nominal count (NOMINAL_SATELLITES): ArduPilot's EKF3 doubles the noise of a
  GPS with 4 satellites or fewer (1.4x at 5), which would halve the weight of a calibrated fix;
  yaw = the vehicle heading the fix implies (0 = unknown); ignore_flags for velocity, speed,
  vertical accuracy and vdop, which a single fix does not measure.
- ODOMETRY / VISION_POSITION_ESTIMATE: position in the autopilot's local frame (x north,
  y east, z down, metres from the origin), attitude of the body, and the pose covariance
  (x, y from the fix; z, roll, pitch, yaw from the constants below). The origin is
  `MavlinkOptions.origin`, else the autopilot's GPS_GLOBAL_ORIGIN, else the first fix's
  position, sent to the autopilot as SET_GPS_GLOBAL_ORIGIN so both agree. ODOMETRY uses
  frame_id MAV_FRAME_LOCAL_FRD (the only one ArduPilot accepts; its axes are north-aligned
  here) or MAV_FRAME_LOCAL_NED (`frame='ned'`, PX4), child frame MAV_FRAME_BODY_FRD,
  velocities unknown (NaN).
A HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER, a companion computer) goes out every second.

In, on a reader thread, into a `TelemetryBuffer` stamped with the receive time: ATTITUDE,
GLOBAL_POSITION_INT (relative_alt: the height prior; alt: GPS_INPUT's altitude), GPS_RAW_INT (to
compare fixes with the autopilot's GPS), GPS_GLOBAL_ORIGIN, the autopilot's HEARTBEAT. An
autopilot streams a companion link only what it is asked for (ArduPilot's SRn_ rates are often 0
there), so once its HEARTBEAT is heard mapdb asks for these with MAV_CMD_SET_MESSAGE_INTERVAL
(and MAV_CMD_REQUEST_MESSAGE for the origin), again every few seconds while one is missing.

Nothing here stops localization: a send that fails (receiver gone, cable out) is logged and
counted; only a connection string that cannot be opened or bound is an error (`LinkError`).
"""

from __future__ import annotations

import logging
import math
import os
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from mapdb.errors import MapdbError
from mapdb.link.priors import TelemetryBuffer, body_attitude
from mapdb.types import Fix

logger = logging.getLogger(__name__)

MESSAGES = ("gps_input", "odometry", "vision_position_estimate")
FRAMES = ("frd", "ned")
GPS_EPOCH_UNIX = 315964800  # 1980-01-06T00:00:00Z
GPS_LEAP_S = 18  # GPS time - UTC, unchanged since 2017-01-01
SECONDS_PER_WEEK = 7 * 86400
HDOP_UERE_M = 5.0  # nominal GPS range error: HDOP x UERE ~ 1-sigma horizontal error
NOMINAL_SATELLITES = 10  # reported as satellites in view: enough that no EKF inflates the accuracy
UINT16_MAX = 65535
HEIGHT_SIGMA_FRAC = 0.05  # 1-sigma of the fix's height, as a fraction of it
ATTITUDE_SIGMA_DEG = 2.0  # roll / pitch / yaw 1-sigma of a solved camera pose
FREE_SIGMA_DEG = 30.0  # roll / pitch not measured by the fix (a gimballed camera)
HEARTBEAT_S = 1.0
ERROR_LOG_S = 10.0  # transport errors are logged at most this often
ORIGIN_REPEATS = 3  # SET_GPS_GLOBAL_ORIGIN goes out with the first few fixes (UDP may lose one)
# what mapdb reads back: message -> the interval asked for, us
STREAMS = {"ATTITUDE": 100_000, "GLOBAL_POSITION_INT": 200_000, "GPS_RAW_INT": 500_000}
REQUEST_EVERY_S = 5.0  # ask again this often while a stream is missing
REQUEST_TRIES = 5  # then give up: the autopilot may refuse (its log says why)
ALT_MAX_AGE_S = 2.0  # the autopilot's altitude for GPS_INPUT may be this old (it moves slowly)


class LinkError(MapdbError, OSError):
    """A MAVLink or NMEA connection cannot be opened, bound or resolved."""


@dataclass(frozen=True)
class MavlinkOptions:
    address: str  # any pymavlink connection string: udpout:HOST:PORT, udpin:, tcp:, /dev/ttyX,BAUD
    messages: tuple = ("gps_input",)  # of MESSAGES
    frame: str = "frd"  # ODOMETRY frame_id: 'frd' MAV_FRAME_LOCAL_FRD, 'ned' MAV_FRAME_LOCAL_NED
    sysid: int = 1  # a companion computer shares the autopilot's system id
    compid: int = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
    gps_id: int = 0  # GPS_INPUT.gps_id
    ground_amsl_m: Optional[float] = None  # the map surface's height above MSL (for GPS alt)
    origin: Optional[tuple] = None  # (lat, lon, alt_amsl_m) of the local frame's origin
    mount: str = "gimbal"  # camera on a nadir gimbal, or 'fixed' to the body
    camera_yaw_deg: float = 0.0  # image top's heading relative to the nose, clockwise
    unknown_accuracy_m: float = 25.0  # horizontal accuracy sent for a fix without covariance
    satellites: int = NOMINAL_SATELLITES  # GPS_INPUT.satellites_visible (mapdb sees none)
    priors: bool = True  # the autopilot's attitude / altitude become the frames' priors
    position_prior_m: Optional[float] = None  # and its position, a search prior of this sigma
    request_streams: bool = True  # ask the autopilot for the telemetry read back

    def __post_init__(self) -> None:
        bad = [m for m in self.messages if m not in MESSAGES]
        if bad or not self.messages:
            raise LinkError(f"--mavlink-message {','.join(bad) or '(none)'}: choose from "
                            f"{', '.join(MESSAGES)}")
        if self.frame not in FRAMES:
            raise LinkError(f"MAVLink frame {self.frame!r}: choose 'frd' or 'ned'")
        if not 0 <= self.satellites <= 255:  # a uint8 on the wire
            raise LinkError(f"--gps-satellites {self.satellites}: give 0-255")
        if self.position_prior_m is not None and not self.position_prior_m > 0:
            raise LinkError(f"--autopilot-prior {self.position_prior_m}: give a sigma in metres > 0")


# -- pure math -----------------------------------------------------------------------------------
def gps_time(unix_s: float) -> tuple[int, int]:
    """(GPS week, ms of the week) of a UNIX time."""
    ms = int(round((unix_s - GPS_EPOCH_UNIX + GPS_LEAP_S) * 1000))
    return ms // (SECONDS_PER_WEEK * 1000), ms % (SECONDS_PER_WEEK * 1000)


def cov_en(fix: Fix, unknown_m: float) -> tuple[np.ndarray, bool]:
    """((2, 2) east/north covariance m^2, known) of a fix; `unknown_m`^2 isotropic if unknown."""
    cov = fix.cov_en
    return (np.eye(2) * unknown_m ** 2, False) if cov is None else (cov, True)


def horizontal_accuracy(fix: Fix, unknown_m: float) -> float:
    """1-sigma along the covariance's major axis, metres (conservative for an ellipse)."""
    cov, _ = cov_en(fix, unknown_m)
    return float(math.sqrt(max(np.linalg.eigvalsh(cov))))


def cdeg_yaw(yaw_deg: Optional[float]) -> int:
    """GPS_INPUT.yaw: centidegrees, 36000 for north, 0 = unknown."""
    if yaw_deg is None or not math.isfinite(yaw_deg):
        return 0
    v = int(round((yaw_deg % 360.0) * 100)) % 36000
    return v or 36000


def vehicle_attitude(fix: Fix, opts: MavlinkOptions) -> Optional[tuple[float, float, float]]:
    """(roll, pitch, yaw) of the vehicle, aerospace degrees, implied by the fix; roll / pitch
    are NaN when the fix does not tell them (a gimballed camera, no pose). None: no yaw."""
    if fix.yaw_deg is None:
        return None
    if opts.mount == "fixed" and fix.roll_deg is not None and fix.pitch_deg is not None:
        return body_attitude(fix.yaw_deg, fix.roll_deg, fix.pitch_deg, opts.camera_yaw_deg)
    return math.nan, math.nan, (fix.yaw_deg - opts.camera_yaw_deg) % 360.0


def gps_altitude(fix: Fix, opts: MavlinkOptions,
                 autopilot_amsl_m: Optional[float] = None) -> tuple[Optional[float], Optional[str]]:
    """(GPS_INPUT altitude AMSL m, where it came from), (None, None) without one: the map
    surface's height (`--ground-amsl`) plus the fix's height above it, else the camera's height
    in a DEM pack's datum (MSL for SRTM / Copernicus heights), else the autopilot's own altitude
    at the capture time."""
    if opts.ground_amsl_m is not None and fix.alt_m is not None:
        return opts.ground_amsl_m + fix.alt_m, "the map surface + the fix's height"
    if fix.alt_amsl_m is not None:
        return fix.alt_amsl_m, "the fix's height in the pack's DEM datum"
    if autopilot_amsl_m is not None and math.isfinite(autopilot_amsl_m):
        return float(autopilot_amsl_m), "the autopilot's own altitude"
    return None, None


def gps_input_fields(fix: Fix, capture_s: float, opts: MavlinkOptions,
                     autopilot_amsl_m: Optional[float] = None) -> dict:
    """Every GPS_INPUT field (the names of the message) for an ok fix; `autopilot_amsl_m`: the
    autopilot's altitude at the capture time (GLOBAL_POSITION_INT.alt), see `gps_altitude`."""
    m = mavutil().mavlink

    week, week_ms = gps_time(capture_s)
    acc = horizontal_accuracy(fix, opts.unknown_accuracy_m)
    alt, _ = gps_altitude(fix, opts, autopilot_amsl_m)
    ignore = (m.GPS_INPUT_IGNORE_FLAG_VDOP | m.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ
              | m.GPS_INPUT_IGNORE_FLAG_VEL_VERT | m.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY
              | m.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY
              | (m.GPS_INPUT_IGNORE_FLAG_ALT if alt is None else 0))
    att = vehicle_attitude(fix, opts)
    return dict(time_usec=int(round(capture_s * 1e6)), gps_id=opts.gps_id, ignore_flags=ignore,
                time_week_ms=week_ms, time_week=week, fix_type=3 if alt is not None else 2,
                lat=int(round(fix.lat * 1e7)), lon=int(round(fix.lon * 1e7)),
                alt=float(alt) if alt is not None else 0.0, hdop=acc / HDOP_UERE_M,
                vdop=float(UINT16_MAX), vn=0.0, ve=0.0, vd=0.0, speed_accuracy=0.0,
                horiz_accuracy=acc, vert_accuracy=0.0, satellites_visible=opts.satellites,
                yaw=cdeg_yaw(None if att is None else att[2]))


def local_ned(lat: float, lon: float, origin: tuple) -> tuple[float, float]:
    """(north, east) metres of (lat, lon) from the origin's (lat, lon), along the geodesic."""
    from pyproj import Geod

    az, _, d = Geod(ellps="WGS84").inv(origin[1], origin[0], lon, lat)
    return d * math.cos(math.radians(az)), d * math.sin(math.radians(az))


def quaternion(roll_deg: float, pitch_deg: float, yaw_deg: float) -> list[float]:
    """(w, x, y, z) of the aerospace Z-Y-X rotation body -> local frame."""
    r, p, y = (math.radians(v) / 2 for v in (roll_deg, pitch_deg, yaw_deg))
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


def pose_covariance(cov_ne: np.ndarray, var_z: float, var_att: tuple) -> list[float]:
    """The 21 upper-triangle elements (row-major) of the 6x6 pose covariance (x, y, z, roll,
    pitch, yaw) from the (2, 2) north/east block, z variance and the 3 attitude variances."""
    full = np.zeros((6, 6))
    full[:2, :2] = cov_ne
    full[2, 2] = var_z
    full[3, 3], full[4, 4], full[5, 5] = var_att
    return [float(full[i, j]) for i in range(6) for j in range(i, 6)]


@dataclass(frozen=True)
class LocalPose:
    """What ODOMETRY and VISION_POSITION_ESTIMATE carry for one fix."""

    north: float
    east: float
    down: float
    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    yaw_known: bool
    covariance: list = field(default_factory=list)  # 21


def local_pose(fix: Fix, height_m: float, origin: tuple, opts: MavlinkOptions,
               autopilot_att: Optional[dict] = None) -> LocalPose:
    """The fix in the local frame of `origin` (lat, lon, alt AMSL). z: the fix's height above
    the map; with `ground_amsl_m` that is also relative to the origin's altitude, else the
    origin is taken to lie on the map surface. Roll / pitch the fix does not tell come from the
    autopilot's own ATTITUDE (`autopilot_att`) when given, else 0 with a free variance."""
    n, e = local_ned(fix.lat, fix.lon, origin)
    up = height_m if opts.ground_amsl_m is None else opts.ground_amsl_m + height_m - origin[2]
    ce, _ = cov_en(fix, opts.unknown_accuracy_m)
    cov_ne = np.array([[ce[1, 1], ce[0, 1]], [ce[0, 1], ce[0, 0]]])  # (E, N) -> (N, E)
    att = vehicle_attitude(fix, opts)
    known = np.radians(ATTITUDE_SIGMA_DEG) ** 2
    free = np.radians(FREE_SIGMA_DEG) ** 2
    if att is None:
        roll = pitch = yaw = 0.0
        var_att = (free, free, math.pi ** 2)
    else:
        roll, pitch, yaw = att
        var_att = (known, known, known)
        if math.isnan(roll):
            if autopilot_att is not None:
                roll, pitch = autopilot_att["roll_deg"], autopilot_att["pitch_deg"]
            else:
                roll, pitch, var_att = 0.0, 0.0, (free, free, known)
    var_z = (HEIGHT_SIGMA_FRAC * height_m) ** 2
    return LocalPose(n, e, -up, roll, pitch, yaw, att is not None,
                     pose_covariance(cov_ne, var_z, var_att))


def odometry_fields(fix: Fix, capture_s: float, pose: LocalPose, opts: MavlinkOptions) -> dict:
    """Every ODOMETRY field for an ok fix in the local frame."""
    m = mavutil().mavlink

    nan = float("nan")
    q = quaternion(pose.roll_deg, pose.pitch_deg, pose.yaw_deg) if pose.yaw_known else \
        [nan, 0.0, 0.0, 0.0]  # NaN first: orientation unknown
    quality = 0 if fix.confidence is None else int(min(100, max(1, round(100 * fix.confidence))))
    return dict(time_usec=int(round(capture_s * 1e6)),
                frame_id=m.MAV_FRAME_LOCAL_NED if opts.frame == "ned" else m.MAV_FRAME_LOCAL_FRD,
                child_frame_id=m.MAV_FRAME_BODY_FRD, x=pose.north, y=pose.east, z=pose.down, q=q,
                vx=nan, vy=nan, vz=nan, rollspeed=nan, pitchspeed=nan, yawspeed=nan,
                pose_covariance=pose.covariance, velocity_covariance=[nan] + [0.0] * 20,
                reset_counter=0, estimator_type=m.MAV_ESTIMATOR_TYPE_VISION, quality=quality)


def vision_fields(capture_s: float, pose: LocalPose) -> dict:
    """Every VISION_POSITION_ESTIMATE field for an ok fix in the local frame."""
    return dict(usec=int(round(capture_s * 1e6)), x=pose.north, y=pose.east, z=pose.down,
                roll=math.radians(pose.roll_deg), pitch=math.radians(pose.pitch_deg),
                yaw=math.radians(pose.yaw_deg), covariance=pose.covariance, reset_counter=0)


# -- the connection ------------------------------------------------------------------------------
def mavutil():
    """pymavlink's mavutil speaking MAVLink 2 (ODOMETRY, id 331, does not exist in MAVLink 1)."""
    os.environ.setdefault("MAVLINK20", "1")  # read by pymavlink when it picks its dialect module
    from pymavlink import mavutil as mu

    if getattr(mu.mavlink, "WIRE_PROTOCOL_VERSION", "") != "2.0":  # imported earlier as v1
        os.environ["MAVLINK20"] = "1"
        mu.set_dialect(mu.current_dialect)
    return mu


def _check_address(address: str) -> None:
    """Resolve a UDP/TCP host now: pymavlink would resolve it on the first send and drop every
    packet silently if it fails."""
    kind, _, rest = address.partition(":")
    if kind not in ("udp", "udpin", "udpout", "udpbcast", "tcp", "tcpin"):
        return
    host, _, port = rest.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise LinkError(f"--mavlink {address}: expected {kind}:HOST:PORT with a port 1-65535")
    try:
        socket.getaddrinfo(host, int(port), socket.AF_INET)
    except OSError as exc:
        raise LinkError(f"--mavlink {address}: cannot resolve host {host!r} ({exc}); give an IP "
                        "address or a known host name") from None


def connect(address: str, sysid: int, compid: int):
    """An open pymavlink connection, or LinkError with one line naming the address and why."""
    _check_address(address)
    mu = mavutil()
    try:
        return mu.mavlink_connection(address, source_system=sysid, source_component=compid,
                                     autoreconnect=True)
    except Exception as exc:  # pymavlink raises socket, serial and value errors alike
        why = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
        raise LinkError(f"--mavlink {address}: cannot open or bind it ({why}); check the address "
                        "(udpout:HOST:PORT sends to HOST, udpin:IP:PORT listens on a local IP, "
                        "/dev/ttyX,BAUD is a serial port) and that nothing else holds it") from None


class MavlinkLink:
    """One MAVLink connection: fixes out, heartbeat, telemetry in (`telemetry`)."""

    def __init__(self, opts: MavlinkOptions, telemetry: Optional[TelemetryBuffer] = None) -> None:
        self.opts = opts
        self.telemetry = telemetry if telemetry is not None else TelemetryBuffer()
        self._conn = connect(opts.address, opts.sysid, opts.compid)
        self._m = mavutil().mavlink
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.sent: dict[str, int] = {k: 0 for k in MESSAGES}
        self.send_errors = 0
        self._last_error_log = 0.0
        self.autopilot: Optional[tuple[int, int]] = None  # (sysid, compid) of its heartbeat
        self.autopilot_origin: Optional[tuple] = None
        self.origin: Optional[tuple] = opts.origin
        self._origin_sends = 0 if opts.origin is None else ORIGIN_REPEATS
        self._requests, self._requested_at = 0, -REQUEST_EVERY_S
        self.heard: set[str] = set()  # message types heard from other systems
        self._alt_source: Optional[str] = None  # GPS_INPUT's altitude source, logged on change
        self._alt_said = False
        self._heartbeat()
        self._reader = threading.Thread(target=self._read_loop, name="mapdb-mavlink", daemon=True)
        self._reader.start()
        logger.info("MAVLink %s: sending %s as system %d component %d", opts.address,
                    ", ".join(m.upper() for m in opts.messages), opts.sysid, opts.compid)

    # -- out -------------------------------------------------------------------------------------
    def _send(self, name: str, **fields: Any) -> bool:
        try:
            with self._lock:
                getattr(self._conn.mav, f"{name}_send")(**fields)
            return True
        except Exception as exc:  # a dropped receiver or cable never stops the localization
            self.send_errors += 1
            now = time.monotonic()
            if now - self._last_error_log > ERROR_LOG_S:
                self._last_error_log = now
                logger.warning("MAVLink %s: sending %s failed (%s); localization goes on",
                               self.opts.address, name.upper(), exc)
            return False

    def _heartbeat(self) -> None:
        m = self._m
        self._send("heartbeat", type=m.MAV_TYPE_ONBOARD_CONTROLLER, autopilot=m.MAV_AUTOPILOT_INVALID,
                   base_mode=0, custom_mode=0, system_status=m.MAV_STATE_ACTIVE)

    def _local_origin(self, fix: Fix) -> tuple:
        if self.origin is None:
            if self.autopilot_origin is not None:
                self.origin, self._origin_sends = self.autopilot_origin, ORIGIN_REPEATS
                logger.info("MAVLink: local frame origin = the autopilot's %s", self.origin)
            else:
                self.origin = (fix.lat, fix.lon, self.opts.ground_amsl_m or 0.0)
                logger.info("MAVLink: local frame origin = the first fix %.7f, %.7f",
                            *self.origin[:2])
        if self._origin_sends < ORIGIN_REPEATS:  # tell the autopilot (its EKF needs one)
            self._origin_sends += 1
            target = self.autopilot[0] if self.autopilot else self.opts.sysid
            self._send("set_gps_global_origin", target_system=target,
                       latitude=int(round(self.origin[0] * 1e7)),
                       longitude=int(round(self.origin[1] * 1e7)),
                       altitude=int(round(self.origin[2] * 1000)), time_usec=0)
        return self.origin

    def send(self, fix: Fix, capture_s: float, height_m: Optional[float] = None) -> list[str]:
        """Send an ok fix as the configured messages; returns the names sent. `height_m`: the
        camera's height above the map for the local-frame messages when the fix has none (the
        frame's prior); without either they are skipped for this fix."""
        if not fix.ok or fix.lat is None:
            return []
        out = []
        if "gps_input" in self.opts.messages:
            tel = self.telemetry.at("altitude", capture_s, max_age_s=ALT_MAX_AGE_S)
            ap_alt = None if tel is None else tel.get("alt_amsl_m")
            self._say_altitude(gps_altitude(fix, self.opts, ap_alt)[1])
            if self._send("gps_input", **gps_input_fields(fix, capture_s, self.opts, ap_alt)):
                out.append("gps_input")
        local = [m for m in ("odometry", "vision_position_estimate") if m in self.opts.messages]
        height = fix.alt_m if fix.alt_m is not None else height_m
        if local and height is not None:
            att = self.telemetry.at("attitude", capture_s)
            pose = local_pose(fix, height, self._local_origin(fix), self.opts, att)
            if "odometry" in local and self._send("odometry", **odometry_fields(
                    fix, capture_s, pose, self.opts)):
                out.append("odometry")
            if "vision_position_estimate" in local and self._send(
                    "vision_position_estimate", **vision_fields(capture_s, pose)):
                out.append("vision_position_estimate")
        elif local:
            logger.info("%s: no height for the local-frame messages (give --alt)", fix.image)
        for name in out:
            self.sent[name] += 1
        return out

    def _say_altitude(self, source: Optional[str]) -> None:
        if source == self._alt_source and self._alt_said:
            return
        self._alt_source, self._alt_said = source, True
        if source is None:
            logger.warning("MAVLink: GPS_INPUT goes out as a 2D fix (no altitude), which "
                           "ArduPilot's EKF3 and PX4's EKF2 ignore: give --ground-amsl, or let the "
                           "autopilot stream GLOBAL_POSITION_INT on this link")
        else:
            logger.info("MAVLink: GPS_INPUT altitude from %s", source)

    # -- in --------------------------------------------------------------------------------------
    def missing_streams(self) -> list[str]:
        """The messages mapdb reads back that have not arrived yet (GPS_GLOBAL_ORIGIN too)."""
        out = [msg for msg in STREAMS if msg not in self.heard]
        return out + (["GPS_GLOBAL_ORIGIN"] if self.autopilot_origin is None else [])

    def _request_streams(self) -> None:
        """Ask the autopilot for what is missing, at most every REQUEST_EVERY_S, REQUEST_TRIES
        times in all."""
        missing = self.missing_streams()
        now = time.monotonic()
        if (not self.opts.request_streams or not missing or self._requests >= REQUEST_TRIES
                or self.autopilot is None or now - self._requested_at < REQUEST_EVERY_S):
            return
        self._requests, self._requested_at = self._requests + 1, now
        m, (sysid, compid) = self._m, self.autopilot
        for msg, interval_us in STREAMS.items():
            if msg in missing:
                self._send("command_long", target_system=sysid, target_component=compid,
                           command=m.MAV_CMD_SET_MESSAGE_INTERVAL, confirmation=0,
                           param1=float(getattr(m, f"MAVLINK_MSG_ID_{msg}")),
                           param2=float(interval_us), param3=0, param4=0, param5=0, param6=0,
                           param7=0)
        if "GPS_GLOBAL_ORIGIN" in missing:
            self._send("command_long", target_system=sysid, target_component=compid,
                       command=m.MAV_CMD_REQUEST_MESSAGE, confirmation=0,
                       param1=float(m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN), param2=0, param3=0,
                       param4=0, param5=0, param6=0, param7=0)
        logger.info("MAVLink: asked the autopilot for %s (try %d of %d)", ", ".join(missing),
                    self._requests, REQUEST_TRIES)

    def _read_loop(self) -> None:
        next_beat = time.monotonic() + HEARTBEAT_S
        while not self._stop.is_set():
            if time.monotonic() >= next_beat:
                self._heartbeat()
                next_beat = time.monotonic() + HEARTBEAT_S
            try:
                msg = self._conn.recv_match(blocking=True, timeout=0.2)
            except Exception as exc:  # a flaky link: keep reading
                logger.debug("MAVLink receive: %s", exc)
                self._stop.wait(0.2)
                continue
            if msg is not None:
                self._take(msg)

    def _take(self, msg) -> None:
        kind = msg.get_type()
        if (msg.get_srcSystem(), msg.get_srcComponent()) == (self.opts.sysid, self.opts.compid):
            return  # our own, echoed
        self.heard.add(kind)
        buf = self.telemetry
        if kind == "ATTITUDE":
            buf.add("attitude", {"roll_deg": math.degrees(msg.roll),
                                 "pitch_deg": math.degrees(msg.pitch),
                                 "yaw_deg": math.degrees(msg.yaw) % 360.0})
        elif kind == "GLOBAL_POSITION_INT":
            buf.add("altitude", {"relative_alt_m": msg.relative_alt / 1000.0,
                                 "alt_amsl_m": msg.alt / 1000.0, "lat": msg.lat / 1e7,
                                 "lon": msg.lon / 1e7})
        elif kind == "GPS_RAW_INT" and msg.fix_type >= 3:
            buf.add("gps", {"lat": msg.lat / 1e7, "lon": msg.lon / 1e7, "fix_type": msg.fix_type})
        elif kind == "GPS_GLOBAL_ORIGIN":
            self.autopilot_origin = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)
        elif kind == "HEARTBEAT" and msg.type not in (self._m.MAV_TYPE_GCS,
                                                      self._m.MAV_TYPE_ONBOARD_CONTROLLER) \
                and msg.autopilot != self._m.MAV_AUTOPILOT_INVALID:  # not a camera or gimbal
            if self.autopilot is None:
                logger.info("MAVLink: autopilot system %d component %d (type %d)",
                            msg.get_srcSystem(), msg.get_srcComponent(), msg.type)
            self.autopilot = (msg.get_srcSystem(), msg.get_srcComponent())
            self._request_streams()

    def gps_offset_m(self, fix: Fix, capture_s: float) -> Optional[float]:
        """Distance from the fix to the autopilot's GPS (GPS_RAW_INT, 3D fix) at capture time."""
        g = self.telemetry.at("gps", capture_s, max_age_s=1.0)
        if g is None or not fix.ok:
            return None
        from pyproj import Geod

        return float(Geod(ellps="WGS84").inv(g["lon"], g["lat"], fix.lon, fix.lat)[2])

    def close(self) -> None:
        self._stop.set()
        self._reader.join(timeout=2.0)
        try:
            self._conn.close()
        except Exception:  # closing a dead link is not worth an error
            pass
