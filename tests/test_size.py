"""#10 §3 pack size: dense features quantized to int8 / int4 with a per-cell scale, WebP or
4:2:0 JPEG tile imagery, `mapdb build --compact`. The codes come back within half a scale step;
a compact pack records its encoding, opens, verifies and localizes frames; the per-tile CRC
covers the stored codes, scales and image bytes, so a damaged compact tile is skipped and named.
The measured MB/km² and SR of each encoding: benchmarks/size.md."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import rasterio
from pyproj import Geod
from rasterio.transform import from_origin

from conftest import cli_run as run
from mapdb import pack as pk
from mapdb.build import resolve_encoding
from mapdb.errors import InputError
from mapdb.pack import (Pack, PackWriter, dequantize_dense, quantize_dense, tile_crc, verify)
from mapdb.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "mapdb" / "data" / "sample_maps" / "sample_summer.tif"
MAP_PX = 768  # 384 m x 384 m at 0.5 m/px, as tests/test_query.py
CROP = (200, 200)
GEOD = Geod(ellps="WGS84")


def unit_cells(shape, seed=0) -> np.ndarray:
    """Random features, L2-normalised per cell like the backbone's, plus an all-zero cell."""
    x = np.random.default_rng(seed).standard_normal(shape).astype(np.float32)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    x[0, 0, 0] = 0.0
    return x


@pytest.mark.parametrize("dtype, levels", [("int8", 127), ("int4", 7)])
def test_quantized_features_come_back_within_half_a_step(dtype, levels):
    x = unit_cells((3, 8, 8, 64))
    x[1, 2, 3] *= 1e-3  # a weak cell keeps its own fine scale
    codes, scale = quantize_dense(x, dtype)
    assert codes.dtype == (np.int8 if dtype == "int8" else np.uint8)
    assert codes.shape == ((3, 8, 8, 64) if dtype == "int8" else (3, 8, 8, 32))
    assert scale.dtype == np.float16 and scale.shape == (3, 8, 8)
    back = dequantize_dense(codes, scale)
    assert back.shape == x.shape and back.dtype == np.float32
    step = scale.astype(np.float32)[..., None]
    # half a step, plus the float16 rounding of the scale at the largest code
    assert np.all(np.abs(back - x) <= step * (0.5 + levels * 2 ** -11) + 1e-7)
    # per cell: a scale shared with the unit cells would err by up to 0.5 / levels there
    assert np.abs(back[1, 2, 3] - x[1, 2, 3]).max() < 1e-4
    assert not back[0, 0, 0].any()  # the zero cell stays zero
    live = x.any(-1)
    cos = (back * x).sum(-1)[live] / (np.linalg.norm(back, axis=-1) * np.linalg.norm(x, axis=-1))[live]
    assert cos.min() > (0.9998 if dtype == "int8" else 0.98)


def test_int4_codes_keep_their_sign_and_order():
    x = np.zeros((1, 1, 1, 8), np.float32)
    x[..., :] = [7, -7, 3, -1, 0, 6, -4, 1]
    codes, scale = quantize_dense(x, "int4")
    assert float(scale[0, 0, 0]) == 1.0
    assert codes.reshape(-1).tolist() == [0x79, 0x3F, 0x06, 0xC1]  # high nibble = even channel
    assert dequantize_dense(codes, scale).reshape(-1).tolist() == x.reshape(-1).tolist()


@pytest.mark.parametrize("dtype", ["int8", "int4"])
def test_a_quantized_pack_round_trips_through_the_writer(tmp_path, dtype):
    from test_pack import DENSE, D, S, base_manifest, finish, make_batch

    batches = [make_batch(0, 4), make_batch(8, 3)]
    part = tmp_path / "q.h5.partial"
    w = PackWriter.open(part, base_manifest(), tile_px=S, global_dim=D, dense_shape=DENSE,
                        fingerprint="f", dense_dtype=dtype)
    for b in batches:
        w.append({**b, "dense": b["dense"].astype(np.float32)})
    finish(w)
    part.rename(tmp_path / "q.h5")
    dense = np.concatenate([b["dense"] for b in batches]).astype(np.float32)
    with Pack(tmp_path / "q.h5") as p:
        assert p.version == 4 and p.manifest["schema_version"] == 4
        assert p.dense_dtype == dtype and p.has_crc
        got = p.dense([6, 0, 6])
        want = dequantize_dense(*quantize_dense(dense, dtype))[[6, 0, 6]]
        assert got.shape == (3, *DENSE) and np.array_equal(got, want)
        step = np.abs(dense).max(-1, keepdims=True) / pk.DENSE_LEVELS[dtype]
        assert np.all(np.abs(p.dense(range(7)) - dense) <= 0.51 * step + 1e-6)
        assert all(p.tile_damage(i) is None for i in range(p.n))
        assert pk.DENSE_SCALE in p.manifest["checksums"]
    assert verify(tmp_path / "q.h5") == []


def test_encoding_options_are_checked_once():
    assert resolve_encoding(False, None, None, None, None) == {
        "dense_dtype": "int8", "image_format": "jpeg", "jpeg_quality": 90, "chroma": "4:4:4"}
    assert resolve_encoding(False, "float16", None, None, None)["dense_dtype"] == "float16"
    c = resolve_encoding(True, None, None, None, None)
    assert c == {"dense_dtype": "int4", "image_format": "jpeg", "jpeg_quality": 75,
                 "chroma": "4:2:0"}
    assert resolve_encoding(True, "int8", None, 80, None)["dense_dtype"] == "int8"
    assert resolve_encoding(False, None, "webp", None, "4:4:4")["chroma"] == "4:2:0"
    for bad in (("float32", None, None, None), (None, "png", None, None),
                (None, None, 0, None), (None, None, 101, None), (None, None, None, "4:2:2")):
        with pytest.raises(InputError):
            resolve_encoding(False, *bad)


# -- a compact pack end to end ------------------------------------------------------------------


def _write_map(path: Path, rgb: np.ndarray) -> Path:
    with rasterio.open(path, "w", driver="GTiff", height=rgb.shape[0], width=rgb.shape[1], count=3,
                       dtype="uint8", crs="EPSG:32633",
                       transform=from_origin(500000.0, 5000000.0, 0.5, 0.5)) as dst:
        dst.write(rgb.transpose(2, 0, 1))
    return path


@pytest.fixture(scope="module")
def packs(tmp_path_factory) -> dict:
    """Packs of one crop of the sample map: `compact` (--compact), `webp` (--compact with WebP
    tiles at quality 50), `f16` (float16 features, today's before int8), and `flight` over it."""
    if not SAMPLE.is_file():
        pytest.skip(f"{SAMPLE} missing; run python tools/make_sample_map.py")
    d = tmp_path_factory.mktemp("compact")
    r0, c0 = CROP
    with rasterio.open(SAMPLE) as src:
        rgb = src.read([1, 2, 3], window=((r0, r0 + MAP_PX), (c0, c0 + MAP_PX))).transpose(1, 2, 0)
    _write_map(d / "map.tif", rgb)
    args = ["--tile-px", "256", "--threads", "1"]
    out = {}
    for name, opts, line in (
            ("compact", ["--compact"], "dense int4, imagery jpeg q75 4:2:0"),
            ("webp", ["--compact", "--image-format", "webp", "--image-quality", "50"],
             "dense int4, imagery webp q50 4:2:0"),
            ("f16", ["--dense", "float16"], "dense float16, imagery jpeg q90 4:4:4")):
        r = run("build", d / "map.tif", "-o", d / f"{name}.h5", *opts, *args)
        assert r.exit_code == 0, r.output
        assert line in r.output  # `mapdb info`'s storage line
        out[name] = d / f"{name}.h5"
    out["flight"] = simulate(d / "map.tif", d / "flight", pattern="random", n_frames=3,
                             alt_m=100.0, hfov_deg=60.0, size=(320, 240), tilt_deg=0.5, seed=1)
    return out


def test_a_compact_pack_records_its_encoding_and_is_smaller(packs):
    small, webp, default = packs["compact"], packs["webp"], packs["f16"]
    with Pack(small) as p, Pack(webp) as w, Pack(default) as q:
        assert p.manifest["encoding"] == {"dense": "int4", "image": "jpeg", "quality": 75,
                                          "chroma": "4:2:0"}
        assert p.manifest["build_args"]["compact"] is True and p.version == 4
        assert p._f[pk.COLUMNS["dense"][0]].dtype == np.uint8 and pk.DENSE_SCALE in p._f
        assert p.jpeg(0)[:2] == b"\xff\xd8" and q.jpeg(0)[:2] == b"\xff\xd8"
        assert w.manifest["encoding"] == {"dense": "int4", "image": "webp", "quality": 50,
                                          "chroma": "4:2:0"}
        assert w.jpeg(0)[:4] == b"RIFF" and w.jpeg(0)[8:12] == b"WEBP"
        for pk_ in (p, w):  # decoded transparently, the same tiles as the float16 pack
            assert pk_.n == q.n and pk_.tile(0).array.shape == (256, 256, 3)
            assert np.abs(pk_.tile(3).array.astype(int) - q.tile(3).array).mean() < 8
        assert q.manifest["encoding"]["dense"] == "float16" and q.version == 3
        # same tiles, same model: the decoded features agree with the float16 ones
        a, b = p.dense(range(p.n)), q.dense(range(q.n))
        assert a.shape == b.shape
        cos = (a * b).sum(-1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1),
                                           1e-12)
        assert np.median(cos) > 0.98
        st_p, st_w, st_q = pk.storage(p._f), pk.storage(w._f), pk.storage(q._f)
    assert st_p["dense"] < 0.3 * st_q["dense"] and st_p["imagery"] < 0.75 * st_q["imagery"]
    assert st_w["imagery"] < st_p["imagery"]
    assert small.stat().st_size < 0.5 * default.stat().st_size
    assert verify(small) == [] and verify(webp) == []
    info = json.loads(run("info", small, "--json").output)
    assert info["encoding"]["dense"] == "int4" and 0 < info["storage"]["dense"] < st_q["dense"]


def _errors(fixes_csv: Path, flight: Path) -> list[float]:
    truth = {r["image"]: r for r in csv.DictReader(open(flight, newline=""))}
    out = []
    for r in csv.DictReader(open(fixes_csv, newline="")):
        if r["status"] == "ok":
            t = truth[r["image"]]
            out.append(GEOD.inv(float(t["lon"]), float(t["lat"]), float(r["lon"]),
                                float(r["lat"]))[2])
    return out


@pytest.mark.parametrize("name", ["compact", "webp"])
def test_a_compact_pack_localizes_frames(packs, tmp_path, name):
    r = run("query", packs[name], packs["flight"], "-o", tmp_path / "fixes.csv", "--threads", "1")
    assert r.exit_code == 0, r.output
    err = _errors(tmp_path / "fixes.csv", packs["flight"])
    assert len(err) >= 2 and max(err) < 4.0, err


@pytest.mark.parametrize("name", ["compact", "webp"])
def test_a_damaged_compact_tile_is_caught_by_its_crc(packs, tmp_path, name):
    small = packs[name]
    for what in ("dense", "scale", "image"):
        bad = tmp_path / f"bad-{what}.h5"
        bad.write_bytes(small.read_bytes())
        with h5py.File(bad, "r+") as f:
            if what == "image":  # one byte in the middle of tile 1's image file
                off, n = int(f[pk.JPEG_OFFSET][1]), int(f[pk.JPEG_LENGTH][1])
                f[pk.JPEG_BYTES][off + n // 2] ^= 0x10
            else:  # rewritten through HDF5: the chunk reads fine, only the CRC can tell
                ds = f[pk.COLUMNS["dense"][0] if what == "dense" else pk.DENSE_SCALE]
                row = ds[1]
                flat = row.reshape(-1).view(np.uint8)
                flat[flat.size // 2] ^= 0x10
                ds[1] = row
        with Pack(bad) as p:
            assert p.tile_damage(0) is None
            why = p.tile_damage(1)
            assert why is not None and "crc" in why, (what, why)
            assert tile_crc(**p._rows(0)) == int(p._f[pk.CRC][0])
        problems = verify(bad)
        assert any("tiles: 1 damaged" in s and "1 (" in s for s in problems), problems


def test_a_quantized_partial_resumes_and_another_encoding_starts_over(tmp_path, caplog):
    from test_pack import DENSE, D, S, base_manifest, finish, make_batch

    def writer(dtype):
        return PackWriter.open(part, base_manifest(), tile_px=S, global_dim=D, dense_shape=DENSE,
                               fingerprint="f", dense_dtype=dtype)

    part = tmp_path / "r.h5.partial"
    w = writer("int8")
    w.append(make_batch(0, 4))
    w.close()  # interrupted after one batch
    w = writer("int8")
    assert w.committed == 4  # resumed
    w.append(make_batch(8, 3))
    w.close()
    with h5py.File(part, "r") as f:
        assert f[pk.DENSE_SCALE].shape[0] == 7 and f[pk.COLUMNS["dense"][0]].dtype == np.int8
    w = writer("int4")  # other storage: the partial file is not this build's
    assert w.committed == 0
    w.append(make_batch(0, 2))
    finish(w)
    with Pack(part) as p:
        assert p.dense_dtype == "int4" and p.n == 2
