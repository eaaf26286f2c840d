"""ArduPilot DataFlash flights (`pymavlink` DFReader): the log's telemetry for a folder of photos.

What is read (the log's clock is `TimeUS`; DFReader puts messages on UTC from the GPS week and
time of week):
- shots: `CAM` (else `TRIG`) messages `TimeUS, Img, GPSTime, GPSWeek, Lat, Lng, Alt, RelAlt,
  R, P, Y`; photos pair with them in order when the counts agree, else by EXIF time. Without
  either, photos match by EXIF capture time against the GPS clock (`sync.frames_for_images`);
- ground truth: the shot's `Lat`/`Lng`, else `GPS` `Lat`/`Lng` (instance 0, Status >= 3);
- height above ground: a downward `RFND` range finder (Orient 25, Stat 4 = good, else any
  reading), else the shot's `RelAlt`, else `POS.RelHomeAlt` (height above home: flat ground);
- attitude: `MNT` (gimbal `Roll`, `Pitch`, earth-frame `YawE`, or vehicle yaw + `YawB`), else
  the shot's `R`, `P`, `Y`, else `ATT` `Roll`, `Pitch`, `Yaw`, the vehicle's, with the camera
  fixed looking straight down, image top forward (`camera.MOUNT_DOWN`).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import numpy as np

from mapdb.errors import FlightError
from mapdb.flight.sync import FlightLog, Track, body_to_camera, frames_for_images, merge_tracks
from mapdb.types import Frame

logger = logging.getLogger(__name__)

TYPES = ["GPS", "ATT", "RFND", "MNT", "CAM", "TRIG", "POS"]
RFND_DOWN, RFND_GOOD = 25, 4


def _messages(path: Path) -> tuple[dict[str, list[dict]], Optional[float]]:
    """{type: [fields]} of the types mapdb reads, and the log clock -> UTC offset (None when the
    log has no GPS time)."""
    from pymavlink import DFReader

    path = Path(path)
    if not path.is_file():
        raise FlightError(f"{path}: no such DataFlash log")
    try:
        log = DFReader.DFReader_binary(str(path), zero_time_base=False)
    except Exception as exc:  # DFReader raises plain Exceptions for bad formats
        raise FlightError(f"{path}: not a readable ArduPilot DataFlash log ({exc}); give the .bin "
                          "the autopilot wrote") from None
    out: dict[str, list[dict]] = {t: [] for t in TYPES}
    offset = None
    try:
        while True:
            m = log.recv_match(type=TYPES)
            if m is None:
                break
            d = m.to_dict()
            if "TimeUS" not in d:
                continue
            d["_t"] = d["TimeUS"] / 1e6
            out[m.get_type()].append(d)
            if offset is None and getattr(log.clock, "timebase", 0) > 0:
                offset = float(m._timestamp - d["_t"])
    except Exception as exc:  # a damaged record deep in the file
        logger.warning("%s: stopped reading at a damaged record (%s)", path, exc)
    finally:
        log.close()
    return out, offset


def _col(rows: list[dict], key: str) -> np.ndarray:
    return np.array([float(r.get(key, np.nan)) for r in rows], np.float64)


def _gps(msgs: dict, sources: dict) -> Optional[Track]:
    rows = [r for r in msgs["GPS"] if r.get("I", 0) == 0 and r.get("Status", 3) >= 3]
    if not rows:
        return None
    sources.update(lat="GPS.Lat", lon="GPS.Lng")
    return Track(_col(rows, "_t"), {"lat": _col(rows, "Lat"), "lon": _col(rows, "Lng")})


def _agl(msgs: dict, sources: dict) -> Optional[Track]:
    rows = [r for r in msgs["RFND"] if r.get("Orient", RFND_DOWN) == RFND_DOWN]
    good = [r for r in rows if r.get("Stat", RFND_GOOD) == RFND_GOOD] or rows
    if good:
        sources["agl_m"] = "RFND.Dist"
        return Track(_col(good, "_t"), {"agl_m": _col(good, "Dist")})
    if msgs["POS"] and not msgs["CAM"] and not msgs["TRIG"]:
        sources["agl_m"] = "POS.RelHomeAlt (height above home)"
        return Track(_col(msgs["POS"], "_t"), {"agl_m": _col(msgs["POS"], "RelHomeAlt")})
    return None


def _camera_track(t: np.ndarray, cam: np.ndarray) -> Track:
    return Track(t, {"yaw": cam[:, 0], "roll": cam[:, 1], "pitch": cam[:, 2]}, frozenset({"yaw"}))


def _attitude(msgs: dict, sources: dict) -> Optional[Track]:
    att = msgs["ATT"]
    mnt = [r for r in msgs["MNT"] if r.get("I", 0) == 0]
    if mnt:
        t = _col(mnt, "_t")
        if "YawE" in mnt[0]:
            yaw = _col(mnt, "YawE")
        else:  # body-frame gimbal yaw + the vehicle's
            yaw = _col(mnt, "YawB" if "YawB" in mnt[0] else "Yaw")
            if att:
                yaw = yaw + np.interp(t, _col(att, "_t"), np.degrees(np.unwrap(np.radians(
                    _col(att, "Yaw")))))
        sources["attitude"] = "MNT (gimbal)"
        return _camera_track(t, body_to_camera(yaw, _col(mnt, "Pitch"), _col(mnt, "Roll"),
                                               mount=None))
    if not att:
        return None
    sources["attitude"] = "ATT, camera fixed looking down (image top forward)"
    return _camera_track(_col(att, "_t"), body_to_camera(_col(att, "Yaw"), _col(att, "Pitch"),
                                                         _col(att, "Roll")))


def _events(msgs: dict, sources: dict) -> tuple[Optional[Track], str]:
    for name in ("CAM", "TRIG"):
        rows = msgs[name]
        if not rows:
            continue
        lat, lon = _col(rows, "Lat"), _col(rows, "Lng")
        bad = (lat == 0) & (lon == 0)
        cols = {"lat": np.where(bad, np.nan, lat), "lon": np.where(bad, np.nan, lon)}
        if not msgs["RFND"]:
            cols["agl_m"] = _col(rows, "RelAlt")
            sources["agl_m"] = f"{name}.RelAlt (height above home)"
        if not msgs["MNT"]:
            cam = body_to_camera(_col(rows, "Y"), _col(rows, "P"), _col(rows, "R"))
            cols.update(yaw=cam[:, 0], roll=cam[:, 1], pitch=cam[:, 2])
            sources["attitude"] = f"{name}.R/P/Y, camera fixed looking down (image top forward)"
        sources["events"] = name
        return Track(_col(rows, "_t"), cols, frozenset({"yaw"})), f"{name} messages"
    return None, "CAM or TRIG messages"


def read_log(path: Path) -> FlightLog:
    """The telemetry of a DataFlash log as a FlightLog (module docstring)."""
    msgs, utc = _messages(path)
    sources: dict = {}
    track = merge_tracks([_gps(msgs, sources), _agl(msgs, sources), _attitude(msgs, sources)])
    events, what = _events(msgs, sources)
    if len(track) == 0 and events is None:
        raise FlightError(f"{path}: no GPS, ATT, CAM or TRIG messages in this DataFlash log; "
                          "give the .bin of the flight")
    if len(track) == 0:
        track = merge_tracks([Track(events.t, {})])
    for key, src in sources.items():
        logger.info("%s: %s from %s", path, key, src)
    return FlightLog(Path(path), track, events, utc, sources, what)


def read_dataflash(path: Path, images: Path, time_offset: Optional[float] = None) -> list[Frame]:
    """Frames of the photos in `images`, with the DataFlash log's telemetry at their times."""
    return frames_for_images(read_log(path), images, time_offset)
