"""Frames of a flight, whatever it was recorded as; image loading; the flight CSV.

One reader per input kind, each yielding the same `Frame` records (schemas/flight.schema.json
and the README map every format's fields to the Frame / CSV columns):

| kind | FLIGHT | module |
|---|---|---|
| photos | a folder of photos (EXIF + DJI XMP), or one photo | `exif` |
| csv | a flight CSV (or a folder holding `flight.csv`) | `csvlog` |
| video | a video + its DJI SRT telemetry (`--srt`, default: beside it) | `video`, `srt` |
| ulog | a PX4 ULog + `--images DIR` | `ulog` |
| dataflash | an ArduPilot DataFlash .bin + `--images DIR` | `dataflash` |

The kind is detected from the path (folder, suffix, then the file's first bytes);
`kind=` (`--flight-format`) overrides. `--hfov` / `--focal-px` / `--camera` fill or override the
intrinsics of every kind (`intrinsics`). Whole-flight problems raise `FlightError` (one line);
a bad frame gets `Frame.status` and `Frame.error` and never stops the run.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np

from mapdb.errors import FlightError
from mapdb.flight.csvlog import (
    ATTITUDE_COLUMNS,
    CAMERA_COLUMNS,
    CSV_RANGES,
    FLIGHT_COLUMNS,
    FLIGHT_CSV_NAME,
    GIMBAL_COLUMNS,
    PRIOR_COLUMNS,
    frame_name,
    frame_row,
    read_csv,
    split_frame_name,
    write_flight_csv,
)
from mapdb.flight.exif import (
    IMAGE_EXTS,
    camera_focal_px,
    camera_hfov,
    check_complete,
    parse_xmp,
    read_photo_metadata,
)
from mapdb.types import Frame

__all__ = ["ATTITUDE_COLUMNS", "CAMERA_COLUMNS", "CSV_RANGES", "FLIGHT_COLUMNS", "FLIGHT_CSV_NAME",
           "GIMBAL_COLUMNS", "IMAGE_EXTS", "KINDS", "PRIOR_COLUMNS", "camera_focal_px",
           "camera_hfov", "check_complete", "detect_kind", "export_flight", "frame_name",
           "frame_row", "load_image", "parse_xmp", "read_flight", "read_photo_metadata",
           "split_frame_name", "write_flight_csv"]

logger = logging.getLogger(__name__)

KINDS = ("photos", "csv", "video", "ulog", "dataflash")
_ULOG_MAGIC = b"ULog\x01\x12\x35"
_DATAFLASH_MAGIC = b"\xa3\x95\x80"  # first message: FMT


def detect_kind(path: Path) -> str:
    """The input kind of `path` (see KINDS); FlightError when it is none of them."""
    from mapdb.flight.video import VIDEO_EXTS

    path = Path(path)
    if path.is_dir():
        return "csv" if (path / FLIGHT_CSV_NAME).is_file() else "photos"
    if not path.exists():
        raise FlightError(f"{path}: no such file or folder; give a folder of photos, a flight "
                          "CSV, a video, a ULog or a DataFlash log")
    suffix = path.suffix.lower()
    by_suffix = {".csv": "csv", ".ulg": "ulog", ".bin": "dataflash"}
    if suffix in by_suffix:
        return by_suffix[suffix]
    if suffix in IMAGE_EXTS:
        return "photos"
    if suffix in VIDEO_EXTS:
        return "video"
    if suffix == ".srt":
        raise FlightError(f"{path}: an SRT is the telemetry of a video; give the video as FLIGHT "
                          "and the SRT with --srt")
    with open(path, "rb") as f:
        head = f.read(16)
    if head.startswith(_ULOG_MAGIC):
        return "ulog"
    if head.startswith(_DATAFLASH_MAGIC):
        return "dataflash"
    if head[4:8] == b"ftyp":
        return "video"
    raise FlightError(f"{path}: not a flight mapdb reads (photos, CSV, video, ULog, DataFlash); "
                      "name the kind with --flight-format if it is one of those")


def _needs_images(path: Path, images: Optional[Path], kind: str) -> Path:
    if images is None:
        raise FlightError(f"{path}: a {kind} log holds no pictures; give the flight's photos "
                          "with --images DIR")
    return Path(images)


def read_flight(path: Path, kind: Optional[str] = None, *, srt: Optional[Path] = None,
                images: Optional[Path] = None, fps: Union[None, float, str] = None,
                camera: Optional[Path] = None, hfov: Optional[float] = None,
                focal_px: Optional[float] = None,
                time_offset: Optional[float] = None) -> list[Frame]:
    """All frames of a flight, in order (module docstring for the kinds).

    srt: a video's telemetry (default: the .SRT beside it). images: the photos of a ULog or
    DataFlash flight. fps: video sampling rate (None = 2 Hz, 'all' = every frame).
    camera / hfov / focal_px: intrinsics that fill or override the flight's own.
    time_offset: seconds added to the photos' EXIF times to give UTC (default: estimated).
    """
    from mapdb.flight import exif, intrinsics

    path = Path(path)
    kind = kind or detect_kind(path)
    if kind not in KINDS:
        raise FlightError(f"--flight-format {kind!r}: use one of {', '.join(KINDS)}")
    for opt, value, kinds in (("--srt", srt, ("video",)), ("--fps", fps, ("video",)),
                              ("--images", images, ("ulog", "dataflash"))):
        if value is not None and kind not in kinds:
            raise FlightError(f"{path}: {opt} applies to {' / '.join(kinds)} flights, not {kind}")
    if kind == "photos":
        frames = exif.read_photos(path) if path.is_dir() else [exif.photo_frame(path, path.name)]
    elif kind == "csv":
        frames = read_csv(path / FLIGHT_CSV_NAME if path.is_dir() else path)
    elif kind == "video":
        from mapdb.flight.video import read_video

        frames = read_video(path, srt=srt, fps=fps)
    elif kind == "ulog":
        from mapdb.flight.ulog import read_ulog

        frames = read_ulog(path, _needs_images(path, images, kind), time_offset)
    else:
        from mapdb.flight.dataflash import read_dataflash

        frames = read_dataflash(path, _needs_images(path, images, kind), time_offset)
    frames = intrinsics.apply(frames, hfov=hfov, focal_px=focal_px, camera=camera)
    bad = sum(f.status is not None for f in frames)
    logger.info("%s: %d frames (%s), %d with errors", path, len(frames), kind, bad)
    return frames


def load_image(frame: Frame, max_side: Optional[int] = None) -> np.ndarray:
    """The frame's pixels as (H, W, 3) uint8 RGB (a photo with EXIF Orientation applied, or a
    video frame), downscaled so the longer side is at most `max_side`. Raises
    FrameError(UNREADABLE) for a missing, truncated or undecodable file."""
    if frame.video_time_s is not None:
        from mapdb.flight.video import load_frame

        return load_frame(frame, max_side)
    from mapdb.flight.exif import load_photo

    return load_photo(frame, max_side)


def export_flight(path: Path, out: Path, *, overwrite: bool = False,
                  **options: Any) -> list[Frame]:
    """`mapdb flight`: read any flight (read_flight options) and write it as a flight CSV whose
    image paths are relative to the CSV's folder; a frame's problem goes in a `problem` column."""
    import os

    from mapdb.outputs import check_not_inputs, check_outputs

    out = Path(out)
    inputs = [Path(path)] + [Path(options[k]) for k in ("srt", "images", "camera")
                             if options.get(k)]
    check_outputs({"-o": out}, inputs, overwrite=overwrite, error=FlightError, parents=["-o"])
    frames = read_flight(Path(path), **options)
    if not frames:
        raise FlightError(f"{path}: no frames to export")
    check_not_inputs({"-o": out}, [f.path for f in frames if f.path is not None], FlightError,
                     what="one of the flight's photos")
    rows = [frame_row(f, out.parent, problem=f.error if f.status is not None else None)
            for f in frames]
    tmp = out.with_name(f".{out.name}.tmp")  # whole or not at all: an interruption leaves none
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        write_flight_csv(rows, tmp)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return frames
