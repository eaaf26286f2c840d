"""#12 §2: never answer from damaged data. One byte flipped in a real pack's stored tile
(its uncompressed JPEG, its compressed dense features or mask, its checksum) is found by the
per-tile CRC (or the chunk's failed read) the first time the query reads the tile: the tile is
skipped and named, every frame answered from sound tiles keeps its fix, and the run ends with
"pack P is damaged (N tiles): run `mapdb verify P`" and exit status 3. Damage to what every
frame needs (the index, the tile table) stops the query at once with one line, exit 3.
`mapdb verify` finds the same tiles. Schema 2 packs (no CRC) still open, with a note."""

from __future__ import annotations

import logging

import h5py
import numpy as np
import pytest

from mapdb import pack as pk
from mapdb.errors import DamagedPackError, DamagedTileError
from mapdb.pack import Pack, tile_crc, verify

from ._util_pack import (QUERY_ARGS, as_schema2, clean_failure, cli, copy_pack, damage_chunk, damage_jpeg,
                         find, flip, ok_by_image, one_line, read_rows, same_fix, scene,
                         snapshot)


@pytest.fixture(scope="session")
def sc(tmp_path_factory):
    return scene(tmp_path_factory)


@pytest.fixture(scope="session")
def used_tile(sc) -> int:
    """The tile the baseline's first fix came from."""
    ok = [r for r in sc["fixes"] if r["status"] == "ok"]
    assert len(ok) >= 3, sc["fixes"]
    return int(ok[0]["tile"])


def query(pack, flight, out, *extra):
    return cli("query", pack, flight, "-o", out, *QUERY_ARGS, *extra)


# -- the checksums as written ----------------------------------------------------------------


def test_a_new_pack_is_schema_4_with_a_crc_per_tile(sc):
    with Pack(sc["pack"]) as p:  # 4: int8 dense features, the default since #10 §3
        assert p.version == pk.SCHEMA_VERSION == 4 and p.has_crc
        assert pk.CRC in p.manifest["checksums"]
        stored = p._f[pk.CRC][()]
        assert stored.dtype == np.dtype("<u4") and stored.shape == (p.n,)
        for i in range(p.n):
            assert tile_crc(**p._rows(i)) == int(stored[i])
            assert p.tile_damage(i) is None
    assert verify(sc["pack"]) == []


def test_tile_crc_covers_every_stored_part(sc):
    with Pack(sc["pack"]) as p:
        rows = p._rows(0)
    base = tile_crc(**rows)
    for key in ("transform", "mask", "dense"):
        changed = dict(rows)
        arr = np.array(rows[key], copy=True)
        arr.view(np.uint8).reshape(-1)[arr.nbytes // 2] ^= 1
        changed[key] = arr
        assert tile_crc(**changed) != base, key
    jp = bytearray(rows["jpeg"])
    jp[len(jp) // 2] ^= 1
    assert tile_crc(**{**rows, "jpeg": bytes(jp)}) != base


def test_a_tile_is_checked_once_per_process(sc, monkeypatch):
    calls = []
    orig = Pack._rows

    def counting(self, i):
        calls.append(i)
        return orig(self, i)

    monkeypatch.setattr(Pack, "_rows", counting)
    with Pack(sc["pack"]) as p:
        for _ in range(3):
            p.tile(2)
            p.dense([2, 2])
            p.mask(2)
    assert calls == [2]


# -- one damaged tile at query time ----------------------------------------------------------

DAMAGE = {
    "jpeg": lambda path, t: damage_jpeg(path, t),  # uncompressed: only the CRC can see it
    "jpeg-one-bit": lambda path, t: _flip_jpeg_bit(path, t),
    "dense-chunk": lambda path, t: damage_chunk(path, "features/dense", t),  # gzip: read error
    "mask-chunk": lambda path, t: damage_chunk(path, "imagery/mask", t, 0.3),
}


def _flip_jpeg_bit(path, tile):
    with h5py.File(path, "r") as f:
        off = int(f["imagery/jpeg_offset"][tile]) + int(f["imagery/jpeg_length"][tile]) // 3
        info = f["imagery/jpeg"].id.get_chunk_info_by_coord((off - off % pk.BLOB_CHUNK,))
    flip(path, info.byte_offset + off % pk.BLOB_CHUNK, mask=0x01)


@pytest.fixture(scope="session")
def damaged_runs(sc, used_tile, tmp_path_factory):
    """Each damage kind applied to a copy of the pack, then `mapdb query` on it (once)."""
    out = {}
    for kind, damage in DAMAGE.items():
        d = tmp_path_factory.mktemp(f"damage-{kind}")
        pack = copy_pack(sc["pack"], d)
        damage(pack, used_tile)
        res = query(pack, sc["flight"], d / "fixes.csv")
        rows = read_rows(d / "fixes.csv") if (d / "fixes.csv").exists() else []
        out[kind] = (pack, res, rows)
    return out


@pytest.mark.parametrize("kind", list(DAMAGE))
def test_query_skips_the_damaged_tile_and_exits_3(damaged_runs, kind, used_tile):
    pack, res, rows = damaged_runs[kind]
    lines = clean_failure(res, 3)
    assert lines[-1] == f"Error: pack {pack} is damaged (1 tiles): run `mapdb verify {pack}`"
    warnings = [ln for ln in lines if ln.startswith("WARNING")]
    assert len(warnings) == 1 and f"{used_tile} (" in warnings[0], lines
    assert "1 damaged tile(s) skipped" in warnings[0]


@pytest.mark.parametrize("kind", list(DAMAGE))
def test_no_fix_comes_from_the_damaged_tile(damaged_runs, kind, used_tile, sc):
    _, _, rows = damaged_runs[kind]
    assert [r["image"] for r in rows] == [r["image"] for r in sc["fixes"]]  # every frame a row
    assert all(int(r["tile"]) != used_tile for r in rows if r["status"] == "ok"), rows
    assert not any(r["status"] == "error" for r in rows), rows  # not "every frame error, exit 0"


@pytest.mark.parametrize("kind", list(DAMAGE))
def test_frames_answered_from_sound_tiles_keep_their_fix(damaged_runs, kind, used_tile, sc):
    _, _, rows = damaged_runs[kind]
    elsewhere = [r for r in sc["fixes"] if r["status"] == "ok" and int(r["tile"]) != used_tile]
    assert elsewhere, "the scene needs frames fixed from another tile"
    for base in elsewhere:
        assert same_fix(find(rows, base["image"]), base), (base, find(rows, base["image"]))


@pytest.mark.parametrize("kind", list(DAMAGE))
def test_verify_names_the_same_tile(damaged_runs, kind, used_tile):
    pack, _, _ = damaged_runs[kind]
    res = cli("-q", "verify", pack)
    lines = clean_failure(res, 3)
    tiles = [ln for ln in lines if ln.startswith("FAIL tiles: ")]
    assert len(tiles) == 1 and f": {used_tile} (" in tiles[0] and "1 damaged" in tiles[0], lines
    assert lines[-1].startswith(f"Error: {pack}: ") and "rebuild the pack" in lines[-1]


def test_library_refuses_the_damaged_tile_and_counts_it(damaged_runs, used_tile):
    pack, _, _ = damaged_runs["jpeg"]
    with Pack(pack) as p:
        with pytest.raises(DamagedTileError, match=f"tile {used_tile} is damaged") as e:
            p.tile(used_tile)
        assert e.value.tile == used_tile and e.value.exit_code == 3
        with pytest.raises(DamagedTileError):
            p.dense([used_tile])
        assert list(p.damaged) == [used_tile] and "/tiles/crc" in p.damaged[used_tile]
        other = (used_tile + 1) % p.n
        assert p.tile(other).array.shape == (p.tile_px, p.tile_px, 3)  # the rest reads fine


def test_tile_cache_usable_drops_damaged_candidates(damaged_runs, used_tile):
    from mapdb.query.cache import TileCache
    from mapdb.query.verify import Candidate

    pack, _, _ = damaged_runs["dense-chunk"]
    with Pack(pack) as p:
        cache = TileCache(p)
        cands = [Candidate(t, 0.5) for t in (used_tile, (used_tile + 1) % p.n,
                                             (used_tile + 2) % p.n)]
        kept = cache.usable(cands, 1)
        assert [c.tile for c in kept] == [(used_tile + 1) % p.n]
        assert used_tile in p.damaged and "/features/dense cannot be read" in p.damaged[used_tile]


# -- damage that every frame depends on: one line, exit 3, before any fix --------------------


@pytest.mark.parametrize("name,row,where", [
    ("index/faiss", 0, 0.5),  # uncompressed: caught by its sha256 when the index is loaded
    ("tiles/bounds", 0, 0.5),
    ("tiles/level", 0, 0.5),
])
def test_damage_every_frame_needs_stops_with_one_line(sc, tmp_path, name, row, where):
    pack = copy_pack(sc["pack"], tmp_path)
    damage_chunk(pack, name, row, where)
    before = snapshot(tmp_path)
    line = one_line(query(pack, sc["flight"], tmp_path / "fixes.csv"), 3)
    assert f"/{name}" in line and "damaged" in line and f"mapdb verify {pack}" in line
    assert snapshot(tmp_path) == before  # no fixes.csv claiming anything


@pytest.mark.parametrize("name", ["tiles/transform", "tiles/crc"])
def test_damage_to_a_column_every_tile_needs_skips_them_all(sc, tmp_path, name):
    pack = copy_pack(sc["pack"], tmp_path)
    damage_chunk(pack, name)  # one chunk holds every row of this small pack
    res = query(pack, sc["flight"], tmp_path / "fixes.csv")
    lines = clean_failure(res, 3)
    with Pack(pack) as p:
        n = p.n
    assert lines[-1] == f"Error: pack {pack} is damaged ({n} tiles): run `mapdb verify {pack}`"
    rows = read_rows(tmp_path / "fixes.csv")
    assert len(rows) == len(sc["fixes"]) and not ok_by_image(rows)  # no answer from it


def test_damaged_index_via_library_is_a_damaged_pack_error(sc, tmp_path):
    pack = copy_pack(sc["pack"], tmp_path)
    damage_chunk(pack, "index/faiss", 0, 0.7)
    with Pack(pack) as p, pytest.raises(DamagedPackError, match="does not match its checksum"):
        p.index()


# -- schema 2 packs (no per-tile CRC) --------------------------------------------------------


def test_a_schema_2_pack_opens_with_a_note_and_answers(sc, tmp_path, caplog):
    pack = copy_pack(sc["pack"], tmp_path)
    as_schema2(pack)
    with caplog.at_level(logging.INFO, logger="mapdb"):
        with Pack(pack) as p:
            assert p.version == 2 and not p.has_crc and p.tile_damage(0) is None
    assert any("without per-tile checksums" in r.getMessage() for r in caplog.records)
    res = query(pack, sc["flight"], tmp_path / "fixes.csv")
    assert res.exit_code == 0, res.output
    rows = read_rows(tmp_path / "fixes.csv")
    for base in sc["fixes"]:
        if base["status"] == "ok":
            assert same_fix(find(rows, base["image"]), base)
    assert verify(pack) == []


def test_a_schema_2_pack_still_skips_an_unreadable_tile(sc, tmp_path, used_tile):
    pack = copy_pack(sc["pack"], tmp_path)
    as_schema2(pack)
    damage_chunk(pack, "features/dense", used_tile)
    res = query(pack, sc["flight"], tmp_path / "fixes.csv")
    assert clean_failure(res, 3)[-1].endswith(f"is damaged (1 tiles): run `mapdb verify {pack}`")
    rows = read_rows(tmp_path / "fixes.csv")
    assert all(int(r["tile"]) != used_tile for r in rows if r["status"] == "ok")


def test_a_schema_2_pack_with_flipped_imagery_is_caught_by_verify(sc, tmp_path, used_tile):
    pack = copy_pack(sc["pack"], tmp_path)
    as_schema2(pack)
    damage_jpeg(pack, used_tile)
    lines = clean_failure(cli("-q", "verify", pack), 3)
    assert any(ln.startswith("FAIL /imagery/jpeg: sha256 mismatch") for ln in lines), lines


def test_live_run_skips_the_damaged_tile_and_exits_3(damaged_runs, sc, used_tile, tmp_path):
    pack, _, _ = damaged_runs["jpeg"]
    res = cli("run", pack, "--source", sc["flight"].parent, "--existing", "--stop-after-idle", 0,
              "--keep-all", "--max-frames", 1, "--alt", 100, "--hfov", 60, "--threads", 1, "--fixes",
              tmp_path / "fixes.csv")
    lines = clean_failure(res, 3)
    assert lines[-1] == f"Error: pack {pack} is damaged (1 tiles): run `mapdb verify {pack}`"
    rows = read_rows(tmp_path / "fixes.csv")
    assert rows and all(int(r["tile"]) != used_tile for r in rows if r["status"] == "ok")
