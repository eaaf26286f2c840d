"""PX4 ULog flights (`pyulog`): the log's telemetry for a folder of photos.

What is read (the log's clock is `timestamp`, microseconds since boot):
- shots: `camera_capture` (else `camera_trigger`) times; photos pair with them in order when the
  counts agree, else by EXIF time. Without either, photos match by EXIF capture time against
  the GPS clock (`sync.frames_for_images`: constant camera clock offset, estimated and logged);
- ground truth: `vehicle_gps_position` (else `sensor_gps`) lat/lon with a 3D fix;
  UTC = `time_utc_usec` - `timestamp`, the median over the fixes;
- height above ground: a downward `distance_sensor` (orientation 25, within its min/max range,
  signal quality not 0), else `vehicle_local_position.dist_bottom` when its
  `dist_bottom_sensor_bitfield` says a range finder measured it, else -`vehicle_local_position.z`
  (height above the EKF origin, normally the take-off point: flat ground assumed);
- attitude: `gimbal_device_attitude_status.q` (yaw relative to the vehicle unless its flags say
  earth frame), else `vehicle_attitude.q` of the vehicle with the camera fixed looking straight
  down, image top forward (`camera.MOUNT_DOWN`).
A truncated log is read up to where it ends (logged); a file that is not a ULog is one FlightError.
"""

from __future__ import annotations

import io
import logging
from pathlib import Path
from typing import Optional

import numpy as np

from mapdb.errors import FlightError
from mapdb.flight.sync import FlightLog, Track, body_to_camera, frames_for_images, merge_tracks
from mapdb.types import Frame

logger = logging.getLogger(__name__)

TOPICS = ["vehicle_gps_position", "sensor_gps", "vehicle_attitude", "vehicle_local_position",
          "distance_sensor", "camera_capture", "camera_trigger", "gimbal_device_attitude_status"]
ROTATION_DOWNWARD_FACING = 25  # distance_sensor.orientation of a range finder looking down
_GIMBAL_YAW_LOCK, _GIMBAL_YAW_IN_VEHICLE, _GIMBAL_YAW_IN_EARTH = 16, 2048, 4096
ATTITUDE_HZ = 20.0  # attitude is decimated to this rate before conversion (priors, not control)


class _ShortReads(io.FileIO):
    """A file that remembers where a read returned less than asked: the log ends mid-message."""

    short_at: Optional[int] = None

    def read(self, size: int = -1) -> bytes:
        data = super().read(size)
        if size and size > 0 and 0 < len(data) < size and self.short_at is None:
            self.short_at = self.tell()
        return data


def open_ulog(path: Path):
    """The parsed ULog (only the topics mapdb reads); FlightError for a file that is not one."""
    from pyulog import ULog

    path = Path(path)
    if not path.is_file():
        raise FlightError(f"{path}: no such ULog file")
    f = _ShortReads(str(path), "rb")
    try:
        log = ULog(f, message_name_filter_list=TOPICS)
    except Exception as exc:  # pyulog raises ULogException, struct/index errors on bad headers
        raise FlightError(f"{path}: not a readable PX4 ULog ({type(exc).__name__}: {exc}); give "
                          "the .ulg the autopilot wrote") from None
    finally:
        f.close()
    if f.short_at is not None or log.file_corruption:
        logger.warning("%s: the log is %s; read up to byte %s", path,
                       "truncated" if f.short_at is not None else "corrupt", f.short_at)
    return log


def _topic(log, name: str):
    return next((d for d in log.data_list if d.name == name and d.multi_id == 0), None) or \
        next((d for d in log.data_list if d.name == name), None)


def quat_to_euler(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(yaw, pitch, roll) degrees, aerospace Z-Y-X, of (N, 4) Hamilton quaternions (w, x, y, z)
    rotating body (FRD) to NED, as PX4 logs them."""
    w, x, y, z = (q[:, i] for i in range(4))
    yaw = np.degrees(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
    pitch = np.degrees(np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0)))
    roll = np.degrees(np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))
    return yaw, pitch, roll


def _quats(d) -> np.ndarray:
    return np.stack([d.data[f"q[{i}]"].astype(np.float64) for i in range(4)], axis=1)


def _seconds(d) -> np.ndarray:
    return d.data["timestamp"].astype(np.float64) / 1e6


def _decimate(t: np.ndarray, hz: float) -> np.ndarray:
    """Indices keeping at most `hz` samples per second."""
    if len(t) < 2:
        return np.arange(len(t))
    keep = np.unique(np.floor((t - t[0]) * hz), return_index=True)[1]
    return np.sort(keep)


def _gps(log, sources: dict) -> tuple[Optional[Track], Optional[float]]:
    d = _topic(log, "vehicle_gps_position") or _topic(log, "sensor_gps")
    if d is None:
        return None, None
    t = _seconds(d)
    if "latitude_deg" in d.data:
        lat, lon = d.data["latitude_deg"].astype(float), d.data["longitude_deg"].astype(float)
    else:
        lat, lon = d.data["lat"] / 1e7, d.data["lon"] / 1e7
    fix = d.data.get("fix_type", np.full(len(t), 3)) >= 3
    lat, lon = np.where(fix, lat, np.nan), np.where(fix, lon, np.nan)
    utc = d.data.get("time_utc_usec")
    offset = None
    if utc is not None and (utc > 0).any():
        offset = float(np.median(utc[utc > 0] / 1e6 - t[utc > 0]))
    sources.update(lat=f"{d.name}.lat", lon=f"{d.name}.lon")
    return Track(t, {"lat": lat, "lon": lon}), offset


def _agl(log, sources: dict) -> Optional[Track]:
    d = _topic(log, "distance_sensor")
    if d is not None:
        v = d.data["current_distance"].astype(float)
        ok = (d.data.get("orientation", np.full(len(v), ROTATION_DOWNWARD_FACING))
              == ROTATION_DOWNWARD_FACING)
        ok &= (v >= d.data.get("min_distance", 0.0)) & (v <= d.data.get("max_distance", np.inf))
        if "signal_quality" in d.data:
            ok &= d.data["signal_quality"] != 0
        if ok.any():
            sources["agl_m"] = "distance_sensor.current_distance"
            return Track(_seconds(d)[ok], {"agl_m": v[ok]})
    d = _topic(log, "vehicle_local_position")
    if d is None:
        return None
    t = _seconds(d)
    bits = d.data.get("dist_bottom_sensor_bitfield")
    if bits is not None:
        ok = (d.data["dist_bottom_valid"] > 0) & ((bits & 1) > 0)
        if ok.any():
            sources["agl_m"] = "vehicle_local_position.dist_bottom (range finder)"
            return Track(t[ok], {"agl_m": d.data["dist_bottom"][ok].astype(float)})
    z_ok = d.data.get("z_valid", np.ones(len(t))) > 0
    sources["agl_m"] = "-vehicle_local_position.z (height above the EKF origin)"
    return Track(t[z_ok], {"agl_m": -d.data["z"][z_ok].astype(float)})


def _attitude(log, sources: dict) -> Optional[Track]:
    body = _topic(log, "vehicle_attitude")
    gimbal = _topic(log, "gimbal_device_attitude_status")
    if gimbal is not None:
        t = _seconds(gimbal)
        keep = _decimate(t, ATTITUDE_HZ)
        yaw, pitch, roll = quat_to_euler(_quats(gimbal)[keep])
        flags = gimbal.data.get("device_flags", np.zeros(len(t), int))[keep].astype(int)
        earth = ((flags & _GIMBAL_YAW_IN_EARTH) > 0) | (((flags & _GIMBAL_YAW_LOCK) > 0)
                                                       & ((flags & _GIMBAL_YAW_IN_VEHICLE) == 0))
        if (~earth).any() and body is not None:
            byaw = quat_to_euler(_quats(body))[0]
            yaw = np.where(earth, yaw, yaw + np.interp(t[keep], _seconds(body), np.unwrap(
                byaw, period=360.0)))
        cam = body_to_camera(yaw, pitch, roll, mount=None)
        sources["attitude"] = "gimbal_device_attitude_status.q"
        return Track(t[keep], {"yaw": cam[:, 0], "roll": cam[:, 1], "pitch": cam[:, 2]})
    if body is None:
        return None
    t = _seconds(body)
    keep = _decimate(t, ATTITUDE_HZ)
    cam = body_to_camera(*quat_to_euler(_quats(body)[keep]))
    sources["attitude"] = "vehicle_attitude.q, camera fixed looking down (image top forward)"
    return Track(t[keep], {"yaw": cam[:, 0], "roll": cam[:, 1], "pitch": cam[:, 2]})


def _events(log, sources: dict) -> tuple[Optional[Track], str]:
    for name in ("camera_capture", "camera_trigger"):
        d = _topic(log, name)
        if d is not None and len(d.data["timestamp"]):
            cols = {}
            if "lat" in d.data:
                lat, lon = d.data["lat"].astype(float), d.data["lon"].astype(float)
                bad = (lat == 0) & (lon == 0)
                cols = {"lat": np.where(bad, np.nan, lat), "lon": np.where(bad, np.nan, lon)}
            sources["events"] = name
            return Track(_seconds(d), cols), f"{name} messages"
    return None, "camera_capture or camera_trigger messages"


def read_log(path: Path) -> FlightLog:
    """The telemetry of a ULog as a FlightLog (module docstring for what comes from where)."""
    log = open_ulog(path)
    sources: dict = {}
    gps, utc = _gps(log, sources)
    track = merge_tracks([gps, _agl(log, sources), _attitude(log, sources)])
    if len(track) == 0:
        raise FlightError(f"{path}: no GPS, position or attitude topic in this ULog; give a log "
                          "of the flight with vehicle_gps_position / vehicle_attitude")
    events, what = _events(log, sources)
    for key, src in sources.items():
        logger.info("%s: %s from %s", path, key, src)
    if utc is None:
        logger.warning("%s: no GPS time in the log; photo times cannot be put on UTC", path)
    return FlightLog(Path(path), track, events, utc, sources, what)


def read_ulog(path: Path, images: Path, time_offset: Optional[float] = None) -> list[Frame]:
    """Frames of the photos in `images`, with the ULog's telemetry at their capture times."""
    return frames_for_images(read_log(path), images, time_offset)
