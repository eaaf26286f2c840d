"""`mapdb run` end to end: a folder filled by a test thread while a loopback autopilot decodes
every GPS_INPUT; a video written by OpenCV from simulated frames with its DJI SRT; a receiver
that is gone; telemetry files as priors; bad inputs as one line; GPX / GeoJSON outputs."""

from __future__ import annotations

import csv
import json
import math
import shutil
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import rasterio

from conftest import cli_run, one_error_line
from mapdb.build import build
from mapdb.link import CameraOptions, MavlinkOptions, run
from mapdb.link.mavlink import mavutil
from mapdb.link.priors import fill, log_priors, srt_priors
from mapdb.link.sources import LiveFrame
from mapdb.query.track import StartPrior
from mapdb.simulate import simulate
from mapdb.types import Frame
from test_flight_inputs import VIDEO_FPS, gps_utc, make_video_flight, write_dataflash
from test_link_mavlink import free_port
from test_query import CROP, MAP_PX, MAX_ERR_M, SAMPLE, _write_map, error_m

N_FRAMES = 4


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """(pack, map GeoTIFF, flight folder with flight.csv, truth rows, work dir)."""
    if not SAMPLE.is_file():
        pytest.skip(f"{SAMPLE} missing; run python tools/make_sample_map.py")
    d = tmp_path_factory.mktemp("run")
    r0, c0 = CROP
    with rasterio.open(SAMPLE) as src:
        rgb = src.read([1, 2, 3], window=((r0, r0 + MAP_PX), (c0, c0 + MAP_PX))).transpose(1, 2, 0)
    tif = _write_map(d / "map.tif", rgb)
    pack = build([tif], d / "area.h5", tile_px=256, threads=1, progress=False)
    flight = simulate(tif, d / "flight", pattern="random", n_frames=N_FRAMES, alt_m=100.0,
                      hfov_deg=60.0, size=(320, 240), tilt_deg=0.5, seed=1)
    return pack, tif, flight.parent, list(csv.DictReader(open(flight))), d


class Autopilot:
    """A loopback autopilot on 127.0.0.1: streams the current frame's true heading and height
    (ATTITUDE, GLOBAL_POSITION_INT) and its position (GPS_RAW_INT), records every GPS_INPUT."""

    def __init__(self) -> None:
        self.port = free_port()
        self.mu = mavutil()
        self.conn = self.mu.mavlink_connection(f"udpin:127.0.0.1:{self.port}", source_system=1,
                                               source_component=1)
        self.truth: dict = {}
        self.gps_input: list = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        next_tx = 0.0
        while not self.stop.is_set():
            t = self.truth
            if t and self.conn.clients and time.monotonic() > next_tx:
                m = self.conn.mav
                m.heartbeat_send(2, 3, 0, 0, 4)
                m.attitude_send(0, 0.0, 0.0, math.radians((t["yaw"] + 180) % 360 - 180), 0, 0, 0)
                m.global_position_int_send(0, t["lat7"], t["lon7"], 400000, int(t["alt"] * 1000),
                                           0, 0, 0, 0)
                m.gps_raw_int_send(int(time.time() * 1e6), 3, t["lat7"], t["lon7"], 400000, 100,
                                   100, 0, 0, 12)
                next_tx = time.monotonic() + 0.05
            msg = self.conn.recv_match(blocking=True, timeout=0.02)
            if msg is not None and msg.get_type() == "GPS_INPUT":
                self.gps_input.append(msg)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.conn.close()


def _truth(row: dict) -> dict:
    return dict(yaw=float(row["yaw_deg"]), alt=float(row["alt_agl_m"]),
                lat7=int(round(float(row["lat"]) * 1e7)), lon7=int(round(float(row["lon"]) * 1e7)))


def test_a_folder_filled_by_a_thread_every_fix_reaches_the_autopilot(scene, tmp_path):
    pack, _, flight, rows, _ = scene
    live = tmp_path / "camera"
    live.mkdir()
    ap = Autopilot()

    def camera():  # a camera writing its frames in place, one by one
        for r in rows:
            ap.truth = _truth(r)
            time.sleep(0.3)
            shutil.copyfile(flight / r["image"], live / r["image"])

    cam = threading.Thread(target=camera)
    cam.start()
    out = {k: tmp_path / f"out.{k}" for k in ("csv", "gpx", "geojson", "json")}
    try:
        res = run(pack, live, camera=CameraOptions(hfov_deg=60.0),
                  mavlink=MavlinkOptions(f"udpout:127.0.0.1:{ap.port}"), fixes_path=out["csv"],
                  gpx=out["gpx"], geojson=out["geojson"], stats_path=out["json"],
                  keep_all=True, existing=True, idle_stop_s=3.0, threads=1,
                  prior=StartPrior(float(rows[0]["lat"]), float(rows[0]["lon"]), 150.0))
        cam.join()
        time.sleep(0.3)
    finally:
        ap.close()
    fixes = list(csv.DictReader(open(out["csv"])))
    assert [f["image"] for f in fixes] == [r["image"] for r in rows]
    ok = [(f, r) for f, r in zip(fixes, rows) if f["status"] == "ok"]
    assert len(ok) >= N_FRAMES - 1, [f["status"] for f in fixes]
    assert all(error_m(f, r) < MAX_ERR_M for f, r in ok)
    stats = json.loads(out["json"].read_text())
    s = stats["summary"]
    assert (s["frames_arrived"], s["frames_localized"], s["frames_dropped"], s["fixes_ok"]) == (
        N_FRAMES, N_FRAMES, 0, len(ok))
    recs = {r["image"]: r for r in stats["frames"]}
    for r in stats["frames"]:
        assert r["capture_s"] <= r["start_s"] <= r["out_s"] and r["latency_ms"] > 0
    # every ok fix arrived once, decoded, as a GPS_INPUT stamped with its frame's capture time
    by_time = {m.time_usec: m for m in ap.gps_input}
    assert len(ap.gps_input) == len(ok) == len(by_time)
    made = {fx.image: fx for fx in res.fixes}
    for f, _ in ok:
        m, fx = by_time[int(round(recs[f["image"]]["capture_s"] * 1e6))], made[f["image"]]
        assert (m.lat, m.lon) == (round(fx.lat * 1e7), round(fx.lon * 1e7))
        assert recs[f["image"]]["sent"] == ["gps_input"]
    # GPX 1.1: one trkpt per ok fix, UTC times = capture times, wptType child order
    ns = {"g": "http://www.topografix.com/GPX/1/1"}
    pts = ET.parse(out["gpx"]).getroot().findall("g:trk/g:trkseg/g:trkpt", ns)
    assert len(pts) == len(ok)
    for p, (f, _) in zip(pts, ok):
        assert float(p.get("lat")) == pytest.approx(float(f["lat"]), abs=1e-8)
        assert [c.tag.split("}")[1] for c in p] == ["time", "name", "desc", "extensions"]
        t = p.find("g:time", ns).text
        assert t.endswith("Z") and abs(_iso(t) - recs[f["image"]]["capture_s"]) < 1e-3
    # GeoJSON: each property one JSON type across the points (QGIS / OGR type the fields)
    feats = [f for f in json.loads(out["geojson"].read_text())["features"]
             if f["geometry"]["type"] == "Point"]
    assert len(feats) == len(ok)
    for key in feats[0]["properties"]:
        kinds = {type(f["properties"][key]).__name__ for f in feats} - {"NoneType"}
        assert len(kinds) <= 1, (key, kinds)
    assert {type(feats[0]["properties"][k]).__name__ for k in ("inliers", "tile")} == {"int"}
    assert type(feats[0]["properties"]["alt_m"]).__name__ == "float"


def _iso(text: str) -> float:
    from datetime import datetime

    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


def test_a_video_written_by_opencv_with_its_srt(scene, tmp_path):
    pack, tif, _, _, _ = scene
    video, rows, _ = make_video_flight(tif, tmp_path, size=(320, 240), alt=100.0, n=N_FRAMES)
    # the SRT beside the video gives each frame its height and heading
    lf = LiveFrame(Frame("v", path=video, video_time_s=1 / VIDEO_FPS), None, 0.0, 1)
    f = fill(lf.frame, lf, [srt_priors(video.with_suffix(".SRT"), video)])
    assert f.alt_agl_m == pytest.approx(100.0, abs=0.01)
    assert f.yaw_deg == pytest.approx(float(rows[1]["yaw_deg"]) % 360, abs=0.1)
    stats, fixes = tmp_path / "s.json", tmp_path / "f.csv"
    r = cli_run("-q", "run", pack, "--source", video, "--hfov", 60, "--keep-all",
                "--fixes", fixes, "--stats", stats, "--threads", 1)
    assert r.exit_code == 0, r.output
    got = list(csv.DictReader(open(fixes)))
    s = json.loads(stats.read_text())["summary"]
    assert s["frames_localized"] + s["frames_dropped"] == N_FRAMES  # played, every frame counted
    assert [g["image"] for g in got] == [f"DJI_0001.MP4#t={i / VIDEO_FPS:.3f}"
                                         for i in range(N_FRAMES)][:len(got)]
    ok = [g for g in got if g["status"] == "ok"]
    assert len(ok) >= min(2, len(got))
    for g in ok:
        i = round(float(g["image"].split("#t=")[1]) * VIDEO_FPS)
        assert error_m(g, rows[i]) < MAX_ERR_M
    assert "latency capture -> output" in r.output and "sustained rate" in r.output


def test_a_receiver_that_is_gone_never_stops_the_run(scene, tmp_path):
    pack, _, flight, rows, _ = scene
    live = tmp_path / "cam"
    shutil.copytree(flight, live, ignore=shutil.ignore_patterns("*.csv"))
    res = run(pack, live, camera=CameraOptions(hfov_deg=60.0, alt_m=100.0),
              mavlink=MavlinkOptions(f"udpout:127.0.0.1:{free_port()}",
                                     messages=("gps_input", "odometry")),
              nmea=f"udp:127.0.0.1:{free_port()}", keep_all=True, existing=True,
              idle_stop_s=0.5, threads=1)
    assert len(res.records) == N_FRAMES and not res.interrupted
    ok = [r for r in res.records if r.status == "ok"]
    assert ok and all(r.sent == ["gps_input", "odometry", "nmea"] for r in ok)


def test_telemetry_logs_are_priors(tmp_path):
    log = write_dataflash(tmp_path / "00000001.BIN")
    prior = log_priors(log)
    at = LiveFrame(Frame("a.jpg", path=None), None, gps_utc(5.0), 0)
    f = fill(at.frame, at, [prior])
    assert f.yaw_deg == pytest.approx(35.0, abs=1.0) and f.roll_deg is not None
    stamped = Frame("b.jpg", path=None, timestamp="2000-01-01T00:00:00Z")  # an EXIF time
    off = LiveFrame(stamped, None, gps_utc(5.0), 0)
    assert fill(stamped, off, [prior]) == stamped  # its own time is outside the log: no prior
    shifted = log_priors(log, time_offset_s=gps_utc(8.0) - _iso("2000-01-01T00:00:00Z"))
    assert fill(stamped, off, [shifted]).yaw_deg == pytest.approx(38.0, abs=1.0)


def test_bad_link_inputs_are_one_line(scene, tmp_path):
    pack, _, flight, _, _ = scene
    r = cli_run("-q", "run", pack, "--source", flight, "--mavlink", "udpin:203.0.113.7:14550")
    assert "cannot open or bind" in one_error_line(r)
    r = cli_run("-q", "run", pack, "--source", flight, "--nmea", "/dev/no-such-tty")
    assert "cannot open serial port" in one_error_line(r)
    r = cli_run("-q", "run", pack, "--source", flight, "--srt", tmp_path / "x.SRT")
    assert "not a video file" in one_error_line(r)
    r = cli_run("-q", "run", pack, "--source", flight, "--hfov", 60, "--focal-px", 500)
    assert "not both" in one_error_line(r)
    r = cli_run("-q", "run", pack, "--source", flight, "--mavlink", "udpout:127.0.0.1:1",
                "--mavlink-message", "gps_input,odometr")
    assert "choose from" in one_error_line(r)
    r = cli_run("-q", "run", pack, "--source", flight, "--autopilot-prior", 100)
    assert "--autopilot-prior" in one_error_line(r)
    r = cli_run("-q", "run", pack, "--source", flight, "--prior", "10,10,100")
    assert "lies outside the pack" in one_error_line(r)
    r = cli_run("-q", "run", pack, "--source", flight, "--prior", "10,10,0")  # a usage error
    assert r.exit_code == 2 and "LAT,LON,RADIUS_M" in r.output
    r = cli_run("-q", "run", pack, "--source", flight, "--min-confidence", 1.5)
    assert r.exit_code == 2 and "--min-confidence" in r.output
    from mapdb.errors import InputError
    from mapdb.link import run as run_live

    with pytest.raises(InputError, match="--min-confidence"):  # the library refuses it too
        run_live(pack, flight, min_confidence=-0.1)


def test_query_gpx_and_eval_plots_over_the_pack(scene, tmp_path):
    """`mapdb query --gpx` (times from the flight's UTC timestamps) and `mapdb eval --plots`
    drawing the tracks over the pack's own imagery and over a lon/lat copy of the map."""
    import numpy as np
    from rasterio.warp import calculate_default_transform, reproject

    import mapdb.evaluate as ev

    pack, tif, flight, rows, _ = scene
    fixes, gpx = tmp_path / "f.csv", tmp_path / "t.gpx"
    r = cli_run("-q", "query", pack, flight / "flight.csv", "-o", fixes, "--gpx", gpx,
                "--threads", 1)
    assert r.exit_code == 0, r.output
    ns = {"g": "http://www.topografix.com/GPX/1/1"}
    pts = ET.parse(gpx).getroot().findall("g:trk/g:trkseg/g:trkpt", ns)
    ok = [f for f in csv.DictReader(open(fixes)) if f["status"] == "ok"]
    assert len(pts) == len(ok) >= N_FRAMES - 1
    when = {r["image"]: _iso(r["timestamp"]) for r in rows}
    for p, f in zip(pts, ok):
        assert _iso(p.find("g:time", ns).text) == pytest.approx(when[f["image"]], abs=1e-3)
    m = ev.evaluate_files(fixes, [flight / "flight.csv"], plots_dir=tmp_path / "plots",
                          map_path=pack)
    assert [Path(p).name for p in m["plots"]] == ["track.png", "error_cdf.png",
                                                  "error_along_track.png"]
    assert all(f["t_s"] is not None for f in m["frames"])  # error over time, not frame number
    with rasterio.open(tif) as src:
        b = src.bounds
        view = (b.left + 50, b.right - 50, b.bottom + 50, b.top - 50)
        rgb, extent = ev._pack_background(pack, view)
        assert extent == pytest.approx(view, abs=1.0)
        assert rgb.std() > 10 and (rgb == 255).all(-1).mean() < 0.01  # imagery all over
        geo = tmp_path / "lonlat.tif"
        tr, w, h = calculate_default_transform(src.crs, "EPSG:4326", src.width, src.height,
                                               *src.bounds)
        with rasterio.open(geo, "w", driver="GTiff", width=w, height=h, count=3, dtype="uint8",
                           crs="EPSG:4326", transform=tr) as dst:
            for band in (1, 2, 3):
                reproject(rasterio.band(src, band), rasterio.band(dst, band))
        warped, _ = ev._tiff_background(geo, src.crs, view)
        ours, _ = ev._tiff_background(tif, src.crs, view)
    small = [np.asarray(a, float)[::8, ::8] for a in (warped, ours)]
    assert small[0].shape == small[1].shape
    assert np.corrcoef(small[0].ravel(), small[1].ravel())[0, 1] > 0.8  # same place, warped
    assert len(ev.plot(m["frames"], tmp_path / "geo", map_path=geo)) == 3


def test_sigterm_ends_a_live_run_cleanly(scene, tmp_path):
    """A service manager's stop (SIGTERM) is the normal end of a live run: exit 0, outputs
    written, the summary printed."""
    import os
    import signal
    import subprocess
    import sys

    pack, _, flight, rows, _ = scene
    live = tmp_path / "cam"
    live.mkdir()
    cmd = [sys.executable, "-m", "mapdb", "run", str(pack), "--source", str(live), "--hfov", "60",
           "--fixes", str(tmp_path / "f.csv"), "--stats", str(tmp_path / "s.json"),
           "--threads", "1"]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env)
    try:
        for line in proc.stdout:
            if " live: " in line:
                break
        shutil.copyfile(flight / rows[0]["image"], live / rows[0]["image"])
        end = time.time() + 120
        while time.time() < end and len((tmp_path / "f.csv").read_text().splitlines()) < 2:
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=60)[0]
    finally:
        proc.kill()
    assert proc.returncode == 0, out
    assert "frames: 1 arrived, 1 localized" in out and "Traceback" not in out
    assert json.loads((tmp_path / "s.json").read_text())["summary"]["frames_localized"] == 1
