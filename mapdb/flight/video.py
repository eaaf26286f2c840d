"""Video flights (OpenCV `VideoCapture`): frames sampled at a rate, paired with SRT telemetry.

A video frame is a `Frame` whose `path` is the video, `video_time_s` its time (frame index /
frame rate) and name `flight.MP4#t=12.345`. `load_frame` decodes it: a reader per video stays
open and decodes forward (`grab`) to the next wanted frame, seeking only backwards or far ahead,
since seeking per frame makes every read decode from the previous key frame.

Sampling rate: `fps=None` takes DEFAULT_FPS (2 Hz, what the query sustains on a 2-core CPU:
2.2 frames/s measured on the demo flight), `fps='all'` every frame, a number that rate (at most
the video's own).

With an SRT (given, or beside the video with the same stem) each frame gets the telemetry
interpolated at its time: lat/lon as ground truth, relative height (H / BAROMETER / rel_alt) as
height above ground, gimbal attitude (G.PRY / gb_*) as the camera attitude (flight yaw when no
gimbal angle is logged), focal_len (35 mm-equivalent) as the focal length. Without an SRT the
frames have no priors.
"""

from __future__ import annotations

import functools
import logging
import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

import numpy as np

from mapdb import camera
from mapdb.errors import FlightError, FrameError
from mapdb.flight.csvlog import frame_name
from mapdb.flight.exif import FULL_FRAME_DIAGONAL_MM, MAX_TILT_DEG
from mapdb.flight.sync import check_overlap, iso_naive
from mapdb.types import Frame, Status

logger = logging.getLogger(__name__)

VIDEO_EXTS = {".mp4", ".mov", ".avi", ".mkv", ".m4v", ".mts", ".ts"}
DEFAULT_FPS = 2.0  # frames per second sampled by default: what the query sustains on 2 CPU cores
SEEK_AHEAD_FRAMES = 90  # decode forward rather than seek for gaps up to this many frames
_OPEN_READERS = 2  # videos kept open at once


@dataclass(frozen=True)
class VideoInfo:
    path: Path
    fps: float
    frames: int
    width: int
    height: int

    @property
    def duration_s(self) -> float:
        return self.frames / self.fps


def _open(path: Path):
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise FlightError(f"{path}: cannot open as a video (OpenCV/FFmpeg could not decode it); "
                          "check the file is a complete video, or convert it to MP4")
    return cap


@functools.lru_cache(maxsize=16)
def _probe(path: str, mtime: float) -> VideoInfo:
    import cv2

    cap = _open(Path(path))
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        ok = cap.grab()
    finally:
        cap.release()
    if not ok or not (fps > 0 and math.isfinite(fps)) or n <= 0 or w <= 0 or h <= 0:
        raise FlightError(f"{path}: the video has no decodable frames (fps {fps:g}, {n} frames, "
                          f"{w}x{h}); check the file is complete")
    return VideoInfo(Path(path), fps, n, w, h)


def probe(path: Path) -> VideoInfo:
    """Frame rate, frame count and size of a video; FlightError when it cannot be opened."""
    path = Path(path)
    if not path.is_file():
        raise FlightError(f"{path}: no such video file")
    return _probe(str(path.resolve()), path.stat().st_mtime)


# ------------------------------------------------------------------------------ decoding
class _Reader:
    """One open VideoCapture that knows the index of the next frame it will decode."""

    def __init__(self, path: Path):
        self.info = probe(path)
        self.cap = _open(path)
        self.next = 0

    def read(self, index: int) -> Optional[np.ndarray]:
        import cv2

        if not (self.next <= index < self.next + SEEK_AHEAD_FRAMES):
            self.cap.set(cv2.CAP_PROP_POS_FRAMES, index)
            self.next = index
        while self.next < index:
            if not self.cap.grab():
                return None
            self.next += 1
        ok, bgr = self.cap.read()
        self.next += 1
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if ok else None

    def close(self) -> None:
        self.cap.release()


_readers: "OrderedDict[str, _Reader]" = OrderedDict()


def _reader(path: Path) -> _Reader:
    key = str(Path(path).resolve())
    r = _readers.pop(key, None)
    if r is None:
        r = _Reader(Path(path))
    _readers[key] = r
    while len(_readers) > _OPEN_READERS:
        _readers.popitem(last=False)[1].close()
    return r


def close_readers() -> None:
    """Release every open video (the readers reopen on demand)."""
    while _readers:
        _readers.popitem()[1].close()


def load_frame(frame: Frame, max_side: Optional[int] = None) -> np.ndarray:
    """The video frame's pixels, (H, W, 3) uint8 RGB, downscaled so the longer side is at most
    `max_side`. Raises FrameError(UNREADABLE) when it does not decode."""
    import cv2

    try:
        r = _reader(frame.path)
    except FlightError as exc:
        raise FrameError(Status.UNREADABLE, str(exc)) from None
    index = int(round(frame.video_time_s * r.info.fps))
    rgb = r.read(index) if 0 <= index < r.info.frames else None
    if rgb is None:
        raise FrameError(Status.UNREADABLE, f"{frame.path}: frame {index} (t={frame.video_time_s:g}"
                         f" s) does not decode; the video may be truncated")
    h, w = rgb.shape[:2]
    if max_side is not None and max(h, w) > max_side:
        s = max_side / max(h, w)
        rgb = cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))),
                         interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(rgb)


# ------------------------------------------------------------------------------ frames
def sample_indices(info: VideoInfo, fps: Union[None, float, str]) -> np.ndarray:
    """Frame indices sampled at `fps` (None = DEFAULT_FPS, 'all' = every frame)."""
    if fps == "all":
        return np.arange(info.frames)
    rate = DEFAULT_FPS if fps is None else float(fps)
    if not rate > 0:
        raise FlightError(f"--fps {fps}: give a positive rate or 'all'")
    step = max(1.0, info.fps / rate)
    return np.unique(np.round(np.arange(0, info.frames, step)).astype(int))


def find_srt(video: Path) -> Optional[Path]:
    """The SRT DJI writes beside a video: same stem, .SRT or .srt."""
    for ext in (".SRT", ".srt"):
        p = video.with_suffix(ext)
        if p.is_file():
            return p
    return None


def _attitude(v: dict) -> tuple[Optional[float], Optional[float], Optional[float]]:
    """(yaw, roll, pitch), mapdb convention, from interpolated SRT gimbal (else flight) angles."""
    if np.isfinite(v["gimbal_pitch"]):
        yaw = v["gimbal_yaw"] if np.isfinite(v["gimbal_yaw"]) else v["flight_yaw"]
        if np.isfinite(yaw):
            y, roll, pitch = camera.from_dji(yaw, v["gimbal_pitch"],
                                             v["gimbal_roll"] if np.isfinite(v["gimbal_roll"])
                                             else 0.0)
            if camera.tilt_deg(roll, pitch) > MAX_TILT_DEG:
                return y, None, None
            return y, roll, pitch
    yaw = v["gimbal_yaw"] if np.isfinite(v["gimbal_yaw"]) else v["flight_yaw"]
    return (float(yaw) % 360.0 if np.isfinite(yaw) else None), None, None


def _fin(x: float) -> Optional[float]:
    return float(x) if np.isfinite(x) else None


def _telemetry(srt, t: float, info: VideoInfo) -> dict:
    v = {c: float(srt.track.at(t, c)[0]) for c in srt.track.columns}
    yaw, roll, pitch = _attitude(v)
    f35 = v.get("focal_35mm", math.nan)
    focal = f35 * math.hypot(info.width, info.height) / FULL_FRAME_DIAGONAL_MM \
        if np.isfinite(f35) and f35 > 0 else None
    agl = v["rel_alt_m"] if np.isfinite(v["rel_alt_m"]) and v["rel_alt_m"] > 0 else None
    return dict(gt_lat=_fin(v["lat"]), gt_lon=_fin(v["lon"]), alt_agl_m=agl, yaw_deg=yaw,
                roll_deg=roll, pitch_deg=pitch, focal_px=focal,
                timestamp=iso_naive(v["unix_s"]) if np.isfinite(v["unix_s"]) else None)


def read_video(path: Path, srt: Optional[Path] = None, fps: Union[None, float, str] = None,
               name: Optional[str] = None) -> list[Frame]:
    """Frames of a video sampled at `fps`, with the SRT's telemetry when there is one."""
    from mapdb.flight.srt import read_srt

    path = Path(path)
    info = probe(path)
    srt = Path(srt) if srt is not None else find_srt(path)
    track = read_srt(srt) if srt is not None else None
    if track is not None:
        check_overlap(srt.name, track.track.span, path.name, (0.0, info.duration_s))
    else:
        logger.warning("%s: no SRT beside it (give --srt); frames have no altitude, attitude or "
                       "ground truth", path)
    name = name or path.name
    frames, uncovered = [], 0
    for i in sample_indices(info, fps):
        t = float(i / info.fps)
        fields = _telemetry(track, t, info) if track is not None else {}
        uncovered += bool(track is not None and fields["gt_lat"] is None
                          and fields["alt_agl_m"] is None and fields["yaw_deg"] is None)
        frames.append(Frame(name=frame_name(name, t), path=path, video_time_s=round(t, 3),
                            width=info.width, height=info.height, **fields))
    if uncovered:
        logger.warning("%s: %d of %d frames lie outside the SRT's samples (%.2f .. %.2f s): no "
                       "telemetry for them", path, uncovered, len(frames), *track.track.span)
    logger.info("%s: %d frames of %d (%.3f fps, %.1f s, %dx%d)", path, len(frames), info.frames,
                info.fps, info.duration_s, info.width, info.height)
    return frames
