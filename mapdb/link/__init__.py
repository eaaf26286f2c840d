"""`mapdb run`: localize frames as they arrive and hand every fix to the autopilot.

    source thread (`sources`: folder / video at its real rate / camera or stream)
      -> FrameSlot (the newest frame waits; older ones are dropped and counted)
      -> priors (`priors`: the frame's own metadata, then telemetry, then --alt)
      -> Localizer.localize (mapdb.query)
      -> outputs: MAVLink (`mavlink`), NMEA (`nmea`), fixes.csv (streamed)
      -> latency record (`stats`)
GeoJSON / KML / GPX tracks and the stats JSON are written when the run ends: the source ends,
`max_frames` are done, or Ctrl-C / SIGTERM (a normal way to stop a live run).

Why a package of its own rather than part of the flight readers: live input differs from a
recorded flight (no random access, no list of frames up front, a clock that matters), and the
outputs to an autopilot belong with it; `mapdb.query` stays the batch pipeline.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union

from mapdb.errors import InputError
from mapdb.link import priors as prior_sources
from mapdb.link.mavlink import NOMINAL_SATELLITES, LinkError, MavlinkLink, MavlinkOptions
from mapdb.link.sources import FrameSlot, LiveFrame, VideoSource, feed, open_source
from mapdb.link.stats import FrameRecord, format_summary, summary, write_stats
from mapdb.types import Fix, Frame

__all__ = ["CameraOptions", "LinkError", "MavlinkOptions", "RunResult", "format_summary", "run"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class CameraOptions:
    """Camera facts for the frames, as `mapdb query` takes them (`mapdb.flight.intrinsics`):
    `camera_file` (an OpenCV calibration), then `hfov_deg` or `focal_px` over its focal length,
    fill or override what a frame says; `alt_m` only fills a height nothing else gives."""

    hfov_deg: Optional[float] = None
    focal_px: Optional[float] = None
    camera_file: Optional[Path] = None
    alt_m: Optional[float] = None

    def __post_init__(self) -> None:
        from mapdb.flight import intrinsics

        intrinsics.apply([], self.hfov_deg, self.focal_px)  # range checks, one line each
        if self.camera_file is not None:
            intrinsics.load_camera(self.camera_file)  # an unusable file fails before the run

    def apply(self, frame: Frame) -> Frame:
        from mapdb.flight import intrinsics

        return intrinsics.apply([frame], self.hfov_deg, self.focal_px, self.camera_file)[0]

# An ok fix more likely wrong than right (its calibrated confidence: P(within 25 m)) is not sent:
# an autopilot weighs a fix by its accuracy field, which says how well the pose fits the place
# it matched, not whether that place is the right one (a chance match at the wrong place can
# carry a tight ellipse). Withholding a right fix costs one update; sending a wrong one can
# pull the estimate kilometres away. 0 sends every ok fix.
DEFAULT_MIN_CONFIDENCE = 0.5


@dataclass
class RunResult:
    fixes: list[Fix]
    records: list[FrameRecord]
    summary: dict
    interrupted: bool  # ended by Ctrl-C / SIGTERM
    damaged: dict = field(default_factory=dict)  # tile -> why: damaged pack tiles skipped


class _Outputs:
    """Where each fix goes as soon as it is made."""

    def __init__(self, mavlink: Optional[MavlinkOptions], nmea: Optional[str],
                 fixes_path: Optional[Path], profile: bool, ground_amsl_m: Optional[float],
                 satellites: int, min_confidence: float = DEFAULT_MIN_CONFIDENCE):
        from mapdb.link.nmea import NmeaOut
        from mapdb.query.output import FixWriter

        self.min_confidence = min_confidence
        self.mav = self.nmea = self.writer = None
        try:
            if mavlink is not None:
                self.mav = MavlinkLink(mavlink)
            if nmea is not None:
                acc = mavlink.unknown_accuracy_m if mavlink is not None else 25.0
                self.nmea = NmeaOut(nmea, acc, ground_amsl_m, satellites=satellites)
            if fixes_path is not None:
                self.writer = FixWriter(Path(fixes_path), profile)
        except BaseException:
            self.close()
            raise

    def held_back(self, fix: Fix) -> bool:
        """An ok fix too unlikely to be within 25 m for the autopilot (`--min-confidence`): kept
        in --fixes, not sent."""
        return fix.ok and fix.confidence is not None and fix.confidence < self.min_confidence

    def send(self, fix: Fix, capture_s: float, height_m: Optional[float]) -> list[str]:
        sent: list[str] = []
        if self.held_back(fix):
            logger.info("%s: confidence %.2f below --min-confidence %.2f; not sent", fix.image,
                        fix.confidence, self.min_confidence)
        else:
            sent = self.mav.send(fix, capture_s, height_m) if self.mav is not None else []
            if self.nmea is not None and self.nmea.send(fix, capture_s):
                sent.append("nmea")
        if self.writer is not None:
            self.writer.write(fix)
        return sent

    def close(self) -> None:
        for out in (self.mav, self.nmea, self.writer):
            if out is not None:
                out.close()


def _one(loc, lf: LiveFrame, outs: _Outputs, sources: Sequence, camera: CameraOptions):
    """Localize one live frame and send its fix: (Fix, FrameRecord)."""
    from mapdb.flight.sync import iso_utc

    start = time.time()
    frame = prior_sources.fill(camera.apply(lf.frame), lf, sources)
    if frame.timestamp is None:  # the track filter's clock: the capture time
        frame = replace(frame, timestamp=iso_utc(lf.capture_s))
    fix = loc.localize(frame, lf.image)
    t_fix = time.time()
    sent = outs.send(fix, lf.capture_s, frame.alt_agl_m)
    out = time.time()
    rec = FrameRecord(fix.image, fix.status.value, lf.seq, lf.capture_s, start, out,
                      round(1000 * (t_fix - start), 1), round(1000 * (out - t_fix), 2), sent,
                      outs.mav.gps_offset_m(fix, lf.capture_s) if outs.mav is not None else None)
    if fix.ok:
        acc = "" if fix.sigma_e_m is None else f" +-{max(fix.sigma_e_m, fix.sigma_n_m):.1f} m"
        logger.info("%s: ok %.7f, %.7f%s, latency %.0f ms (%s)", fix.image, fix.lat, fix.lon, acc,
                    rec.latency_ms, ", ".join(sent) or "no output")
    else:
        logger.info("%s: %s %s, latency %.0f ms", fix.image, fix.status, fix.message,
                    rec.latency_ms)
    return fix, rec


def _loop(loc, src, outs: _Outputs, sources: Sequence, camera: CameraOptions, keep_all: bool,
          max_frames: Optional[int]):
    slot, stop = FrameSlot(keep_all), threading.Event()
    fixes: list[Fix] = []
    records: list[FrameRecord] = []
    times: dict[str, float] = {}
    interrupted, error = False, None
    feeder = feed(src, slot, stop)
    try:
        while max_frames is None or len(records) < max_frames:
            lf = slot.get()
            if lf is None:
                break
            fix, rec = _one(loc, lf, outs, sources, camera)
            fixes.append(fix)
            records.append(rec)
            times[fix.image] = lf.capture_s
    except KeyboardInterrupt:
        interrupted = True
        logger.info("stopped; writing the outputs")
    except InputError as exc:  # the source failed: keep what was made, then say why
        error = exc
    finally:
        stop.set()
        feeder.join(timeout=2.0)
    return fixes, records, times, slot, interrupted, error


def _file_priors(src, srt: Optional[Path], log: Optional[Path],
                 time_offset_s: Optional[float]) -> list:
    """Prior sources from telemetry files: the video's SRT (given, or beside it), a log."""
    from mapdb.flight.video import find_srt

    out = []
    if isinstance(src, VideoSource):
        srt = srt if srt is not None else find_srt(src.path)
        if srt is not None:
            out.append(prior_sources.srt_priors(srt, src.path))
        else:
            logger.info("%s: no SRT beside it (give --srt); no telemetry from the video", src.path)
    elif srt is not None:
        raise InputError(f"--srt {srt}: an SRT is the telemetry of a video; the source "
                         f"{src.name} is not a video file")
    if log is not None:
        out.append(prior_sources.log_priors(log, time_offset_s))
    return out


def run(pack: Path, source: Union[str, Path], *, conf: Union[Mapping[str, Any], Any] = None,
        camera: CameraOptions = CameraOptions(), srt: Optional[Path] = None,
        log: Optional[Path] = None, time_offset_s: Optional[float] = None,
        mavlink: Optional[MavlinkOptions] = None,
        nmea: Optional[str] = None, ground_amsl_m: Optional[float] = None,
        gps_satellites: int = NOMINAL_SATELLITES,
        min_confidence: float = DEFAULT_MIN_CONFIDENCE,
        fixes_path: Optional[Path] = None, geojson: Optional[Path] = None,
        kml: Optional[Path] = None, gpx: Optional[Path] = None, stats_path: Optional[Path] = None,
        profile: bool = False, keep_all: bool = False, existing: bool = False,
        idle_stop_s: Optional[float] = None, max_frames: Optional[int] = None,
        priors: Sequence[prior_sources.PriorFn] = (), prior: Optional[Any] = None,
        threads: Optional[int] = None, device: str = "cpu", overwrite: bool = False) -> RunResult:
    """Localize the frames of `source` as they arrive (see the module docstring).

    `srt` (a video source's DJI SRT; default: the one beside it), `log` (a ULog / DataFlash
    log; `time_offset_s` added to photo EXIF times gives UTC): telemetry priors.
    `priors`: extra prior sources (callables LiveFrame -> Frame fields), consulted first.
    `prior`: where the flight starts (`mapdb.query.track.StartPrior`, `--prior`): the first
    frames are searched within it until the track locks.
    `ground_amsl_m`: the map surface's height above MSL, for MSL altitudes in GPS_INPUT / GGA.
    `gps_satellites`: the satellite count GPS_INPUT and GGA report (a nominal one, see mavlink).
    `min_confidence`: ok fixes whose confidence (P(within 25 m)) is lower are written to
    `fixes_path` but not sent to the autopilot or the NMEA target.
    `keep_all`: localize every frame (a replay) instead of dropping to the newest.
    """
    from mapdb import extract
    from mapdb.outputs import check_outputs
    from mapdb.query import Localizer, QueryConf
    from mapdb.query.output import write_tracks

    conf = QueryConf.coerce(conf)
    if not 0.0 <= min_confidence <= 1.0:
        from mapdb.errors import InputError

        raise InputError(f"--min-confidence {min_confidence:g}: give a probability in 0..1")
    outputs = {"--fixes": fixes_path, "--geojson": geojson, "--kml": kml, "--gpx": gpx,
               "--stats": stats_path}
    inputs = [Path(pack)] + ([Path(source)] if Path(source).exists() else []) + [
        Path(p) for p in (srt, log, camera.camera_file, conf.weights, conf.head) if p is not None]
    check_outputs(outputs, inputs, overwrite=overwrite)
    if mavlink is not None:
        mavlink = replace(mavlink, satellites=gps_satellites, ground_amsl_m=(
            ground_amsl_m if ground_amsl_m is not None else mavlink.ground_amsl_m))
    extract.set_threads(threads)
    src = open_source(str(source), existing=existing, idle_stop_s=idle_stop_s)
    try:
        chain = list(priors) + _file_priors(src, srt, log, time_offset_s)
        outs = _Outputs(mavlink, nmea, fixes_path, profile, ground_amsl_m, gps_satellites,
                        min_confidence)
    except BaseException:
        src.close()
        raise
    try:
        loc = Localizer(pack, conf, device=device)
        loc.set_start(prior)
        if outs.mav is not None and mavlink.priors:
            chain.append(prior_sources.autopilot_priors(
                outs.mav.telemetry, mavlink.mount, mavlink.camera_yaw_deg,
                position_sigma_m=mavlink.position_prior_m))
        chain.append(prior_sources.constant_priors(alt_agl_m=camera.alt_m))
        logger.info("live: %s -> %s", src.name, pack)
        fixes, records, times, slot, interrupted, error = _loop(loc, src, outs, chain, camera,
                                                               keep_all, max_frames)
    finally:
        outs.close()
        src.close()
    s = summary(records, slot.arrived, slot.dropped + src.skipped)
    write_tracks(fixes, geojson, kml, gpx, times)
    if stats_path is not None:
        write_stats(stats_path, records, s)
    from mapdb.query import warn_damaged

    warn_damaged(loc.pack)
    if error is not None:
        raise error
    return RunResult(fixes, records, s, interrupted, dict(loc.pack.damaged))
