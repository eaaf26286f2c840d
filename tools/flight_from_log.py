"""Render a simulated flight along a real PX4 ULog's trajectory, moved onto a map, as three inputs:

    OUT/flight.ulg          the ULog with its GPS track moved onto the map (pyulog writes it back);
                            its timing, attitude and height profile are the log's own
    OUT/images/*.jpg        the frames as photos, EXIF DateTimeOriginal + SubSecTimeOriginal on
                            the log's UTC clock (matched to flight.ulg by time: the shared logs
                            have no camera_capture topic)
    OUT/images/flight.csv   the same frames as a flight CSV with exact ground truth
    OUT/DJI_0001.MP4 + .SRT the same flight as a video (OpenCV mp4v) with Mavic 3 style SRT
                            telemetry (date, lat/lon, rel_alt, gimbal angles), one block a frame

Frames are rendered by `mapdb.simulate.render_frame` at the poses that `mapdb.flight.ulog` reads
back from the moved log (so the three inputs describe the same poses). The horizontal shape is
the log's (scaled by --scale, 1 = as flown) centred on the map; height above ground = --alt plus
the log's own height above its origin.

    python tools/flight_from_log.py ../shared/data/flightlogs/ulog/sample_log_small.ulg \
        ../shared/data/levir-austin/test_1_B_EPSG4326.tif -o flight_e2e
"""

from __future__ import annotations

import argparse
import csv
import logging
import math
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from mapdb import camera as cam
from mapdb.flight import write_flight_csv
from mapdb.flight.ulog import read_log
from mapdb.geo import from_lonlat, to_lonlat
from mapdb.simulate import Camera, Pose, enu_jacobian, render_frame, working_crs

logger = logging.getLogger("flight_from_log")


def moved_log(src: Path, dst: Path, map_path: Path, scale: float, alt: float) -> None:
    """Copy the ULog with its GPS track moved so its start lies at the map centre (the shape
    scaled by `scale` around the start) and its height above origin raised by `alt`."""
    import pyproj
    import rasterio
    from pyulog import ULog

    log = ULog(str(src))
    with rasterio.open(map_path) as ds:
        work = working_crs(ds)
        b = ds.bounds
        cx, cy = from_lonlat([(b.left + b.right) / 2], [(b.bottom + b.top) / 2], work)
    cx, cy = float(cx[0]), float(cy[0])
    geod = pyproj.Geod(ellps="WGS84")
    for d in log.data_list:
        if d.name in ("vehicle_gps_position", "sensor_gps"):
            lat, lon = d.data["lat"] / 1e7, d.data["lon"] / 1e7
            ok = d.data["fix_type"] >= 3
            i0 = int(np.flatnonzero(ok)[0])
            az, _, dist = geod.inv(np.full(len(lat), lon[i0]), np.full(len(lat), lat[i0]), lon,
                                   lat)
            e = scale * dist * np.sin(np.radians(az))
            n = scale * dist * np.cos(np.radians(az))
            jac = enu_jacobian(work, cx, cy)
            x, y = cx + jac[0, 0] * e + jac[0, 1] * n, cy + jac[1, 0] * e + jac[1, 1] * n
            new_lon, new_lat = to_lonlat(x, y, work)
            d.data["lat"] = np.round(np.asarray(new_lat) * 1e7).astype(d.data["lat"].dtype)
            d.data["lon"] = np.round(np.asarray(new_lon) * 1e7).astype(d.data["lon"].dtype)
        if d.name == "vehicle_local_position":
            d.data["z"] = (d.data["z"] - alt).astype(d.data["z"].dtype)  # z is down
    log.write_ulog(str(dst))


def dji_gimbal(yaw: float, roll: float, pitch: float) -> tuple[float, float, float]:
    """DJI gimbal (yaw, pitch, roll), aerospace Z-Y-X of a body whose x is the optical axis, of a
    camera with mapdb attitude (yaw, roll, pitch); inverse of `camera.from_dji`."""
    r = cam.camera_to_enu(yaw, roll, pitch)
    body = cam._NED_TO_ENU.T @ r @ cam._CAM_TO_BODY.T
    y = math.degrees(math.atan2(body[1, 0], body[0, 0]))
    p = math.degrees(math.asin(max(-1.0, min(1.0, -body[2, 0]))))
    rr = math.degrees(math.atan2(body[2, 1], body[2, 2]))
    back = cam.from_dji(y, p, rr)
    assert abs((back[0] - yaw + 180) % 360 - 180) < 1e-6 and abs(back[1] - roll) < 1e-6
    return y, p, rr


def srt_block(i: int, t0: float, t1: float, when: float, v: dict) -> str:
    def tc(t: float) -> str:
        ms = int(round(t * 1000))
        return f"{ms // 3600000:02d}:{ms // 60000 % 60:02d}:{ms // 1000 % 60:02d},{ms % 1000:03d}"

    gy, gp, gr = dji_gimbal(v["yaw"], v["roll"], v["pitch"])
    d = datetime.fromtimestamp(when, timezone.utc)
    return (f"{i}\n{tc(t0)} --> {tc(t1)}\n<font size=\"28\">FrameCnt: {i}, DiffTime: "
            f"{int(round((t1 - t0) * 1000))}ms\n{d:%Y-%m-%d %H:%M:%S}.{d.microsecond // 1000:03d}\n"
            f"[iso: 100] [shutter: 1/500.0] [fnum: 2.8] [ev: 0] [latitude: {v['lat']:.7f}] "
            f"[longitude: {v['lon']:.7f}] [rel_alt: {v['agl_m']:.3f} abs_alt: "
            f"{v['agl_m'] + 150:.3f}] [gb_yaw: {gy:.3f} gb_pitch: {gp:.3f} gb_roll: {gr:.3f}] "
            "</font>\n")


def render(args) -> None:
    import rasterio

    out = Path(args.out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    moved_log(args.ulog, out / "flight.ulg", args.map, args.scale, args.alt)
    fl = read_log(out / "flight.ulg")
    tr = fl.track
    lat = tr.columns["lat"]
    t_start = float(tr.t[np.isfinite(lat)][0])
    t_end = float(tr.t[np.isfinite(lat)][-1])
    w, h = (int(v) for v in args.size.lower().split("x"))
    camera = Camera(w, h, args.hfov)
    times = np.arange(t_start, t_end, 1.0 / args.video_fps)
    writer = cv2.VideoWriter(str(out / "DJI_0001.MP4"), cv2.VideoWriter_fourcc(*"mp4v"),
                             args.video_fps, (w, h))
    rows, blocks, every = [], [], int(round(args.video_fps / args.photo_fps))
    with rasterio.open(args.map) as src:
        work = working_crs(src)
        for i, t in enumerate(times):
            v = {c: float(tr.at(t, c)[0]) for c in ("lat", "lon", "agl_m", "yaw", "roll", "pitch")}
            x, y = (float(a[0]) for a in from_lonlat([v["lon"]], [v["lat"]], work))
            pose = Pose(x, y, v["agl_m"], v["yaw"], v["roll"], v["pitch"])
            img, why = render_frame(src, work, pose, camera)
            if img is None:
                raise SystemExit(f"frame at {t:.2f} s not rendered ({why}); lower --alt/--scale")
            rgb = np.clip(img, 0, 255).astype(np.uint8)
            writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            when = t + fl.utc_offset_s
            blocks.append(srt_block(i + 1, t - t_start, t - t_start + 1 / args.video_fps, when, v))
            if i % every == 0:
                name = f"frame_{i // every:04d}.jpg"
                exif = Image.Exif()
                ifd = exif.get_ifd(0x8769)
                d = datetime.fromtimestamp(when, timezone.utc)
                ifd[0x9003] = d.strftime("%Y:%m:%d %H:%M:%S")
                ifd[0x9291] = f"{d.microsecond // 1000:03d}"
                Image.fromarray(rgb).save(out / "images" / name, exif=exif, quality=92)
                rows.append(dict(image=name, timestamp=d.isoformat(timespec="milliseconds"),
                                 alt_agl_m=v["agl_m"], yaw_deg=v["yaw"], hfov_deg=args.hfov,
                                 focal_px=camera.focal_px, lat=v["lat"], lon=v["lon"],
                                 roll_deg=v["roll"], pitch_deg=v["pitch"]))
    writer.release()
    (out / "DJI_0001.SRT").write_text("\n".join(blocks), encoding="utf-8")
    write_flight_csv(rows, out / "images" / "flight.csv")
    logger.info("%s: %d video frames at %g fps, %d photos at %g Hz over %.1f s (log %s)", out,
                len(times), args.video_fps, len(rows), args.photo_fps, t_end - t_start,
                args.ulog.name)
    with open(out / "images" / "flight.csv") as f:
        logger.info("ground truth rows: %d", sum(1 for _ in csv.DictReader(f)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("ulog", type=Path)
    ap.add_argument("map", type=Path, help="GeoTIFF the frames are rendered from")
    ap.add_argument("-o", "--out", type=Path, required=True)
    ap.add_argument("--alt", type=float, default=120.0, help="added to the log's height, m")
    ap.add_argument("--scale", type=float, default=1.0, help="horizontal shape scale")
    ap.add_argument("--hfov", type=float, default=60.0)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--video-fps", type=float, default=10.0)
    ap.add_argument("--photo-fps", type=float, default=2.0)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    render(ap.parse_args())


if __name__ == "__main__":
    main()
