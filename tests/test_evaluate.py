"""Evaluation: the paper's metrics at their boundaries, the all-frames figures, files, plots."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest
from pyproj import Geod

from mapdb import evaluate as ev
from mapdb.errors import FlightError, InputError

GEOD = Geod(ellps="WGS84")
LAT0, LON0 = 45.1, 15.0
COLS = ["image", "status", "lat", "lon", "x", "y", "crs", "yaw_deg", "inliers", "score", "tile",
        "ms_total"]


def _offset(dist_m: float, az: float = 37.0) -> tuple[float, float]:
    lon, lat, _ = GEOD.fwd(LON0, LAT0, az, dist_m)
    return lat, lon


def _fix(name, dist=None, status="ok", ms=100.0, tile=3, **extra):
    lat, lon = _offset(dist) if dist is not None else ("", "")
    row = dict(image=name, status=status if dist is not None else status, lat=lat, lon=lon, x="",
               y="", crs="", yaw_deg="", inliers=50, score=0.5, tile=tile, ms_total=ms)
    row.update(extra)
    return row


def _write_fixes(path, rows, extra_cols=()):
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, COLS + list(extra_cols))
        w.writeheader()
        for r in rows:
            w.writerow(r)
    return path


def _write_flight(path, names, lat=LAT0, lon=LON0, extra=None):
    from mapdb.flight import write_flight_csv

    rows = [dict(image=n, timestamp="", alt_agl_m=100.0, yaw_deg=0.0, hfov_deg=60.0, focal_px="",
                 lat=lat, lon=lon, **(extra or {}).get(n, {})) for n in names]
    write_flight_csv(rows, path)
    return path


DISTS = [0.0, 10.0, 24.999, 25.0, 30.0, 50.0, 50.001, 100.0]


def _case(tmp_path):
    rows = [_fix(f"f{i}.jpg", d) for i, d in enumerate(DISTS)]
    rows.append(_fix("nofix.jpg", None, status="no_match"))
    fixes = ev.read_fixes(_write_fixes(tmp_path / "fixes.csv", rows))
    truth = {r["image"]: (LAT0, LON0) for r in rows}
    truth["never_queried.jpg"] = (LAT0, LON0)
    return fixes, truth


def test_boundaries_exactly_as_the_paper(tmp_path):
    fixes, truth = _case(tmp_path)
    per = ev.frame_errors(fixes, truth)
    assert [p["error_m"] for p in per[:8]] == pytest.approx(DISTS, abs=1e-6)
    assert per[8]["error_m"] is None and per[9]["status"] == "missing"
    m = ev.metrics(per, fixes)
    assert (m["n_frames"], m["n_fixed"], m["n_nofix"], m["n_missing"]) == (10, 8, 2, 1)
    # success < 25 (24.999 yes, 25 no); drift > 50 (50 no, 50.001 yes)
    assert m["n_success"] == 3 and m["n_drift"] == 2
    nondrift = [0.0, 10.0, 24.999, 25.0, 30.0, 50.0]
    assert m["sr_paper"] == pytest.approx(3 / 6)
    assert m["mle_paper_m"] == pytest.approx(sum(nondrift) / 6, abs=1e-6)
    assert m["sr_all"] == pytest.approx(3 / 10)
    # recall@r: error <= r, over all frames
    assert m["recall"] == pytest.approx({"5": 0.1, "10": 0.2, "25": 0.4, "50": 0.6})
    assert m["median_m"] == pytest.approx(27.5, abs=1e-6)
    assert m["mean_m"] == pytest.approx(sum(DISTS) / 8, abs=1e-6)
    assert m["fps"] == pytest.approx(10.0) and m["ms_mean"] == pytest.approx(100.0)
    assert "retrieval_recall" not in m


def test_empty_and_all_nofix_are_well_formed(tmp_path):
    m = ev.metrics([])
    assert m["n_frames"] == 0 and m["sr_all"] is None and m["sr_paper"] is None
    assert m["mle_paper_m"] is None and m["median_m"] is None and m["fps"] is None
    assert m["recall"] == {"5": None, "10": None, "25": None, "50": None}
    truth = {"a.jpg": (LAT0, LON0), "b.jpg": (LAT0, LON0)}
    per = ev.frame_errors([], truth)
    m = ev.metrics(per, [])
    assert m["n_frames"] == 2 and m["n_missing"] == 2 and m["sr_all"] == 0.0
    assert m["sr_paper"] is None and m["mle_paper_m"] is None
    rows = [_fix("a.jpg", None, status="no_match"), _fix("b.jpg", None, status="unreadable")]
    fixes = ev.read_fixes(_write_fixes(tmp_path / "fx.csv", rows))
    m = ev.metrics(ev.frame_errors(fixes, truth), fixes)
    assert (m["n_fixed"], m["n_nofix"], m["sr_all"], m["recall"]["50"]) == (0, 2, 0.0, 0.0)
    for text in (ev.format_metrics(m), ev.format_metrics(ev.metrics([]))):
        assert "frames" in text and "-" in text


def test_status_not_ok_is_no_fix_even_with_coordinates(tmp_path):
    lat, lon = _offset(3.0)
    rows = [dict(_fix("a.jpg", 3.0), status="low_score", lat=lat, lon=lon)]
    fixes = ev.read_fixes(_write_fixes(tmp_path / "fx.csv", rows))
    per = ev.frame_errors(fixes, {"a.jpg": (LAT0, LON0)})
    assert per[0]["error_m"] is None and ev.metrics(per)["sr_all"] == 0.0


def test_read_fixes_parses_and_rejects(tmp_path):
    rows = [_fix("a.jpg", 5.0, ms_load=1.5, ms_fine=20.0), _fix("b.jpg", None, status="no_match")]
    path = _write_fixes(tmp_path / "fx.csv", rows, extra_cols=("ms_load", "ms_fine"))
    fixes = ev.read_fixes(path)
    assert isinstance(fixes[0]["lat"], float) and fixes[1]["lat"] is None
    assert fixes[0]["tile"] == 3 and fixes[0]["ms_load"] == 1.5
    m = ev.metrics(ev.frame_errors(fixes, {"a.jpg": (LAT0, LON0), "b.jpg": (LAT0, LON0)}), fixes)
    assert m["ms_stages"] == {"fine": 20.0, "load": 1.5}
    with pytest.raises(InputError, match="not found"):
        ev.read_fixes(tmp_path / "nope.csv")
    (tmp_path / "bad.csv").write_text("image,lat\na,1\n")
    with pytest.raises(InputError, match="missing column"):
        ev.read_fixes(tmp_path / "bad.csv")
    (tmp_path / "bad2.csv").write_text("image,status,lat,lon\na,ok,north,1\n")
    with pytest.raises(InputError, match="line 2"):
        ev.read_fixes(tmp_path / "bad2.csv")


def test_basename_fallback_and_unscored_rows(tmp_path):
    rows = [_fix("photos/a.jpg", 4.0), _fix("zzz.jpg", 4.0)]
    fixes = ev.read_fixes(_write_fixes(tmp_path / "fx.csv", rows))
    per = ev.frame_errors(fixes, {"a.jpg": (LAT0, LON0)})
    assert len(per) == 1 and per[0]["error_m"] == pytest.approx(4.0)


def test_evaluate_files_json_multi_flight_and_tiles(tmp_path):
    a = _write_flight(tmp_path / "a.csv", ["a1.jpg", "a2.jpg"],
                      extra={"a1.jpg": {"gt_tile": "3;4"}, "a2.jpg": {"gt_tile": "9"}})
    b = _write_flight(tmp_path / "b.csv", ["b1.jpg", "b2.jpg"])
    rows = [_fix("a1.jpg", 5.0, tile=4), _fix("a2.jpg", 60.0, tile=3), _fix("b1.jpg", 20.0),
            _fix("b2.jpg", None, status="no_match"), _fix("other.jpg", 1.0)]
    fixes = _write_fixes(tmp_path / "fixes.csv", rows)
    out = tmp_path / "m" / "metrics.json"
    m = ev.evaluate_files(fixes, [a, b], json_out=out)
    assert m["n_frames"] == 4 and m["n_unscored"] == 1 and m["n_success"] == 2
    assert m["sr_all"] == pytest.approx(0.5) and m["sr_paper"] == pytest.approx(1.0)
    assert m["retrieval_recall"] == {"1": 0.5}  # a1's tile 4 is true, a2's tile 3 is not
    assert set(m["per_flight"]) == {str(a), str(b)}
    assert m["per_flight"][str(a)]["n_drift"] == 1 and m["per_flight"][str(b)]["n_nofix"] == 1
    data = json.loads(out.read_text())  # strict JSON: no NaN
    assert data["sr_all"] == pytest.approx(0.5) and len(data["frames"]) == 4
    assert data["frames"][0]["gt_tile"] == [3, 4]
    text = ev.format_metrics(m)
    assert "0.50" in text and "tile recall" in text and "frames/s" in text
    with pytest.raises(InputError, match="no image name matches"):
        ev.evaluate_files(_write_fixes(tmp_path / "f2.csv", [_fix("x.jpg", 1.0)]), [a])


def test_candidates_give_recall_at_k(tmp_path):
    rows = [_fix("a.jpg", 1.0, candidates="7;8;3", gt_tile="3"),
            _fix("b.jpg", 1.0, candidates="1;2;3;4;5;6", gt_tile="6"),
            _fix("c.jpg", 1.0, candidates="2", gt_tile="2")]
    fixes = ev.read_fixes(_write_fixes(tmp_path / "fx.csv", rows, ("candidates", "gt_tile")))
    truth = {r["image"]: (LAT0, LON0) for r in rows}
    rr = ev.metrics(ev.frame_errors(fixes, truth))["retrieval_recall"]
    assert rr == pytest.approx({"1": 1 / 3, "5": 2 / 3, "10": 1.0})


def test_ground_truth_requires_positions(tmp_path):
    path = _write_flight(tmp_path / "f.csv", ["a.jpg", "b.jpg"])
    assert ev.ground_truth(path) == {"a.jpg": (LAT0, LON0), "b.jpg": (LAT0, LON0)}
    nogt = _write_flight(tmp_path / "g.csv", ["a.jpg"], lat=None, lon=None)
    with pytest.raises(FlightError, match="ground truth"):
        ev.ground_truth(nogt)


def test_markdown_table():
    good = dict(sr_all=0.8, sr_paper=0.9, mle_paper_m=12.0)
    bad = dict(sr_all=0.4, sr_paper=0.6, mle_paper_m=20.0)
    t = ev.markdown_table({"ours": {"T.1": good, "T.2": bad}, "sift": {"T.1": bad}},
                          ["T.1", "T.2"])
    lines = t.splitlines()
    assert lines[0] == "| Method | T.1 | T.2 | Avg. |"
    assert lines[2] == "| ours | 0.80 (0.90) / 12.00 | 0.40 (0.60) / 20.00 | 0.60 (0.75) / 16.00 |"
    assert lines[3] == "| sift | 0.40 (0.60) / 20.00 | - | - |"
    assert "SR_all" in t and "non-drift" in t


def test_plots_write_pngs(tmp_path, make_geotiff):
    from mapdb.geo import to_lonlat

    fixes, truth = _case(tmp_path)
    per = ev.frame_errors(fixes, truth)
    for p in ev.plot(per, tmp_path / "plain"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000
    lon, lat = (float(v) for v in to_lonlat(500064.0, 4999936.0, "EPSG:32633"))
    near = {k: (lat, lon) for k in truth}
    per = ev.frame_errors(fixes, near)  # fixes land ~LAT0/LON0: far away, still plotted
    tif = make_geotiff(size=(256, 256), res=0.5)
    paths = ev.plot(per, tmp_path / "map", map_path=tif)
    assert [p.name for p in paths] == ["track.png", "error_cdf.png", "error_along_track.png"]
    assert all(p.stat().st_size > 5000 for p in paths)
    assert len(ev.plot([], tmp_path / "empty")) == 3
    (tmp_path / "pack.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 64)
    assert len(ev.plot(per, tmp_path / "pack", map_path=tmp_path / "pack.h5")) == 3


def test_module_never_imports_models():
    code = ("import sys, mapdb.evaluate; "
            "bad = {'torch', 'faiss', 'h5py'} & set(sys.modules); "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_silent_drift_is_a_drift_outside_its_own_ellipse():
    from mapdb.evaluate import metrics, silent_drift

    wide = {"error_m": 80.0, "err_en": (80.0, 0.0), "cov_en": ((40.0 ** 2, 0), (0, 40.0 ** 2))}
    tight = {"error_m": 80.0, "err_en": (80.0, 0.0), "cov_en": ((5.0 ** 2, 0), (0, 5.0 ** 2))}
    bare = {"error_m": 80.0}
    near = {"error_m": 10.0, "err_en": (10.0, 0.0), "cov_en": ((1.0, 0), (0, 1.0))}
    assert not silent_drift(wide)  # 2 sigma off: it said so
    assert silent_drift(tight) and silent_drift(bare)
    assert not silent_drift(near)  # not a drift at all, however overconfident
    m = metrics([wide, tight, bare, near, {"error_m": None}])
    assert m["n_drift"] == 3 and m["n_silent"] == 2
