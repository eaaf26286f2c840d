"""Live sources: the newest-wins slot, a folder written to by another thread (files picked up
whole, in order, once), a video played at its real rate, what cannot be opened."""

from __future__ import annotations

import io
import os
import threading
import time

import cv2
import numpy as np
import pytest
from PIL import Image

from conftest import cli_run, one_error_line, texture
from mapdb.errors import InputError
from mapdb.link.sources import FolderSource, FrameSlot, VideoSource, feed, open_source


def jpeg_bytes(seed: int, size=(96, 64)) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(texture(size[1], size[0], seed)).save(buf, "JPEG", quality=90)
    return buf.getvalue()


def test_slot_keeps_the_newest_and_counts_the_rest():
    slot = FrameSlot()
    for i in range(5):
        slot.put(i)
    assert slot.get(timeout=0) == 4 and (slot.arrived, slot.dropped) == (5, 4)
    assert slot.get(timeout=0.01) is None  # empty, still open
    slot.put(5)
    slot.close()
    assert slot.get() == 5 and slot.get() is None  # drained after close
    keep = FrameSlot(keep_all=True)
    for i in range(3):
        keep.put(i)
    keep.close(InputError("--source x: gone"))
    assert [keep.get(), keep.get(), keep.get()] == [0, 1, 2] and keep.dropped == 0
    with pytest.raises(InputError, match="gone"):
        keep.get()


def _write_slowly(path, data: bytes, pieces: int = 4, pause: float = 0.15) -> None:
    """A camera writing a file in place in pieces, pausing longer than a poll between them."""
    step = len(data) // pieces + 1
    with open(path, "wb") as f:
        for i in range(0, len(data), step):
            f.write(data[i:i + step])
            f.flush()
            time.sleep(pause)


def test_folder_files_are_taken_whole_once_in_order(tmp_path):
    (tmp_path / "old_0001.jpg").write_bytes(jpeg_bytes(0))  # there before the run: skipped
    src = FolderSource(tmp_path, idle_stop_s=1.5)
    slot, stop = FrameSlot(keep_all=True), threading.Event()
    th = feed(src, slot, stop)
    data = {n: jpeg_bytes(i + 1) for i, n in enumerate(["img_2.jpg", "img_10.jpg", "img_9.jpg"])}

    def writer():
        _write_slowly(tmp_path / "img_2.jpg", data["img_2.jpg"])
        (tmp_path / ".img_10.jpg.part").write_bytes(data["img_10.jpg"])  # a hidden temp name...
        time.sleep(0.2)
        os.replace(tmp_path / ".img_10.jpg.part", tmp_path / "img_10.jpg")  # ...then renamed
        (tmp_path / "img_9.jpg").write_bytes(data["img_9.jpg"])
        (tmp_path / "notes.txt").write_text("not an image")

    w = threading.Thread(target=writer)
    w.start()
    got = []
    while (lf := slot.get(timeout=10)) is not None:
        got.append(lf)
    w.join()
    th.join(5)
    assert [g.frame.name for g in got] == ["img_2.jpg", "img_9.jpg", "img_10.jpg"]
    for g in got:
        assert g.image is None and g.frame.status is None  # decoded by the localizer, complete
        assert g.frame.path.read_bytes() == data[g.frame.name]
        assert g.capture_s == pytest.approx(os.stat(g.frame.path).st_mtime)
        assert (g.frame.width, g.frame.height) == (96, 64)
    assert [g.seq for g in got] == [0, 1, 2]


def test_folder_existing_files_and_a_file_that_never_completes(tmp_path, monkeypatch):
    import mapdb.link.sources as sources

    (tmp_path / "a_1.jpg").write_bytes(jpeg_bytes(0))
    (tmp_path / "a_2.jpg").write_bytes(jpeg_bytes(1)[:-500])  # truncated for good
    monkeypatch.setattr(sources, "GIVE_UP_S", 0.3)
    src = FolderSource(tmp_path, existing=True, idle_stop_s=1.0)
    names = [lf.frame.name for lf in src.frames(threading.Event())]
    assert names == ["a_1.jpg", "a_2.jpg"]  # the broken one is passed on (reported unreadable)


def write_video(path, frames, fps: float) -> None:
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    vw.release()


def test_video_plays_at_its_rate_and_skips_what_it_cannot_keep_up_with(tmp_path):
    frames = [texture(64, 96, i) for i in range(12)]
    video = tmp_path / "clip.mp4"
    write_video(video, frames, fps=10.0)
    src = VideoSource(video)
    assert src.fps == pytest.approx(10.0)
    it = src.frames(threading.Event())
    first = next(it)
    assert first.frame.name == "clip.mp4#t=0.000" and first.frame.video_time_s == 0.0
    assert first.image.shape == (64, 96, 3) and first.image.dtype == np.uint8
    assert np.abs(first.image.astype(int) - frames[0]).mean() < 12  # RGB, not BGR
    time.sleep(0.55)  # a consumer this slow misses the frames played meanwhile
    late = next(it)
    assert late.frame.video_time_s >= 0.4 and src.skipped >= 3
    rest = list(it)
    assert rest[-1].frame.video_time_s == pytest.approx(1.1)
    assert 1 + 1 + len(rest) + src.skipped == 12  # every frame either yielded or skipped
    src.close()


@pytest.mark.parametrize("kind", ["garbage", "missing"])
def test_what_cannot_be_opened_is_one_line(tmp_path, kind):
    if kind == "garbage":
        bad = tmp_path / "broken.mp4"
        bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + os.urandom(2000))
        want = "OpenCV"
    else:
        bad = tmp_path / "nothing_here"
        want = "no such folder, video, camera or stream"
    with pytest.raises(InputError, match=want):
        open_source(str(bad))
    r = cli_run("-q", "run", tmp_path / "area.h5", "--source", bad)
    assert want in one_error_line(r)
