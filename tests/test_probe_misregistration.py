"""tools/probe_misregistration.py on generated textured rasters: it recovers a known sub-pixel shift
(through the simulator's photometric change and JPEG), reads a shift that lives only in the
georeference in metres with the right sign, and keeps few windows of two unrelated images."""

from __future__ import annotations

import sys

import cv2
import numpy as np
import pytest
from conftest import load_tool, texture

RES = 0.5
ORIGIN = (500000.0, 5000000.0)


@pytest.fixture(scope="module")
def probe():
    mod = load_tool("probe_misregistration")
    yield mod
    sys.modules.pop(mod.__name__, None)


def rich_texture(h: int, w: int, seed: int) -> np.ndarray:
    """conftest's texture plus a 2 px-correlated random field: aerial images have texture at every
    scale, while the bare texture's flat blobs hold only pixel noise, which the control's blur,
    noise and JPEG wipe out (the probe then has nothing to measure there)."""
    rng = np.random.default_rng(seed + 100)
    fine = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 2.0)
    return np.clip(texture(h, w, seed) + (fine / fine.std() * 25)[..., None], 0, 255).astype(np.uint8)


def test_recovers_a_known_subpixel_shift(probe, make_geotiff):
    rgb = rich_texture(384, 384, 3)
    shift = (0.37, -0.81)  # px, x east, y south
    a = make_geotiff("a.tif", size=(384, 384), res=RES, origin=ORIGIN, data=rgb)
    b = make_geotiff("b.tif", size=(384, 384), res=RES, origin=ORIGIN,
                     data=np.clip(np.rint(probe.fourier_shift(rgb.astype(np.float32), *shift)),
                                  0, 255).astype(np.uint8))
    r = probe.probe_pair(a, b, window=64, footprint_m=100.0, control=False)
    field, keep = r["field"], r["keep"]
    assert r["res_m"] == pytest.approx(RES)
    assert keep.sum() >= 0.9 * len(keep) and len(keep) >= 50
    err = np.median(field.fwd[keep], axis=0) - np.array(shift)
    assert np.abs(err).max() < 0.03, err
    s = r["summary"]  # metres, east / north: content moved east and north
    assert s["mean_e"] == pytest.approx(shift[0] * RES, abs=0.02)
    assert s["mean_n"] == pytest.approx(-shift[1] * RES, abs=0.02)
    assert s["spread_rms"] < 0.05 and s["fp_median"] < 0.05

    # The same-date control's photometric change and JPEG on top of the shift.
    imgs = probe.load_pair(a, a)
    ctrl = probe.measure_field(imgs.a, probe.control_image(imgs.a, shift, seed=1), imgs.valid, 64)
    ck = ctrl.kept()
    assert ck.sum() >= 0.9 * len(ck)
    e = np.linalg.norm(ctrl.fwd[ck] - np.array(shift), axis=1)
    assert np.median(e) < 0.05, np.median(e)


def test_shift_in_the_georeference_is_read_in_metres(probe, make_geotiff):
    rgb = rich_texture(320, 320, 4)
    a = make_geotiff("a.tif", size=(320, 320), res=RES, origin=ORIGIN, data=rgb)
    # Same pixels, georeferenced 3 px further east: on A's grid B's content sits 1.5 m east.
    b = make_geotiff("b.tif", size=(320, 320), res=RES, origin=(ORIGIN[0] + 3 * RES, ORIGIN[1]),
                     data=rgb)
    r = probe.probe_pair(a, b, window=64, control=False)
    s = r["summary"]
    assert s["kept"] >= 0.9 * s["n"]
    assert s["mean_e"] == pytest.approx(1.5, abs=0.02)
    assert s["mean_n"] == pytest.approx(0.0, abs=0.02)
    assert s["median"] == pytest.approx(1.5, abs=0.02)


def test_rejects_unrelated_images(probe, make_geotiff):
    a = make_geotiff("a.tif", size=(384, 384), res=RES, origin=ORIGIN, data=rich_texture(384, 384, 5))
    b = make_geotiff("b.tif", size=(384, 384), res=RES, origin=ORIGIN, data=rich_texture(384, 384, 6))
    r = probe.probe_pair(a, b, window=64, control=False)
    keep = r["keep"]
    assert len(keep) >= 50
    assert keep.sum() <= 0.05 * len(keep), (keep.sum(), len(keep))


def test_per_frame_prediction_of_a_perfect_matcher(probe, make_geotiff, tmp_path):
    """Frames rendered from B, fixed by a matcher that is exact on A: each fix is off by minus
    the field, and the per-frame comparison must say the field explains the errors (slope 1,
    no residual); fixes with the wrong sign must not."""
    import csv

    from mapdb import geo

    rgb = rich_texture(384, 384, 7)
    a = make_geotiff("a.tif", size=(384, 384), res=RES, origin=ORIGIN, data=rgb)
    b = make_geotiff("b.tif", size=(384, 384), res=RES, origin=(ORIGIN[0] + 4 * RES, ORIGIN[1]),
                     data=rgb)  # B's content 2 m east of A's
    r = probe.probe_pair(a, b, window=64, control=False)
    crs = r["crs_obj"]
    cx = ORIGIN[0] + np.array([60.0, 90.0, 120.0])
    cy = ORIGIN[1] - np.array([60.0, 100.0, 130.0])
    lon, lat = geo.to_lonlat(cx, cy, crs)
    flight = tmp_path / "flights" / "b-0123456789"
    flight.mkdir(parents=True)
    names = [f"frame_{i:05d}.jpg" for i in range(3)]
    with open(flight / "flight.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image", "alt_agl_m", "hfov_deg", "yaw_deg", "center_lat", "center_lon"])
        for n, la, lo in zip(names, lat, lon):
            w.writerow([n, 60.0, 60.0, 30.0, f"{la:.10f}", f"{lo:.10f}"])
    for sign, name in ((-1.0, "exact.csv"), (1.0, "wrong.csv")):
        flon, flat = geo.to_lonlat(cx + sign * 2.0, cy, crs)
        with open(tmp_path / name, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["image", "status", "ground_lat", "ground_lon"])
            for n, la, lo in zip(names, flat, flon):
                w.writerow([n, "ok", f"{la:.10f}", f"{lo:.10f}"])
    exact = probe.per_frame(r, tmp_path / "exact.csv", tmp_path / "flights", "b")
    assert exact["n"] == 3 and exact["err"] == pytest.approx(2.0, abs=1e-3)
    assert exact["pred"] == pytest.approx(2.0, abs=0.02)
    assert exact["resid"] < 0.02 and exact["slope"] == pytest.approx(1.0, abs=0.01)
    wrong = probe.per_frame(r, tmp_path / "wrong.csv", tmp_path / "flights", "b")
    assert wrong["slope"] == pytest.approx(-1.0, abs=0.01) and wrong["resid"] > 3.9
