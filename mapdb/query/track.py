"""Flight continuity: a constant-velocity Kalman filter over the fixes of one flight.

Why a dozen lines of numpy and not filterpy: the state is four numbers (x, y, vx, vy in the
working CRS, metres), the model is linear, and the filter must expose its prediction and
innovation covariance to the query (search prior, gating) and reset on gaps; the arithmetic is
shorter than the adapter, and one dependency fewer ships on the drone.

- predict(t): the position and covariance where the next frame must be (process noise: white
  acceleration of `accel` m/s^2, and the turn the log's heading reports since the last fix);
- gate(fix): the Mahalanobis distance of a fix from the prediction, against its own
  covariance plus the track's;
- update(fix): fuse it. The track locks after two mutually consistent fixes (the second within
  the gate of the first plus any speed up to `max_speed`); a time gap, or too many frames
  without a fix, drops the lock. Two refused fixes (no accepted one between them, at most
  `max_gap_s` apart) that agree with each other restart it on them (a turn the log did not
  report).
The filter never invents positions: fixes.csv stays one measured fix per frame; the filtered
track is a separate output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import datetime
from enum import Enum
from typing import Optional

import numpy as np

CHI2_2D = {0.99: 9.210, 0.999: 13.816}


class TrackState(str, Enum):
    EMPTY = "empty"  # no fix yet (or reset)
    TENTATIVE = "tentative"  # one fix: not yet a track
    LOCKED = "locked"  # two or more consistent fixes: the prediction is trusted

    def __str__(self) -> str:
        return self.value


def parse_time(text: Optional[str]) -> Optional[float]:
    """Seconds since the epoch from an ISO 8601 timestamp (a naive one is taken as UTC), None
    when absent or unreadable."""
    if not text:
        return None
    t = text.strip().replace("Z", "+00:00")
    try:
        d = datetime.fromisoformat(t)
    except ValueError:
        return None
    if d.tzinfo is None:
        from datetime import timezone

        d = d.replace(tzinfo=timezone.utc)
    return d.timestamp()


@dataclass(frozen=True)
class Prediction:
    t: float
    xy: np.ndarray  # (2,)
    cov: np.ndarray  # (2, 2) position covariance, m^2
    velocity: np.ndarray  # (2,) m/s

    def radius(self, n_sigma: float = 3.0) -> float:
        """Half the major axis of the n-sigma ellipse, metres."""
        return n_sigma * math.sqrt(max(float(np.linalg.eigvalsh(self.cov).max()), 0.0))


@dataclass
class Track:
    accel: float = 2.0  # white-acceleration process noise, m/s^2
    max_speed: float = 40.0  # m/s: bounds the velocity of a track from a single fix
    max_gap_s: float = 10.0  # a longer gap in time resets the track
    max_misses: int = 5  # frames in a row without an accepted fix before the lock is dropped
    gate_p: float = 0.999  # gate probability (chi-square, 2 dof)
    state: TrackState = TrackState.EMPTY
    x: np.ndarray = field(default_factory=lambda: np.zeros(4))
    p: np.ndarray = field(default_factory=lambda: np.eye(4))
    t: Optional[float] = None
    misses: int = 0

    def reset(self) -> None:
        self.state, self.t, self.misses = TrackState.EMPTY, None, 0

    @property
    def locked(self) -> bool:
        return self.state is TrackState.LOCKED

    def _f_q(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        q1 = self.accel ** 2 * np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]])
        q = np.zeros((4, 4))
        q[np.ix_([0, 2], [0, 2])] = q1
        q[np.ix_([1, 3], [1, 3])] = q1
        return f, q

    def _turn(self, dt: float, turn_deg: Optional[float]) -> tuple[np.ndarray, np.ndarray]:
        """State shift and process noise of a turn the log reports (its heading changed by
        `turn_deg` since the last fix). Somewhere in `dt` the velocity swung from u0 to u1: the
        frame lies between the straight line and |v| dt (u1 - u0) off it, and flies a new
        velocity. The prediction moves half way and takes half the swing as its 1-sigma, so
        both a straight flight (a yaw without a turn) and the full turn lie within the gate."""
        shift, q = np.zeros(4), np.zeros((4, 4))
        speed = float(np.hypot(self.x[2], self.x[3]))
        if not turn_deg or speed <= 0:
            return shift, q
        u0 = self.x[2:] / speed
        a = math.radians(turn_deg)  # headings turn clockwise: (east, north) rotates by -a
        u1 = np.array([u0[0] * math.cos(a) + u0[1] * math.sin(a),
                       -u0[0] * math.sin(a) + u0[1] * math.cos(a)])
        swing = speed * (u1 - u0)  # the velocity change, m/s
        n2 = float(swing @ swing)
        if n2 < 1e-12:
            return shift, q
        shift[:2], shift[2:] = swing * dt / 2, swing / 2
        w = np.outer(swing, swing) / n2
        q[:2, :2] = n2 * dt ** 2 / 4 * w
        q[2:, 2:] = n2 / 4 * w
        return shift, q

    def predict(self, t: float, turn_deg: Optional[float] = None) -> Optional[Prediction]:
        """Where the frame at time `t` must be (None without a track); `turn_deg`: how far the
        log's heading turned since the last fix. A gap beyond `max_gap_s`, or time running
        backwards, resets the track."""
        if self.state is TrackState.EMPTY or self.t is None:
            return None
        dt = t - self.t
        if dt < 0 or dt > self.max_gap_s:
            self.reset()
            return None
        f, q = self._f_q(dt)
        shift, q_turn = self._turn(dt, turn_deg)
        x, p = f @ self.x + shift, f @ self.p @ f.T + q + q_turn
        return Prediction(t, x[:2].copy(), p[:2, :2].copy(), x[2:].copy())

    def distance2(self, pred: Prediction, xy, cov) -> float:
        """Squared Mahalanobis distance of a measured position from the prediction."""
        s = pred.cov + np.asarray(cov, np.float64)
        d = np.asarray(xy, np.float64) - pred.xy
        return float(d @ np.linalg.solve(s, d))

    def consistent(self, pred: Optional[Prediction], xy, cov) -> bool:
        return pred is None or self.distance2(pred, xy, cov) <= CHI2_2D[self.gate_p]

    def update(self, t: float, xy, cov, turn_deg: Optional[float] = None) -> None:
        """Fuse a fix (position, covariance m^2) taken at time `t` (`turn_deg`: as `predict`)."""
        xy, cov = np.asarray(xy, np.float64), np.asarray(cov, np.float64)
        if self.state is TrackState.EMPTY:
            self.x = np.array([xy[0], xy[1], 0.0, 0.0])
            self.p = np.zeros((4, 4))
            self.p[:2, :2] = cov
            self.p[2:, 2:] = np.eye(2) * (self.max_speed / 2) ** 2  # any speed, up to max
            self.state, self.t, self.misses = TrackState.TENTATIVE, t, 0
            return
        f, q = self._f_q(t - self.t)
        shift, q_turn = self._turn(t - self.t, turn_deg)
        x, p = f @ self.x + shift, f @ self.p @ f.T + q + q_turn
        h = np.zeros((2, 4))
        h[0, 0] = h[1, 1] = 1.0
        s = h @ p @ h.T + cov
        k = p @ h.T @ np.linalg.inv(s)
        self.x = x + k @ (xy - h @ x)
        self.p = (np.eye(4) - k @ h) @ p
        self.p = (self.p + self.p.T) / 2
        self.state, self.t, self.misses = TrackState.LOCKED, t, 0

    def offer(self, t: float, xy, cov, turn_deg: Optional[float] = None) -> None:
        """`update`, except that a second fix inconsistent with a tentative track (one fix)
        replaces it: one of the two was wrong, and the newer one is the better bet."""
        if self.state is TrackState.TENTATIVE:
            pred = self.predict(t)
            if pred is not None and not self.consistent(pred, xy, cov):
                self.reset()
        self.update(t, xy, cov, turn_deg)

    def miss(self) -> None:
        """A frame without an accepted fix; too many in a row and the lock is dropped."""
        self.misses += 1
        if self.misses >= self.max_misses:
            self.reset()


@dataclass(frozen=True)
class SearchPrior:
    """Where one frame must be, and why: the locked track's prediction, the frame's own prior
    (an INS estimate), or the flight's start prior."""

    xy: np.ndarray  # (2,) working CRS
    radius: float  # metres: the frame centre is searched within this of xy
    source: str  # 'track' | 'frame' | 'start'


@dataclass(frozen=True)
class StartPrior:
    """`--prior LAT,LON,RADIUS_M`: where the flight starts, used until the track locks."""

    lat: float
    lon: float
    radius_m: float

    @classmethod
    def parse(cls, text: str) -> "StartPrior":
        from mapdb.errors import InputError

        try:
            lat, lon, r = (float(v) for v in text.split(","))
        except ValueError:
            raise InputError(f"--prior {text!r}: give LAT,LON,RADIUS_M, e.g. "
                             "46.8426,-91.9945,300") from None
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise InputError(f"--prior {text!r}: latitude must be in -90..90 and longitude in "
                             "-180..180 (LAT comes first)")
        if not (math.isfinite(r) and r > 0):
            raise InputError(f"--prior {text!r}: the radius must be a positive number of metres")
        return cls(lat, lon, r)


class Flight:
    """What a flight teaches its next frame: the track, how its logged yaw relates to the truth,
    and where to search. `search_prior(frame, pred)` says where the frame must be; `gate(...)`
    decides a fix against the locked track; `observe(frame, fix)` learns from it."""

    def __init__(self, conf, crs=None) -> None:
        from mapdb.query.hypotheses import YawMemory

        self.conf = conf
        self.crs = crs
        # the retrieval-only ablation's "fixes" are tile centres: nothing a track can follow
        self.tracking = not (conf.independent or conf.retrieval_only)
        self.track = Track(conf.track_accel, conf.max_speed_mps, conf.max_gap_s,
                           conf.track_misses, conf.gate_p)
        self.yaw = YawMemory()
        self.start: Optional[SearchPrior] = None
        self.t_last: Optional[float] = None
        self.heading: Optional[float] = None  # estimated yaw of the last accepted fix
        self.fixes = 0
        self.outlier: Optional[tuple] = None  # (frame, t, xy, cov) the track last refused
        self.log_yaw: Optional[float] = None  # the logged yaw of the last accepted fix

    def reset(self) -> None:
        from mapdb.query.hypotheses import YawMemory

        self.track.reset()
        self.yaw = YawMemory()
        self.t_last, self.heading, self.fixes, self.outlier = None, None, 0, None
        self.log_yaw = None

    def time_of(self, timestamp: Optional[str]) -> float:
        """The frame's time: its timestamp, else `frame_interval_s` after the previous frame."""
        t = parse_time(timestamp)
        if t is None:
            t = (self.t_last if self.t_last is not None else 0.0) + self.conf.frame_interval_s
        return t

    def turn(self, yaw_deg: Optional[float]) -> Optional[float]:
        """How far the log's heading turned (degrees, clockwise) since the last accepted fix;
        None when either is not logged. The log's, not the fixes': a false fix cannot claim a
        turn to pass the gate."""
        if yaw_deg is None or self.log_yaw is None:
            return None
        return (yaw_deg - self.log_yaw + 180.0) % 360.0 - 180.0

    def prediction(self, t: float, yaw_deg: Optional[float] = None) -> Optional[Prediction]:
        """The locked track's prediction for time `t` of a frame whose log says `yaw_deg`
        (None: no track, or not tracking)."""
        if not self.tracking:
            return None
        pred = self.track.predict(t, self.turn(yaw_deg))
        return pred if self.track.locked else None

    def _xy(self, lat: float, lon: float) -> np.ndarray:
        from mapdb import geo

        x, y = geo.from_lonlat([lon], [lat], self.crs)
        return np.array([float(x[0]), float(y[0])])

    def set_start(self, prior: Optional[StartPrior], centres: np.ndarray, reach: float,
                  where: str = "the pack") -> None:
        """Search the flight's first frames within `prior` (until the first fix); refused when
        it lies wholly outside the tiles (`centres`, each reaching `reach` metres)."""
        from mapdb.errors import InputError

        if prior is None:
            self.start = None
            return
        xy = self._xy(prior.lat, prior.lon)
        d = np.hypot(centres[:, 0] - xy[0], centres[:, 1] - xy[1])
        if not np.any(d <= prior.radius_m + reach):
            raise InputError(f"--prior {prior.lat},{prior.lon},{prior.radius_m:g}: lies outside "
                             f"{where} (nearest tile {d.min():.0f} m away); check the "
                             "coordinates (LAT,LON order) or the pack")
        self.start = SearchPrior(xy, prior.radius_m, "start")

    def search_prior(self, frame, pred: Optional[Prediction]) -> Optional[SearchPrior]:
        """Where this frame must be: the locked track, else the frame's own prior (prior_lat /
        prior_lon / prior_sigma_m), else the flight's start prior until the first fix."""
        if not self.tracking:
            return None
        if pred is not None:
            return SearchPrior(pred.xy, pred.radius(3.0), "track")
        if frame.prior_lat is not None and frame.prior_lon is not None:
            sigma = frame.prior_sigma_m or DEFAULT_PRIOR_SIGMA_M
            return SearchPrior(self._xy(frame.prior_lat, frame.prior_lon), 3.0 * sigma, "frame")
        if self.start is not None and self.fixes == 0:
            return self.start
        return None

    def fix_cov(self, frame, fix) -> np.ndarray:
        """A fix's position covariance for the track (m^2), with the floor of what it does not
        model; an image-centre fix (no pose) is the camera's position only within the tilt."""
        floor = self.conf.fix_floor_m ** 2 * np.eye(2)
        if fix.cov_en is not None:
            return fix.cov_en + floor
        alt = fix.alt_m or frame.alt_agl_m or 100.0
        return floor + (alt * math.tan(math.radians(CENTRE_TILT_DEG))) ** 2 * np.eye(2)

    def gate(self, frame, fix, pred: Optional[Prediction], policy) -> None:
        """A fix outside the locked track's gate becomes `inconsistent` (its position kept for
        inspection) unless verified far better than any track would be, which restarts it."""
        import logging

        from mapdb.types import Status

        if pred is None or not fix.ok or fix.x is None:
            return
        log = logging.getLogger(__name__)
        t, xy, cov = self.time_of(frame.timestamp), (fix.x, fix.y), self.fix_cov(frame, fix)
        d2 = self.track.distance2(pred, xy, cov)
        status = policy.gate(d2, fix.inliers)
        if status is Status.OK and d2 > policy.gate_d2:
            log.info("%s: %d inliers override the track (%.0f sigma off); it restarts here",
                     frame.name, fix.inliers, math.sqrt(d2))
            self.track.reset()
        elif status is not Status.OK and self._agrees_with_outlier(t, xy, cov):
            # two refused fixes that agree with each other: the vehicle turned (or the track
            # was wrong); they are a new lock, as any two consistent fixes
            name = self.outlier[0]
            log.info("%s: agrees with %s, not with the track; the track restarts on the two",
                     frame.name, name)
            self.track.reset()
            self.track.update(*self.outlier[1:])
            status = Status.OK
        if status is not Status.OK:
            fix.status = status
            fix.message = (f"{math.hypot(fix.x - pred.xy[0], fix.y - pred.xy[1]):.0f} m from "
                           f"the track's prediction ({math.sqrt(d2):.1f} sigma) with "
                           f"{fix.inliers} inliers")
            self.outlier = (frame.name, t, np.asarray(xy, np.float64), cov)
        else:
            self.outlier = None

    def _agrees_with_outlier(self, t: float, xy, cov) -> bool:
        """Whether a fix the track refuses agrees with the last one it refused (no fix accepted
        since, at most `max_gap_s` before): within the gate of a track started on that one alone
        (any speed up to `max_speed`)."""
        if self.outlier is None:
            return False
        _, t0, xy0, cov0 = self.outlier
        single = Track(self.track.accel, self.track.max_speed, self.track.max_gap_s,
                       gate_p=self.track.gate_p)
        single.update(t0, xy0, cov0)
        pred = single.predict(t)
        return pred is not None and single.consistent(pred, xy, cov)

    def observe(self, frame, fix) -> None:
        """Learn from a fix of this flight (made now, or read back when a query resumes): the
        yaw offset, and the track (an accepted fix updates it, a failed frame is a miss)."""
        t = self.time_of(frame.timestamp)
        if fix.ok:
            self.yaw.learn(frame.yaw_deg, fix.yaw_deg)
            self.heading = fix.yaw_deg
            if self.tracking and fix.x is not None:
                self.track.offer(t, (fix.x, fix.y), self.fix_cov(frame, fix),
                                 self.turn(frame.yaw_deg))
            self.log_yaw = frame.yaw_deg
            self.fixes += 1
        elif frame.status is None:
            self.track.miss()
        self.t_last = t


DEFAULT_PRIOR_SIGMA_M = 50.0  # a frame prior without its sigma
CENTRE_TILT_DEG = 3.0  # an image-centre fix is the camera's position within height x tan(this)


def time_order(frames: list, where: str = "the flight") -> list:
    """Frames in time order (stable): by timestamp when every frame has one, else as given.
    Out-of-order and duplicate times are said once in the log."""
    import logging

    log = logging.getLogger(__name__)
    times = [parse_time(f.timestamp) for f in frames]
    if len(frames) < 2 or any(t is None for t in times):
        if any(t is not None for t in times) and any(t is None for t in times):
            log.warning("%s: some frames have no timestamp; keeping the file order", where)
        return list(frames)
    order = sorted(range(len(frames)), key=lambda i: times[i])
    if order != list(range(len(frames))):
        log.warning("%s: frames are not in time order; localizing them in time order", where)
    dup = len(times) - len(set(times))
    if dup:
        log.warning("%s: %d frames share a timestamp with another", where, dup)
    return [frames[i] for i in order]
