"""The pack contract: write in batches, resume, finalize, open, verify, info."""

from __future__ import annotations

import errno
import io
import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from affine import Affine

from mapdb import index as faiss_index
from mapdb import pack as pk
from mapdb.errors import NoSpaceError, PackError
from mapdb.pack import SCHEMA_VERSION, Pack, PackWriter, format_info, info, verify

SCHEMA = Path(__file__).resolve().parents[1] / "schemas" / "manifest.schema.json"
S, D, DENSE = 64, 16, (4, 4, 8)  # tile_px, global dim, dense (h, w, C)


def jpeg(rgb: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def make_batch(start: int, b: int, seed: int = 0) -> dict:
    """Rows for candidates start, start+2, ... (every other candidate, as if some were skipped)."""
    rng = np.random.default_rng(seed + start)
    cand = start + 2 * np.arange(b)
    x0 = 500000.0 + 32.0 * cand
    transform = np.stack([np.full(b, 0.5), np.zeros(b), x0, np.zeros(b), np.full(b, -0.5),
                          np.full(b, 5e6)], axis=1)
    g = rng.standard_normal((b, D)).astype(np.float32)
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    yy, xx = np.mgrid[0:S, 0:S]
    imgs = [np.stack([(xx * 4 + k * 10) % 256, (yy * 4) % 256, np.full((S, S), 40 * (k % 6))],
                     -1).astype(np.uint8) for k in cand]
    mask = rng.random((b, S, S)) > 0.2
    return {
        "transform": transform,
        "bounds": np.stack([x0, np.full(b, 5e6 - 32), x0 + 32, np.full(b, 5e6)], axis=1),
        "lonlat": rng.uniform(-1, 1, (b, 5, 2)) + [15.0, 45.0],
        "level": (cand // 2 % 2).astype(np.int16),
        "source": np.zeros(b, np.int16),
        "grid": np.stack([cand // 10, cand % 10], axis=1).astype(np.int32),
        "valid": mask.mean(axis=(1, 2)).astype(np.float32),
        "candidate": cand.astype(np.int64),
        "global": g,
        "dense": rng.standard_normal((b, *DENSE)).astype(np.float16),
        "jpeg": [jpeg(im) for im in imgs],
        "mask": mask,
    }


def concat(batches: list[dict]) -> dict:
    return {k: (sum((b[k] for b in batches), []) if k == "jpeg" else
                np.concatenate([b[k] for b in batches])) for k in batches[0]}


def base_manifest() -> dict:
    return {
        "mapdb_version": "0.1.0", "crs_wkt": 'PROJCS["WGS 84 / UTM zone 33N",GEOGCS["WGS 84",'
        'DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563]],PRIMEM["Greenwich",0],'
        'UNIT["degree",0.0174532925199433]],PROJECTION["Transverse_Mercator"],'
        'PARAMETER["latitude_of_origin",0],PARAMETER["central_meridian",15],'
        'PARAMETER["scale_factor",0.9996],PARAMETER["false_easting",500000],'
        'PARAMETER["false_northing",0],UNIT["metre",1],AUTHORITY["EPSG","32633"]]',
        "crs": "EPSG:32633", "levels": [0.5, 1.0], "tile_px": S, "overlap": 0.5, "min_valid": 0.5,
        "preset": "xfeat",
        "models": {"backbone": {"name": "xfeat", "weights_sha256": "0" * 64, "global_dim": D,
                                "dense_dim": DENSE[2], "dense_stride": 16}},
        "build_args": {"batch_size": 4}, "jpeg_quality": 95, "area_km2": 0.25,
        "inputs": [{"path": "m.tif", "sha256": "a" * 64, "crs": "EPSG:32633",
                    "bounds_lonlat": [15.0, 45.0, 15.1, 45.1], "width": 512, "height": 512,
                    "bands": [1, 2, 3]}],
    }


def open_writer(path: Path, fp: str = "fp1") -> PackWriter:
    return PackWriter.open(path, base_manifest(), tile_px=S, global_dim=D, dense_shape=DENSE,
                           fingerprint=fp)


def finish(w: PackWriter, candidates: int = 40) -> None:
    idx = faiss_index.build_index(w.read_global(), "flat")
    update = {"created": "2024-05-01T12:00:00+00:00",
              "counts": {"tiles": w.committed, "candidates": candidates,
                         "skipped_invalid": candidates - w.committed},
              "index": {"kind": "flat", "ntotal": int(idx.ntotal)}}
    w.finalize(update, faiss_index.serialize(idx), faiss_index.index_kind(idx))


@pytest.fixture
def batches() -> list[dict]:
    return [make_batch(0, 5), make_batch(10, 4), make_batch(20, 3)]


@pytest.fixture
def built(tmp_path, batches) -> Path:
    part = tmp_path / "p.h5.partial"
    w = open_writer(part)
    for b in batches:
        w.append(b)
    finish(w)
    final = tmp_path / "p.h5"
    os.replace(part, final)
    return final


def test_round_trip_every_column(built, batches):
    want = concat(batches)
    with Pack(built) as p:
        assert p.n == len(p) == 12 and p.tile_px == S and p.levels == [0.5, 1.0]
        assert p.crs.to_epsg() == 32633
        np.testing.assert_array_equal(p.transforms(), want["transform"])
        np.testing.assert_array_equal(p.bounds(), want["bounds"])
        np.testing.assert_array_equal(p.lonlat(), want["lonlat"])
        np.testing.assert_array_equal(p.levels_col(), want["level"])
        np.testing.assert_array_equal(p.sources(), want["source"])
        np.testing.assert_array_equal(p.grid(), want["grid"])
        np.testing.assert_array_equal(p.valid(), want["valid"])
        np.testing.assert_array_equal(p.candidates(), want["candidate"])
        np.testing.assert_array_equal(p.global_desc(), want["global"])
        assert p.global_desc().dtype == np.float32
        np.testing.assert_array_equal(p.gsd_col(), np.where(want["level"] == 1, 1.0, 0.5))
        ids = [7, 2, 7, 11]
        dense = p.dense(ids)
        assert dense.dtype == np.float32 and dense.shape == (4, *DENSE)
        np.testing.assert_array_equal(dense, want["dense"][ids].astype(np.float32))
        for i in (0, 6, 11):
            assert p.jpeg(i) == want["jpeg"][i]
            t = p.tile(i)
            assert t.array.shape == (S, S, 3) and t.array.dtype == np.uint8
            np.testing.assert_array_equal(t.mask, want["mask"][i])
            from PIL import Image

            ref = np.asarray(Image.open(io.BytesIO(want["jpeg"][i])).convert("RGB"))
            np.testing.assert_array_equal(t.array, ref)
            s = p.spec(i)
            assert s.index == i and s.size == S and s.level == want["level"][i]
            assert s.gsd == [0.5, 1.0][want["level"][i]]
            assert (s.grid_row, s.grid_col) == tuple(want["grid"][i])
            assert s.transform == Affine(*want["transform"][i])
            assert t.crs == p.crs and t.transform == s.transform
        with pytest.raises(IndexError):
            p.spec(12)
        scores, top = faiss_index.search(p.index(), p.global_desc()[:3], 1)
        assert top[:, 0].tolist() == [0, 1, 2]
        m = p.manifest
        # float16 features: the schema-3 layout (quantized packs are 4: tests/test_size.py)
        assert m["schema_version"] == pk.schema_for("float16") == 3 and m["counts"]["tiles"] == 12
        assert m["index"] == {"kind": "flat", "ntotal": 12}
        assert set(m["checksums"]) == set(pk.DATASETS) | {pk.CRC}


def test_layout_chunking_and_compression(built):
    with h5py.File(built, "r") as f:
        dense, mask = f["features/dense"], f["imagery/mask"]
        assert dense.chunks == (1, *DENSE) and dense.compression == "gzip"
        assert mask.chunks == (1, S, S // 8) and mask.compression == "gzip"
        assert mask.dtype == np.uint8
        for name in pk.ROW_DATASETS + (pk.JPEG_BYTES,):
            assert f[name].maxshape[0] is None, name
        assert f[pk.INDEX].chunks is None  # contiguous
        assert f.attrs["schema_version"] == 3 and f.attrs["state"] == "complete"
        assert json.loads(f.attrs["manifest"])["checksums"]["tiles/transform"] == \
            pk.dataset_sha256(f["tiles/transform"])


def test_manifest_matches_json_schema(built):
    jsonschema = pytest.importorskip("jsonschema")
    schema = json.loads(SCHEMA.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)
    with Pack(built) as p:
        manifest = p.manifest
    validator.validate(manifest)
    assert tuple(schema["required"]) == pk.REQUIRED_MANIFEST_KEYS
    assert set(schema["properties"]["checksums"]["required"]) == set(pk.DATASETS)
    broken = json.loads(json.dumps(manifest))
    broken["index"]["kind"] = "lsh"
    del broken["crs_wkt"]
    assert len(list(validator.iter_errors(broken))) == 2


def test_verify_clean_pack(built):
    assert verify(built) == []


def _flip(path: Path, offset: int) -> None:
    with open(path, "r+b") as fh:
        fh.seek(offset)
        byte = fh.read(1)
        fh.seek(offset)
        fh.write(bytes([byte[0] ^ 0xFF]))


@pytest.mark.parametrize("name", ["imagery/jpeg", "tiles/transform", "features/dense",
                                  "index/faiss"])
def test_verify_names_a_flipped_byte(built, name):
    with h5py.File(built, "r") as f:
        ds = f[name]
        if ds.chunks is None:
            offset = ds.id.get_offset() + ds.id.get_storage_size() // 2
        else:
            chunk = ds.id.get_chunk_info(0)  # an uncompressed chunk is padded past the data
            offset = chunk.byte_offset + min(chunk.size, ds.size * ds.dtype.itemsize) // 2
    _flip(built, offset)
    problems = verify(built)
    assert problems, name
    assert any(p.startswith(f"/{name}:") for p in problems), problems
    # nothing else blamed; the per-tile check names the tiles a query would skip
    assert all(("/" + name) in p or p.startswith("tiles: ") for p in problems), problems
    if name != "index/faiss":
        assert any(p.startswith("tiles: ") for p in problems), problems
    if name == "features/dense":  # readers report the damage as a PackError, not an h5py error
        with Pack(built) as p, pytest.raises(PackError, match="/features/dense"):
            p.dense([0])


def test_verify_reports_index_mismatch(built):
    with h5py.File(built, "r+") as f:  # a self-consistent pack whose index lost rows
        desc = f["features/global"][()]
        idx = faiss_index.build_index(desc[:5], "flat")
        del f[pk.INDEX]
        f.create_dataset(pk.INDEX, data=faiss_index.serialize(idx))
        m = json.loads(f.attrs["manifest"])
        m["checksums"][pk.INDEX] = pk.dataset_sha256(f[pk.INDEX])
        f.attrs["manifest"] = json.dumps(m)
    problems = verify(built)
    assert len(problems) == 1 and "holds 5 vectors" in problems[0] and "/index/faiss" in problems[0]


def test_open_errors(tmp_path, built):
    with pytest.raises(PackError, match="no such pack"):
        Pack(tmp_path / "missing.h5")
    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"not an hdf5 file at all" * 100)
    with pytest.raises(PackError, match="is not a mapdb pack or is corrupt; rebuild it"):
        Pack(garbage)
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(built.read_bytes()[: built.stat().st_size // 3])
    with pytest.raises(PackError, match="not a mapdb pack or is corrupt|corrupt"):
        Pack(truncated)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = 1
    with pytest.raises(PackError, match="not a mapdb pack"):
        Pack(other)


def test_open_wrong_schema_version(built):
    with h5py.File(built, "r+") as f:
        f.attrs["schema_version"] = SCHEMA_VERSION + 1
    with pytest.raises(PackError) as e:
        Pack(built)
    msg = str(e.value)
    assert f"version {SCHEMA_VERSION + 1}" in msg and "versions [1, 2, 3, 4]" in msg
    assert "rebuild" in msg and str(built) in msg


def test_a_version_1_pack_still_opens_as_a_plane(built):
    with h5py.File(built, "r+") as f:  # a v1 pack is a v2 pack without terrain heights
        f.attrs["schema_version"] = 1
    with Pack(built) as p:
        assert not p.has_heights and p.heights(0) is None and p.n > 0


def test_open_missing_dataset(built):
    with h5py.File(built, "r+") as f:
        del f["features/dense"]
    with pytest.raises(PackError, match="/features/dense"):
        Pack(built)


def test_partial_file_is_not_a_pack(tmp_path, batches):
    part = tmp_path / "p.h5.partial"
    w = open_writer(part)
    w.append(batches[0])
    w.close()
    with pytest.raises(PackError, match="unfinished build"):
        Pack(part)


def test_resume_keeps_committed_and_overwrites_the_rest(tmp_path, built, batches):
    part = tmp_path / "r.h5.partial"
    w = open_writer(part)
    w.append(batches[0])
    w.append(batches[1])
    w.close()
    with h5py.File(part, "r+") as f:  # as if killed after batch 1's rows but before its commit
        f.attrs["committed"] = 5
        f.attrs["last_candidate"] = int(batches[0]["candidate"][-1])
        f["tiles/valid"][5:] = -1.0  # garbage in the uncommitted rows
    w = open_writer(part)
    assert w.committed == 5 and w.last_candidate == batches[0]["candidate"][-1]
    with pytest.raises(ValueError, match="candidates must increase"):
        w.append(batches[0])  # a resumed build must continue after last_candidate
    w.append(batches[1])
    w.append(batches[2])
    assert w.committed == 12
    finish(w)
    with Pack(part) as a, Pack(built) as b:
        assert a.manifest["checksums"] == b.manifest["checksums"]
        np.testing.assert_array_equal(a.valid(), b.valid())


KILL_SCRIPT = """
import os, sys
sys.path.insert(0, {tests!r})
import test_pack as t
from mapdb.pack import PackWriter
w = t.open_writer(__import__("pathlib").Path({part!r}))
bs = [t.make_batch(0, 5), t.make_batch(10, 4), t.make_batch(20, 3)]
w.append(bs[0])
PackWriter._commit = lambda self, *a: os.kill(os.getpid(), 9)  # die between flush and commit
w.append(bs[1])
"""


def test_kill_9_mid_append_resumes_to_identical_content(tmp_path, built, batches):
    part = tmp_path / "k.h5.partial"
    script = KILL_SCRIPT.format(tests=str(Path(__file__).parent), part=str(part))
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=60)
    assert proc.returncode == -9, proc.stderr.decode()
    w = open_writer(part)
    assert w.committed == 5 and w.last_candidate == 8
    w.append(batches[1])
    w.append(batches[2])
    finish(w)
    with Pack(part) as a, Pack(built) as b:
        assert a.manifest["checksums"] == b.manifest["checksums"]
    assert verify(part) == []


def test_different_fingerprint_starts_over(tmp_path, batches, caplog):
    part = tmp_path / "f.h5.partial"
    w = open_writer(part, fp="old")
    w.append(batches[0])
    w.close()
    with caplog.at_level(logging.WARNING, logger="mapdb.pack"):
        w = open_writer(part, fp="new")
    assert w.committed == 0 and w.last_candidate == -1
    assert "starting the build over" in caplog.text
    w.append(batches[0])
    assert w.committed == 5
    w.close()


def test_other_shapes_start_over(tmp_path, batches):
    part = tmp_path / "s.h5.partial"
    w = open_writer(part)
    w.append(batches[0])
    w.close()
    w = PackWriter.open(part, base_manifest(), tile_px=S, global_dim=D + 1, dense_shape=DENSE,
                        fingerprint="fp1")
    assert w.committed == 0
    w.close()


def test_garbage_partial_starts_over(tmp_path, batches):
    part = tmp_path / "g.h5.partial"
    part.write_bytes(b"\0" * 1000)
    w = open_writer(part)
    assert w.committed == 0
    w.append(batches[0])
    w.close()


def test_unwritable_directory(tmp_path):
    with pytest.raises(PackError, match="does not exist"):
        open_writer(tmp_path / "nope" / "p.h5.partial")
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(PackError, match="does not exist"):
        open_writer(afile / "p.h5.partial")
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        try:
            with pytest.raises(PackError, match="not writable"):
                open_writer(ro / "p.h5.partial")
        finally:
            ro.chmod(0o700)


def test_unwritable_directory_as_seen_by_os_access(tmp_path, monkeypatch):
    import mapdb.outputs

    monkeypatch.setattr(mapdb.outputs.os, "access", lambda p, mode: False)
    with pytest.raises(PackError, match=f"{tmp_path}.*not writable"):
        open_writer(tmp_path / "p.h5.partial")


@pytest.mark.parametrize("exc", [OSError(errno.ENOSPC, "No space left on device"),
                                 OSError("Can't write data (file write failed: errno = 28, "
                                         "error message = 'No space left on device')")])
def test_enospc_becomes_no_space_error(tmp_path, batches, monkeypatch, exc):
    part = tmp_path / "n.h5.partial"
    w = open_writer(part)
    w.append(batches[0])

    def full(self, key, value):
        raise exc

    monkeypatch.setattr(h5py.Dataset, "__setitem__", full)
    with pytest.raises(NoSpaceError) as e:
        w.append(batches[1])
    assert str(part) in str(e.value) and "run the same command again to resume" in str(e.value)
    assert w.committed == 5
    monkeypatch.undo()
    w.close()
    w = open_writer(part)
    assert w.committed == 5
    w.close()


def test_append_rejects_bad_batches(tmp_path, batches):
    w = open_writer(tmp_path / "b.h5.partial")
    bad = dict(batches[0])
    bad["global"] = bad["global"][:, :-1]
    with pytest.raises(ValueError, match="'global'"):
        w.append(bad)
    bad = dict(batches[0])
    del bad["mask"]
    with pytest.raises(ValueError, match="mask"):
        w.append(bad)
    assert w.committed == 0
    w.close()


def test_finalize_requires_manifest_keys(tmp_path, batches):
    m = base_manifest()
    del m["crs_wkt"]
    w = PackWriter.open(tmp_path / "m.h5.partial", m, tile_px=S, global_dim=D, dense_shape=DENSE,
                        fingerprint="x")
    w.append(batches[0])
    with pytest.raises(ValueError, match="crs_wkt"):
        finish(w)
    w.close()


def test_info_and_format(built, batches):
    d = info(built)
    assert d["tiles"] == 12 and d["area_km2"] == 0.25 and d["tile_px"] == S
    assert d["bytes"] == built.stat().st_size
    assert d["bytes_per_km2"] == pytest.approx(d["bytes"] / 0.25)
    assert d["levels"] == [0.5, 1.0] and d["crs"] == "EPSG:32633" and d["overlap"] == 0.5
    per_level = np.bincount(np.concatenate([b["level"] for b in batches]), minlength=2)
    assert d["tiles_per_level"] == {"0.5": per_level[0], "1.0": per_level[1]}
    assert d["created"] == "2024-05-01T12:00:00+00:00" and d["inputs"] == ["m.tif"]
    json.dumps(d)
    text = format_info(d)
    assert "12 tiles" in text and "EPSG:32633" in text and "xfeat" in text and "flat" in text
    assert 3 <= len(text.splitlines()) <= 8


def test_ivfpq_pack_verifies(tmp_path):
    part = tmp_path / "q.h5.partial"
    w = open_writer(part)
    w.append(make_batch(0, 1100))
    idx = faiss_index.build_index(w.read_global(), "ivfpq")
    assert faiss_index.index_kind(idx) == "ivfpq"
    w.finalize({"created": "2024-05-01T12:00:00Z",
                "counts": {"tiles": 1100, "candidates": 2200, "skipped_invalid": 1100}},
               faiss_index.serialize(idx), "ivfpq")
    assert verify(part) == []
    with Pack(part) as p:
        assert p.manifest["index"] == {"kind": "ivfpq", "ntotal": 1100}
        assert faiss_index.index_kind(p.index()) == "ivfpq"


def test_schema_accepts_build_py_model_records(built):
    jsonschema = pytest.importorskip("jsonschema")
    validator = jsonschema.Draft202012Validator(json.loads(SCHEMA.read_text()))
    with Pack(built) as p:
        m = p.manifest
    m["models"] = {"backbone": {"backbone": "xfeat", "weights_name": "xfeat.pt",
                                "weights_sha256": None, "global_dim": 64, "dense_dim": 64,
                                "dense_stride": 16}}
    validator.validate(m)
    del m["models"]["backbone"]["dense_stride"]
    assert not validator.is_valid(m)


def test_finalized_but_not_renamed_partial_resumes(tmp_path, built, batches):
    part = tmp_path / "c.h5.partial"
    w = open_writer(part)
    for b in batches:
        w.append(b)
    finish(w)  # crash before os.replace(partial, final)
    w = open_writer(part)
    assert w.committed == 12 and w.last_candidate == batches[-1]["candidate"][-1]
    finish(w)
    with Pack(part) as a, Pack(built) as b:
        assert a.manifest["checksums"] == b.manifest["checksums"]


def test_open_reads_no_column_and_spec_reads_single_rows(built, batches):
    rows = concat(batches)
    with Pack(built) as p:
        assert p._cache == {}  # opening reads attributes and shapes only
        for i in (0, 7, 11):
            s = p.spec(i)
            assert s.level == rows["level"][i] and s.source == rows["source"][i]
            assert (s.grid_row, s.grid_col) == tuple(rows["grid"][i])
            assert tuple(s.transform)[:6] == tuple(rows["transform"][i])
        assert p._cache == {}  # ... and so does spec(i): a few rows of a big pack, not columns
        np.testing.assert_array_equal(p.levels_col(), rows["level"])
        assert p.spec(7) == Pack(built).spec(7)  # from the cached column, the same record


@pytest.mark.parametrize("kind", ["ivfflat", "ivfpq-rerank", "hnsw"])
def test_new_index_kinds_make_packs_that_verify(tmp_path, kind):
    part = tmp_path / "k.h5.partial"
    w = open_writer(part)
    w.append(make_batch(0, 1100))
    idx = faiss_index.build_index(w.read_global(), kind)
    w.finalize({"created": "2024-05-01T12:00:00Z",
                "counts": {"tiles": 1100, "candidates": 2200, "skipped_invalid": 1100}},
               faiss_index.serialize(idx), faiss_index.index_kind(idx))
    assert verify(part) == []
    with Pack(part) as p:
        assert p.manifest["index"] == {"kind": kind, "ntotal": 1100}
        assert faiss_index.index_kind(p.index()) == kind
        jsonschema = pytest.importorskip("jsonschema")
        jsonschema.validate(p.manifest, json.loads(SCHEMA.read_text()))


@pytest.fixture
def big_tool():
    from conftest import load_tool

    return load_tool("make_big_pack")


def test_make_big_pack_copies_the_source_then_adds_distractors(tmp_path, built, big_tool,
                                                              monkeypatch, caplog):
    part = tmp_path / "donor.h5.partial"
    w = open_writer(part, fp="donor")
    w.append(make_batch(0, 6, seed=9))
    finish(w)
    donor = tmp_path / "donor.h5"
    os.replace(part, donor)
    out = big_tool.make(built, tmp_path / "big.h5", 40, [donor], seed=3, kind="flat")
    assert verify(out) == []
    with Pack(out) as b, Pack(built) as s, Pack(donor) as d:
        n = s.n
        assert b.n == 40 and b.manifest["counts"]["tiles"] == 40
        for col in ("transform", "level", "grid", "global", "candidate"):
            np.testing.assert_array_equal(b._column(col)[:n], s._column(col))
        assert all(b.jpeg(i) == s.jpeg(i) for i in range(n))
        k = np.arange(40 - n)
        assert all(b.jpeg(n + j) == d.jpeg(j % d.n) for j in k)
        np.testing.assert_array_equal(b.dense(n + k), d.dense(k % d.n))
        cos = np.einsum("ij,ij->i", b.global_desc()[n:], d.global_desc()[k % d.n])
        assert abs(cos.mean() - big_tool.JITTER_COS) < 0.002 and cos.max() < 1 - 1e-4
        assert (b.levels_col()[n:] == 0).all() and np.all(np.diff(b.candidates()) > 0)
        left = b.bounds()[n:, 0]
        assert left.min() >= s.bounds()[:, 2].max() + big_tool.EAST_GAP_M - 32
        assert len({tuple(g) for g in b.grid()[n:]}) == 40 - n  # one lattice cell each
        assert b.manifest["inputs"] == s.manifest["inputs"] + d.manifest["inputs"]
        assert (b.sources()[n:] == len(s.manifest["inputs"])).all()
        checksums = b.manifest["checksums"]
    # interrupted after two batches, the same command resumes to the same bytes
    monkeypatch.setattr(big_tool, "BATCH", 8)
    real_append, calls = PackWriter.append, []

    def dying_append(self, batch):
        calls.append(len(batch["jpeg"]))
        if len(calls) == 3:
            raise KeyboardInterrupt
        real_append(self, batch)

    monkeypatch.setattr(PackWriter, "append", dying_append)
    with pytest.raises(KeyboardInterrupt):
        big_tool.make(built, tmp_path / "again.h5", 40, [donor], seed=3, kind="flat")
    monkeypatch.setattr(PackWriter, "append", real_append)
    with caplog.at_level(logging.INFO, logger="mapdb.pack"):
        again = big_tool.make(built, tmp_path / "again.h5", 40, [donor], seed=3, kind="flat")
    assert "at row 16" in caplog.text  # resumed after the two committed batches
    with Pack(again) as a:
        assert a.manifest["checksums"] == checksums
