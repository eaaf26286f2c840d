"""mapdb.query.output tracks: GeoJSON (a Point per ok fix + the track LineString) and KML, written atomically."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import pytest

from mapdb.query.output import geojson, write_geojson, write_kml
from mapdb.types import Fix

KML = "{http://www.opengis.net/kml/2.2}"


def _ok(i: int, name: str | None = None) -> Fix:
    return Fix(name or f"frame_{i:05d}.jpg", "ok", lat=48.1 + i * 1e-4, lon=15.2 + i * 2e-4,
               x=455000.0 + i, y=5411000.0 - i, crs="EPSG:32633", yaw_deg=90.0 + i, inliers=40 + i,
               score=40.5 + i, tile=i, ms_total=120.0)


def _fixes() -> list[Fix]:
    return [_ok(0), Fix("frame_00001.jpg", "no_match", inliers=3), _ok(2),
            Fix("frame_00003.jpg", "unreadable", message="unreadable: truncated"), _ok(4)]


def test_geojson_has_a_point_per_ok_fix_and_the_track():
    gj = geojson(_fixes())
    assert gj["type"] == "FeatureCollection"
    points = [f for f in gj["features"] if f["geometry"]["type"] == "Point"]
    lines = [f for f in gj["features"] if f["geometry"]["type"] == "LineString"]
    assert [p["properties"]["image"] for p in points] == [
        "frame_00000.jpg", "frame_00002.jpg", "frame_00004.jpg"]
    first = points[0]
    assert first["geometry"]["coordinates"] == [15.2, 48.1]  # GeoJSON is lon, lat
    props = first["properties"]
    assert props["status"] == "ok" and props["inliers"] == 40 and props["yaw_deg"] == 90.0
    assert props["tile"] == 0 and props["crs"] == "EPSG:32633" and props["x"] == 455000.0
    assert len(lines) == 1
    assert lines[0]["geometry"]["coordinates"] == [p["geometry"]["coordinates"] for p in points]
    assert lines[0]["properties"]["frames"] == 3


@pytest.mark.parametrize("n_ok", [0, 1])
def test_geojson_without_a_track(n_ok):
    fixes = [Fix("a.jpg", "no_match")] + [_ok(i) for i in range(n_ok)]
    gj = geojson(fixes)
    assert len(gj["features"]) == n_ok
    assert all(f["geometry"]["type"] == "Point" for f in gj["features"])


def test_write_geojson_is_valid_json_and_atomic(tmp_path):
    out = tmp_path / "track.geojson"
    out.write_text("old contents")  # replaced, not appended to
    write_geojson(_fixes(), out)
    assert json.loads(out.read_text()) == geojson(_fixes())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["track.geojson"]  # no .tmp left


def test_write_kml_parses_with_placemarks(tmp_path):
    out = tmp_path / "track.kml"
    fixes = _fixes() + [_ok(5, name="a&b <c>.jpg")]  # names are escaped
    write_kml(fixes, out)
    root = ET.parse(out).getroot()
    assert root.tag == f"{KML}kml"
    marks = root.findall(f".//{KML}Placemark")
    names = [m.findtext(f"{KML}name") for m in marks]
    assert names == ["frame_00000.jpg", "frame_00002.jpg", "frame_00004.jpg", "a&b <c>.jpg",
                     "track"]
    lon, lat, alt = (float(v) for v in marks[0].findtext(f".//{KML}coordinates").split(","))
    assert (lon, lat, alt) == pytest.approx((15.2, 48.1, 0.0))
    track = marks[-1].findtext(f".//{KML}LineString/{KML}coordinates").split()
    assert len(track) == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["track.kml"]


def test_write_kml_without_fixes_is_still_a_document(tmp_path):
    out = tmp_path / "none.kml"
    write_kml([Fix("a.jpg", "no_match")], out)
    root = ET.parse(out).getroot()
    assert root.find(f"{KML}Document") is not None
    assert root.findall(f".//{KML}Placemark") == []


def test_non_ascii_image_names_round_trip(tmp_path):
    fixes = [_ok(0, name="přelet_0001.jpg"), _ok(1, name="Überflug.jpg")]
    write_kml(fixes, tmp_path / "t.kml")
    write_geojson(fixes, tmp_path / "t.geojson")
    root = ET.fromstring((tmp_path / "t.kml").read_bytes())
    assert root.findall(f".//{KML}Placemark")[0].findtext(f"{KML}name") == "přelet_0001.jpg"
    gj = json.loads((tmp_path / "t.geojson").read_bytes().decode("utf-8"))
    assert gj["features"][1]["properties"]["image"] == "Überflug.jpg"


def test_kml_is_utf8_on_a_machine_whose_locale_is_not(tmp_path, monkeypatch):
    import io

    real = io.text_encoding
    # what Path.write_text resolves encoding=None to on a Latin-1 (e.g. Windows cp1252) machine
    monkeypatch.setattr(io, "text_encoding", lambda enc, *a: "latin-1" if enc is None
                        else real(enc, *a))
    write_kml([_ok(0, name="Überflug.jpg")], tmp_path / "t.kml")
    root = ET.fromstring((tmp_path / "t.kml").read_bytes())
    assert root.findall(f".//{KML}Placemark")[0].findtext(f"{KML}name") == "Überflug.jpg"
