"""Flight inputs beyond photos and CSVs: DJI SRT, video, PX4 ULog, ArduPilot DataFlash, camera
files, the `mapdb flight` export, and the bad inputs of each."""

from __future__ import annotations

import json
import math
import re
import struct
from datetime import datetime, timedelta, timezone
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from conftest import cli_run, one_error_line
from mapdb.errors import FlightError
from mapdb.flight import load_image, read_flight
from mapdb.flight.srt import parse_srt_text, read_srt
from mapdb.types import Status

SRT_DIR = "flightlogs/srt"
ULOG_DIR = "flightlogs/ulog"


# --------------------------------------------------------------------------- SRT, real files
def _expected_blocks(text: str) -> int:
    """Blocks with telemetry, counted independently of the parser: timecode lines, or date
    lines in files without timecodes."""
    tc = len(re.findall(r"^\d\d:\d\d:\d\d,\d{3} --> ", text, re.M))
    return tc or len(re.findall(r"^\d{4}\.\d\d\.\d\d \d\d:\d\d:\d\d", text, re.M))


# file -> (first lat, first lon, a field the file has, its first value)
SRT_FIRST = {
    "air2s.srt": (41.424724, 2.234156, "abs_alt_m", 117.0),
    "matrice_300.srt": (36.6146, -6.1120, "rel_alt_m", 0.3),
    "mavic_2_style.SRT": (-20.2533, 149.0251, None, None),
    "mavic_air2.srt": (41.420684, 2.162162, "focal_35mm", 24.0),
    "mavic_mini.SRT": (48.0771, -121.7458, "rel_alt_m", 200.70),
    "mavic_pro.SRT": (-20.2533, 149.0251, "rel_alt_m", 1.9),
    "mavic_pro_buggy.SRT": (42.4668, -1.2218, "rel_alt_m", 0.0),
    "old_format.SRT": (-20.2533, 149.0251, "rel_alt_m", 1.9),
    "p4_rtk.SRT": (-34.237922, -58.851745, "gimbal_pitch", -24.4),
    "p4p_sample.SRT": (47.4692, 8.2090, "rel_alt_m", 45.60),
    "mix_p4rtk_mavic2pro.srt": (-34.650200, -59.409424, "flight_yaw", -75.0),
    "broken_incomplete.SRT": (-34.7383, -58.4563, "rel_alt_m", 20.1),
    "broken_incomplete2.SRT": (-34.869950, -57.823395, "focal_35mm", 28.0),
}


def _srt_files(shared: Path) -> list[Path]:
    return sorted(p for p in (shared / SRT_DIR).iterdir() if p.suffix.lower() == ".srt")


def test_every_shared_srt_parses_with_its_fields(shared_data, caplog):
    files = _srt_files(shared_data)
    assert len(files) == 16  # 14 models + 2 empty
    report = []
    for path in files:
        text = path.read_text(encoding="utf-8-sig", errors="replace")
        if path.name.startswith("broken_empty"):
            with pytest.raises(FlightError, match="no telemetry samples"):
                read_srt(path)
            report.append(f"{path.name}: no samples (error)")
            continue
        srt = read_srt(path)
        report.append(srt.summary())
        assert srt.samples == _expected_blocks(text), path.name
        if path.name == "mavic_air.SRT":  # no GPS in this model's SRT at all
            assert srt.fields() == ["unix_s"]
            continue
        lat0, lon0, key, value = SRT_FIRST[path.name]
        lat = srt.track.columns["lat"]
        i = int(np.flatnonzero(np.isfinite(lat))[0])
        assert (lat[i], srt.track.columns["lon"][i]) == pytest.approx((lat0, lon0), abs=1e-9)
        if key is not None:
            col = srt.track.columns[key]
            assert col[np.isfinite(col)][0] == pytest.approx(value), (path.name, key)
    print("\n".join(report))


def test_broken_srt_lines_are_reported_with_their_numbers(shared_data):
    srt = read_srt(shared_data / SRT_DIR / "broken_incomplete2.SRT")
    lines = (shared_data / SRT_DIR / "broken_incomplete2.SRT").read_text(
        encoding="utf-8-sig").splitlines()
    cut = [n for n, _, why in srt.unread if why.startswith("truncated")]
    assert cut == [17, 35]  # the two lines cut mid-bracket
    assert lines[16].endswith("[latit") and lines[34].endswith("[lo")
    assert any("last block truncated" in why for _, _, why in srt.unread)
    whole = read_srt(shared_data / SRT_DIR / "mavic_pro.SRT")
    assert whole.unread == [] and whole.no_fix() == 0
    buggy = read_srt(shared_data / SRT_DIR / "mavic_pro_buggy.SRT")
    assert buggy.no_fix() == 16  # GPS(N/A,N/A,..) samples: no position, not a parse failure


def test_srt_gps_order_by_dialect(shared_data):
    assert read_srt(shared_data / SRT_DIR / "matrice_300.srt").gps_order == "lat,lon"
    assert read_srt(shared_data / SRT_DIR / "mavic_pro.SRT").gps_order == "lon,lat"
    assert read_srt(shared_data / SRT_DIR / "mavic_2_style.SRT").time_source == "date"


# --------------------------------------------------------------------------- SRT writers
def p4rtk_srt(samples: list[dict]) -> str:
    """Phantom 4 RTK style SRT (GPS (lon, lat, sats), H, F.PRY, G.PRY), one block per sample."""
    out = []
    for i, s in enumerate(samples, 1):
        t0, t1 = s["t"], s["t1"]
        tc = "{:02d}:{:02d}:{:02d},{:03d}"
        fmt = lambda t: tc.format(int(t // 3600), int(t // 60 % 60), int(t % 60),  # noqa: E731
                                  int(round(t * 1000)) % 1000)
        out.append(f"{i}\n{fmt(t0)} --> {fmt(t1)}\nF/5.6, SS 400, ISO 100, EV 0, GPS "
                   f"({s['lon']:.7f}, {s['lat']:.7f}, 15), HOME ({s['lon']:.6f}, {s['lat']:.6f}, "
                   f"7.60m), D 10.00m, H {s['h']:.2f}m, H.S 0.00m/s, V.S 0.00m/s, F.PRY (0.0°, "
                   f"0.0°, {s['yaw']:.1f}°), G.PRY ({s['gpitch']:.1f}°, 0.0°, {s['yaw']:.1f}°)\n")
    return "\n".join(out)


def test_mavic3_style_brackets_with_gimbal_and_rel_alt(tmp_path):
    text = ("1\n00:00:00,000 --> 00:00:00,033\n<font size=\"28\">FrameCnt: 1, DiffTime: 33ms\n"
            "2023-04-01 10:00:00.123\n[iso: 100] [shutter: 1/500.0] [fnum: 2.8] [ev: 0] "
            "[focal_len: 24.00] [latitude: 30.289440] [longitude: -97.737511] [rel_alt: 95.400 "
            "abs_alt: 260.100] [gb_yaw: -120.5 gb_pitch: -90.0 gb_roll: 0.0] </font>\n")
    srt = parse_srt_text(text, tmp_path / "m3.SRT")
    c = {k: float(v[0]) for k, v in srt.track.columns.items()}
    assert (c["lat"], c["lon"], c["rel_alt_m"], c["abs_alt_m"]) == (30.28944, -97.737511, 95.4,
                                                                   260.1)
    assert (c["gimbal_yaw"], c["gimbal_pitch"], c["focal_35mm"]) == (-120.5, -90.0, 24.0)
    assert c["unix_s"] == pytest.approx(datetime(2023, 4, 1, 10, 0, 0, 123000,
                                                 tzinfo=timezone.utc).timestamp())
    assert srt.unread == []


# --------------------------------------------------------------------------- video + SRT
VIDEO_FPS = 5.0


def make_video_flight(tif: Path, out: Path, size=(160, 120), alt=60.0, n=8):
    """Frames rendered by mapdb.simulate over `tif`, written as an MP4 (OpenCV) with a P4 RTK
    style SRT: (video path, simulated CSV rows as dicts, the source RGB frames)."""
    import csv

    from mapdb.simulate import simulate

    csv_path = simulate(tif, out / "sim", pattern="straight", n_frames=n, alt_m=alt,
                        hfov_deg=60, size=size, seed=3, tilt_deg=0, appearance={},
                        jpeg_quality=95)
    rows = list(csv.DictReader(open(csv_path)))
    frames = [np.asarray(Image.open(csv_path.parent / r["image"]).convert("RGB")) for r in rows]
    video = out / "DJI_0001.MP4"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), VIDEO_FPS, size)
    for f in frames:
        w.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    w.release()
    samples = [dict(t=i / VIDEO_FPS, t1=(i + 1) / VIDEO_FPS, lat=float(r["lat"]),
                    lon=float(r["lon"]), h=float(r["alt_agl_m"]), yaw=float(r["yaw_deg"]),
                    gpitch=-90.0) for i, r in enumerate(rows)]
    (out / "DJI_0001.SRT").write_text(p4rtk_srt(samples), encoding="utf-8")
    return video, rows, frames


@pytest.fixture
def video_flight(make_geotiff, tmp_path):
    return make_video_flight(make_geotiff(size=(768, 768), res=0.5), tmp_path)


def test_video_with_srt_end_to_end(video_flight):
    video, rows, src = video_flight
    frames = read_flight(video, fps="all", hfov=60)
    assert [f.name for f in frames] == [f"DJI_0001.MP4#t={i / VIDEO_FPS:.3f}"
                                        for i in range(len(rows))]
    for f, r in zip(frames, rows):
        assert f.video_time_s == pytest.approx(float(f.name.split("=")[1]))
        assert (f.gt_lat, f.gt_lon) == pytest.approx((float(r["lat"]), float(r["lon"])), abs=2e-7)
        assert f.alt_agl_m == pytest.approx(float(r["alt_agl_m"]), abs=0.01)
        assert abs((f.yaw_deg - float(r["yaw_deg"]) + 180) % 360 - 180) < 0.06
        assert abs(f.roll_deg) < 1e-6 and abs(f.pitch_deg) < 1e-6  # G.PRY pitch -90 = nadir
        assert (f.width, f.height, f.hfov_deg) == (160, 120, 60)
    # pixels: each decoded frame is closest to its own source frame, within codec tolerance
    order = [3, 4, 5, 0, 7, 1]  # forwards, then a seek back, then a jump
    for i in order:
        img = load_image(frames[i]).astype(float)
        errs = [np.abs(img - s.astype(float)).mean() for s in src]
        assert int(np.argmin(errs)) == i and errs[i] < 12.0, (i, errs)
    small = load_image(frames[2], max_side=80)
    assert small.shape == (60, 80, 3)


def test_video_sampling_rate_and_no_srt(video_flight, caplog):
    video, rows, _ = video_flight
    assert len(read_flight(video)) == math.ceil(len(rows) / (VIDEO_FPS / 2.0))  # default 2 Hz
    video.with_suffix(".SRT").rename(video.with_suffix(".txt"))
    frames = read_flight(video, fps=5)
    assert len(frames) == len(rows)
    assert all(f.gt_lat is None and f.alt_agl_m is None and f.status is None for f in frames)
    assert "no SRT" in caplog.text


def test_srt_of_another_video_and_unopenable_video(video_flight, tmp_path):
    video, rows, _ = video_flight
    other = tmp_path / "other.SRT"
    samples = [dict(t=600 + i, t1=601 + i, lat=1.0, lon=2.0, h=50, yaw=0, gpitch=-90)
               for i in range(5)]
    other.write_text(p4rtk_srt(samples))
    with pytest.raises(FlightError, match="do not overlap"):
        read_flight(video, srt=other)
    bad = tmp_path / "broken.MP4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(200))
    with pytest.raises(FlightError, match="cannot open as a video|no decodable frames"):
        read_flight(bad)


def test_video_frames_through_the_csv_export(video_flight, tmp_path):
    video, rows, src = video_flight
    out = tmp_path / "export" / "flight.csv"
    r = cli_run("-qq", "flight", video, "-o", out, "--fps", "all", "--hfov", "60")
    assert r.exit_code == 0, r.output
    again = read_flight(out)
    first = read_flight(video, fps="all", hfov=60)
    assert [f.name.split("#")[1] for f in again] == [f.name.split("#")[1] for f in first]
    for a, b in zip(again, first):
        assert (a.gt_lat, a.alt_agl_m, a.yaw_deg, a.hfov_deg, a.video_time_s) == pytest.approx(
            (b.gt_lat, b.alt_agl_m, b.yaw_deg, b.hfov_deg, b.video_time_s))
    assert np.array_equal(load_image(again[4]), load_image(first[4]))
    r = cli_run("-qq", "flight", video, "-o", out)
    assert "exists" in one_error_line(r)


# --------------------------------------------------------------------------- camera files
def test_camera_file_layouts_fill_intrinsics(tmp_path):
    Image.fromarray(np.zeros((60, 80, 3), np.uint8)).save(tmp_path / "a.png")
    k = [[100.0, 0, 40.0], [0, 100.0, 30.0], [0, 0, 1]]
    layouts = {
        "plain.json": {"K": k, "dist": [0.1, -0.01, 0, 0, 0.001], "width": 160, "height": 120},
        "opencv.json": {"camera_matrix": {"rows": 3, "cols": 3, "data": sum(k, [])},
                        "distortion_coefficients": {"rows": 1, "cols": 5,
                                                    "data": [0.1, -0.01, 0, 0, 0.001]},
                        "image_width": 160, "image_height": 120},
        "flat.json": {"fx": 100.0, "fy": 100.0, "cx": 40.0, "cy": 30.0, "k1": 0.1, "k2": -0.01,
                      "k3": 0.001, "image_size": [160, 120]},
    }
    fs = cv2.FileStorage(str(tmp_path / "cv.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", np.array(k))
    fs.write("distortion_coefficients", np.array([[0.1, -0.01, 0, 0, 0.001]]))
    fs.write("image_width", 160)
    fs.write("image_height", 120)
    fs.release()
    for name, data in layouts.items():
        (tmp_path / name).write_text(json.dumps(data))
    for name in list(layouts) + ["cv.yml"]:
        (f,) = read_flight(tmp_path / "a.png", camera=tmp_path / name)
        # calibrated at 160x120, the photo is 80x60: everything halves (pixel-centre convention)
        assert (f.focal_px, f.cx_px, f.cy_px) == pytest.approx((50.0, 19.75, 14.75)), name
        assert f.distortion == pytest.approx((0.1, -0.01, 0, 0, 0.001)), name
    (f,) = read_flight(tmp_path / "a.png", camera=tmp_path / "plain.json", hfov=90)
    assert (f.hfov_deg, f.focal_px, f.focal()) == (90.0, None, pytest.approx(40.0))
    (tmp_path / "bad.json").write_text(json.dumps({"K": k}))
    with pytest.raises(FlightError, match="no image size"):
        read_flight(tmp_path / "a.png", camera=tmp_path / "bad.json")
    (tmp_path / "wide.json").write_text(json.dumps({"K": k, "width": 200, "height": 100}))
    with pytest.raises(FlightError, match="another aspect ratio"):
        read_flight(tmp_path / "a.png", camera=tmp_path / "wide.json")


# --------------------------------------------------------------------------- photos for logs
def exif_photo(path: Path, when: datetime | None, lat: float | None = None,
               lon: float | None = None, size=(64, 48), seed=0) -> Path:
    """A JPEG with EXIF DateTimeOriginal + SubSecTimeOriginal (camera clock, no zone) and,
    optionally, GPS tags."""
    exif = Image.Exif()
    ifd = exif.get_ifd(0x8769)
    if when is not None:
        ifd[0x9003] = when.strftime("%Y:%m:%d %H:%M:%S")
        ifd[0x9291] = f"{when.microsecond // 1000:03d}"
    if lat is not None:
        gps = exif.get_ifd(0x8825)

        def dms(v):
            v = abs(v)
            d, m = int(v), int((v - int(v)) * 60)
            return (float(d), float(m), round((v - d - m / 60) * 3600, 6))
        gps[1], gps[2] = ("N" if lat >= 0 else "S"), dms(lat)
        gps[3], gps[4] = ("E" if lon >= 0 else "W"), dms(lon)
    rgb = np.random.default_rng(seed).integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
    Image.fromarray(rgb).save(path, exif=exif, quality=90)
    return path


def utc(unix_s: float) -> datetime:
    return datetime.fromtimestamp(unix_s, timezone.utc).replace(tzinfo=None)


# --------------------------------------------------------------------------- PX4 ULog
def test_real_ulogs_parse(shared_data):
    from mapdb.flight.ulog import read_log

    small = read_log(shared_data / ULOG_DIR / "sample_log_small.ulg")
    lat = small.track.columns["lat"]
    assert np.nanmedian(lat) == pytest.approx(63.41706, abs=1e-4)  # Trondheim
    assert utc(small.utc_offset_s + small.track.span[0]).date().isoformat() == "2021-04-21"
    assert small.events is None and small.sources["agl_m"].startswith("-vehicle_local_position.z")
    assert np.nanmax(small.track.columns["agl_m"]) == pytest.approx(1.18, abs=0.01)
    yaw = small.track.at([21.0, 26.0], "yaw")
    assert yaw[0] > yaw[1] > 0  # the vehicle turns from ~13 to ~2 degrees
    sitl = read_log(shared_data / ULOG_DIR / "sample_logging_tagged_and_default_params.ulg")
    assert np.nanmedian(sitl.track.columns["lat"]) == pytest.approx(47.39774, abs=1e-4)
    assert sitl.track.at([10.0], "lat")[0] == pytest.approx(47.39774, abs=1e-4)  # 3D fix
    assert math.isnan(sitl.track.at([3.0], "lat")[0])  # before the 3D fix: no ground truth


def test_ulog_photos_matched_by_exif_time(shared_data, tmp_path, caplog):
    from mapdb.flight.ulog import read_log

    log = shared_data / ULOG_DIR / "sample_log_small.ulg"
    fl = read_log(log)
    t0 = fl.track.span[0] + fl.utc_offset_s
    photos = tmp_path / "photos"
    photos.mkdir()
    for i, dt in enumerate([1.0, 2.5, 4.0, 60.0]):  # the last one after the log ends
        exif_photo(photos / f"IMG_{i}.jpg", utc(t0 + dt))
    frames = read_flight(log, images=photos)
    assert [f.status for f in frames] == [None, None, None, Status.BAD_ROW]
    assert "outside the log" in frames[3].error
    for f, dt in zip(frames[:3], [1.0, 2.5, 4.0]):
        t = fl.track.span[0] + dt
        assert f.gt_lat == pytest.approx(float(fl.track.at(t, "lat")[0]), abs=1e-7)
        assert f.yaw_deg == pytest.approx(float(fl.track.at(t, "yaw")[0]), abs=0.01)  # 1 ms
        assert datetime.fromisoformat(f.timestamp).timestamp() == pytest.approx(t0 + dt, abs=2e-3)
    assert "camera clock offset +0.000 s" in caplog.text


def _add_camera_capture(src: Path, dst: Path, times_us: list[int]) -> None:
    """Copy a real ULog with a `camera_capture` topic added (pyulog writes it back)."""
    from pyulog import ULog

    log = ULog(str(src))
    fmt = b"camera_capture:uint64_t timestamp;uint32_t seq;double lat;double lon;float alt;" \
          b"float ground_distance;float[4] q;int8_t result;"
    hdr = ULog._MessageHeader()
    log._message_formats["camera_capture"] = ULog.MessageFormat(fmt, hdr)
    msg_id = max(d.msg_id for d in log.data_list) + 1
    added = ULog._MessageAddLogged(struct.pack("<BH", 0, msg_id) + b"camera_capture", hdr,
                                   log._message_formats)
    rec = np.zeros(len(times_us), added.dtype)
    rec["timestamp"], rec["seq"] = times_us, np.arange(len(times_us))
    rec["lat"], rec["lon"], rec["q[0]"], rec["result"] = 63.4, 10.4, 1.0, 1
    added.buffer = bytearray(rec.tobytes())
    log._data_list.append(ULog.Data(added))
    log.write_ulog(str(dst))


def test_ulog_camera_capture_pairs_photos_in_order(shared_data, tmp_path):
    from mapdb.flight.ulog import read_log

    src = shared_data / ULOG_DIR / "sample_log_small.ulg"
    dst = tmp_path / "cam.ulg"
    times = [21_000_000, 23_000_000, 25_000_000]
    _add_camera_capture(src, dst, times)
    fl = read_log(dst)
    assert list(fl.events.t) == [21.0, 23.0, 25.0] and fl.sources["events"] == "camera_capture"
    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(3):  # no EXIF at all: paired in order with the events
        Image.fromarray(np.zeros((20, 30, 3), np.uint8)).save(photos / f"p{i}.png")
    frames = read_flight(dst, images=photos)
    for f, t in zip(frames, times):
        assert f.status is None and f.gt_lat == pytest.approx(63.4)
        assert f.alt_agl_m == pytest.approx(float(fl.track.at(t / 1e6, "agl_m")[0]))
        assert datetime.fromisoformat(f.timestamp).timestamp() == pytest.approx(
            t / 1e6 + fl.utc_offset_s, abs=1e-3)


def test_truncated_and_foreign_ulogs(shared_data, tmp_path, caplog):
    src = (shared_data / ULOG_DIR / "sample_log_small.ulg").read_bytes()
    photos = tmp_path / "photos"
    photos.mkdir()
    exif_photo(photos / "a.jpg", datetime(2021, 4, 21, 6, 31, 0))
    half = tmp_path / "half.ulg"
    half.write_bytes(src[: len(src) // 2])
    from mapdb.flight.ulog import read_log

    fl = read_log(half)
    assert "truncated" in caplog.text and len(fl.track) > 0
    for name, data in (("head.ulg", src[:100]), ("junk.ulg", b"not a log" * 50)):
        (tmp_path / name).write_bytes(data)
        r = cli_run("-qq", "flight", tmp_path / name, "--images", photos, "-o", tmp_path / "o.csv")
        assert "not a readable PX4 ULog" in one_error_line(r) or "no GPS" in r.stderr
    r = cli_run("-qq", "flight", shared_data / ULOG_DIR / "sample_log_small.ulg", "-o",
                tmp_path / "o.csv")
    assert "--images" in one_error_line(r)


# --------------------------------------------------------------------------- DataFlash
def _df_formats():
    from pymavlink import DFReader

    mk = lambda t, n, f, c: DFReader.DFFormat(t, n, 0, f, c)  # noqa: E731
    return {
        "GPS": mk(130, "GPS", "QBBIHBcLLeffffB",
                  "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U"),
        "ATT": mk(131, "ATT", "QccccCCCCB",
                  "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw,AEKF"),
        "CAM": mk(132, "CAM", "QBHIHLLeeeccC",
                  "TimeUS,I,Img,GPSTime,GPSWeek,Lat,Lng,Alt,RelAlt,GPSAlt,R,P,Y"),
        "RFND": mk(133, "RFND", "QBCBB", "TimeUS,Instance,Dist,Stat,Orient"),
    }


GPS_WEEK, TOW0_MS = 2300, 100_000_000
LAT0, LON0 = 30.29, -97.74


def _df_position(t: float) -> tuple[float, float]:
    return LAT0 + 1e-5 * t, LON0 + 2e-5 * t  # ~1.1 m/s north, ~1.9 m/s east


def write_dataflash(path: Path, cam_times=(2.0, 5.0, 8.0, 11.0), rangefinder=False,
                    duration=14.0) -> Path:
    """A small DataFlash log in the documented layout (FMT records, then GPS 5 Hz, ATT 10 Hz,
    CAM at `cam_times`, optionally RFND), packed by pymavlink's own DFReader helpers."""
    from pymavlink import DFReader

    class _Fmt:  # make_format_msgbuf reads the FMT format from `formats`
        formats = {0x80: DFReader.DFFormat(0x80, "FMT", 89, "BBnNZ",
                                           "Type,Length,Name,Format,Columns")}

    f = _df_formats()
    pack = DFReader.DFReader_binary.make_msgbuf
    buf = bytearray()
    for fmt in f.values():
        buf += DFReader.DFReader_binary.make_format_msgbuf(_Fmt, fmt)
    records = []
    for i in range(int(duration * 10)):
        t = 1.0 + i / 10
        us = int(round(t * 1e6))
        if i % 2 == 0:
            lat, lon = _df_position(t)
            records.append((t, pack(None, f["GPS"], [us, 0, 3, TOW0_MS + int(round(t * 1000)),
                                                     GPS_WEEK, 14, 70, int(round(lat * 1e7)),
                                                     int(round(lon * 1e7)), 25000, 2.2, 60.0,
                                                     0.0, 0.0, 1])))
        records.append((t, pack(None, f["ATT"], [us, 0, 150, 0, -250, 0, int(100 * (30 + t)),
                                                 0, 0, 0])))
        if rangefinder:
            records.append((t, pack(None, f["RFND"], [us, 0, int(8000 + 10 * t), 4, 25])))
    for k, t in enumerate(cam_times):
        lat, lon = _df_position(t)
        records.append((t, pack(None, f["CAM"], [int(t * 1e6), 0, k + 1, TOW0_MS + int(t * 1000),
                                                 GPS_WEEK, int(round(lat * 1e7)),
                                                 int(round(lon * 1e7)), 25000, 9000 + 100 * k,
                                                 25000, 200, -300, int(100 * (30 + t))])))
    for _, rec in sorted(records, key=lambda r: r[0]):
        buf += rec
    path.write_bytes(bytes(buf))
    return path


def gps_utc(t: float) -> float:
    """Unix seconds of log time t: GPS week + time of week, less the 18 leap seconds."""
    gps_epoch = datetime(1980, 1, 6, tzinfo=timezone.utc)
    return (gps_epoch + timedelta(weeks=GPS_WEEK, milliseconds=TOW0_MS + t * 1000,
                                  seconds=-18)).timestamp()


def test_dataflash_written_and_read_back_through_dfreader(tmp_path):
    from mapdb.camera import MOUNT_DOWN, attitude, from_aerospace

    log = write_dataflash(tmp_path / "00000001.BIN")
    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(4):
        Image.fromarray(np.zeros((30, 40, 3), np.uint8)).save(photos / f"IMG_{i:04d}.png")
    frames = read_flight(log, images=photos)
    for k, (f, t) in enumerate(zip(frames, (2.0, 5.0, 8.0, 11.0))):
        lat, lon = _df_position(t)
        assert (f.gt_lat, f.gt_lon) == pytest.approx((lat, lon), abs=1e-7)
        assert f.alt_agl_m == pytest.approx(90.0 + k)  # CAM.RelAlt: no range finder logged
        want = attitude(from_aerospace(30 + t, -3.0, 2.0, mount=MOUNT_DOWN))
        assert (f.yaw_deg, f.roll_deg, f.pitch_deg) == pytest.approx(want, abs=1e-6)
        assert datetime.fromisoformat(f.timestamp).timestamp() == pytest.approx(gps_utc(t),
                                                                                abs=1e-3)
    with_rf = write_dataflash(tmp_path / "rf.bin", rangefinder=True)
    frames = read_flight(with_rf, images=photos)
    assert frames[1].alt_agl_m == pytest.approx(80.5, abs=0.01)  # RFND wins over RelAlt


def test_dataflash_without_cam_matches_exif_time_with_estimated_offset(tmp_path, caplog):
    log = write_dataflash(tmp_path / "nocam.bin", cam_times=())
    photos = tmp_path / "photos"
    photos.mkdir()
    skew = 3.4  # the camera clock runs 3.4 s behind UTC
    for i, t in enumerate((3.0, 6.0, 9.0, 12.0)):
        lat, lon = _df_position(t)
        exif_photo(photos / f"IMG_{i}.jpg", utc(gps_utc(t) - skew), lat, lon, seed=i)
    frames = read_flight(log, images=photos)
    m = re.search(r"camera clock offset ([-+]\d+\.\d+) s \(fitted to the photos' GPS", caplog.text)
    assert m and float(m.group(1)) == pytest.approx(skew, abs=0.05)
    for f, t in zip(frames, (3.0, 6.0, 9.0, 12.0)):
        assert f.status is None
        assert datetime.fromisoformat(f.timestamp).timestamp() == pytest.approx(gps_utc(t),
                                                                                abs=0.06)
    for p in photos.iterdir():  # photos without capture times: one clear error
        Image.open(p).save(p.with_suffix(".png"))
        p.unlink()
    r = cli_run("-qq", "flight", log, "--images", photos, "-o", tmp_path / "o.csv")
    assert "no CAM or TRIG messages and the photos carry no EXIF capture time" in \
        one_error_line(r)


def test_dataflash_photo_outside_the_log_and_count_mismatch(tmp_path):
    log = write_dataflash(tmp_path / "a.bin")
    photos = tmp_path / "photos"
    photos.mkdir()
    times = (2.0, 5.0, 8.0, 11.0, 40.0)  # five photos, four CAM events; the last after the log
    for i, t in enumerate(times):
        exif_photo(photos / f"IMG_{i}.jpg", utc(gps_utc(t)), seed=i)
    frames = read_flight(log, images=photos)
    assert [f.status for f in frames] == [None] * 4 + [Status.BAD_ROW]
    assert "matches no CAM messages" in frames[4].error
    assert frames[2].alt_agl_m == pytest.approx(92.0)  # third CAM event
    out = tmp_path / "flight.csv"
    r = cli_run("-qq", "flight", log, "--images", photos, "-o", out)
    assert r.exit_code == 0, r.output
    back = read_flight(out)
    assert [Path(f.name).name for f in back] == [f.name for f in frames]  # paths from the CSV
    assert [f.gt_lat for f in back[:4]] == pytest.approx([f.gt_lat for f in frames[:4]], abs=1e-9)
    assert back[4].gt_lat is None and frames[4].gt_lat is None
    text = out.read_text()
    assert "problem" in text.splitlines()[0] and "matches no CAM messages" in text


def test_garbage_dataflash_is_one_line(tmp_path):
    (tmp_path / "x.bin").write_bytes(bytes(range(256)) * 4)
    (tmp_path / "photos").mkdir()
    exif_photo(tmp_path / "photos" / "a.jpg", datetime(2024, 1, 1))
    r = cli_run("-qq", "flight", tmp_path / "x.bin", "--images", tmp_path / "photos", "-o",
                tmp_path / "o.csv")
    assert "DataFlash" in one_error_line(r)


# --------------------------------------------------------------------------- query over a video
def test_query_reads_a_video_flight_with_its_options(tmp_path):
    """`mapdb query` over MP4 + SRT localizes the frames the same flight CSV localizes."""
    import csv

    import rasterio
    from test_query import CROP, MAP_PX, SAMPLE, _write_map

    if not SAMPLE.is_file():
        pytest.skip(f"{SAMPLE} missing; run python tools/make_sample_map.py")
    r0, c0 = CROP
    with rasterio.open(SAMPLE) as src:
        rgb = src.read([1, 2, 3], window=((r0, r0 + MAP_PX), (c0, c0 + MAP_PX))).transpose(1, 2, 0)
    tif = _write_map(tmp_path / "map.tif", rgb)
    video, rows, _ = make_video_flight(tif, tmp_path, size=(320, 240), alt=100.0, n=4)
    pack = tmp_path / "area.h5"
    assert cli_run("-qq", "build", tif, "-o", pack, "--tile-px", 256, "--threads", 1).exit_code == 0
    runs = {}
    for name, flight, extra in (("video", video, ["--fps", "all", "--hfov", 60]),
                                ("csv", tmp_path / "sim" / "flight.csv", [])):
        fixes = tmp_path / f"fixes_{name}.csv"
        r = cli_run("-qq", "query", pack, flight, "-o", fixes, "--threads", 1, *extra)
        assert r.exit_code == 0, r.output
        runs[name] = list(csv.DictReader(open(fixes)))
    assert [g["image"] for g in runs["video"]] == [f"DJI_0001.MP4#t={i / VIDEO_FPS:.3f}"
                                                   for i in range(len(rows))]
    ok = [g["status"] == "ok" for g in runs["video"]]
    assert sum(ok) >= sum(g["status"] == "ok" for g in runs["csv"]) - 1 and sum(ok) >= 2, ok
    for g, row in zip(runs["video"], rows):
        if g["status"] == "ok":
            assert abs(float(g["lat"]) - float(row["lat"])) < 5e-5  # ~5 m
    r = cli_run("-qq", "query", pack, video, "-o", tmp_path / "f2.csv", "--images", tmp_path)
    assert "--images applies to ulog / dataflash flights" in one_error_line(r)
