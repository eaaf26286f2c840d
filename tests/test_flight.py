"""Flight input: photo folders (EXIF + DJI XMP), flight CSVs, image loading and bad inputs."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mapdb import flight as flightlog
from mapdb.errors import FlightError, FrameError
from mapdb.flight import (
    FLIGHT_COLUMNS,
    camera_hfov,
    load_image,
    parse_xmp,
    read_flight,
    read_photo_metadata,
    write_flight_csv,
)
from mapdb.types import Frame, Status

SCHEMA = Path(__file__).resolve().parents[1] / "schemas" / "flight.schema.json"

XMP_ELEMENTS = (b'<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF><rdf:Description>'
                b"<drone-dji:RelativeAltitude>+52.50</drone-dji:RelativeAltitude>"
                b"<drone-dji:GimbalYawDegree> -120.5 </drone-dji:GimbalYawDegree>"
                b"<drone-dji:GimbalPitchDegree>-90.0</drone-dji:GimbalPitchDegree>"
                b"</rdf:Description></rdf:RDF></x:xmpmeta>")


def noise_rgb(h: int, w: int, seed: int = 0) -> np.ndarray:
    """Incompressible pixels, so half of a JPEG file cuts into the image data."""
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def dji_like_jpeg(path: Path, size=(120, 80), orientation: int = 1, xmp: bytes = XMP_ELEMENTS,
                  seed: int = 0) -> Path:
    """A JPEG with DJI-style EXIF (model, focal, GPS, time) and XMP."""
    w, h = size
    exif = Image.Exif()
    exif[0x0110] = "FC300S"
    exif[0x0112] = orientation
    ifd = exif.get_ifd(0x8769)
    ifd[0x920A] = 3.61
    ifd[0x9003] = "2020:01:02 03:04:05"
    gps = exif.get_ifd(0x8825)
    gps[1], gps[2] = "S", (46.0, 50.0, 33.3855)
    gps[3], gps[4] = "E", (91.0, 59.0, 40.4156)
    Image.fromarray(noise_rgb(h, w, seed)).save(path, exif=exif, xmp=xmp, quality=90)
    return path


# --------------------------------------------------------------------------- real DJI photos


@pytest.mark.slow
def test_brighton_photos_parse(shared_data):
    folder = shared_data / "brighton" / "images"
    frames = read_flight(folder)
    assert [f.name for f in frames] == [f"DJI_{i:04d}.JPG" for i in range(18, 36)]
    with open(shared_data / "brighton" / "ground_truth.csv", newline="") as f:
        truth = {r["filename"]: r for r in csv.DictReader(f)}
    for fr in frames:
        t = truth[fr.name]
        assert fr.status is None
        assert fr.alt_agl_m == pytest.approx(float(t["rel_alt_m"]), abs=1e-6)
        assert 38 < fr.alt_agl_m < 42
        assert fr.yaw_deg == pytest.approx(float(t["gimbal_yaw_deg"]) % 360, abs=1e-6)
        assert fr.gt_lat == pytest.approx(float(t["lat"]), abs=1e-7)
        assert fr.gt_lon == pytest.approx(float(t["lon"]), abs=1e-7)
        assert (fr.width, fr.height) == (4000, 2250)
        assert fr.gsd() == pytest.approx(0.017, rel=0.10)
        # the XMP gimbal attitude, in mapdb's nadir-relative convention: pitch = gimbal + 90
        assert fr.pitch_deg == pytest.approx(float(t["gimbal_pitch_deg"]) + 90, abs=1e-6)
        assert fr.roll_deg == pytest.approx(float(t["gimbal_roll_deg"]), abs=1e-6)
    # DateTimeOriginal (capture time), not DateTime (rewritten by an editor for DJI_0024..29)
    stamps = [fr.timestamp for fr in frames]
    assert stamps[0] == "2016-06-23T16:31:59" and stamps == sorted(set(stamps))
    meta = read_photo_metadata(frames[0].path)
    assert meta["format"] == "MPO" and meta["model"] == "FC300S"
    assert meta["gimbal_pitch_deg"] == pytest.approx(-89.9)


@pytest.mark.slow
def test_brighton_load_image_mpo_and_truncated_copy(shared_data, tmp_path):
    src = shared_data / "brighton" / "images" / "DJI_0018.JPG"
    frame = read_flight(src)[0]
    small = load_image(frame, max_side=1000)
    assert small.dtype == np.uint8 and small.shape[2] == 3
    assert max(small.shape[:2]) == 1000 and small.shape[0] == pytest.approx(562, abs=1)
    assert 20 < small.mean() < 235 and small.std() > 10  # real content, not a grey fill
    cut = tmp_path / "DJI_0018.JPG"
    data = src.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    bad = read_flight(tmp_path)[0]
    assert bad.status is Status.UNREADABLE and "DJI_0018.JPG" in bad.error
    with pytest.raises(FrameError, match="DJI_0018.JPG: ") as exc:
        load_image(Frame(name=cut.name, path=cut), max_side=1000)
    assert exc.value.status is Status.UNREADABLE


# --------------------------------------------------------------------------- photos


def test_photo_exif_and_xmp_elements(tmp_path):
    dji_like_jpeg(tmp_path / "a.jpg")
    (fr,) = read_flight(tmp_path)
    assert fr.status is None
    assert fr.alt_agl_m == pytest.approx(52.5)
    assert fr.yaw_deg == pytest.approx(239.5)  # -120.5 modulo 360
    assert fr.gt_lat == pytest.approx(-(46 + 50 / 60 + 33.3855 / 3600), abs=1e-7)
    assert fr.gt_lon == pytest.approx(91 + 59 / 60 + 40.4156 / 3600, abs=1e-7)
    assert fr.timestamp == "2020-01-02T03:04:05"
    # FC300S: 6.16 mm sensor width -> focal_px = 3.61 mm * 120 px / 6.16 mm
    assert fr.focal_px == pytest.approx(3.61 * 120 / 6.16)
    assert fr.hfov() == pytest.approx(math.degrees(2 * math.atan(3.08 / 3.61)))


def test_parse_xmp_attribute_and_element_forms():
    attrs = (b'<rdf:Description drone-dji:RelativeAltitude="+39.80" '
             b"drone-dji:GimbalYawDegree='-45' drone-dji:FlightYawDegree=\"+46.00\"/>")
    got = parse_xmp(attrs)
    assert got["rel_alt_m"] == pytest.approx(39.8)
    assert got["gimbal_yaw_deg"] == pytest.approx(-45.0)
    assert got["flight_yaw_deg"] == pytest.approx(46.0)
    assert got["gimbal_pitch_deg"] is None
    got = parse_xmp(XMP_ELEMENTS)
    assert got["rel_alt_m"] == pytest.approx(52.5)
    assert got["gimbal_yaw_deg"] == pytest.approx(-120.5)
    assert parse_xmp(b"")["rel_alt_m"] is None


def test_orientation_rotates_size_image_and_yaw(tmp_path):
    path = dji_like_jpeg(tmp_path / "r.jpg", size=(60, 40), orientation=6)
    (fr,) = read_flight(path)
    assert (fr.width, fr.height) == (40, 60)  # as displayed
    assert fr.yaw_deg == pytest.approx((-120.5 - 90) % 360)
    assert load_image(fr).shape == (60, 40, 3)
    assert load_image(fr, max_side=30).shape == (30, 20, 3)
    # focal_px is orientation-independent, so the displayed hfov uses the displayed width
    assert fr.hfov() == pytest.approx(math.degrees(2 * math.atan(40 / (2 * fr.focal_px))))


def test_load_image_downscales_large_jpeg(tmp_path):
    rgb = np.kron(noise_rgb(64, 100), np.ones((25, 25, 1), np.uint8))  # 1600 x 2500
    path = tmp_path / "big.jpg"
    Image.fromarray(rgb).save(path, quality=95)
    fr = read_flight(path)[0]
    out = load_image(fr, max_side=500)
    assert out.shape == (320, 500, 3)
    # the downscaled image is the photo, not just its size: compare with a plain resize
    ref = np.asarray(Image.fromarray(rgb).resize((500, 320), Image.Resampling.BOX)).astype(float)
    assert np.abs(out.astype(float) - ref).mean() < 12
    assert load_image(fr).shape == (1600, 2500, 3)


def test_photo_without_exif_is_usable_with_unknowns(tmp_path):
    Image.fromarray(noise_rgb(30, 50)).save(tmp_path / "plain.png")
    (fr,) = read_flight(tmp_path)
    assert fr.status is None  # usable: the query needs --gsd or reports no scale
    assert (fr.width, fr.height) == (50, 30)
    assert fr.alt_agl_m is None and fr.yaw_deg is None and fr.hfov() is None and fr.gsd() is None
    assert fr.gt_lat is None
    assert read_photo_metadata(fr.path)["has_exif"] is False
    assert load_image(fr).shape == (30, 50, 3)


def test_truncated_and_garbage_photos_get_unreadable_status(tmp_path):
    good = dji_like_jpeg(tmp_path / "f_01.jpg", size=(400, 300))
    data = good.read_bytes()
    (tmp_path / "f_02.jpg").write_bytes(data[: len(data) // 2])
    (tmp_path / "f_03.png").write_bytes(b"not an image at all")
    frames = read_flight(tmp_path)
    assert [f.name for f in frames] == ["f_01.jpg", "f_02.jpg", "f_03.png"]
    assert frames[0].status is None
    for fr in frames[1:]:
        assert fr.status is Status.UNREADABLE and fr.name in fr.error
        with pytest.raises(FrameError, match=fr.name) as exc:
            load_image(fr)
        assert exc.value.status is Status.UNREADABLE


def test_jpeg_with_trailing_bytes_is_not_truncated(tmp_path):
    path = dji_like_jpeg(tmp_path / "t.jpg")
    path.write_bytes(path.read_bytes() + b"vendor trailer")
    assert read_flight(path)[0].status is None


def test_folder_sorted_naturally_and_non_images_ignored(tmp_path):
    for name in ["img10.png", "img2.png", "img1.PNG"]:
        Image.fromarray(noise_rgb(8, 8)).save(tmp_path / name)
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / ".hidden.png").write_bytes(b"")
    assert [f.name for f in read_flight(tmp_path)] == ["img1.PNG", "img2.png", "img10.png"]


def test_camera_hfov_sources():
    base = dict(width=1200, height=800, raw_width=1200, raw_height=800, model=None, focal_mm=None,
                focal_35mm=None, focal_plane_xres=None, focal_plane_unit=None, exif_width=None)
    assert camera_hfov(base) is None
    # 35 mm equivalent is diagonal-based: horizontal width = 43.27 mm * 1200 / hypot(1200, 800)
    f35 = dict(base, focal_35mm=24.0)
    w35 = 43.27 * 1200 / math.hypot(1200, 800)
    assert camera_hfov(f35) == pytest.approx(math.degrees(2 * math.atan(w35 / 48)))
    # focal plane resolution: 100 px/mm at the 2400 px original, image resized to 1200 px
    fp = dict(f35, focal_mm=10.0, focal_plane_xres=100.0, focal_plane_unit=4, exif_width=2400)
    assert camera_hfov(fp) == pytest.approx(math.degrees(2 * math.atan(600 / 500)))
    # a known sensor width beats both
    table = dict(fp, model="FC6310", focal_mm=8.8)
    assert camera_hfov(table) == pytest.approx(math.degrees(2 * math.atan(6.6 / 8.8)))


# --------------------------------------------------------------------------- flight CSVs


def write_rows(path: Path, header: list[str], rows: list[list[str]]) -> Path:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    return path


def test_csv_relative_paths_values_and_bad_rows(tmp_path, monkeypatch):
    (tmp_path / "frames").mkdir()
    for i in range(4):
        Image.fromarray(noise_rgb(48, 64, i)).save(tmp_path / "frames" / f"f{i}.png")
    write_rows(tmp_path / "flight.csv",
                          ["image", "timestamp", "alt_agl_m", "yaw_deg", "hfov_deg", "focal_px",
                           "lat", "lon", "roll_deg"],
                          [["frames/f0.png", "2024-05-01T10:00:00", "120", "370", "60", "", "48.1",
                            "14.2", "1.5"],
                           ["frames/f1.png", "", "abc", "", "", "", "", "", ""],
                           ["frames/f2.png", "", " 80.5 ", "", "", "500", "", "", ""],
                           ["frames/nope.png", "", "100", "", "", "", "", "", ""],
                           ["frames/f3.png", "", "-5", "", "200", "", "95", "1", ""]])
    monkeypatch.chdir(tmp_path / "frames")  # paths resolve against the CSV, not the cwd
    frames = read_flight(Path("..") / "flight.csv")
    assert [f.name for f in frames] == ["frames/f0.png", "frames/f1.png", "frames/f2.png",
                                        "frames/nope.png", "frames/f3.png"]
    f0, f1, f2, f3, f4 = frames
    assert f0.status is None and (f0.width, f0.height) == (64, 48)
    assert f0.path.resolve() == (tmp_path / "frames" / "f0.png").resolve()
    assert (f0.alt_agl_m, f0.yaw_deg, f0.hfov_deg) == (120.0, 10.0, 60.0)
    assert (f0.gt_lat, f0.gt_lon, f0.timestamp) == (48.1, 14.2, "2024-05-01T10:00:00")
    assert (f0.roll_deg, f0.pitch_deg) == (1.5, 0.0)  # one tilt logged: the other is level
    assert f0.gsd() == pytest.approx(2 * 120 * math.tan(math.radians(30)) / 64)
    assert f1.status is Status.BAD_ROW and f1.error.startswith("flight.csv line 3: alt_agl_m='abc'")
    assert f2.status is None and f2.alt_agl_m == 80.5 and f2.focal_px == 500.0
    assert f2.hfov_deg is None
    assert f2.hfov() == pytest.approx(math.degrees(2 * math.atan(64 / 1000)))
    assert f3.status is Status.MISSING and f3.error.startswith("flight.csv line 5")
    assert "nope.png" in f3.error
    assert f4.status is Status.BAD_ROW and all(k in f4.error for k in ("alt_agl_m", "hfov_deg",
                                                                         "lat"))


def test_csv_without_image_column_names_the_file(tmp_path):
    path = write_rows(tmp_path / "log.csv", ["file", "alt_agl_m"], [["a.png", "100"]])
    with pytest.raises(FlightError, match=r"log\.csv: no 'image' column \(found: file, alt_agl_m"):
        read_flight(path)


@pytest.mark.parametrize("content,match", [
    (b"\xff\xfe\x00garbage\x80\x81", "unreadable flight CSV"),
    (b"image,alt_agl_m\n", "no rows after the header"),
    (b"", "no 'image' column"),
])
def test_unusable_csv_is_one_flight_error(tmp_path, content, match):
    path = tmp_path / "bad.csv"
    path.write_bytes(content)
    with pytest.raises(FlightError, match=match) as info:
        read_flight(path)
    assert "bad.csv" in str(info.value) and "\n" not in str(info.value)


def test_whole_flight_errors(tmp_path):
    with pytest.raises(FlightError, match="no such file or folder"):
        read_flight(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "readme.txt").write_text("no photos")
    with pytest.raises(FlightError, match="empty: no photos"):
        read_flight(tmp_path / "empty")
    (tmp_path / "x.kml").write_text("<kml/>")
    with pytest.raises(FlightError, match="not a flight mapdb reads"):
        read_flight(tmp_path / "x.kml")


def test_write_flight_csv_round_trip_and_folder_with_flight_csv(tmp_path):
    Image.fromarray(noise_rgb(20, 30)).save(tmp_path / "a.png")
    Image.fromarray(noise_rgb(20, 30, 1)).save(tmp_path / "b.png")
    rows = [dict(image="a.png", alt_agl_m=123.456789012345, yaw_deg=1 / 3, hfov_deg=60.0,
                 lat=48.123456789012, lon=14.987654321098, roll_deg=0.5),
            dict(image=Path("b.png"), focal_px=800.0, pitch_deg=-2.0, timestamp=None)]
    write_flight_csv(rows, tmp_path / flightlog.FLIGHT_CSV_NAME)
    with open(tmp_path / "flight.csv", newline="") as f:
        header = next(csv.reader(f))
    assert header == FLIGHT_COLUMNS + ["roll_deg", "pitch_deg"]
    a, b = read_flight(tmp_path)  # a folder holding flight.csv is read as that CSV
    assert a.alt_agl_m == rows[0]["alt_agl_m"] and a.gt_lat == rows[0]["lat"]  # exact floats
    assert a.yaw_deg == 1 / 3 and b.focal_px == 800.0 and b.timestamp is None
    with pytest.raises(FlightError, match="no 'image'"):
        write_flight_csv([dict(alt_agl_m=1.0)], tmp_path / "x.csv")


# --------------------------------------------------------------------------- schema


def test_schema_matches_the_reader():
    schema = json.loads(SCHEMA.read_text())
    assert schema["$schema"].endswith("2020-12/schema")
    assert schema["required"] == ["image"]
    assert set(FLIGHT_COLUMNS) <= set(schema["properties"])
    for col, (lo, hi, lo_inc, hi_inc) in flightlog.CSV_RANGES.items():
        prop = schema["properties"][col]
        assert prop["type"] == "number"
        lo_key = "minimum" if lo_inc else "exclusiveMinimum"
        hi_key = "maximum" if hi_inc else "exclusiveMaximum"
        assert prop.get(lo_key, -math.inf) == lo, col
        assert prop.get(hi_key, math.inf) == hi, col


def test_schema_agrees_with_reader_on_rows(tmp_path):
    jsonschema = pytest.importorskip("jsonschema")
    validator = jsonschema.Draft202012Validator(json.loads(SCHEMA.read_text()))
    Image.fromarray(noise_rgb(8, 8)).save(tmp_path / "a.png")
    cases = [dict(alt_agl_m="100", lat="90", lon="-180"), dict(alt_agl_m="0"),
             dict(hfov_deg="180"), dict(lat="-90.5", lon="0"), dict(yaw_deg="-725"),
             dict(focal_px="-1"), dict(lat="10")]
    for cells in cases:
        write_rows(tmp_path / "f.csv", ["image", *cells], [["a.png", *cells.values()]])
        (fr,) = read_flight(tmp_path / "f.csv")
        obj = {"image": "a.png", **{k: float(v) for k, v in cells.items()}}
        assert validator.is_valid(obj) == (fr.status is None), cells


def test_the_attitude_sigma_column_is_read_and_checked(tmp_path):
    Image.fromarray(noise_rgb(8, 8)).save(tmp_path / "a.png")
    write_rows(tmp_path / "f.csv", ["image", "roll_deg", "pitch_deg", "attitude_sigma_deg"],
               [["a.png", "1", "2", "0.2"], ["a.png", "1", "2", "0"], ["a.png", "1", "2", ""]])
    good, zero, empty = read_flight(tmp_path / "f.csv")
    assert good.status is None and good.attitude_sigma_deg == 0.2
    assert zero.status is Status.BAD_ROW and "attitude_sigma_deg" in zero.error
    assert empty.status is None and empty.attitude_sigma_deg is None
