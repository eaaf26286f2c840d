"""The `mapdb` CLI end to end through click's CliRunner (real xfeat weights, tiny mosaics): build ->
info (text and --json) -> verify, verify naming a dataset with one flipped byte, --overwrite,
Ctrl-C (exit 130, the partial kept and resumed), multi-level builds, and every user error as one
clean line with exit status 1."""

from __future__ import annotations

import json
import logging
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from mapdb.build import partial_path
from conftest import cli_run as run
from conftest import fill_disk_at, one_error_line
from mapdb.pack import Pack
from mapdb.weights import REGISTRY

ROOT = Path(__file__).resolve().parents[1]




@pytest.fixture(scope="module")
def mosaic(tmp_path_factory) -> Path:
    import rasterio
    from conftest import texture
    from rasterio.transform import from_origin

    path = tmp_path_factory.mktemp("in") / "area.tif"
    with rasterio.open(path, "w", driver="GTiff", height=384, width=384, count=3, dtype="uint8",
                       crs="EPSG:32633", transform=from_origin(500000.0, 5000000.0, 0.5, 0.5)) as d:
        d.write(texture(384, 384, 7).transpose(2, 0, 1))
    return path


@pytest.fixture(scope="module")
def built(mosaic, tmp_path_factory):
    """`mapdb build IN.tif -o P.h5 --tile-px 256` once for the module: (pack path, result)."""
    pack = tmp_path_factory.mktemp("pack") / "area.h5"
    lg = logging.getLogger("mapdb")
    handlers, level = lg.handlers[:], lg.level
    result = run("build", mosaic, "-o", pack, "--tile-px", 256, "--threads", 1)
    lg.handlers[:], lg.level = handlers, level
    return pack, result


# -- help, weights -------------------------------------------------------------------------------


def test_help_lists_every_command():
    result = run("--help")
    assert result.exit_code == 0
    for cmd in ("build", "query", "eval", "simulate", "info", "verify", "weights", "demo"):
        assert cmd in result.output
    assert run("build", "--help").exit_code == 0


def test_python_m_mapdb_help_and_cli_import_stays_light():
    proc = subprocess.run([sys.executable, "-m", "mapdb", "--help"], capture_output=True,
                          text=True, timeout=120, cwd=ROOT, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "Usage:" in proc.stdout and "build" in proc.stdout
    code = "import sys, mapdb.cli; print(sorted({'torch', 'faiss', 'h5py'} & set(sys.modules)))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.stdout.strip() == "[]", proc.stdout  # heavy modules load inside the commands


def test_weights_lists_xfeat_and_geoembed_present():
    result = run("weights")
    assert result.exit_code == 0
    rows = {line.split()[0]: line.split() for line in result.output.splitlines()
            if line and not line.startswith(" ")}
    for name in ("xfeat", "geoembed_v3"):
        assert rows[name][1] == "present", result.output
        assert Path(rows[name][2]).is_file()
    assert rows["dinov2_vits14"][1] == "MISSING" and "obtain:" in result.output


# -- build, info, verify -------------------------------------------------------------------------


def test_build_info_verify(built):
    pack, result = built
    assert result.exit_code == 0, result.output
    assert pack.exists() and not partial_path(pack).exists()
    assert "tiles over" in result.stdout and "km²" in result.stdout

    text = run("info", pack)
    assert text.exit_code == 0
    for part in ("tiles over", "km²", "levels 0.5 m/px", "256 px tiles", "/km²", "index flat",
                 "backbone: xfeat", REGISTRY["xfeat"].sha256[:12]):
        assert part in text.stdout, (part, text.stdout)

    js = run("info", pack, "--json")
    assert js.exit_code == 0
    d = json.loads(js.stdout)
    with Pack(pack) as p:
        n = len(p)
    assert d["tiles"] == n >= 4
    # 192 m x 192 m, measured geodesically (the UTM scale factor near the central meridian)
    assert d["area_km2"] == pytest.approx(0.192 ** 2, rel=0.01)
    assert d["levels"] == [0.5] and d["tiles_per_level"] == {"0.5": n}
    assert d["bytes"] == pack.stat().st_size
    assert d["bytes_per_km2"] == pytest.approx(d["bytes"] / d["area_km2"])
    assert d["crs"] == "EPSG:32633" and d["tile_px"] == 256 and d["preset"] == "xfeat"
    bb = d["models"]["backbone"]
    assert bb["backbone"] == "xfeat" and bb["weights_sha256"] == REGISTRY["xfeat"].sha256
    assert bb["global_dim"] == 128 and bb["dense_dim"] == 64 and bb["dense_stride"] == 16
    assert d["index"] == {"kind": "flat", "ntotal": n}

    ok = run("verify", pack)
    assert ok.exit_code == 0 and ok.stdout.strip() == f"{pack}: OK"


def test_info_of_a_missing_pack_is_one_line(tmp_path):
    line = one_error_line(run("-q", "info", tmp_path / "none.h5"))
    assert "no such pack" in line


def _data_offset(ds: h5py.Dataset) -> tuple[int, int]:
    """(file offset, byte count) of a dataset's stored data: contiguous or its first chunk."""
    if ds.chunks is None:
        return ds.id.get_offset(), ds.id.get_storage_size()
    info = ds.id.get_chunk_info(0)
    return info.byte_offset, info.size


@pytest.mark.parametrize("name", ["index/faiss", "imagery/jpeg", "tiles/transform",
                                  "features/global"])
def test_verify_names_the_dataset_with_a_flipped_byte(built, tmp_path, name):
    pack = tmp_path / "damaged.h5"
    shutil.copy(built[0], pack)
    with h5py.File(pack, "r") as f:
        offset, size = _data_offset(f[name])
    assert size > 16
    with open(pack, "r+b") as fh:
        fh.seek(offset + size // 2)
        byte = fh.read(1)
        fh.seek(offset + size // 2)
        fh.write(bytes([byte[0] ^ 0xFF]))
    result = run("-q", "verify", pack)
    assert result.exit_code == 3 and "Traceback" not in result.output  # 3: a damaged pack
    fails = [ln for ln in result.stderr.splitlines() if ln.startswith("FAIL ")]
    named = [ln for ln in fails if not ln.startswith("FAIL tiles: ")]  # + the tiles a query skips
    assert len(named) == 1 and named[0].startswith(f"FAIL /{name}: "), result.stderr
    assert f"{pack}: {len(fails)} problem(s); rebuild the pack" in result.stderr


# -- overwrite, multi-level ----------------------------------------------------------------------


def test_refuses_to_overwrite_without_the_flag(built, tmp_path):
    pack = tmp_path / "area.h5"
    shutil.copy(built[0], pack)
    before = pack.read_bytes()
    mosaic = Path(json.loads(run("info", pack, "--json").stdout)["inputs"][0])
    line = one_error_line(run("-q", "build", mosaic, "-o", pack, "--tile-px", 256))
    assert line == f"Error: {pack} exists; pass --overwrite to replace it"
    assert pack.read_bytes() == before

    result = run("-q", "build", mosaic, "-o", pack, "--tile-px", 128, "--overwrite")
    assert result.exit_code == 0, result.output
    with Pack(pack) as p:
        assert p.tile_px == 128 and len(p) > 4
    assert run("verify", pack).exit_code == 0


def test_multi_level_build(mosaic, tmp_path):
    pack = tmp_path / "levels.h5"
    result = run("-q", "build", mosaic, "-o", pack, "--gsd", "0.5,1", "--tile-px", 128,
                 "--threads", 1)
    assert result.exit_code == 0, result.output
    d = json.loads(run("info", pack, "--json").stdout)
    assert d["levels"] == [0.5, 1.0]
    per = d["tiles_per_level"]
    assert per["0.5"] > per["1.0"] > 0 and per["0.5"] + per["1.0"] == d["tiles"]
    with Pack(pack) as p:
        levels = p.levels_col()
        np.testing.assert_array_equal(p.transforms()[:, 0], p.gsd_col())
        assert (np.diff(levels) >= 0).all()  # rows ordered by level
    assert run("verify", pack).exit_code == 0


# -- Ctrl-C --------------------------------------------------------------------------------------

# The real CLI in a subprocess; it announces its second committed batch on stdout, then idles so
# that the parent's SIGINT lands mid-build. Run with -qq: no progress bar, so stderr holds only
# what the interruption prints.
INTERRUPTIBLE = """
import signal, sys, time
import mapdb.pack as pk
from mapdb.cli import main

signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal, even if inherited
orig = pk.PackWriter.append
calls = [0]

def append(self, batch):
    orig(self, batch)
    calls[0] += 1
    if calls[0] == 2:
        print("COMMITTED", self.committed, flush=True)
        time.sleep(120)

pk.PackWriter.append = append
main(sys.argv[1:], prog_name="mapdb")
"""


def test_ctrl_c_exits_130_keeps_the_partial_and_resumes(mosaic, tmp_path):
    pack = tmp_path / "int.h5"
    args = ["build", str(mosaic), "-o", str(pack), "--tile-px", "128", "--batch-size", "2",
            "--threads", "1"]
    proc = subprocess.Popen([sys.executable, "-c", INTERRUPTIBLE, "-qq", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()  # blocks until the 2nd batch is committed (or exit)
        assert line.startswith("COMMITTED 4"), (line, proc.stderr.read() if proc.poll() else "")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines == [("interrupted: the partial output is kept; run the same command again to "
                      "resume")], err
    part = partial_path(pack)
    assert part.exists() and not pack.exists()
    with h5py.File(part, "r") as f:
        assert int(f.attrs["committed"]) == 4 and f.attrs["state"] == "partial"

    resumed = run(*args)  # the same command, in-process
    assert resumed.exit_code == 0, resumed.output
    assert "resuming" in resumed.stderr and "4 tiles already built" in resumed.stderr
    assert pack.exists() and not part.exists()
    assert run("verify", pack).exit_code == 0

    fresh = tmp_path / "fresh.h5"
    assert run("-q", *[str(fresh) if a == str(pack) else a for a in args]).exit_code == 0
    with Pack(pack) as a, Pack(fresh) as b:
        assert len(a) == len(b)
        assert a.manifest["checksums"] == b.manifest["checksums"]


# -- user errors: one line, exit 1 ---------------------------------------------------------------


def test_error_no_crs(make_geotiff, tmp_path):
    src = make_geotiff(name="nocrs.tif", crs=None, size=(128, 128))
    line = one_error_line(run("-q", "build", src, "-o", tmp_path / "p.h5"))
    assert str(src) in line and "has no CRS" in line and "gdal_edit.py -a_srs" in line


def test_error_fewer_than_three_bands(make_geotiff, tmp_path):
    src = make_geotiff(name="grey.tif", bands=1, size=(128, 128))
    line = one_error_line(run("-q", "build", src, "-o", tmp_path / "p.h5"))
    assert str(src) in line and "1 band(s)" in line and "--bands 1,1,1" in line


def test_error_truncated_and_unreadable_files(make_geotiff, tmp_path):
    src = make_geotiff(name="cut.tif", size=(256, 256))
    with open(src, "r+b") as f:
        f.truncate(src.stat().st_size // 2)
    line = one_error_line(run("-q", "build", src, "-o", tmp_path / "p.h5"))
    assert str(src) in line and "truncated" in line

    text = tmp_path / "notes.tif"
    text.write_text("not a raster")
    line = one_error_line(run("-q", "build", text, "-o", tmp_path / "p.h5"))
    assert str(text) in line and "not a readable raster" in line

    line = one_error_line(run("-q", "build", tmp_path / "missing.tif", "-o", tmp_path / "p.h5"))
    assert "no such file" in line
    assert not list(tmp_path.glob("p.h5*"))


def test_error_pack_directory_missing(mosaic, tmp_path):
    out = tmp_path / "no" / "such" / "dir" / "p.h5"
    line = one_error_line(run("-q", "build", mosaic, "-o", out))
    assert str(out.parent) in line and "does not exist" in line


def test_error_no_space_left(mosaic, tmp_path, monkeypatch):
    fill_disk_at(monkeypatch, 2)
    pack = tmp_path / "p.h5"
    result = run("-qq", "build", mosaic, "-o", pack, "--tile-px", 128, "--batch-size", 2)
    line = one_error_line(result)
    assert line == (f"Error: no space left on device writing {partial_path(pack)}; free space and "
                    f"run the same command again to resume")
    assert partial_path(pack).exists() and not pack.exists()


def test_error_missing_weights(mosaic, tmp_path, monkeypatch):
    monkeypatch.setenv("MAPDB_WEIGHTS", str(tmp_path))  # an empty folder
    out = tmp_path / "p.h5"
    line = one_error_line(run("-q", "build", mosaic, "-o", out, "--preset", "dinov2_s14"))
    assert "dinov2_vits14_pretrain.pth" in line and "not found" in line and "--weights" in line
    assert not out.exists() and not partial_path(out).exists()

    missing = tmp_path / "nowhere.pth"
    line = one_error_line(run("-q", "build", mosaic, "-o", out, "--preset", "dinov2_s14",
                              "--weights", missing))
    assert str(missing) in line


@pytest.mark.parametrize("args,needle", [
    (["--preset", "nope"], "unknown preset 'nope'"),
    (["--crs", "EPSG:4326"], "not a projected CRS"),
    (["--crs", "bogus"], "not a CRS"),
    (["--bands", "1,2,9"], "--bands asks for [9]"),
])
def test_error_bad_options(mosaic, tmp_path, args, needle):
    line = one_error_line(run("-q", "build", mosaic, "-o", tmp_path / "p.h5", *args))
    assert needle in line
    assert not list(tmp_path.glob("p.h5*"))


@pytest.mark.parametrize("args,needle", [
    (["--gsd", "0,1"], "expected positive numbers"),
    (["--tile-px", "100"], "must be a multiple of 32"),  # ranges: tests/hostile/test_bounds.py
    (["--overlap", "1.5"], "0<=x<=0.9"),
])
def test_bad_numbers_are_usage_errors(mosaic, tmp_path, args, needle):
    result = run("-q", "build", mosaic, "-o", tmp_path / "p.h5", *args)
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert needle in result.stderr


def test_far_away_crs_is_clean(mosaic, tmp_path):
    """A UTM zone on the other side of the globe: no traceback, whatever the outcome.

    Today it builds a heavily distorted pack (reported to the lead); a refusal would be one line.
    """
    out = tmp_path / "far.h5"
    result = run("-q", "build", mosaic, "-o", out, "--crs", "EPSG:32601", "--tile-px", 128)
    assert "Traceback" not in result.output
    if result.exit_code == 0:
        assert run("verify", out).exit_code == 0
    else:
        one_error_line(result)
