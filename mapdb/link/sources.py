"""Live frame sources for `mapdb run`: a folder being written to, a video file played at its
real rate, a camera or stream OpenCV opens; and the one-frame slot between a source and the
localizer.

Each source yields `LiveFrame`s (the `Frame` record, decoded pixels when the source decoded them,
and the wall-clock capture time) from its own thread. The slot keeps only the newest frame
(`FrameSlot`): when frames arrive faster than the localizer keeps up, the older ones are
dropped and counted, so a fix is always about the latest view.

Capture time (UNIX seconds, the clock latency is measured against): a folder file's
modification time (when its writer finished it), the time a video or camera frame was decoded
(for a video, at or just after its due time on the playback clock).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from mapdb.errors import FrameError, InputError
from mapdb.flight.csvlog import VIDEO_TIME_SEP
from mapdb.flight.exif import IMAGE_EXTS, check_complete, natural_key, photo_frame, read_photo_metadata
from mapdb.types import Frame

logger = logging.getLogger(__name__)

SETTLE_S = 0.2  # a file without an end marker (TIFF) unchanged this long is tried
GIVE_UP_S = 10.0  # a file that stays incomplete this long is passed on (reported unreadable)
POLL_S = 0.05
STREAM_FAILS = 50  # consecutive failed reads that end a camera / stream


@dataclass(frozen=True)
class LiveFrame:
    """One frame as it arrived."""

    frame: Frame
    image: Optional[np.ndarray]  # (H, W, 3) uint8 RGB, None: the localizer reads frame.path
    capture_s: float  # UNIX seconds (see the module docstring)
    seq: int  # arrival number, from 0


class FrameSlot:
    """Hands frames from a source thread to the localizer. Only the newest waits unless
    `keep_all` (a replay that must localize every frame); `dropped` counts the others."""

    def __init__(self, keep_all: bool = False) -> None:
        self.keep_all = keep_all
        self._items: deque = deque()
        self._cond = threading.Condition()
        self._closed = False
        self._error: Optional[BaseException] = None
        self.arrived = 0
        self.dropped = 0

    def put(self, item) -> None:
        with self._cond:
            self.arrived += 1
            if not self.keep_all and self._items:
                self.dropped += len(self._items)
                self._items.clear()
            self._items.append(item)
            self._cond.notify_all()

    def close(self, error: Optional[BaseException] = None) -> None:
        """No more frames; `error` is raised to the consumer once the slot is empty."""
        with self._cond:
            self._closed = True
            self._error = error
            self._cond.notify_all()

    def get(self, timeout: Optional[float] = None):
        """The next frame; None once closed and empty (or after `timeout` seconds). Waits in
        short steps so Ctrl-C reaches the main thread."""
        end = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while not self._items:
                if self._closed:
                    if self._error is not None:
                        err, self._error = self._error, None
                        raise err
                    return None
                left = 0.25 if end is None else min(0.25, end - time.monotonic())
                if left <= 0:
                    return None
                self._cond.wait(left)
            return self._items.popleft()


class Source:
    """A live source: `frames(stop)` yields LiveFrames until the source ends or `stop` is set;
    `skipped` counts frames the source itself let go (a video decoder behind real time)."""

    name = "source"
    skipped = 0

    def frames(self, stop: threading.Event) -> Iterator[LiveFrame]:  # pragma: no cover
        raise NotImplementedError

    def close(self) -> None:
        pass


# -- a folder being written to ---------------------------------------------------------------
def _folder_frame(path: Path) -> Frame:
    """A Frame from a photo's metadata; a photo without EXIF is a bare frame (the run's camera
    options and telemetry fill it) without the per-file warning a flight query gives."""
    try:
        meta = read_photo_metadata(path)
    except FrameError as exc:
        return Frame(name=path.name, path=path, status=exc.status, error=str(exc))
    if meta["has_exif"]:
        return photo_frame(path, path.name)
    return Frame(name=path.name, path=path, width=meta["width"], height=meta["height"])


def _end_marker(path: Path) -> Optional[bool]:
    """True / False: a JPEG or PNG whose end marker is / is not at the end of the file yet;
    None for formats without one. Steady size plus the marker = complete (a JPEG's embedded
    thumbnail also ends in FFD9, so the size must have stopped changing too)."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            f.seek(0, 2)
            f.seek(max(0, f.tell() - 64))
            tail = f.read().rstrip(b"\x00\r\n\t ")
    except OSError:
        return False
    if head[:2] == b"\xff\xd8":
        return tail.endswith(b"\xff\xd9")
    if head == b"\x89PNG\r\n\x1a\n":
        return b"IEND" in tail[-12:]
    return None


class FolderSource(Source):
    """New image files in `folder`, in natural name order, each once it is completely written
    (size and mtime steady over one poll and the JPEG / PNG end marker present; other formats
    steady for `settle_s` and decodable). Files already there at the
    start are skipped unless `existing`. Ends after `idle_stop_s` without a new file (None:
    runs until stopped)."""

    def __init__(self, folder: Path, existing: bool = False, idle_stop_s: Optional[float] = None,
                 settle_s: float = SETTLE_S) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError(f"--source {folder}: not a folder")
        self.name = str(self.folder)
        self.idle_stop_s, self.settle_s = idle_stop_s, settle_s
        self._seen: set[str] = set() if existing else set(self._images())
        if self._seen:
            logger.info("%s: %d images already there are skipped (--existing to localize them)",
                        folder, len(self._seen))

    def _images(self) -> list[str]:
        try:
            with os.scandir(self.folder) as it:
                return [e.name for e in it if e.is_file() and not e.name.startswith(".")
                        and os.path.splitext(e.name)[1].lower() in IMAGE_EXTS]
        except OSError as exc:
            raise InputError(f"--source {self.folder}: cannot list it ({exc})") from None

    def _ready(self, name: str, state: dict, now: float) -> bool:
        """Whether `name` is completely written; `state[name]` = ((size, mtime), first seen)."""
        path = self.folder / name
        try:
            st = os.stat(path)
        except OSError:  # renamed or removed meanwhile
            state.pop(name, None)
            return False
        key = (st.st_size, st.st_mtime_ns)
        old = state.get(name)
        if old is None or old[0] != key:  # new or still growing: look again next poll
            state[name] = (key, now if old is None else old[1])
            return False
        if st.st_size == 0:
            return False
        marker = _end_marker(path)
        if marker is None:  # no end marker (TIFF): steady for settle_s, then it must decode
            if time.time() - st.st_mtime < self.settle_s:
                return False
            try:
                check_complete(path)
                return True
            except FrameError:
                pass
        elif marker:
            return True
        return now - state[name][1] > GIVE_UP_S  # never completes: pass it on (unreadable)

    def frames(self, stop: threading.Event) -> Iterator[LiveFrame]:
        pending: dict[str, tuple] = {}
        seq, last_new = 0, time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            for name in self._images():
                if name not in self._seen and name not in pending:
                    pending[name] = ((-1, -1), now)
                    last_new = now
            ready = sorted((n for n in list(pending) if self._ready(n, pending, now)),
                           key=natural_key)
            for name in ready:
                del pending[name]
                self._seen.add(name)
                path = self.folder / name
                try:
                    capture = os.stat(path).st_mtime
                except OSError:
                    continue
                yield LiveFrame(_folder_frame(path), None, capture, seq)
                seq += 1
            if self.idle_stop_s is not None and not pending \
                    and time.monotonic() - last_new > self.idle_stop_s:
                logger.info("%s: no new image for %.1f s; stopping", self.folder, self.idle_stop_s)
                return
            stop.wait(POLL_S)


# -- video file at its real rate, camera / stream --------------------------------------------
def _capture(target, what: str):
    import cv2

    cap = cv2.VideoCapture(target)
    if not cap.isOpened():
        cap.release()
        why = "not a video, or its codec is missing" if Path(what).is_file() else \
            "no such camera or stream, or it does not answer"
        raise InputError(f"--source {what}: OpenCV cannot open it ({why}); check the path or "
                         "address")
    return cap


def _rgb(bgr: np.ndarray) -> np.ndarray:
    import cv2

    if bgr.ndim == 2:
        return cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class VideoSource(Source):
    """A video file played at its real rate: frame i is due i / fps seconds after the start;
    frames the decoder reaches more than one frame late are skipped (grabbed, not decoded)."""

    def __init__(self, path: Path) -> None:
        import cv2

        self.path = Path(path)
        self.name = str(self.path)
        self._cap = _capture(str(self.path), str(self.path))
        fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        ok, first = self._cap.read()
        if not ok or first is None:
            self._cap.release()
            raise InputError(f"--source {self.path}: OpenCV opens it but decodes no frame; "
                             "re-encode it (e.g. H.264 in MP4) or check the file is complete")
        if not 0 < fps < 1000:
            logger.warning("%s: frame rate unknown (%.3g); playing at 30 fps", self.path, fps)
            fps = 30.0
        self.fps = fps
        self._first = first
        self.skipped = 0

    def frames(self, stop: threading.Event) -> Iterator[LiveFrame]:
        start, i, seq, bgr = time.time(), 0, 0, self._first
        while not stop.is_set():
            if bgr is None:
                due = start + i / self.fps
                if stop.wait(max(0.0, due - time.time())):
                    return
                while time.time() > due + 1.0 / self.fps:  # behind: skip without decoding
                    if not self._cap.grab():
                        return
                    self.skipped += 1
                    i += 1
                    due = start + i / self.fps
                ok, bgr = self._cap.read()
                if not ok:
                    return
            t = i / self.fps
            rgb = _rgb(bgr)
            frame = Frame(name=f"{self.path.name}{VIDEO_TIME_SEP}{t:.3f}", path=self.path,
                          width=rgb.shape[1], height=rgb.shape[0], video_time_s=round(t, 3))
            yield LiveFrame(frame, rgb, time.time(), seq)
            seq, i, bgr = seq + 1, i + 1, None

    def close(self) -> None:
        self._cap.release()


class StreamSource(Source):
    """A camera (`/dev/video0`, `0`) or a stream (`rtsp://...`) read as fast as it delivers;
    ends after STREAM_FAILS failed reads in a row."""

    def __init__(self, target: str) -> None:
        import cv2

        self.name = target
        self._cap = _capture(int(target) if target.isdigit() else target, target)
        self._cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not a backlog

    def frames(self, stop: threading.Event) -> Iterator[LiveFrame]:
        seq, fails = 0, 0
        while not stop.is_set():
            ok, bgr = self._cap.read()
            now = time.time()
            if not ok or bgr is None:
                fails += 1
                if fails >= STREAM_FAILS:
                    logger.warning("%s: %d reads failed in a row; the stream has ended",
                                   self.name, fails)
                    return
                stop.wait(0.02)
                continue
            fails = 0
            rgb = _rgb(bgr)
            frame = Frame(name=f"{Path(self.name).name or 'camera'}-{seq:06d}", path=Path(self.name),
                          width=rgb.shape[1], height=rgb.shape[0])
            yield LiveFrame(frame, rgb, now, seq)
            seq += 1

    def close(self) -> None:
        self._cap.release()


def open_source(source: str, *, existing: bool = False,
                idle_stop_s: Optional[float] = None) -> Source:
    """The Source for `--source`: a folder, a video file, else a camera or stream."""
    p = Path(source)
    if p.is_dir():
        return FolderSource(p, existing=existing, idle_stop_s=idle_stop_s)
    if p.is_file():
        return VideoSource(p)
    if "://" not in source and not source.isdigit() and not p.exists():
        raise InputError(f"--source {source}: no such folder, video, camera or stream; give a "
                         "folder, a video file, /dev/videoN or a URL (rtsp://...)")
    return StreamSource(source)


def feed(source: Source, slot: FrameSlot, stop: threading.Event) -> threading.Thread:
    """Run `source` into `slot` on a daemon thread; the slot closes when the source ends (with
    the source's error, if it failed)."""

    def loop() -> None:
        error = None
        try:
            for lf in source.frames(stop):
                slot.put(lf)
        except Exception as exc:  # surfaces in the consumer as one line
            error = exc if isinstance(exc, InputError) else InputError(
                f"--source {source.name}: reading failed ({type(exc).__name__}: {exc})")
        finally:
            slot.close(error)

    th = threading.Thread(target=loop, name="mapdb-source", daemon=True)
    th.start()
    return th


def with_fields(frame: Frame, **fields) -> Frame:
    """`frame` with the given fields set (None values ignored)."""
    given = {k: v for k, v in fields.items() if v is not None}
    return replace(frame, **given) if given else frame


__all__ = ["FolderSource", "FrameSlot", "LiveFrame", "Source", "StreamSource", "VideoSource",
           "feed", "open_source", "with_fields"]
