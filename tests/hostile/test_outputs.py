"""Every output option of every command, aimed where it would fail or destroy something: a
folder, a missing or unwritable folder (immutable even for root), an existing file without
--overwrite, an input (the GeoTIFF, the pack, the flight CSV, one of its photos; through a
symlink or a hard link too), another output of the same run. Each is refused before any work
with one line naming the option and the file, and nothing is left behind or changed (#12 §1,
§5). A few cases are correct results instead (a missing folder that the command makes)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from .conftest import cli, error_line

# A case: (world, tmp_path, lock) -> (args, text the line must hold); ids: command.class.detail


def _dir(t: Path, name: str = "adir") -> Path:
    (t / name).mkdir(exist_ok=True)
    return t / name


def _file(t: Path, name: str = "afile.txt") -> Path:
    (t / name).write_text("keep me\n")
    return t / name


def _ro(t: Path, lock, name: str = "ro") -> Path:
    d = _dir(t, name)
    return lock(d)


def _symlink(t: Path, target: Path, name: str) -> Path:
    (t / name).symlink_to(target)
    return t / name


def _copy(src: Path, dst: Path) -> Path:
    shutil.copy(src, dst)
    return dst


def B(w, *args):  # build
    return ["build", w.tif, "--tile-px", 128, "--threads", 1, *args]


def Q(w, *args):  # query
    return ["query", w.pack, w.flight, *args]


def E(w, *args, fixes=None, flight=None):  # eval
    return ["eval", fixes or w.fixes, flight or w.flight, *args]


def R(w, t, *args):  # run over an empty folder
    _dir(t, "live")
    return ["run", w.pack, "--source", t / "live", "--stop-after-idle", 0, *args]


CASES = [
    # -- build -o --------------------------------------------------------------------------
    ("build.outputs.is-a-folder", lambda w, t, L: (B(w, "-o", _dir(t)), "is a folder")),
    ("build.outputs.folder-missing", lambda w, t, L: (B(w, "-o", t / "no" / "p.h5"),
                                                      "does not exist")),
    ("build.outputs.parent-is-a-file", lambda w, t, L: (B(w, "-o", _file(t) / "p.h5"),
                                                        "a file has that name")),
    ("build.outputs.folder-unwritable", lambda w, t, L: (B(w, "-o", _ro(t, L) / "p.h5"),
                                                         "not writable")),
    ("build.outputs.is-the-geotiff", lambda w, t, L: (B(w, "-o", w.tif, "--overwrite"),
                                                      "is an input")),
    ("build.outputs.symlink-to-geotiff", lambda w, t, L: (
        B(w, "-o", _symlink(t, w.tif, "l.h5"), "--overwrite"), "is an input")),
    ("build.outputs.hardlink-to-geotiff", lambda w, t, L: (
        ["build", _copy(w.tif, t / "in.tif"), "--tile-px", 128, "-o", _link(t / "in.tif", t / "h.h5"),
         "--overwrite"], "is an input")),
    ("build.outputs.exists", lambda w, t, L: (B(w, "-o", _copy(w.pack, t / "p.h5")),
                                              "exists; pass --overwrite")),
    ("build.outputs.exists-read-only", lambda w, t, L: (
        B(w, "-o", L(_copy(w.pack, t / "p.h5")), "--overwrite"), "cannot be written")),
    ("build.outputs.partial-is-a-folder", lambda w, t, L: (
        B(w, "-o", t / "p.h5") if _dir(t, "p.h5.partial") else None, "is a folder")),
    ("build.outputs.is-the-dem", lambda w, t, L: (
        B(w, "-o", _copy(w.tif, t / "dem.tif"), "--dem", t / "dem.tif", "--overwrite"),
        "is an input")),
    # -- query: -o, --geojson, --kml, --gpx, --track -----------------------------------------
    *[(f"query.outputs.{opt.strip('-')}-is-a-folder",
       lambda w, t, L, opt=opt: (Q(w, "-o", t / "f.csv", opt, _dir(t)) if opt != "-o" else
                                 Q(w, "-o", _dir(t)), f"{opt} ")) for opt in
      ("-o", "--geojson", "--kml", "--gpx", "--track")],
    *[(f"query.outputs.{opt.strip('-')}-folder-missing",
       lambda w, t, L, opt=opt: (Q(w, "-o", t / "f.csv", opt, t / "no" / "x") if opt != "-o" else
                                 Q(w, "-o", t / "no" / "f.csv"), "does not exist"))
      for opt in ("-o", "--geojson", "--kml", "--gpx", "--track")],
    *[(f"query.outputs.{opt.strip('-')}-folder-unwritable",
       lambda w, t, L, opt=opt: (Q(w, "-o", t / "f.csv", opt, _ro(t, L) / "x") if opt != "-o" else
                                 Q(w, "-o", _ro(t, L) / "f.csv"), "not writable"))
      for opt in ("-o", "--geojson", "--kml", "--gpx", "--track")],
    ("query.outputs.o-is-the-pack", lambda w, t, L: (Q(w, "-o", w.pack, "--overwrite"),
                                                     "is an input")),
    ("query.outputs.o-is-the-flight-csv", lambda w, t, L: (Q(w, "-o", w.flight, "--overwrite"),
                                                           "is an input")),
    ("query.outputs.o-is-a-photo", lambda w, t, L: (Q(w, "-o", w.photo, "--overwrite"),
                                                    "flight's photos")),
    ("query.outputs.geojson-is-the-pack", lambda w, t, L: (
        Q(w, "-o", t / "f.csv", "--geojson", w.pack, "--overwrite"), "is an input")),
    ("query.outputs.kml-symlink-to-flight-csv", lambda w, t, L: (
        Q(w, "-o", t / "f.csv", "--kml", _symlink(t, w.flight, "t.kml"), "--overwrite"),
        "is an input")),
    ("query.outputs.gpx-symlink-to-photo", lambda w, t, L: (
        Q(w, "-o", t / "f.csv", "--gpx", _symlink(t, w.photo, "t.gpx"), "--overwrite"),
        "flight's photos")),
    ("query.outputs.track-is-the-conf-file", lambda w, t, L: (
        Q(w, "-o", t / "f.csv", "--conf", _conf(t), "--track", t / "conf.json", "--overwrite"),
        "is an input")),
    ("query.outputs.geojson-is-o", lambda w, t, L: (
        Q(w, "-o", t / "f.csv", "--geojson", t / "f.csv"), "the same file")),
    ("query.outputs.kml-is-geojson", lambda w, t, L: (
        Q(w, "-o", t / "f.csv", "--geojson", t / "t.x", "--kml", t / "t.x"), "the same file")),
    ("query.outputs.gpx-is-o-by-another-name", lambda w, t, L: (
        Q(w, "-o", t / "f.csv", "--gpx", t / "." / "sub" / ".." / "f.csv") if _dir(t, "sub")
        else None, "the same file")),
    ("query.outputs.track-is-o", lambda w, t, L: (
        Q(w, "-o", t / "f.csv", "--track", t / "f.csv"), "the same file")),
    ("query.outputs.track-symlink-to-gpx", lambda w, t, L: (
        Q(w, "-o", t / "f.csv", "--gpx", t / "t.gpx", "--track", _symlink(t, t / "t.gpx", "l")),
        "the same file")),
    ("query.outputs.o-exists", lambda w, t, L: (Q(w, "-o", _file(t, "f.csv")), "--overwrite")),
    ("query.outputs.o-exists-read-only", lambda w, t, L: (
        Q(w, "-o", L(_file(t, "f.csv")), "--overwrite"), "cannot be written")),
    ("query.outputs.resume-o-read-only", lambda w, t, L: (
        Q(w, "-o", L(_file(t, "f.csv")), "--resume"), "cannot be written")),
    # -- flight -o ----------------------------------------------------------------------------
    ("flight.outputs.is-a-folder", lambda w, t, L: (["flight", w.flight, "-o", _dir(t)],
                                                    "is a folder")),
    ("flight.outputs.folder-unwritable", lambda w, t, L: (
        ["flight", w.flight, "-o", _ro(t, L) / "f.csv"], "not writable")),
    ("flight.outputs.parent-is-a-file", lambda w, t, L: (
        ["flight", w.flight, "-o", _file(t) / "f.csv"], "a file has that name")),
    ("flight.outputs.is-the-flight", lambda w, t, L: (
        ["flight", w.flight, "-o", w.flight, "--overwrite"], "is an input")),
    ("flight.outputs.is-a-photo", lambda w, t, L: (
        ["flight", w.flight, "-o", w.photo, "--overwrite"], "flight's photos")),
    ("flight.outputs.exists", lambda w, t, L: (["flight", w.flight, "-o", _file(t, "f.csv")],
                                               "--overwrite")),
    # -- simulate -o (a folder) ---------------------------------------------------------------
    ("simulate.outputs.is-a-file", lambda w, t, L: (
        ["simulate", w.tif, "-o", _file(t), "--frames", 2], "is a file")),
    ("simulate.outputs.under-a-file", lambda w, t, L: (
        ["simulate", w.tif, "-o", _file(t) / "sub", "--frames", 2], "is a file, not a folder")),
    ("simulate.outputs.folder-unwritable", lambda w, t, L: (
        ["simulate", w.tif, "-o", _ro(t, L), "--frames", 2], "not writable")),
    ("simulate.outputs.parent-unwritable", lambda w, t, L: (
        ["simulate", w.tif, "-o", _ro(t, L) / "new" / "fl", "--frames", 2], "not writable")),
    ("simulate.outputs.holds-a-flight", lambda w, t, L: (
        ["simulate", w.tif, "-o", w.flight.parent, "--frames", 2], "--overwrite")),
    ("simulate.outputs.input-is-its-flight-csv", lambda w, t, L: (
        ["simulate", _copy(w.tif, _dir(t, "fl") / "flight.csv"), "-o", t / "fl", "--frames", 2,
         "--overwrite"], "is an input")),
    # -- demo -o (a folder) -------------------------------------------------------------------
    ("demo.outputs.is-a-file", lambda w, t, L: (["demo", "-o", _file(t)], "is a file")),
    ("demo.outputs.under-a-file", lambda w, t, L: (["demo", "-o", _file(t) / "d"],
                                                   "is a file, not a folder")),
    ("demo.outputs.folder-unwritable", lambda w, t, L: (["demo", "-o", _ro(t, L)],
                                                        "not writable")),
    ("demo.outputs.parent-unwritable", lambda w, t, L: (["demo", "-o", _ro(t, L) / "d"],
                                                        "not writable")),
    # -- eval --json / --plots ----------------------------------------------------------------
    ("eval.outputs.json-is-a-folder", lambda w, t, L: (E(w, "--json", _dir(t)), "is a folder")),
    ("eval.outputs.json-folder-unwritable", lambda w, t, L: (
        E(w, "--json", _ro(t, L) / "m.json"), "not writable")),
    ("eval.outputs.json-is-the-fixes", lambda w, t, L: (
        E(w, "--json", _copy(w.fixes, t / "fx.csv"), fixes=t / "fx.csv"), "is an input")),
    ("eval.outputs.json-is-the-flight", lambda w, t, L: (E(w, "--json", w.flight),
                                                         "is an input")),
    ("eval.outputs.json-is-a-photo", lambda w, t, L: (E(w, "--json", w.photo),
                                                      "flight's photos")),
    ("eval.outputs.json-symlink-to-fixes", lambda w, t, L: (
        E(w, "--json", _symlink(t, w.fixes, "m.json")), "is an input")),
    ("eval.outputs.json-is-the-map", lambda w, t, L: (
        E(w, "--json", _copy(w.tif, t / "m.tif"), "--map", t / "m.tif"), "is an input")),
    ("eval.outputs.json-is-a-plot", lambda w, t, L: (
        E(w, "--json", t / "p" / "track.png", "--plots", t / "p"), "the same file")),
    ("eval.outputs.json-read-only", lambda w, t, L: (
        E(w, "--json", L(_file(t, "m.json"))), "cannot be written")),
    ("eval.outputs.plots-is-a-file", lambda w, t, L: (E(w, "--plots", _file(t)), "is a file")),
    ("eval.outputs.plots-unwritable", lambda w, t, L: (E(w, "--plots", _ro(t, L)),
                                                       "not writable")),
    ("eval.outputs.plots-under-a-file", lambda w, t, L: (E(w, "--plots", _file(t) / "p"),
                                                         "is a file, not a folder")),
    ("eval.outputs.plots-hold-the-fixes", lambda w, t, L: (
        E(w, "--plots", t, fixes=_copy(w.fixes, t / "error_cdf.png")), "is an input")),
    # -- run --fixes / --geojson / --kml / --gpx / --stats ------------------------------------
    ("run.outputs.fixes-is-a-folder", lambda w, t, L: (R(w, t, "--fixes", _dir(t)),
                                                       "is a folder")),
    ("run.outputs.geojson-folder-unwritable", lambda w, t, L: (
        R(w, t, "--geojson", _ro(t, L) / "t.geojson"), "not writable")),
    ("run.outputs.stats-is-the-pack", lambda w, t, L: (R(w, t, "--stats", w.pack, "--overwrite"),
                                                       "is an input")),
    ("run.outputs.fixes-is-geojson", lambda w, t, L: (
        R(w, t, "--fixes", t / "a", "--geojson", t / "a"), "the same file")),
    ("run.outputs.gpx-folder-missing", lambda w, t, L: (R(w, t, "--gpx", t / "no" / "t.gpx"),
                                                        "does not exist")),
    ("run.outputs.stats-is-the-log", lambda w, t, L: (
        R(w, t, "--log", _file(t, "f.ulg"), "--stats", t / "f.ulg", "--overwrite"),
        "is an input")),
    ("run.outputs.kml-exists", lambda w, t, L: (R(w, t, "--kml", _file(t, "t.kml")),
                                                "--overwrite")),
]


def _link(src: Path, dst: Path) -> Path:
    os.link(src, dst)
    return dst


def _conf(t: Path) -> Path:
    (t / "conf.json").write_text('{"top_k": 2}')
    return t / "conf.json"


@pytest.mark.parametrize("case", [c[1] for c in CASES], ids=[c[0] for c in CASES])
def test_refused_before_any_work(case, world, tmp_path, snap, locked, request):
    args, needle = case(world, tmp_path, locked)
    s = snap()
    line = error_line(cli(*args))
    assert needle in line, line
    opt_path = [a for a in args if isinstance(a, Path)]
    assert any(str(p) in line for p in opt_path), line  # names the file
    s.assert_unchanged()


# -- correct results: what the command makes itself ------------------------------------------
def case(case_id: str):
    """A single case with its id (command.class.detail), for the count."""
    return pytest.mark.parametrize("case_id", [case_id])


@case("flight.outputs.folder-made")
def test_flight_makes_a_missing_folder(case_id, world, tmp_path):
    out = tmp_path / "new" / "sub" / "f.csv"
    r = cli("flight", world.flight, "-o", out)
    assert r.exit_code == 0, r.output
    assert out.is_file() and not list(out.parent.glob(".*.tmp"))


@case("eval.outputs.json-made-then-replaced")
def test_eval_json_folder_made_and_replaced(case_id, world, tmp_path):
    out = tmp_path / "m" / "metrics.json"
    for _ in range(2):  # made, then replaced (eval always rewrites its metrics)
        r = cli("eval", world.fixes, world.flight, "--json", out)
        assert r.exit_code == 0, r.output
        assert json.loads(out.read_text())["n_fixed"] == len(world.rows)
    assert sorted(p.name for p in out.parent.iterdir()) == ["metrics.json"]


@case("query.outputs.unwritable-before-the-pack")
def test_unwritable_o_is_found_before_the_pack_is_opened(case_id, world, tmp_path, locked):
    """A pack that cannot even be opened is never reached."""
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not a pack")
    line = error_line(cli("query", junk, world.flight, "-o", locked(tmp_path) / "f.csv"))
    assert "-o" in line and "not writable" in line
