"""Time: telemetry tracks, interpolation at frame times, clock offsets, images <-> log events.

A `Track` is a telemetry time series on one clock (seconds). Values are interpolated linearly
at frame times (angles on the circle), never extrapolated beyond half a sample interval, and
never across a gap of missing samples longer than `max_gap_s`: a frame there gets None, not a
guess.

Images are matched to a flight log (`frames_for_images`) by its camera events when it has them
(PX4 `camera_capture`, ArduPilot `CAM`/`TRIG`), else by their EXIF capture time on the log's UTC
clock, with a constant camera clock offset that is given, estimated from the photos' own GPS
tags against the log's GPS track, or found as the time zone that puts the photos inside the log.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Optional

import numpy as np

from mapdb import camera
from mapdb.errors import FlightError
from mapdb.types import Frame, Status

logger = logging.getLogger(__name__)

EVENT_TOLERANCE_S = 0.5  # an image and a camera event closer than this in time are one shot
ZONE_STEP_S = 900.0  # time zones are whole quarter hours
OFFSET_SEARCH_STEP_S = 0.25  # coarse grid of the GPS-based clock offset search (then refined)


@dataclass
class Track:
    """Samples at times `t` (seconds, increasing) of named columns ((N,) float, NaN = absent).

    `angles` name the columns in degrees that wrap at 360 (interpolated on the circle)."""

    t: np.ndarray
    columns: dict[str, np.ndarray]
    angles: frozenset = frozenset()
    max_gap_s: Optional[float] = None  # default: 3 x the median sample interval, at least 1.5 s

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, np.float64)
        order = np.argsort(self.t, kind="stable")
        self.t = self.t[order]
        self.columns = {k: np.asarray(v, np.float64)[order] for k, v in self.columns.items()}

    def __len__(self) -> int:
        return len(self.t)

    @property
    def span(self) -> tuple[float, float]:
        return (float(self.t[0]), float(self.t[-1])) if len(self.t) else (math.nan, math.nan)

    def has(self, name: str) -> bool:
        return name in self.columns and bool(np.isfinite(self.columns[name]).any())

    def at(self, times, name: str) -> np.ndarray:
        """Column `name` interpolated at `times` (NaN where unknown)."""
        times = np.atleast_1d(np.asarray(times, np.float64))
        if name not in self.columns:
            return np.full(times.shape, np.nan)
        return interpolate(self.t, self.columns[name], times, angle=name in self.angles,
                           max_gap_s=self.max_gap_s)


def interpolate(t: np.ndarray, v: np.ndarray, times: np.ndarray, angle: bool = False,
                max_gap_s: Optional[float] = None) -> np.ndarray:
    """Linear interpolation of samples (t, v) at `times` over the finite samples only.

    Outside the samples a value is held for half the median interval, then NaN; between two
    finite samples further apart than `max_gap_s` (default: 3 x the median interval, at least
    1.5 s) it is NaN. `angle`: degrees, interpolated along the shorter arc."""
    ok = np.isfinite(v) & np.isfinite(t)
    t, v = t[ok], v[ok]
    out = np.full(np.shape(times), np.nan)
    if len(t) == 0:
        return out
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    gap = max(3 * dt, 1.5) if max_gap_s is None else max_gap_s
    if angle:
        v = np.degrees(np.unwrap(np.radians(v)))
    inside = (times >= t[0] - dt / 2) & (times <= t[-1] + dt / 2)
    if len(t) == 1:
        out[inside | (np.abs(times - t[0]) < 1e-9)] = v[0]
    else:
        out[inside] = np.interp(times[inside], t, v)
        j = np.clip(np.searchsorted(t, times, side="right"), 1, len(t) - 1)
        out[inside & (t[j] - t[j - 1] > gap) & (times > t[0]) & (times < t[-1])] = np.nan
    return np.mod(out, 360.0) if angle else out


def unix_seconds(iso: Optional[str]) -> Optional[float]:
    """Seconds since 1970 of an ISO 8601 time; a time without UTC offset is read as UTC (the
    caller's clock offset absorbs the zone)."""
    if not iso:
        return None
    try:
        d = datetime.fromisoformat(iso.replace("Z", "+00:00"))
    except ValueError:
        return None
    if d.tzinfo is None:
        d = d.replace(tzinfo=timezone.utc)
    return d.timestamp()


def iso_utc(unix_s: float) -> str:
    """ISO 8601 with a UTC offset, millisecond precision."""
    return datetime.fromtimestamp(unix_s, timezone.utc).isoformat(timespec="milliseconds")


def iso_naive(unix_s: float) -> str:
    """ISO 8601 without an offset (a clock of unknown zone, e.g. a DJI SRT's local time)."""
    d = datetime(1970, 1, 1) + timedelta(seconds=unix_s)
    return d.isoformat(timespec="milliseconds")


# ------------------------------------------------------------------------------ clock offsets
def offset_from_positions(photo_t: np.ndarray, photo_lat: np.ndarray, photo_lon: np.ndarray,
                          gps: Track, lo: float, hi: float) -> tuple[Optional[float], float]:
    """(offset, median metres): the constant added to the photos' clock that best puts their own
    GPS tags on the log's GPS track, searched in [lo, hi]; (None, inf) when it cannot tell."""
    import pyproj

    geod = pyproj.Geod(ellps="WGS84")
    ok = np.isfinite(photo_lat) & np.isfinite(photo_lon) & np.isfinite(photo_t)
    if ok.sum() < 2 or not gps.has("lat") or hi <= lo:
        return None, math.inf

    def cost(off: float) -> float:
        lat, lon = gps.at(photo_t[ok] + off, "lat"), gps.at(photo_t[ok] + off, "lon")
        good = np.isfinite(lat)
        if good.sum() < max(2, ok.sum() // 2):
            return math.inf
        d = geod.inv(photo_lon[ok][good], photo_lat[ok][good], lon[good], lat[good])[2]
        return float(np.median(d))

    grid = np.arange(lo, hi + OFFSET_SEARCH_STEP_S, OFFSET_SEARCH_STEP_S)
    costs = np.array([cost(o) for o in grid])
    if not np.isfinite(costs).any():
        return None, math.inf
    best = float(grid[int(np.argmin(costs))])
    fine = np.arange(best - OFFSET_SEARCH_STEP_S, best + OFFSET_SEARCH_STEP_S, 0.01)
    fcosts = np.array([cost(o) for o in fine])
    i = int(np.argmin(fcosts))
    return float(fine[i]), float(fcosts[i])


def offset_from_zone(photo_t: np.ndarray, span: tuple[float, float]) -> Optional[float]:
    """The whole quarter-hour offset (a camera clock set to local time) that puts the most
    photos inside the log's span, preferring 0; None when none puts any inside."""
    t = photo_t[np.isfinite(photo_t)]
    if len(t) == 0:
        return None
    zones = np.arange(-12 * 3600, 14 * 3600 + 1, ZONE_STEP_S)
    inside = np.array([((t + z >= span[0]) & (t + z <= span[1])).sum() for z in zones])
    if inside.max() == 0:
        return None
    best = zones[inside == inside.max()]
    return float(best[np.argmin(np.abs(best))])


def offset_from_events(photo_t: np.ndarray, event_t: np.ndarray) -> Optional[float]:
    """The constant added to the photos' clock that makes the most photos coincide (within
    EVENT_TOLERANCE_S) with a camera event; candidates pair one of the first photos with each
    event. None when no candidate pairs at least half of the photos."""
    t = np.sort(photo_t[np.isfinite(photo_t)])
    ev = np.sort(np.asarray(event_t, np.float64))
    if len(t) == 0 or len(ev) == 0:
        return None

    def nearest(off: float) -> np.ndarray:
        q = t + off
        j = np.clip(np.searchsorted(ev, q), 1, max(len(ev) - 1, 1))
        if len(ev) == 1:
            return ev[0] - q
        left, right = ev[j - 1] - q, ev[j] - q
        return np.where(np.abs(left) < np.abs(right), left, right)

    best, score = None, 0
    for c in (ev[None, :] - t[:5, None]).ravel():
        s = int((np.abs(nearest(c)) <= EVENT_TOLERANCE_S).sum())
        if s > score:
            best, score = float(c), s
    if best is None or score < max(1, len(t) // 2):
        return None
    d = nearest(best)
    return best + float(np.median(d[np.abs(d) <= EVENT_TOLERANCE_S]))


# ------------------------------------------------------------------------------ logs -> frames
@dataclass
class FlightLog:
    """What a flight log gives, on its own clock (seconds).

    track: lat, lon (GPS, ground truth), agl_m, yaw/roll/pitch (camera attitude, mapdb
    convention); events: camera shots, with the same columns where the event itself logs them
    (they win over the track); utc_offset_s: log clock + this = Unix seconds (None: unknown);
    sources: column -> what it was read from (for the log and the report)."""

    path: Path
    track: Track
    events: Optional[Track] = None
    utc_offset_s: Optional[float] = None
    sources: dict = field(default_factory=dict)
    event_name: str = "camera events"


COLUMNS = ("lat", "lon", "agl_m", "yaw", "roll", "pitch")
ANGLES = frozenset({"yaw"})


def body_to_camera(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray,
                   mount: Optional[np.ndarray] = camera.MOUNT_DOWN) -> np.ndarray:
    """(N, 3) mapdb (yaw, roll, pitch) of a camera from aerospace Euler angles (degrees): a
    vehicle body with a fixed `mount`, or (mount None) a gimbal whose x axis is the optical axis."""
    out = np.full((len(yaw), 3), np.nan)
    for i, (y, p, r) in enumerate(zip(yaw, pitch, roll)):
        if np.isfinite(y) and np.isfinite(p) and np.isfinite(r):
            out[i] = camera.attitude(camera.from_aerospace(y, p, r, mount=mount))
    return out


def merge_tracks(tracks: list[Optional[Track]]) -> Track:
    """One Track over the union of the sample times; each column NaN where its topic has none."""
    tracks = [tr for tr in tracks if tr is not None and len(tr)]
    t = np.concatenate([tr.t for tr in tracks]) if tracks else np.zeros(0)
    cols = {c: np.full(len(t), np.nan) for c in COLUMNS}
    i = 0
    for tr in tracks:
        for c, v in tr.columns.items():
            cols[c][i:i + len(tr)] = v
        i += len(tr)
    return Track(t, cols, frozenset({"yaw"}))


def _value(log: FlightLog, name: str, t: float, k: Optional[int]) -> Optional[float]:
    if k is not None and log.events is not None and name in log.events.columns:
        v = log.events.columns[name][k]
        if np.isfinite(v):
            return float(v)
    v = float(log.track.at(t, name)[0])
    return v if math.isfinite(v) else None


def _telemetry(log: FlightLog, t: float, k: Optional[int]) -> dict:
    vals = {c: _value(log, c, t, k) for c in COLUMNS}
    yaw, roll, pitch = vals["yaw"], vals["roll"], vals["pitch"]
    if roll is not None and pitch is not None and camera.tilt_deg(roll, pitch) > 80.0:
        roll = pitch = None  # looking at the horizon: no nadir prior
    agl = vals["agl_m"] if vals["agl_m"] is not None and vals["agl_m"] > 0 else None
    ts = None if log.utc_offset_s is None else iso_utc(t + log.utc_offset_s)
    return dict(gt_lat=vals["lat"], gt_lon=vals["lon"], alt_agl_m=agl, yaw_deg=yaw,
                roll_deg=roll, pitch_deg=pitch, timestamp=ts)


@dataclass
class _Photo:
    path: Path
    name: str
    frame: Frame  # from the photo's own header
    t: Optional[float]  # its EXIF capture time, Unix seconds on the camera clock
    lat: Optional[float]
    lon: Optional[float]


def _photos(images: Path) -> list[_Photo]:
    from mapdb.flight import exif

    images = Path(images)
    if not images.is_dir():
        raise FlightError(f"{images}: not a folder; --images names the folder of the flight's "
                          "photos")
    out = []
    for p in exif.list_photos(images):
        f = exif.photo_frame(p, p.name)
        out.append(_Photo(p, p.name, f, unix_seconds(f.timestamp), f.gt_lat, f.gt_lon))
    return out


def _photo_times(photos: list[_Photo]) -> np.ndarray:
    return np.array([np.nan if p.t is None else p.t for p in photos])


def _by_events(log: FlightLog, photos: list[_Photo],
               time_offset_s: Optional[float]) -> list[tuple[Optional[float], Optional[int]]]:
    """(log time, event index) per photo: in order when the counts agree, else by EXIF time."""
    ev = log.events.t
    if len(ev) == len(photos) and time_offset_s is None:
        logger.info("%s: %d photos paired in order with its %d %s", log.path, len(photos),
                    len(ev), log.event_name)
        return [(float(ev[i]), i) for i in range(len(ev))]
    times = _photo_times(photos)
    if time_offset_s is not None and log.utc_offset_s is not None:
        off = time_offset_s - log.utc_offset_s  # photo clock -> UTC -> log clock
    else:
        off = offset_from_events(times, ev)
        if off is not None:
            logger.warning("%s: %d photos but %d %s; matched by EXIF time (photo clock %+.3f s "
                           "= log clock)", log.path, len(photos), len(ev), log.event_name, off)
    if off is None:
        n = min(len(ev), len(photos))
        logger.warning("%s: %d photos but %d %s, and their capture times do not line up; "
                       "paired the first %d in order", log.path, len(photos), len(ev),
                       log.event_name, n)
        return [(float(ev[i]), i) if i < n else (None, None) for i in range(len(photos))]
    out: list[tuple[Optional[float], Optional[int]]] = []
    for t in times:
        k = int(np.argmin(np.abs(ev - (t + off)))) if np.isfinite(t) else -1
        ok = k >= 0 and abs(ev[k] - (t + off)) <= EVENT_TOLERANCE_S
        out.append((float(ev[k]), k) if ok else (None, None))
    return out


def _camera_offset(log: FlightLog, photos: list[_Photo], times: np.ndarray,
                   span: tuple[float, float]) -> tuple[float, str]:
    """(seconds added to the photos' clock to give UTC, how it was found)."""
    aware = all(p.frame.timestamp and p.frame.timestamp[19:].lstrip(".0123456789")
                for p in photos if p.t is not None)  # EXIF OffsetTime: the zone is known
    zone = 0.0 if aware else offset_from_zone(times, span)
    if zone is None:
        raise FlightError(
            f"{log.path}: the photos' capture times ({iso_naive(float(np.nanmin(times)))} ..) fall "
            f"outside the log ({iso_utc(span[0])} .. {iso_utc(span[1])}) whatever the time zone; "
            "give the log of this flight or the camera clock offset (--time-offset)")
    lat = np.array([np.nan if p.lat is None else p.lat for p in photos])
    lon = np.array([np.nan if p.lon is None else p.lon for p in photos])
    n = len(log.track)
    gps = Track(log.track.t + log.utc_offset_s,
                {c: log.track.columns.get(c, np.full(n, np.nan)) for c in ("lat", "lon")})
    off, err = offset_from_positions(times, lat, lon, gps, zone - 120.0, zone + 120.0)
    if off is not None:
        return off, f"fitted to the photos' GPS tags: median {err:.1f} m off the log's track"
    return zone, ("the photos' EXIF UTC offset" if aware else
                  "the time zone that puts the photos inside the log")


def _by_time(log: FlightLog, photos: list[_Photo],
             time_offset_s: Optional[float]) -> list[tuple[Optional[float], Optional[int]]]:
    """(log time, None) per photo, from its EXIF time and the camera clock offset."""
    times = _photo_times(photos)
    if not np.isfinite(times).any():
        raise FlightError(f"{log.path}: no {log.event_name} and the photos carry no EXIF capture "
                          "time; give photos with DateTimeOriginal or a log with camera events")
    if log.utc_offset_s is None:
        raise FlightError(f"{log.path}: the log has no GPS time to match the photos' capture "
                          "times against; give a log with a GPS fix or camera events")
    lo, hi = log.track.span
    span = (lo + log.utc_offset_s, hi + log.utc_offset_s)
    if time_offset_s is not None:
        off, how = float(time_offset_s), "given"
    else:
        off, how = _camera_offset(log, photos, times, span)
    logger.warning("%s: camera clock offset %+.3f s (%s)", log.path, off, how)
    return [(None, None) if not np.isfinite(t) else (t + off - log.utc_offset_s, None)
            for t in times]


def frames_for_images(log: FlightLog, images: Path,
                      time_offset_s: Optional[float] = None) -> list[Frame]:
    """One Frame per photo of `images`, with the log's telemetry at the photo's log time.

    The log's values win over the photo header's; ground truth comes from the log only. A photo
    the log says nothing about (no matching event, a time outside the log) keeps its header
    values, no ground truth, and gets `Status.BAD_ROW` saying why."""
    photos = _photos(images)
    has_events = log.events is not None and len(log.events) > 0
    if not has_events:
        logger.warning("%s: no %s; matching the photos by EXIF capture time", log.path,
                       log.event_name)
    match = _by_events(log, photos, time_offset_s) if has_events else \
        _by_time(log, photos, time_offset_s)
    lo, hi = log.track.span
    out = []
    for p, (t, k) in zip(photos, match):
        f = p.frame
        if f.status is not None:
            out.append(f)
            continue
        if t is None or not (lo - 0.5 <= t <= hi + 0.5):
            why = ("has no capture time" if p.t is None else "matches no " + log.event_name
                   if t is None else f"was taken at {t:.2f} s on the log's clock, outside the "
                   f"log ({lo:.2f} .. {hi:.2f} s)")
            out.append(replace(f, gt_lat=None, gt_lon=None, status=Status.BAD_ROW, error=(
                f"{p.path}: {why}; check the camera clock offset (--time-offset) or give the "
                "log of this flight")))
            continue
        vals = _telemetry(log, t, k)
        keep = {key: getattr(f, key) for key, v in vals.items()
                if v is None and key not in ("gt_lat", "gt_lon")}
        out.append(replace(f, **{**vals, **keep}))
    bad = sum(f.status is Status.BAD_ROW for f in out)
    if bad:
        logger.warning("%s: %d of %d photos have no telemetry (status bad_row)", log.path, bad,
                       len(out))
    return out


def check_overlap(name: str, span: tuple[float, float], other: str,
                  other_span: tuple[float, float]) -> None:
    """FlightError when two time spans do not overlap at all (telemetry of another flight)."""
    if span[1] < other_span[0] or other_span[1] < span[0]:
        raise FlightError(f"{name} covers {span[0]:.2f} .. {span[1]:.2f} s but {other} covers "
                          f"{other_span[0]:.2f} .. {other_span[1]:.2f} s: they do not overlap; "
                          "give the telemetry recorded with this flight")
