"""Frame priors for live mode: what telemetry says about a frame at its capture time.

A prior source is a callable `(LiveFrame) -> dict` of `Frame` fields (alt_agl_m, yaw_deg,
roll_deg, pitch_deg, prior_lat, ...), {} when it knows nothing for that frame. `fill` applies
them in order: a field the frame already has (its own EXIF) is kept, and each source fills only
what is still unknown. Sources today:

- a DJI SRT beside the video (`srt_priors`): the SRT track at the frame's video time, as
  `mapdb query` reads a video (`mapdb.flight.video`);
- a PX4 ULog or ArduPilot DataFlash log (`log_priors`): its track at the frame's time on the
  log's clock: the frame's own timestamp (a photo's EXIF time) + `time_offset_s`, else its
  capture time (the companion's UTC clock), through the log's GPS-to-UTC offset;
- the autopilot over MAVLink (`TelemetryBuffer` + `autopilot_priors`): ATTITUDE and
  GLOBAL_POSITION_INT.relative_alt, nearest in time to the capture, at most `max_age_s` away;
  opt-in (`position_sigma_m`, `--autopilot-prior`), its position estimate too, as the frame's
  search prior (prior_lat / prior_lon / prior_sigma_m): without GNSS that is the autopilot's
  inertial dead reckoning (fed by mapdb's own fixes, if it fuses them), trusted to the sigma
  the user gives, since GLOBAL_POSITION_INT carries none;
- fixed options (`--alt`): `constant_priors`.
Ground truth in a telemetry file (its GPS) is never a prior.

Vehicle vs camera attitude: the autopilot reports the body's aerospace Euler angles. A camera
on a gimbal (`mount='gimbal'`, the default) is held at nadir, so only the heading passes on
(yaw + `camera_yaw_deg`); a camera fixed to the body (`mount='fixed'`) takes the whole body
attitude through `mapdb.camera.from_aerospace` with the down-looking mount turned by
`camera_yaw_deg` (the image top's heading relative to the nose, clockwise).
"""

from __future__ import annotations

import bisect
import logging
import math
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np

from mapdb import camera
from mapdb.types import Frame

logger = logging.getLogger(__name__)

PriorFn = Callable[[Any], Mapping[str, Any]]  # LiveFrame -> Frame fields
MOUNTS = ("gimbal", "fixed")
MAX_AGE_S = 0.5  # telemetry further than this from the capture is not this frame's
KEEP_S = 600.0  # telemetry history kept: frames of a --keep-all backlog wait minutes


class TelemetryBuffer:
    """Recent telemetry samples per kind ('attitude', 'altitude', 'gps'), thread-safe: the
    MAVLink reader adds, the localizer reads the sample nearest a capture time. At least
    `keep_s` (at most twice that) is kept: it must cover the longest a frame waits before it is
    localized (a --keep-all backlog)."""

    def __init__(self, keep_s: float = KEEP_S) -> None:
        self.keep_s = keep_s
        self._t: dict[str, list] = {}
        self._v: dict[str, list] = {}
        self._lock = threading.Lock()

    def add(self, kind: str, values: dict, t: Optional[float] = None) -> None:
        t = time.time() if t is None else t
        with self._lock:
            ts, vs = self._t.setdefault(kind, []), self._v.setdefault(kind, [])
            i = bisect.bisect_right(ts, t)  # receive times rarely go backwards; keep them sorted
            ts.insert(i, t)
            vs.insert(i, values)
            old = bisect.bisect_left(ts, ts[-1] - self.keep_s)
            if old > len(ts) // 2:  # drop the expired half at once (amortized O(1))
                del ts[:old], vs[:old]

    def at(self, kind: str, t: float, max_age_s: float = MAX_AGE_S) -> Optional[dict]:
        """The sample of `kind` nearest to time `t`, None when none is within `max_age_s`."""
        with self._lock:
            ts, vs = self._t.get(kind, []), self._v.get(kind, [])
            i = bisect.bisect_left(ts, t)
            near = [j for j in (i - 1, i) if 0 <= j < len(ts)]
            if not near:
                return None
            j = min(near, key=lambda k: abs(ts[k] - t))
            return vs[j] if abs(ts[j] - t) <= max_age_s else None

    def latest(self, kind: str) -> Optional[tuple[float, dict]]:
        with self._lock:
            ts = self._t.get(kind)
            return (ts[-1], self._v[kind][-1]) if ts else None


def mount_matrix(camera_yaw_deg: float = 0.0) -> np.ndarray:
    """camera axes -> body axes of a down-looking camera whose image top faces `camera_yaw_deg`
    clockwise from the nose (0: image top forward)."""
    c, s = math.cos(math.radians(camera_yaw_deg)), math.sin(math.radians(camera_yaw_deg))
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # about body z (down)
    return rz @ camera.MOUNT_DOWN


def camera_attitude(roll_deg: float, pitch_deg: float, yaw_deg: float, mount: str = "gimbal",
                    camera_yaw_deg: float = 0.0) -> dict:
    """Frame fields (yaw_deg, roll_deg, pitch_deg; mapdb convention) of the camera from the
    vehicle's aerospace attitude (degrees); a gimballed camera gets the heading only."""
    if mount == "gimbal":
        return {"yaw_deg": (yaw_deg + camera_yaw_deg) % 360.0}
    r = camera.from_aerospace(yaw_deg, pitch_deg, roll_deg, mount=mount_matrix(camera_yaw_deg))
    yaw, roll, pitch = camera.attitude(r)
    return {"yaw_deg": yaw, "roll_deg": roll, "pitch_deg": pitch}


def body_attitude(yaw_deg: float, roll_deg: float, pitch_deg: float,
                  camera_yaw_deg: float = 0.0) -> tuple[float, float, float]:
    """Vehicle (roll, pitch, yaw) aerospace degrees of a camera fixed to the body at
    `mount_matrix(camera_yaw_deg)` whose attitude (mapdb convention) is given: the inverse of
    `camera_attitude(..., mount='fixed')`."""
    r_cam = camera.camera_to_enu(yaw_deg, roll_deg, pitch_deg)
    ned_to_enu = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    body = ned_to_enu.T @ r_cam @ mount_matrix(camera_yaw_deg).T  # body -> NED
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, -body[2, 0]))))
    roll = math.degrees(math.atan2(body[2, 1], body[2, 2]))
    yaw = math.degrees(math.atan2(body[1, 0], body[0, 0])) % 360.0
    return roll, pitch, yaw


def autopilot_priors(buf: TelemetryBuffer, mount: str = "gimbal", camera_yaw_deg: float = 0.0,
                     max_age_s: float = MAX_AGE_S,
                     position_sigma_m: Optional[float] = None) -> PriorFn:
    """A prior source from the autopilot's telemetry in `buf` (see the module docstring);
    `position_sigma_m`: also its position estimate, as a search prior of that 1-sigma."""

    def prior(lf) -> dict:
        out: dict = {}
        att = buf.at("attitude", lf.capture_s, max_age_s)
        if att is not None:
            out.update(camera_attitude(att["roll_deg"], att["pitch_deg"], att["yaw_deg"], mount,
                                       camera_yaw_deg))
        alt = buf.at("altitude", lf.capture_s, max_age_s)
        if alt is not None and alt["relative_alt_m"] > 0:  # height above home ~ above the map
            out["alt_agl_m"] = alt["relative_alt_m"]
        if position_sigma_m is not None and alt is not None and alt.get("lat") is not None \
                and (alt["lat"], alt["lon"]) != (0.0, 0.0):  # 0, 0: the autopilot has no position
            out.update(prior_lat=alt["lat"], prior_lon=alt["lon"], prior_sigma_m=position_sigma_m)
        return out

    return prior


PRIOR_FIELDS = ("alt_agl_m", "yaw_deg", "roll_deg", "pitch_deg", "focal_px", "timestamp")


def _priors_only(values: Mapping[str, Any]) -> dict:
    return {k: values[k] for k in PRIOR_FIELDS if values.get(k) is not None}


def srt_priors(srt: Path, video: Path) -> PriorFn:
    """A prior source from the DJI SRT of `video`, at each frame's `video_time_s`."""
    from mapdb.flight import video as videos
    from mapdb.flight.srt import read_srt

    track, info = read_srt(Path(srt)), videos.probe(Path(video))
    logger.info("%s", track.summary())

    def prior(lf) -> dict:
        t = lf.frame.video_time_s
        return {} if t is None else _priors_only(videos._telemetry(track, t, info))

    return prior


def log_priors(path: Path, time_offset_s: Optional[float] = None) -> PriorFn:
    """A prior source from a ULog or DataFlash log (kind from the file's first bytes)."""
    from mapdb.errors import FlightError
    from mapdb.flight import detect_kind
    from mapdb.flight.sync import _telemetry, unix_seconds

    kind = detect_kind(Path(path))
    if kind == "ulog":
        from mapdb.flight.ulog import read_log
    elif kind == "dataflash":
        from mapdb.flight.dataflash import read_log
    else:
        raise FlightError(f"--log {path}: a {kind}, not a ULog or DataFlash log")
    log = read_log(Path(path))
    if log.utc_offset_s is None:
        raise FlightError(f"--log {path}: no GPS time in the log, so live frames cannot be put "
                          "on its clock; give a log with a GPS fix")
    lo, hi = log.track.span

    def prior(lf) -> dict:
        own = unix_seconds(lf.frame.timestamp)
        unix = own + (time_offset_s or 0.0) if own is not None else lf.capture_s
        t = unix - log.utc_offset_s
        if not lo - 0.5 <= t <= hi + 0.5:
            return {}
        return _priors_only(_telemetry(log, t, None))

    return prior


def constant_priors(**fields: Optional[float]) -> PriorFn:
    """A prior source giving the same fields for every frame (None ones left out)."""
    given = {k: v for k, v in fields.items() if v is not None}
    return lambda lf: given


def fill(frame: Frame, lf, sources: Sequence[PriorFn]) -> Frame:
    """`frame` with each still-unknown field filled from the first source that knows it."""
    from dataclasses import replace

    missing: dict = {}
    for src in sources:
        for k, v in src(lf).items():
            if v is not None and getattr(frame, k) is None and k not in missing:
                missing[k] = v
    return replace(frame, **missing) if missing else frame
