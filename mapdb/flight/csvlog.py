"""Flight CSVs (`schemas/flight.schema.json`): read them into Frames, write them from rows.

Whole-file problems (unreadable, no `image` column, no rows) raise `FlightError`; a bad row never
stops the run: its `Frame.status` says what is wrong and `Frame.error` why:

- `Status.MISSING`: a row names an image (or video) file that does not exist,
- `Status.BAD_ROW`: a cell that should be a number does not parse or is out of range, or a video
  frame's time lies outside the video,
- `Status.UNREADABLE`: the image cannot be opened or is truncated.

An `image` cell `flight.MP4#t=12.345` names the frame of that video shown at 12.345 s (what
`mapdb flight` writes for a video flight).
"""

from __future__ import annotations

import csv
import logging
import math
from pathlib import Path
from typing import Any, Iterable, Optional

import numpy as np

from mapdb import camera
from mapdb.errors import FlightError, FrameError
from mapdb.flight.exif import MAX_TILT_DEG, check_complete, read_photo_metadata
from mapdb.types import Frame, Status

logger = logging.getLogger(__name__)

FLIGHT_COLUMNS = [
    "image", "timestamp", "alt_agl_m", "yaw_deg", "hfov_deg", "focal_px", "lat", "lon",
]
# Optional columns the query reads (schemas/flight.schema.json says what each means).
ATTITUDE_COLUMNS = ["roll_deg", "pitch_deg", "attitude_sigma_deg"]  # mapdb convention
GIMBAL_COLUMNS = ["gimbal_yaw_deg", "gimbal_pitch_deg", "gimbal_roll_deg"]  # DJI convention
CAMERA_COLUMNS = ["cx_px", "cy_px", "k1", "k2", "p1", "p2", "k3"]
PRIOR_COLUMNS = ["prior_lat", "prior_lon", "prior_sigma_m"]
FLIGHT_CSV_NAME = "flight.csv"  # a folder holding this file is read as that CSV (simulator output)

# Valid ranges of the numeric CSV columns: (low, high, low_inclusive, high_inclusive); the same
# ranges are written in schemas/flight.schema.json (a test keeps the two in step).
CSV_RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "alt_agl_m": (0.0, math.inf, False, False),
    "alt_amsl_m": (-500.0, 12000.0, True, True),
    "yaw_deg": (-math.inf, math.inf, False, False),
    "hfov_deg": (0.0, 180.0, False, False),
    "focal_px": (0.0, math.inf, False, False),
    "lat": (-90.0, 90.0, True, True),
    "lon": (-180.0, 180.0, True, True),
    "roll_deg": (-90.0, 90.0, False, False),
    "pitch_deg": (-90.0, 90.0, False, False),
    "attitude_sigma_deg": (0.0, 30.0, False, True),
    "gimbal_yaw_deg": (-math.inf, math.inf, False, False),
    "gimbal_pitch_deg": (-180.0, 180.0, True, True),
    "gimbal_roll_deg": (-180.0, 180.0, True, True),
    "cx_px": (-math.inf, math.inf, False, False),
    "cy_px": (-math.inf, math.inf, False, False),
    "k1": (-math.inf, math.inf, False, False),
    "k2": (-math.inf, math.inf, False, False),
    "p1": (-math.inf, math.inf, False, False),
    "p2": (-math.inf, math.inf, False, False),
    "k3": (-math.inf, math.inf, False, False),
    "prior_lat": (-90.0, 90.0, True, True),
    "prior_lon": (-180.0, 180.0, True, True),
    "prior_sigma_m": (0.0, math.inf, False, False),
}


VIDEO_TIME_SEP = "#t="  # `flight.MP4#t=12.345`: the frame of a video shown at 12.345 s


def frame_name(video_name: str, t: float) -> str:
    """The name of a video's frame at `t` seconds, as in fixes.csv and flight CSVs."""
    return f"{video_name}{VIDEO_TIME_SEP}{t:.3f}"


def split_frame_name(name: str) -> tuple[str, Optional[float]]:
    """('flight.MP4', 12.345) for 'flight.MP4#t=12.345'; (name, None) for anything else."""
    base, sep, t = name.rpartition(VIDEO_TIME_SEP)
    if not sep:
        return name, None
    try:
        v = float(t)
    except ValueError:
        return name, None
    return (base, v) if math.isfinite(v) else (name, None)


def _parse_cell(column: str, text: str) -> tuple[Optional[float], Optional[str]]:
    """(value, problem) of one numeric CSV cell; an empty cell is (None, None)."""
    text = text.strip()
    if not text:
        return None, None
    try:
        v = float(text)
    except ValueError:
        return None, f"{column}={text!r} is not a number"
    lo, hi, lo_inc, hi_inc = CSV_RANGES[column]
    ok = math.isfinite(v) and (v >= lo if lo_inc else v > lo) and (v <= hi if hi_inc else v < hi)
    if not ok:
        return None, f"{column}={text!r} is out of range"
    return v, None


def _csv_attitude(v: dict) -> tuple[Optional[float], Optional[float], Optional[float]]:
    """(yaw, roll, pitch), mapdb convention, from the row's yaw/roll/pitch columns, else from its
    DJI gimbal columns; None where unknown."""
    yaw = v["yaw_deg"] if v["yaw_deg"] is not None else v["gimbal_yaw_deg"]
    if v["roll_deg"] is not None or v["pitch_deg"] is not None or v["gimbal_pitch_deg"] is None:
        roll, pitch = v["roll_deg"], v["pitch_deg"]
        if (roll is None) != (pitch is None):  # one tilt logged: the other is level
            roll, pitch = roll or 0.0, pitch or 0.0
        return (None if yaw is None else yaw % 360.0), roll, pitch
    g = camera.from_aerospace(yaw or 0.0, v["gimbal_pitch_deg"], v["gimbal_roll_deg"] or 0.0)
    y, roll, pitch = camera.attitude(g)
    return (None if yaw is None else y), roll, pitch


def _bad_frame(status: Status, msg: str, **fields) -> Frame:
    logger.warning("%s: %s", status, msg)
    return Frame(**fields, status=status, error=msg)


def _csv_frame(csv_path: Path, line: int, row: dict) -> Frame:
    name = (row.get("image") or "").strip()
    where = f"{csv_path.name} line {line}"
    if not name:
        return _bad_frame(Status.BAD_ROW, f"{where}: empty image cell; give the image path",
                          name=f"<{where}>", path=csv_path)
    file_name, video_t = split_frame_name(name)
    path = csv_path.parent / file_name
    values: dict[str, Optional[float]] = {}
    problems = []
    for col in CSV_RANGES:
        values[col], problem = _parse_cell(col, row.get(col) or "")
        if problem:
            problems.append(problem)
    for a, b in (("lat", "lon"), ("prior_lat", "prior_lon"), ("cx_px", "cy_px")):
        if (values[a] is None) != (values[b] is None) and not problems:
            problems.append(f"{a} and {b} must be given together")
    yaw, roll, pitch = _csv_attitude(values)
    if roll is not None and camera.tilt_deg(roll, pitch) > MAX_TILT_DEG and not problems:
        problems.append(f"the attitude (roll {roll:g}, pitch {pitch:g}) looks "
                        f"{camera.tilt_deg(roll, pitch):.0f} deg from nadir, above "
                        f"{MAX_TILT_DEG:g}")
    dist = [values[k] for k in ("k1", "k2", "p1", "p2", "k3")]
    fields = dict(
        name=name, path=path, video_time_s=video_t,
        timestamp=(row.get("timestamp") or "").strip() or None,
        alt_agl_m=values["alt_agl_m"], alt_amsl_m=values["alt_amsl_m"], yaw_deg=yaw,
        roll_deg=roll, pitch_deg=pitch, attitude_sigma_deg=values["attitude_sigma_deg"],
        hfov_deg=values["hfov_deg"], focal_px=values["focal_px"],
        cx_px=values["cx_px"], cy_px=values["cy_px"],
        distortion=tuple(v or 0.0 for v in dist) if any(v is not None for v in dist) else None,
        prior_lat=values["prior_lat"], prior_lon=values["prior_lon"],
        prior_sigma_m=values["prior_sigma_m"], gt_lat=values["lat"], gt_lon=values["lon"],
    )
    if problems:
        return _bad_frame(Status.BAD_ROW, f"{where}: {'; '.join(problems)}; fix the cell or "
                          "leave it empty", **fields)
    if not path.is_file():
        return _bad_frame(Status.MISSING, f"{where}: {path} not found (image paths are relative "
                          "to the CSV's folder)", **fields)
    try:
        if video_t is not None:
            return _video_row(where, fields)
        meta = read_photo_metadata(path)
        check_complete(path)
    except FrameError as exc:
        return _bad_frame(exc.status, str(exc), **fields)
    return Frame(**fields, width=meta["width"], height=meta["height"])


def _video_row(where: str, fields: dict) -> Frame:
    """A row naming a video frame: the video must open and last past the frame's time."""
    from mapdb.flight import video

    info = video.probe(fields["path"])
    t = fields["video_time_s"]
    if not 0 <= t < info.duration_s + 0.5 / info.fps:
        return _bad_frame(Status.BAD_ROW, f"{where}: t={t:g} s is outside the video "
                          f"({info.duration_s:.3f} s long); fix the time after '#t='", **fields)
    return Frame(**fields, width=info.width, height=info.height)


def read_csv(csv_path: Path) -> list[Frame]:
    try:
        with open(csv_path, newline="", encoding="utf-8-sig") as f:
            reader = csv.DictReader(f)
            header = [c.strip() for c in (reader.fieldnames or [])]
            reader.fieldnames = header
            if "image" not in header:
                found = ", ".join(header) if header else "none"
                raise FlightError(f"{csv_path}: no 'image' column (found: {found}); the header "
                                  f"must name the columns, e.g. {','.join(FLIGHT_COLUMNS)}")
            rows = [(reader.line_num, r) for r in reader]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise FlightError(f"{csv_path}: unreadable flight CSV ({exc}); write it as UTF-8 "
                          "comma-separated text with a header row") from None
    if not rows:
        raise FlightError(f"{csv_path}: no rows after the header; add one row per image")
    return [_csv_frame(csv_path, line, row) for line, row in rows]


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, (float, np.floating)):
        value = float(value)  # repr of a numpy scalar is 'np.float64(...)'
        return "" if not math.isfinite(value) else repr(value)
    if isinstance(value, Path):
        return value.as_posix()
    return str(value)


def write_flight_csv(rows: Iterable[dict], path: Path) -> None:
    """Write a flight CSV: FLIGHT_COLUMNS first, then extra keys in first-seen order.

    None (or NaN) becomes an empty cell; floats keep their full precision.
    """
    rows = list(rows)
    path = Path(path)
    extras: list[str] = []
    for i, row in enumerate(rows):
        if not row.get("image"):
            raise FlightError(f"{path}: row {i} has no 'image'; every row needs the image path")
        extras += [k for k in row if k not in FLIGHT_COLUMNS and k not in extras]
    columns = FLIGHT_COLUMNS + extras
    try:
        with open(path, "w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f, lineterminator="\n")
            writer.writerow(columns)
            for row in rows:
                writer.writerow([_cell(row.get(c)) for c in columns])
    except OSError as exc:
        raise FlightError(f"{path}: cannot write the flight CSV ({exc}); check the folder") \
            from None


def frame_row(frame: Frame, relative_to: Optional[Path] = None, **extra: Any) -> dict:
    """A flight CSV row (dict of columns) for a Frame; `image` is the frame's file relative to
    `relative_to` (the CSV's folder; absolute when elsewhere), with `#t=` for a video frame."""
    import os

    path = Path(frame.path)
    if relative_to is not None:
        try:
            path = Path(os.path.relpath(path.resolve(), Path(relative_to).resolve()))
        except ValueError:  # another drive
            path = path.resolve()
    image = path.as_posix()
    if frame.video_time_s is not None:
        image = frame_name(image, frame.video_time_s)
    dist = frame.distortion or (None,) * 5
    row = dict(image=image, timestamp=frame.timestamp, alt_agl_m=frame.alt_agl_m,
               yaw_deg=frame.yaw_deg, hfov_deg=frame.hfov_deg, focal_px=frame.focal_px,
               lat=frame.gt_lat, lon=frame.gt_lon, roll_deg=frame.roll_deg,
               pitch_deg=frame.pitch_deg, attitude_sigma_deg=frame.attitude_sigma_deg,
               cx_px=frame.cx_px, cy_px=frame.cy_px,
               **dict(zip(("k1", "k2", "p1", "p2", "k3"), dist)),
               prior_lat=frame.prior_lat, prior_lon=frame.prior_lon,
               prior_sigma_m=frame.prior_sigma_m)
    row.update(extra)
    return row
