"""fixes.csv written as the flight goes, read back for --resume; rows round-trip."""

from __future__ import annotations

import csv

import pytest

from mapdb.errors import InputError
from mapdb.query.output import FIX_COLUMNS, STAGES, FixWriter, columns, parse_fix, write_fixes
from mapdb.types import Fix, Position, Status


def ok(i: int) -> Fix:
    return Fix(f"f{i}.jpg", Status.OK, lat=48.0 + i * 1e-5, lon=15.0, x=1000.0 + i, y=2000.0,
               crs="EPSG:32633", yaw_deg=12.5, inliers=40, score=40.7, tile=3, ms_total=99.0,
               alt_m=120.25, roll_deg=1.5, pitch_deg=-2.0, ground_lat=48.001, ground_lon=15.001,
               position=Position.CAMERA, sigma_e_m=1.5, sigma_n_m=2.25, cov_en_m2=0.5,
               confidence=0.93, ms={"fine": 12.0})


def test_rows_round_trip(tmp_path):
    fixes = [ok(0), Fix("f1.jpg", Status.NO_MATCH, inliers=7, tile=2, ms_total=50.0), ok(2)]
    path = tmp_path / "fixes.csv"
    write_fixes(fixes, path, profile=True)
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == columns(True) == FIX_COLUMNS + [f"ms_{s}" for s in STAGES]
    assert rows[1]["lat"] == rows[1]["position"] == rows[1]["sigma_e_m"] == ""
    back = [parse_fix(r) for r in rows]
    assert [b.status for b in back] == [Status.OK, Status.NO_MATCH, Status.OK]
    a, b = fixes[0], back[0]
    for k in ("lat", "lon", "x", "y", "alt_m", "sigma_e_m", "confidence", "ground_lat"):
        assert getattr(b, k) == pytest.approx(getattr(a, k), abs=1e-6), k
    assert b.position is Position.CAMERA and b.crs == "EPSG:32633" and b.inliers == 40
    assert not list(tmp_path.glob("*.tmp"))


def test_each_row_is_on_disk_when_written(tmp_path):
    path = tmp_path / "fixes.csv"
    w = FixWriter(path)
    w.write(ok(0))
    lines = path.read_text().splitlines()  # read while the writer is still open
    assert lines[0].split(",") == FIX_COLUMNS and lines[1].startswith("f0.jpg,ok,")
    w.close()


def test_resume_keeps_rows_and_drops_a_torn_line(tmp_path):
    path = tmp_path / "fixes.csv"
    with FixWriter(path) as w:
        w.write(ok(0))
        w.write(ok(1))
    data = path.read_bytes()
    path.write_bytes(data + b"f2.jpg,ok,48.0")  # a kill in the middle of a row
    with FixWriter(path, resume=True) as w:
        assert w.done == {"f0.jpg", "f1.jpg"}
        w.write(ok(2))
    rows = list(csv.DictReader(open(path, newline="")))
    assert [r["image"] for r in rows] == ["f0.jpg", "f1.jpg", "f2.jpg"]
    assert all(r["status"] == "ok" and r["lat"] for r in rows)


def test_resume_refuses_other_columns(tmp_path):
    path = tmp_path / "fixes.csv"
    with FixWriter(path, profile=True) as w:
        w.write(ok(0))
    with pytest.raises(InputError, match="other columns.*--profile"):
        FixWriter(path, profile=False, resume=True)


def test_resume_of_a_missing_or_empty_file_starts_over(tmp_path):
    path = tmp_path / "fixes.csv"
    with FixWriter(path, resume=True) as w:
        assert w.done == set()
        w.write(ok(0))
    assert path.read_text().count("\n") == 2


def test_fixes_schema_matches_the_writer(tmp_path):
    import json
    from pathlib import Path

    jsonschema = pytest.importorskip("jsonschema")
    schema = json.loads((Path(__file__).resolve().parents[1] / "schemas" /
                         "fixes.schema.json").read_text())
    assert set(FIX_COLUMNS) == set(schema["properties"])
    assert set(schema["properties"]["status"]["enum"]) == {s.value for s in Status}
    validator = jsonschema.Draft202012Validator(schema)
    path = tmp_path / "fixes.csv"
    write_fixes([ok(0), Fix("f1.jpg", Status.NO_MATCH, inliers=7, ms_total=5.0, ms={"load": 1.0}),
                 Fix("f2.jpg", Status.UNREADABLE)], path, profile=True)
    numeric = set(FIX_COLUMNS) - {"image", "status", "crs", "position"}
    for row in csv.DictReader(open(path, newline="")):
        obj = {k: (float(v) if (k in numeric or k.startswith("ms_")) else v)
               for k, v in row.items() if v != ""}
        for k in ("inliers", "tile"):
            if k in obj:
                obj[k] = int(obj[k])
        errors = list(validator.iter_errors(obj))
        assert not errors, (row["image"], [e.message for e in errors])


def test_learned_log_round_trips_and_survives_a_kill(tmp_path):
    import dataclasses
    import json

    from mapdb.query.output import LearnedLog, learned_path

    fixes = tmp_path / "fixes.csv"
    path = learned_path(fixes)
    a, b, c, d = ok(1), ok(2), ok(3), ok(4)
    with LearnedLog(fixes) as log:
        log.write(a, None)  # nothing learned: no line, no file
        assert not path.exists()
        log.write(a, {"kappa": [0.1, -0.2, 1e-3, 2e-5, 3e-3, 0.5]})
        log.write(b, {"tilt": [0.0, -3.0]})
        log.write(c, {"tilt": [0.0, -1.0]})
        log.write(d, {"tilt": [0.0, -2.0]})
    with open(path, "a") as f:
        f.write('not json\n{"image": "x", "row": [], "learned": {"kappa": ["a"]}}\n'
                '{"image": "f5.jpg", "learned": {"tilt": [0')  # damaged, wrong values, torn
    moved = dataclasses.replace(c, x=c.x + 1.0)  # c's row is not the one its line was written for
    with LearnedLog(fixes, resume=True, kept=[a, b, moved]) as log:
        assert log.get(a.image) == {"kappa": [0.1, -0.2, 1e-3, 2e-5, 3e-3, 0.5]}  # exact floats
        assert log.get(b.image) == {"tilt": [0.0, -3.0]}
        assert log.get(c.image) is None and log.get(d.image) is None  # stale, or not kept
        log.write(d, {"tilt": [-1.0, 0.0]})
    # the resume rewrote the file: the kept rows' lines, then the new one
    assert [json.loads(ln)["image"] for ln in path.read_text().splitlines()] == \
        [a.image, b.image, d.image]
    LearnedLog(fixes).close()  # a fresh run: the old flight's evidence is gone
    assert not path.exists()
