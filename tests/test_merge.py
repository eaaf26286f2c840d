"""Shards, merge and mission subsets (mapdb.packops): shards 0/2 + 1/2 merged equal a single build
(every dataset but the features byte-equal, features within float16 rounding, same index kind,
same counts) and carry a per-tile dataset they do not know; merges of the same shard twice,
shards of another build, a missing shard and a damaged shard are refused with one line; subsets
by bbox, GeoJSON, GPX corridor and level keep exactly the tiles that meet the area, verify, and
still localize; an area outside the pack is one line; `mapdb info` reports the query memory."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import cli_run, one_error_line, texture
from rasterio.transform import from_origin

from mapdb import geo
from mapdb.build import build
from mapdb.pack import Pack, dataset_sha256, dumps_manifest, verify
from mapdb.packops import tiles_meeting
from test_distributed import assert_same_pack

SIZE = 384
ARGS = {"tile_px": 128, "batch_size": 2, "threads": 1, "progress": False, "gsd": [0.5, 1.0]}


@pytest.fixture(scope="module")
def mosaic(tmp_path_factory) -> Path:
    import rasterio

    path = tmp_path_factory.mktemp("mmosaic") / "area.tif"
    with rasterio.open(path, "w", driver="GTiff", height=SIZE, width=SIZE, count=3, dtype="uint8",
                       crs="EPSG:32633", transform=from_origin(500000.0, 5000000.0, 0.5, 0.5)) as d:
        d.write(texture(SIZE, SIZE, 7).transpose(2, 0, 1))
    return path


@pytest.fixture(scope="module")
def built(mosaic, tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("shards")
    return {"whole": build([mosaic], d / "whole.h5", **ARGS),
            "s0": build([mosaic], d / "s0.h5", shard=(0, 2), **ARGS),
            "s1": build([mosaic], d / "s1.h5", shard=(1, 2), **ARGS),
            "t0": build([mosaic], d / "t0.h5", shard=(0, 3), **ARGS),
            "t2": build([mosaic], d / "t2.h5", shard=(2, 3), **ARGS),
            "dir": d}


def add_column(path: Path, name: str, values: np.ndarray) -> None:
    """A per-tile dataset this mapdb does not know (as a later schema's /tiles/crc would be),
    with its checksum in the manifest."""
    with h5py.File(path, "r+") as f:
        f.create_dataset(name, data=values, chunks=(16,), compression="gzip")
        m = json.loads(f.attrs["manifest"])
        m["checksums"][name] = dataset_sha256(f[name])
        f.attrs["manifest"] = dumps_manifest(m)


def test_shards_merge_to_the_single_build(built, tmp_path):
    with Pack(built["s0"]) as a, Pack(built["s1"]) as b, Pack(built["whole"]) as w:
        assert a.manifest["shard"]["candidates"][1] == b.manifest["shard"]["candidates"][0]
        assert a.n + b.n == w.n and a.n > 0 and b.n > 0
        assert set(a.candidates()).isdisjoint(b.candidates())
        total = w.manifest["counts"]["candidates"]
    out = tmp_path / "all.h5"
    r = cli_run("-q", "merge", built["s1"], built["s0"], "-o", out)  # any order
    assert r.exit_code == 0, r.output
    assert verify(out) == []
    assert_same_pack(built["whole"], out)
    with Pack(out) as m, Pack(built["whole"]) as w:
        assert m.manifest["counts"] == w.manifest["counts"]
        assert m.manifest["counts"]["candidates"] == total
        assert m.manifest["index"] == w.manifest["index"]
        assert m.manifest["levels"] == w.manifest["levels"]
        assert "shard" not in m.manifest and "shard" not in m.manifest["build_args"]
        assert [s["shard"] for s in m.manifest["shards"]] == [[0, 2], [1, 2]]
        assert m.manifest["build_args"] == w.manifest["build_args"]


def test_merge_carries_an_unknown_per_tile_dataset(built, tmp_path):
    parts = []
    for k in ("s0", "s1"):
        p = tmp_path / f"{k}.h5"
        shutil.copy(built[k], p)
        with Pack(p) as pk:
            cand = np.asarray(pk.candidates())
        add_column(p, "tiles/extra", (cand * 3 + 1).astype(np.uint32))
        parts.append(p)
    out = tmp_path / "all.h5"
    assert cli_run("-q", "merge", *parts, "-o", out).exit_code == 0
    assert verify(out) == []
    with h5py.File(out, "r") as f:
        np.testing.assert_array_equal(f["tiles/extra"][()], f["tiles/candidate"][()] * 3 + 1)
        assert f["tiles/extra"].dtype == np.uint32


def test_merge_refusals(built, mosaic, tmp_path):
    s0, s1, whole = built["s0"], built["s1"], built["whole"]
    line = one_error_line(cli_run("-q", "merge", s0, s0, "-o", tmp_path / "a.h5"))
    assert "both shard 0/2" in line
    copy = tmp_path / "s0copy.h5"
    shutil.copy(s0, copy)
    assert "both shard 0/2" in one_error_line(cli_run("-q", "merge", s0, copy, s1, "-o",
                                                      tmp_path / "a.h5"))
    assert "not a shard" in one_error_line(cli_run("-q", "merge", whole, s1, "-o",
                                                   tmp_path / "a.h5"))
    other = build([mosaic], tmp_path / "o1.h5", shard=(1, 2), **{**ARGS, "gsd": [0.5]})
    line = one_error_line(cli_run("-q", "merge", s0, other, "-o", tmp_path / "a.h5"))
    assert "not shards of one build" in line and "levels" in line
    line = one_error_line(cli_run("-q", "merge", built["t0"], s1, "-o", tmp_path / "a.h5"))
    assert "shard count" in line
    # a shard with a per-tile dataset the other lacks (another schema)
    extra = tmp_path / "extra.h5"
    shutil.copy(s1, extra)
    with Pack(extra) as pk:
        n1 = pk.n
    add_column(extra, "tiles/extra", np.zeros(n1, np.uint32))
    line = one_error_line(cli_run("-q", "merge", s0, extra, "-o", tmp_path / "a.h5"))
    assert "hold different per-tile datasets" in line and "/tiles/extra" in line
    # a shard damaged after it was written: its checksum no longer matches
    bad = tmp_path / "bad.h5"
    shutil.copy(s1, bad)
    with h5py.File(bad, "r+") as f:
        f["tiles/valid"][0] = 0.123
    line = one_error_line(cli_run("-q", "merge", s0, bad, "-o", tmp_path / "a.h5"))
    assert "/tiles/valid does not match its manifest checksum" in line
    assert not (tmp_path / "a.h5").exists() and not (tmp_path / "a.h5.partial").exists()


def test_merge_refuses_a_missing_shard(built, tmp_path):
    line = one_error_line(cli_run("-q", "merge", built["t0"], built["t2"], "-o", tmp_path / "a.h5"))
    assert "shard(s) 1/3 missing" in line
    one = tmp_path / "one.h5"
    line = one_error_line(cli_run("-q", "merge", built["s1"], "-o", one))
    assert "two or more" in line


# -- subsets --------------------------------------------------------------------------------------
def _lonlat_box(path: Path, frac: tuple) -> tuple:
    """A lon/lat box over part (fractions x0, y0, x1, y1 of the mosaic, y from the north)."""
    x0, y0 = 500000.0 + frac[0] * SIZE * 0.5, 5000000.0 - frac[3] * SIZE * 0.5
    x1, y1 = 500000.0 + frac[2] * SIZE * 0.5, 5000000.0 - frac[1] * SIZE * 0.5
    lon, lat = geo.to_lonlat(np.array([x0, x1]), np.array([y0, y1]), "EPSG:32633")
    return float(lon.min()), float(lat.min()), float(lon.max()), float(lat.max())


def test_subset_by_bbox_keeps_the_tiles_that_meet_it(built, tmp_path):
    whole = built["whole"]
    w, s, e, n = _lonlat_box(whole, (0.1, 0.1, 0.4, 0.45))
    out = tmp_path / "m.h5"
    r = cli_run("-q", "subset", whole, "-o", out, "--bbox", f"{w},{s},{e},{n}")
    assert r.exit_code == 0, r.output
    assert verify(out) == []
    with Pack(whole) as p, Pack(out) as q:
        # expected: tiles whose UTM rectangle meets the (slightly curved) lon/lat box's UTM bounds
        lons = np.r_[np.linspace(w, e, 50), np.full(50, e), np.linspace(e, w, 50), np.full(50, w)]
        lats = np.r_[np.full(50, s), np.linspace(s, n, 50), np.full(50, n), np.linspace(n, s, 50)]
        x, y = geo.from_lonlat(lons, lats, p.crs)
        b = p.bounds()
        expect = ((b[:, 0] <= x.max()) & (b[:, 2] >= x.min()) & (b[:, 1] <= y.max())
                  & (b[:, 3] >= y.min()))
        rows = np.flatnonzero(expect)
        assert 0 < q.n == len(rows) < p.n
        np.testing.assert_array_equal(q.candidates(), p.candidates()[rows])
        np.testing.assert_array_equal(q.global_desc(), p.global_desc()[rows])
        assert q.jpeg(q.n - 1) == p.jpeg(int(rows[-1]))
        np.testing.assert_array_equal(q.dense([0]), p.dense([int(rows[0])]))
        assert q.manifest["subset"]["source_tiles"] == p.n
        assert 0 < q.manifest["area_km2"] < p.manifest["area_km2"]
        assert q.index().ntotal == q.n


def test_subset_by_geojson_corridor_and_levels(built, tmp_path):
    whole = built["whole"]
    w, s, e, n = _lonlat_box(whole, (0.0, 0.0, 0.5, 0.5))
    gj = tmp_path / "area.geojson"  # a triangle: fewer tiles than its bounding box
    gj.write_text(json.dumps({"type": "FeatureCollection", "features": [{"type": "Feature",
                  "properties": {}, "geometry": {"type": "Polygon", "coordinates": [
                      [[w, s], [e, s], [w, n], [w, s]]]}}]}))
    box, tri = tmp_path / "box.h5", tmp_path / "tri.h5"
    assert cli_run("-q", "subset", whole, "-o", box, "--bbox", f"{w},{s},{e},{n}").exit_code == 0
    assert cli_run("-q", "subset", whole, "-o", tri, "--geojson", gj).exit_code == 0
    with Pack(box) as a, Pack(tri) as b:
        assert 0 < b.n < a.n and set(b.candidates()) <= set(a.candidates())

    gpx = tmp_path / "track.gpx"  # a west-east line across the middle of the mosaic
    (lon0, lat0, lon1, _), = [_lonlat_box(whole, (0.0, 0.5, 1.0, 0.5))]
    gpx.write_text('<?xml version="1.0"?><gpx version="1.1" xmlns="http://www.topografix.com/GPX/1/1">'
                   f'<trk><trkseg><trkpt lat="{lat0}" lon="{lon0}"/><trkpt lat="{lat0}" lon="{lon1}"/>'
                   '</trkseg></trk></gpx>')
    cor = tmp_path / "cor.h5"
    r = cli_run("-q", "subset", whole, "-o", cor, "--corridor", gpx, "--width-m", 20,
                "--levels", "0.5")
    assert r.exit_code == 0, r.output
    assert verify(cor) == []
    with Pack(whole) as p, Pack(cor) as q:
        yline = geo.from_lonlat(np.array([lon0]), np.array([lat0]), p.crs)[1][0]
        b = p.bounds()
        expect = (p.levels_col() == 0) & (b[:, 1] - 10 <= yline) & (b[:, 3] + 10 >= yline)
        np.testing.assert_array_equal(q.candidates(), p.candidates()[expect])
        assert q.levels == [0.5] and set(q.levels_col()) == {0}
    fine = tmp_path / "coarse.h5"  # dropping the first level renumbers /tiles/level
    assert cli_run("-q", "subset", whole, "-o", fine, "--bbox", f"{w},{s},{e},{n}", "--levels",
                   "1").exit_code == 0
    with Pack(fine) as q:
        assert q.levels == [1.0] and set(q.levels_col()) == {0} and q.n > 0
        assert q.tile(0).spec.gsd == 1.0


def test_subset_refusals(built, tmp_path):
    whole = built["whole"]
    line = one_error_line(cli_run("-q", "subset", whole, "-o", tmp_path / "x.h5", "--bbox",
                                  "10,10,10.01,10.01"))
    assert "no tile of" in line and "meets the area" in line
    line = one_error_line(cli_run("-q", "subset", whole, "-o", tmp_path / "x.h5", "--bbox",
                                  "10,10,9,11"))
    assert "W < E" in line
    w, s, e, n = _lonlat_box(whole, (0.1, 0.1, 0.4, 0.45))
    line = one_error_line(cli_run("-q", "subset", whole, "-o", tmp_path / "x.h5", "--bbox",
                                  f"{w},{s},{e},{n}", "--levels", "2"))
    assert "--levels 2" in line and "0.5, 1" in line
    assert not (tmp_path / "x.h5").exists()


def test_tiles_meeting_geometry():
    """Tiles touching, crossing, inside, containing and missing a polygon; corridor distance."""
    b = np.array([[0, 0, 10, 10], [20, 0, 30, 10], [4, 4, 6, 6], [-100, -100, 100, 100],
                  [11, 11, 12, 12]], float)
    tri = [np.array([[0, 0], [30, 0], [0, 30]], float)]
    np.testing.assert_array_equal(tiles_meeting(b, tri), [True, True, True, True, True])
    small = [np.array([[4.5, 4.5], [5.5, 4.5], [5, 5.5]], float)]  # inside tiles 0, 2, 3
    np.testing.assert_array_equal(tiles_meeting(b, small), [True, False, True, True, False])
    line = np.array([[0, 20], [30, 20]], float)
    np.testing.assert_array_equal(tiles_meeting(b, line=line, half_width=8.5),
                                  [False, False, False, True, True])
    np.testing.assert_array_equal(tiles_meeting(b, line=line, half_width=10.0),
                                  [True, True, False, True, True])


def test_manifests_follow_the_schema_and_info_reports_query_memory(built, tmp_path):
    jsonschema = pytest.importorskip("jsonschema")
    schema = json.loads((Path(__file__).resolve().parents[1] / "schemas"
                         / "manifest.schema.json").read_text())
    merged = tmp_path / "all.h5"
    assert cli_run("-q", "merge", built["s0"], built["s1"], "-o", merged).exit_code == 0
    for p in (built["s0"], merged):
        with Pack(p) as pk:
            jsonschema.validate(pk.manifest, schema)
    r = cli_run("info", merged, "--json")
    q = json.loads(r.output)["query_memory"]
    with Pack(merged) as pk:
        index_bytes = pk._f["index/faiss"].shape[0]
        # the pack's share: at least its index and global descriptors
        assert q["pack_bytes"] >= index_bytes + pk.n * 128 * 4
    assert q["bytes"] == q["base_bytes"] + q["pack_bytes"] < q["max_bytes"]
    assert "resident when opened for a query" in cli_run("info", merged).output
