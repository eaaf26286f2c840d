"""Simulator: geometry against independent crops and geodesics, yaw convention, skipping, CSV."""

from __future__ import annotations

import csv
import logging
import math

import cv2
import numpy as np
import pytest
import rasterio
from pyproj import Geod

from mapdb.errors import InputError
from mapdb.geo import from_lonlat, to_lonlat
from mapdb.simulate import (Camera, Pose, _undistort, ground_offsets, render_frame, simulate,
                            source_pixels, working_crs)

GEOD = Geod(ellps="WGS84")
ORIGIN = (500000.0, 5000000.0)  # UTM 33N, on the central meridian (convergence ~0)


def _rows(csv_path):
    with open(csv_path, newline="") as f:
        return list(csv.DictReader(f))


def _quiet(**kw):
    """No tilt, no appearance change, near-lossless JPEG: frames comparable to the map."""
    base = dict(tilt_deg=0.0, appearance={}, jpeg_quality=100, seed=3)
    base.update(kw)
    return base


def _read_rgb(path):
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def _expected_from_gt(arr, transform, crs, lat, lon, yaw_deg, gsd_m, res, w, h):
    """Independent expectation for a nadir frame: crop the map around the GT position, rotated.

    Output pixel centre (u, v), offset (du, dv) from the image centre, sees the ground point
    east = s(du cos t - dv sin t), north = -s(du sin t + dv cos t) (s = frame gsd / map res), i.e.
    map col = c + s(du cos t - dv sin t), row = r + s(du sin t + dv cos t).
    """
    x, y = from_lonlat(lon, lat, crs)
    c, r = ~transform @ (float(x), float(y))
    s, t = gsd_m / res, math.radians(yaw_deg)
    ct, st = math.cos(t), math.sin(t)
    # inverse map dst (u, v) -> src array (x, y) in OpenCV's pixel-centre convention
    m = np.array([[s * ct, -s * st, c - 0.5 + s * (ct * (0.5 - w / 2) - st * (0.5 - h / 2))],
                  [s * st, s * ct, r - 0.5 + s * (st * (0.5 - w / 2) + ct * (0.5 - h / 2))]])
    return cv2.warpAffine(arr, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def test_render_equals_crop_north_up_and_rotated(make_geotiff):
    path = make_geotiff(size=(512, 512), res=0.5, origin=ORIGIN)
    cam = Camera(160, 120, 60.0)
    alt = 0.5 * cam.focal_px  # frame gsd == map resolution
    with rasterio.open(path) as src:
        arr = np.moveaxis(src.read(), 0, -1).astype(np.float32)
        work = working_crs(src)
        assert work == src.crs
        x, y = src.transform @ (256, 256)
        img, reason = render_frame(src, work, Pose(x, y, alt, 0.0), cam)
        assert reason == "" and img.shape == (120, 160, 3)
        crop = arr[256 - 60:256 + 60, 256 - 80:256 + 80]
        assert np.abs(img - crop).mean() < 1.0
        # a half-pixel error would already show (the texture has per-pixel noise)
        assert np.abs(img - arr[256 - 60:256 + 60, 256 - 79:256 + 81]).mean() > 3.0
        # top of the image facing east: the world appears rotated counter-clockwise by 90
        img90, _ = render_frame(src, work, Pose(x, y, alt, 90.0), cam)
        crop90 = np.rot90(arr[256 - 80:256 + 80, 256 - 60:256 + 60], 1)
        assert np.abs(img90 - crop90).mean() < 1.0


def test_yaw_convention_with_asymmetric_map(make_geotiff):
    """Map: red north of the centre, blue south. Image top facing heading yaw (clockwise from
    north): yaw 90 puts north on the image's left; rotating the image clockwise by yaw makes it
    north-up (DJI GimbalYaw semantics)."""
    h = w = 256
    data = np.zeros((h, w, 3), np.uint8)
    data[: h // 2] = (220, 30, 30)
    data[h // 2:] = (30, 30, 220)
    data[h // 2:, w // 2:] = (30, 200, 30)  # south-east green: breaks the mirror symmetry
    path = make_geotiff(size=(h, w), res=0.5, origin=ORIGIN, data=data)
    cam = Camera(64, 64, 60.0)
    with rasterio.open(path) as src:
        work = working_crs(src)
        x, y = src.transform @ (w / 2, h / 2)
        frames = {yaw: render_frame(src, work, Pose(x, y, 20.0, yaw), cam)[0]
                  for yaw in (0.0, 90.0, 180.0, 270.0, 37.0)}
    red = lambda im: (im[..., 0] > 150) & (im[..., 2] < 100)  # noqa: E731
    green = lambda im: im[..., 1] > 150  # noqa: E731
    top, bottom, left, right = (slice(0, 24), slice(None)), (slice(40, 64), slice(None)), \
        (slice(None), slice(0, 24)), (slice(None), slice(40, 64))
    assert red(frames[0.0])[top].all() and not red(frames[0.0])[bottom].any()
    assert green(frames[0.0])[40:, 40:].all()  # south-east = bottom right when north-up
    assert red(frames[90.0])[left].all() and not red(frames[90.0])[right].any()
    assert green(frames[90.0])[:24, 40:].all()  # top faces east, right faces south
    assert red(frames[180.0])[bottom].all() and not red(frames[180.0])[top].any()
    assert red(frames[270.0])[right].all() and not red(frames[270.0])[left].any()
    for yaw, im in frames.items():  # clockwise by yaw (OpenCV angle -yaw) -> north-up
        m = cv2.getRotationMatrix2D((32.0, 32.0), -yaw, 1.0)
        north_up = cv2.warpAffine(im, m, (64, 64), flags=cv2.INTER_NEAREST)
        dy, dx = np.mgrid[0:64, 0:64] - 31.5
        disc = (np.hypot(dx, dy) < 28) & (np.abs(dx) > 3) & (np.abs(dy) > 3)  # off the edges
        agree = np.all(np.abs(north_up.astype(int) - frames[0.0].astype(int)) < 40, axis=-1)
        assert agree[disc].mean() > 0.98, yaw


@pytest.mark.parametrize("crs,origin,res", [
    ("EPSG:32633", (300000.0, 5000000.0), 0.25),  # ~2.7 deg off the central meridian
    ("EPSG:4326", (15.0, 45.1), 3e-6),  # geographic: rendered through UTM
])
def test_geodesic_dot_lands_where_expected(make_geotiff, crs, origin, res):
    """A dot 20 m north and 15 m east of the drone (exact geodesic) appears at the pixel the
    true-north convention predicts, for yaw 0 and 90: meridian convergence and scale handled."""
    h = w = 512
    tmp = make_geotiff(name="probe.tif", crs=crs, size=(h, w), res=res, origin=origin)
    with rasterio.open(tmp) as src:
        tr = src.transform
    lon0, lat0 = (float(v) for v in to_lonlat(*(tr @ (w / 2, h / 2)), crs))
    dlon, dlat, _ = GEOD.fwd(lon0, lat0, math.degrees(math.atan2(15, 20)), math.hypot(15, 20))
    dx, dy = from_lonlat(dlon, dlat, crs)
    dc, dr = ~tr @ (float(dx), float(dy))
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    blob = np.exp(-((xx - dc) ** 2 + (yy - dr) ** 2) / (2 * 2.0 ** 2))
    data = np.repeat((40 + 200 * blob)[..., None], 3, axis=-1).astype(np.uint8)
    path = make_geotiff(name="dot.tif", crs=crs, size=(h, w), res=res, origin=origin, data=data)
    cam = Camera(320, 240, 60.0)
    gsd = 0.2
    with rasterio.open(path) as src:
        work = working_crs(src)
        assert work.is_projected
        x0, y0 = (float(v) for v in from_lonlat(lon0, lat0, work))
        # (right, up) metres of the dot in the image: yaw 0 (east, north), yaw 90 (-north, east)
        for yaw, (east_px, north_px) in {0.0: (15, 20), 90.0: (-20, 15)}.items():
            img, reason = render_frame(src, work, Pose(x0, y0, gsd * cam.focal_px, yaw), cam)
            assert reason == ""
            wgt = np.clip(img[..., 0] - 45.0, 0, None)
            vv, uu = np.mgrid[0:240, 0:320] + 0.5
            u, v = (wgt * uu).sum() / wgt.sum(), (wgt * vv).sum() / wgt.sum()
            assert u == pytest.approx(160 + east_px / gsd, abs=0.5)
            assert v == pytest.approx(120 - north_px / gsd, abs=0.5)


def test_simulated_frames_match_independent_crops(make_geotiff, tmp_path):
    path = make_geotiff(size=(512, 512), res=0.5, origin=ORIGIN)
    cam = Camera(160, 120, 60.0)
    csv_path = simulate(path, tmp_path / "f", pattern="straight", n_frames=4,
                        alt_m=0.5 * cam.focal_px, size=(160, 120), **_quiet())
    with rasterio.open(path) as src:
        arr = np.moveaxis(src.read(), 0, -1)
        tr, crs = src.transform, src.crs
    rows = _rows(csv_path)
    assert len(rows) == 4

    def luma(a):  # JPEG subsamples chroma even at quality 100: compare luma
        return cv2.cvtColor(np.clip(a, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY).astype(float)

    for r in rows:
        img = luma(_read_rgb(csv_path.parent / r["image"]))
        lat, lon, yaw, gsd = (float(r[k]) for k in ("lat", "lon", "yaw_deg", "gsd_m"))
        exp = luma(_expected_from_gt(arr, tr, crs, lat, lon, yaw, gsd, 0.5, 160, 120))
        assert np.abs(img - exp).mean() < 1.0, r["image"]
        # the check can fail: the truth moved by half a map pixel, or the yaw turned
        lon2, lat2, _ = GEOD.fwd(lon, lat, 90.0, 0.25)
        shifted = luma(_expected_from_gt(arr, tr, crs, lat2, lon2, yaw, gsd, 0.5, 160, 120))
        assert np.abs(img - shifted).mean() > 1.5
        turned = luma(_expected_from_gt(arr, tr, crs, lat, lon, yaw + 2.0, gsd, 0.5, 160, 120))
        assert np.abs(img - turned).mean() > 1.5


def test_deterministic_by_seed(make_geotiff, tmp_path):
    path = make_geotiff(size=(384, 384), res=0.5, origin=ORIGIN)
    kw = dict(pattern="random", n_frames=4, alt_m=(40.0, 60.0), size=(96, 72), seed=5)
    a = simulate(path, tmp_path / "a", **kw).parent
    b = simulate(path, tmp_path / "b", **kw).parent
    c = simulate(path, tmp_path / "c", **{**kw, "seed": 6}).parent
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir()) and len(names) == 5
    for n in names:
        assert (a / n).read_bytes() == (b / n).read_bytes(), n
    assert (a / "flight.csv").read_bytes() != (c / "flight.csv").read_bytes()


def test_csv_reads_with_flight_reader(make_geotiff, tmp_path):
    from mapdb.flight import read_flight

    path = make_geotiff(size=(512, 512), res=0.5, origin=ORIGIN)
    csv_path = simulate(path, tmp_path / "f", n_frames=5, alt_m=50.0, size=(128, 96), seed=1)
    frames = read_flight(csv_path)
    assert len(frames) == 5 and all(f.status is None for f in frames)
    with rasterio.open(path) as src:
        left, bottom, right, top = src.bounds
    for f in frames:
        assert f.gt_lat is not None and f.alt_agl_m == pytest.approx(50.0)
        assert (f.width, f.height) == (128, 96) and f.hfov() == pytest.approx(60.0)
        assert f.gsd() == pytest.approx(2 * 50 * math.tan(math.radians(30)) / 128, rel=1e-4)
        x, y = from_lonlat(f.gt_lon, f.gt_lat, "EPSG:32633")
        assert left < x < right and bottom < y < top
    header = _rows(csv_path)[0].keys()
    for col in ("center_lat", "center_lon", "roll_deg", "pitch_deg", "gsd_m", "jpeg_quality"):
        assert col in header
    assert read_flight(csv_path.parent)[0].name == frames[0].name  # the folder reads as the CSV


def test_tilt_is_true_perspective_and_center_columns(make_geotiff, tmp_path):
    path = make_geotiff(size=(512, 512), res=0.5, origin=ORIGIN)
    csv_path = simulate(path, tmp_path / "f", n_frames=6, alt_m=60.0, size=(128, 96), seed=2,
                        tilt_deg=8.0)
    for r in _rows(csv_path):
        roll, pitch = math.radians(float(r["roll_deg"])), math.radians(float(r["pitch_deg"]))
        assert max(abs(roll), abs(pitch)) <= math.radians(8.0) + 1e-9
        # centre ray Ry(roll) Rx(pitch) z = (cos p sin r, -sin p, cos r cos p) in camera axes
        fwd, right, down = math.sin(pitch), math.cos(pitch) * math.sin(roll), \
            math.cos(roll) * math.cos(pitch)
        az, _, dist = GEOD.inv(float(r["lon"]), float(r["lat"]), float(r["center_lon"]),
                               float(r["center_lat"]))
        assert dist == pytest.approx(60.0 * math.hypot(fwd, right) / down, abs=0.01)
        want = float(r["yaw_deg"]) + math.degrees(math.atan2(right, fwd))
        assert (az - want + 180) % 360 - 180 == pytest.approx(0, abs=0.05)
    # pitched towards the top: rows near the top see farther ground, at a coarser spacing
    cam = Camera(128, 96, 60.0)
    e, n = ground_offsets(cam.rays(), Pose(0, 0, 60.0, 0.0, 0.0, 10.0))
    top_step, bottom_step = np.diff(n[:2, 64])[0], np.diff(n[-2:, 64])[0]
    assert abs(top_step) > abs(bottom_step) * 1.1


def test_an_oblique_camera_pitches_every_frame_and_stays_inside(make_geotiff, tmp_path):
    """pitch_deg: a constant forward pitch (a gimbal at -60 is 30) plus the drawn tilt; the
    footprint, far ahead of the drone, still lies inside the imagery."""
    path = make_geotiff(size=(1024, 1024), res=0.5, origin=ORIGIN)
    csv_path = simulate(path, tmp_path / "f", n_frames=5, alt_m=40.0, size=(128, 96), seed=4,
                        tilt_deg=2.0, pitch_deg=30.0, appearance={})
    rows = _rows(csv_path)
    assert len(rows) == 5
    for r in rows:
        assert 28.0 - 1e-9 <= float(r["pitch_deg"]) <= 32.0 + 1e-9
        assert abs(float(r["roll_deg"])) <= 2.0 + 1e-9
        _, _, ahead = GEOD.inv(float(r["lon"]), float(r["lat"]), float(r["center_lon"]),
                               float(r["center_lat"]))
        assert ahead == pytest.approx(40.0 * math.tan(math.radians(float(r["pitch_deg"]))),
                                      rel=0.05)
    with pytest.raises(InputError, match="45 degrees off nadir"):
        simulate(path, tmp_path / "g", n_frames=2, alt_m=20.0, size=(48, 36), tilt_deg=5.0,
                 pitch_deg=42.0)
    with pytest.raises(InputError, match="horizon"):
        simulate(path, tmp_path / "g", n_frames=2, alt_m=20.0, size=(48, 36), tilt_deg=0.0,
                 pitch_deg=45.0, hfov_deg=120.0)


def test_frames_leaving_the_imagery_are_not_produced(make_geotiff, tmp_path, caplog):
    path = make_geotiff(size=(256, 256), res=0.5, origin=ORIGIN)
    cam = Camera(64, 48, 60.0)
    with rasterio.open(path) as src:
        work = working_crs(src)
        x, y = src.transform @ (5, 128)
        assert render_frame(src, work, Pose(x, y, 30.0, 0.0), cam) == (None, "outside")
    caplog.set_level(logging.INFO, logger="mapdb.simulate")
    csv_path = simulate(path, tmp_path / "f", pattern="straight", length_m=140.0, n_frames=15,
                        alt_m=30.0, size=(64, 48), margin_m=0.0, seed=0, appearance={})
    rows = _rows(csv_path)
    msg = [r.message for r in caplog.records if "skipped" in r.message][-1]
    n_out = int(msg.split("skipped (")[1].split(" outside")[0])
    assert n_out > 0 and len(rows) + n_out == 15
    assert len(list(csv_path.parent.glob("*.jpg"))) == len(rows)
    with rasterio.open(path) as src:
        work = working_crs(src)
        for r in rows:  # every produced frame lies inside the raster
            x, y = from_lonlat(float(r["lon"]), float(r["lat"]), work)
            pose = Pose(float(x), float(y), 30.0, float(r["yaw_deg"]), float(r["roll_deg"]),
                        float(r["pitch_deg"]))
            cols, rws = source_pixels(src, work, pose, cam)
            assert cols.min() >= 0 and cols.max() <= 256 and rws.min() >= 0 and rws.max() <= 256


def test_nodata_frames_are_skipped_and_planned_around(make_geotiff, tmp_path, caplog):
    from conftest import texture

    data = np.maximum(texture(384, 384, 4), 1)
    data[:, 180:200] = 0  # a nodata cross inside the imagery
    data[180:200] = 0
    path = make_geotiff(size=(384, 384), res=0.5, origin=ORIGIN, nodata=0, data=data)
    cam = Camera(64, 48, 60.0)
    with rasterio.open(path) as src:
        work = working_crs(src)
        img, reason = render_frame(src, work, Pose(*(src.transform @ (190, 100)), 25.0, 0.0), cam)
        assert img is None and reason.startswith("nodata")
        # a footprint touching the stripe by a sliver (< 1 %) is still produced
        half = 25.0 * math.tan(math.radians(30)) / 0.5  # footprint half-width, map px
        x, y = src.transform @ (180 - half - 0.2, 100)  # bilinear taps reach the stripe
        img, reason = render_frame(src, work, Pose(x, y, 25.0, 0.0), Camera(256, 192, 60.0))
        assert reason == "" and img[:, -1].mean() < img[:, -4].mean() - 5
    caplog.set_level(logging.INFO, logger="mapdb.simulate")
    csv_path = simulate(path, tmp_path / "f", pattern="lawnmower", n_frames=30, alt_m=25.0,
                        size=(64, 48), **_quiet())
    assert " 0 skipped" in [r.message for r in caplog.records if "skipped" in r.message][-1]
    for r in _rows(csv_path):  # planned inside the largest valid rectangle: never padded
        img = _read_rgb(csv_path.parent / r["image"])
        assert (img.max(axis=-1) < 8).mean() == 0


def test_patterns_spacing_and_heading(make_geotiff, tmp_path):
    path = make_geotiff(size=(512, 512), res=0.5, origin=(300000.0, 5000000.0))
    for pattern, n in (("straight", 20), ("lawnmower", 80), ("random", 40)):
        csv_path = simulate(path, tmp_path / pattern, pattern=pattern, n_frames=n, alt_m=20.0,
                            size=(48, 36), heading_noise_deg=0.0, seed=1, appearance={},
                            speed_mps=8.0, interval_s=0.5)
        rows = _rows(csv_path)
        assert len(rows) == n
        d, az = [], []
        for a, b in zip(rows, rows[1:]):
            fa, ba, dist = GEOD.inv(float(a["lon"]), float(a["lat"]), float(b["lon"]),
                                    float(b["lat"]))
            d.append(dist)
            az.append((fa - float(a["yaw_deg"]) + 180) % 360 - 180)
        d, az = np.array(d), np.array(az)
        assert np.all(d <= 4.0 * 1.01) and np.median(d) == pytest.approx(4.0, rel=0.01)
        straight = d > 3.99  # steps that do not cut a corner: the camera faces the travel
        assert straight.mean() > 0.8 and np.all(np.abs(az[straight]) < 0.1), pattern
        if pattern == "lawnmower":  # at least one turn onto the next leg, facing back
            assert np.ptp([float(r["yaw_deg"]) for r in rows]) > 170
        ts = [r["timestamp"] for r in rows]
        assert ts[0].endswith("Z") and ts == sorted(ts)


def test_epsg4326_input_and_uint16(make_geotiff, tmp_path):
    geo = make_geotiff(name="geo.tif", crs="EPSG:4326", size=(400, 400), res=5e-6,
                       origin=(15.0, 45.1))
    csv_path = simulate(geo, tmp_path / "g", n_frames=3, alt_m=30.0, size=(64, 48))
    with rasterio.open(geo) as src:
        left, bottom, right, top = src.bounds
    for r in _rows(csv_path):
        assert left < float(r["lon"]) < right and bottom < float(r["lat"]) < top
    u16 = make_geotiff(name="u16.tif", size=(256, 256), res=0.5, origin=ORIGIN, dtype="uint16")
    out = simulate(u16, tmp_path / "u", n_frames=2, alt_m=20.0, size=(64, 48), appearance={})
    img = _read_rgb(out.parent / _rows(out)[0]["image"])
    assert img.std() > 10 and img.max() > 100  # stretched, not clipped to black/white


def test_refuses_overwrite_and_bad_inputs(make_geotiff, tmp_path):
    path = make_geotiff(size=(256, 256), res=0.5, origin=ORIGIN)
    kw = dict(n_frames=2, alt_m=20.0, size=(48, 36))
    simulate(path, tmp_path / "f", **kw)
    with pytest.raises(InputError, match="overwrite"):
        simulate(path, tmp_path / "f", **kw)
    simulate(path, tmp_path / "f", overwrite=True, **kw)
    with pytest.raises(InputError, match="too small"):
        simulate(path, tmp_path / "g", n_frames=2, alt_m=500.0, size=(48, 36))
    with pytest.raises(InputError, match="pattern"):
        simulate(path, tmp_path / "g", pattern="zigzag", **kw)
    with pytest.raises(InputError, match="appearance"):
        simulate(path, tmp_path / "g", appearance={"sepia": (0, 1)}, **kw)
    nogeo = make_geotiff(name="nogeo.tif", crs=None)
    with pytest.raises(InputError):
        simulate(nogeo, tmp_path / "g", **kw)


def test_radial_distortion(make_geotiff):
    xu = np.array([0.0, 0.2, 0.5, -0.4])
    yu = np.array([0.0, 0.1, -0.3, 0.35])
    k1 = -0.15
    scale = 1 + k1 * (xu ** 2 + yu ** 2)
    x2, y2 = _undistort(xu * scale, yu * scale, k1)
    assert np.allclose(x2, xu, atol=1e-9) and np.allclose(y2, yu, atol=1e-9)
    path = make_geotiff(size=(384, 384), res=0.5, origin=ORIGIN)
    with rasterio.open(path) as src:
        work = working_crs(src)
        x, y = src.transform @ (192, 192)
        plain, _ = render_frame(src, work, Pose(x, y, 40.0, 0.0), Camera(96, 72, 60.0))
        barrel, _ = render_frame(src, work, Pose(x, y, 40.0, 0.0), Camera(96, 72, 60.0, -0.2))
    assert np.abs(plain[33:39, 45:51] - barrel[33:39, 45:51]).mean() < 2.0  # centre unchanged
    assert np.abs(plain[:8, :8] - barrel[:8, :8]).mean() > 5.0  # corners see farther
    with pytest.raises(InputError, match="folds"):
        Camera(96, 72, 120.0, -0.9).rays()


def test_fitted_reprojection_matches_pyproj(make_geotiff):
    path = make_geotiff(name="geo.tif", crs="EPSG:4326", size=(400, 400), res=5e-6,
                        origin=(15.0, 45.1))
    cam = Camera(200, 150, 70.0, -0.15)
    with rasterio.open(path) as src:
        work = working_crs(src)
        x, y = src.transform @ (200, 200)
        x, y = (float(v) for v in from_lonlat(*(float(v) for v in to_lonlat(x, y, src.crs)), work))
        pose = Pose(x, y, 40.0, 33.0, 7.0, -9.0)
        exact = source_pixels(src, work, pose, cam, exact=True)
        fast = source_pixels(src, work, pose, cam)
    assert np.abs(exact[0] - fast[0]).max() < 1e-3 and np.abs(exact[1] - fast[1]).max() < 1e-3


def test_date_warp_is_smooth_seeded_and_moves_only_the_imagery(tmp_path, make_geotiff):
    """The misregistration between two dates: a smooth field of the asked RMS, the same for a
    seed; the flight's truth (the camera on the map) does not move with it."""
    import csv

    from mapdb.simulate import Warp, simulate

    w = Warp(1.5, 300.0, seed=4)
    x, y = np.meshgrid(np.linspace(0, 3000, 120), np.linspace(0, 3000, 120))
    dx, dy = w.offsets(x, y)
    assert np.sqrt((dx ** 2).mean()) == pytest.approx(1.5, rel=0.35)
    step = 3000 / 119
    slope = Warp.N_WAVES * 1.5 * np.sqrt(2 / Warp.N_WAVES) * 2 * np.pi / (0.7 * 300)
    assert np.abs(np.diff(dx, axis=1)).max() <= slope * step  # smooth: no wave shorter than 0.7 L
    assert np.array_equal(w.offsets(x, y)[0], dx) and not np.array_equal(
        Warp(1.5, 300.0, seed=5).offsets(x, y)[0], dx)
    m = make_geotiff(size=(600, 600), res=0.5)
    kw = dict(pattern="straight", n_frames=2, alt_m=40.0, size=(96, 72), tilt_deg=0.0, seed=2,
              appearance={})
    plain = simulate(m, tmp_path / "plain", **kw)
    warped = simulate(m, tmp_path / "warped", warp_m=3.0, warp_wavelength_m=80.0, **kw)
    a, b = list(csv.DictReader(open(plain))), list(csv.DictReader(open(warped)))
    assert [(r["lat"], r["lon"]) for r in a] == [(r["lat"], r["lon"]) for r in b]
    ia = cv2.imread(str(plain.parent / a[0]["image"])).astype(float)
    ib = cv2.imread(str(warped.parent / b[0]["image"])).astype(float)
    assert np.abs(ia - ib).mean() > 1.0  # the pixels did move
