"""`mapdb eval` on hostile fixes.csv files (#12 §5): a UTF-8 BOM (Excel writes one) and CRLF
lines are read; an `ok` row whose position is not one (empty, NaN, infinite, out of range,
0..360 longitudes, a row torn by a kill) is a bad row: counted (n_bad_rows), warned about and
scored as a frame without a fix, never as a position; files that are not a fixes.csv at all are
one line."""

from __future__ import annotations

import json
import math

import pytest

from .conftest import FIXES_HEADER, cli, error_line, write_fixes

BAD = {  # id -> (lat, lon) written for the first frame
    "nan-lat": ("nan", None),
    "nan-lon": (None, "nan"),
    "lat-above-90": ("91.0", None),
    "lat-below-minus-90": ("-90.5", None),
    "lon-above-180": (None, "181.0"),
    "lon-0-to-360": (None, "345.0"),
    "empty-lat": ("", None),
    "empty-lon": (None, ""),
    "both-empty": ("", ""),
    "inf-lat": ("inf", None),
    "minus-inf-lon": (None, "-inf"),
    "huge-lat": ("1e400", None),
}


def _rows(world, first=None):
    rows = [(r["image"], "ok", r["lat"], r["lon"]) for r in world.rows]
    if first is not None:
        lat, lon = first
        img, st, la, lo = rows[0]
        rows[0] = (img, st, la if lat is None else lat, lo if lon is None else lon)
    return rows


def _eval(world, fixes, tmp_path):
    out = tmp_path / "m.json"
    r = cli("eval", fixes, world.flight, "--json", out)
    assert r.exit_code == 0, r.output
    assert "Traceback" not in r.output
    return r, json.loads(out.read_text())


@pytest.mark.parametrize("bad", list(BAD.values()), ids=[f"eval.evalrows.{k}" for k in BAD])
def test_an_ok_row_without_a_position_is_a_bad_row(bad, world, tmp_path):
    fixes = write_fixes(tmp_path / "f.csv", _rows(world, bad))
    r, m = _eval(world, fixes, tmp_path)
    n = len(world.rows)
    assert m["n_bad_rows"] == 1 and m["n_fixed"] == n - 1 and m["n_nofix"] == 1, m
    assert all(e is None or (math.isfinite(e) and e < 1.0) for e in
               (f["error_m"] for f in m["frames"])), m["frames"]
    bad_frame = [f for f in m["frames"] if f["image"] == world.rows[0]["image"]][0]
    assert bad_frame["status"] == "bad_row" and bad_frame["error_m"] is None
    assert "invalid position" in r.stderr and "1 'ok' row" in r.stderr


@pytest.mark.parametrize("variant", ["bom", "bom-crlf", "crlf"],
                         ids=["eval.evalrows.bom", "eval.evalrows.bom-crlf", "eval.evalrows.crlf"])
def test_bom_and_crlf_are_read(variant, world, tmp_path):
    fixes = write_fixes(tmp_path / "f.csv", _rows(world), bom=variant.startswith("bom"),
                        newline="\r\n" if variant.endswith("crlf") else "\n")
    r, m = _eval(world, fixes, tmp_path)
    assert m["n_fixed"] == len(world.rows) and m["n_bad_rows"] == 0, m
    assert m["recall"]["5"] == 1.0
    assert r.stderr.strip() == ""


@pytest.mark.parametrize("case_id", ["eval.evalrows.all-bad"])
def test_every_row_bad(case_id, world, tmp_path):
    fixes = write_fixes(tmp_path / "f.csv", [(r["image"], "ok", "nan", "") for r in world.rows])
    r, m = _eval(world, fixes, tmp_path)
    assert m["n_bad_rows"] == len(world.rows) and m["n_fixed"] == 0 and m["sr_all"] == 0.0


@pytest.mark.parametrize("case_id", ["eval.evalrows.no-fix-with-nan-is-not-bad"])
def test_a_row_without_a_fix_may_have_no_position(case_id, world, tmp_path):
    rows = _rows(world)
    rows[0] = (rows[0][0], "no_match", "nan", "")
    r, m = _eval(world, write_fixes(tmp_path / "f.csv", rows), tmp_path)
    assert m["n_bad_rows"] == 0 and m["n_fixed"] == len(world.rows) - 1
    assert "invalid position" not in r.stderr


@pytest.mark.parametrize("case_id", ["eval.evalrows.torn-last-row"])
def test_a_row_torn_by_a_kill(case_id, world, tmp_path):
    fixes = write_fixes(tmp_path / "f.csv", _rows(world))
    text = fixes.read_text()
    last = text.rstrip("\n").rsplit("\n", 1)[1]
    fixes.write_text(text.rstrip("\n").rsplit("\n", 1)[0] + "\n" + last.split(",")[0] + ",ok,"
                     + last.split(",")[2][:4])  # image,ok,45.1 and no more
    r, m = _eval(world, fixes, tmp_path)
    assert m["n_bad_rows"] == 1 and m["n_fixed"] == len(world.rows) - 1


@pytest.mark.parametrize("case_id", ["eval.evalrows.header-with-spaces"])
def test_header_cells_with_spaces(case_id, world, tmp_path):
    fixes = write_fixes(tmp_path / "f.csv", _rows(world), bom=True)
    data = fixes.read_bytes().replace(b"image,status,lat,lon", b"image, status, lat, lon", 1)
    fixes.write_bytes(data)
    _, m = _eval(world, fixes, tmp_path)
    assert m["n_fixed"] == len(world.rows)


NOT_FIXES = {
    "empty-file": b"",
    "header-only-other-columns": b"a,b,c\n1,2,3\n",
    "random-bytes": bytes(range(256)) * 8,
    "latin-1-text": ",".join(FIXES_HEADER).encode() + b"\nphoto_\xe9t\xe9.jpg,ok,45,15\n",
    "nul-bytes": ",".join(FIXES_HEADER).encode() + b"\n\x00\x00,ok,1,2\n",
    "non-numeric-lat": ",".join(FIXES_HEADER).encode() + b"\nframe_00000.jpg,ok,north,15\n",
}


@pytest.mark.parametrize("data", list(NOT_FIXES.values()),
                         ids=[f"eval.inputs.{k}" for k in NOT_FIXES])
def test_not_a_fixes_csv_is_one_line(data, world, tmp_path, snap):
    fixes = tmp_path / "f.csv"
    fixes.write_bytes(data)
    s = snap()
    line = error_line(cli("eval", fixes, world.flight, "--json", tmp_path / "m.json"))
    assert str(fixes) in line
    s.assert_unchanged()
