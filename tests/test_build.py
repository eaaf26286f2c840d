"""build.py end to end (real xfeat weights, tiny mosaics): the index finds each tile's own
descriptor, stored tiles show the ground their georeference says (rotated inputs included), a build
killed with SIGKILL (between batches, or between a batch's data and its commit) or stopped by a
full disk resumes to the same content as an uninterrupted build, inputs outside the requested area
are refused, and every real GeoTIFF of ../shared/data/geotiffs builds a pack that verifies."""

from __future__ import annotations

import hashlib
import json
import logging
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import rasterio
from affine import Affine
from conftest import fill_disk_at, texture
from rasterio.transform import from_origin

from mapdb import index as faiss_index
from mapdb.build import build, partial_path
from mapdb.errors import GeorefError, NoSpaceError
from mapdb.pack import Pack, PackWriter, verify

ROOT = Path(__file__).resolve().parents[1]
SIZE = 384  # mosaic side, px
ARGS = {"tile_px": 128, "batch_size": 2, "threads": 1, "progress": False}  # 45 of 49 tiles


def smooth_texture(size: int, seed: int) -> np.ndarray:
    """conftest's texture, blurred so that bilinear resampling reproduces it to ~1 grey level."""
    import cv2

    return cv2.GaussianBlur(texture(size, size, seed), (0, 0), 1.5)


def write_tif(path: Path, rgb: np.ndarray, transform: Affine, crs: str = "EPSG:32633") -> Path:
    h, w = rgb.shape[:2]
    with rasterio.open(path, "w", driver="GTiff", height=h, width=w, count=3, dtype="uint8",
                       crs=crs, transform=transform) as dst:
        dst.write(rgb.transpose(2, 0, 1))
    return path


@pytest.fixture(scope="module")
def mosaic(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("mosaic")
    tr = from_origin(500000.0, 5000000.0, 0.5, 0.5)
    return write_tif(d / "area.tif", smooth_texture(SIZE, 3), tr)


@pytest.fixture(scope="module")
def reference(mosaic, tmp_path_factory) -> Path:
    """An uninterrupted build: what every resumed build must equal."""
    return build([mosaic], tmp_path_factory.mktemp("ref") / "ref.h5", **ARGS)


def _plain(v):
    if isinstance(v, bytes):
        return v.decode()
    return v.tolist() if isinstance(v, np.ndarray) else v


def pack_content(path: Path) -> dict:
    """Every dataset's dtype, shape, attributes and sha256 of its bytes, the root attributes and
    the manifest without `created` (the only thing allowed to differ between two builds)."""
    out: dict = {}
    with h5py.File(path, "r") as f:
        manifest = json.loads(f.attrs["manifest"])
        manifest.pop("created")
        out["/manifest"] = manifest
        out["/attrs"] = {k: _plain(v) for k, v in f.attrs.items() if k != "manifest"}

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                digest = hashlib.sha256(obj[()].tobytes()).hexdigest()
                out[name] = (obj.dtype.str, obj.shape, digest,
                             {k: _plain(v) for k, v in obj.attrs.items()})

        f.visititems(visit)
    return out


def bilinear(img: np.ndarray, cols: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Sample (H, W, 3) at continuous pixel coordinates (pixel centres at +0.5)."""
    u, v = cols - 0.5, rows - 0.5
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = (u - u0)[:, None], (v - v0)[:, None]
    h, w = img.shape[:2]

    def at(r, c):
        return img[np.clip(r, 0, h - 1), np.clip(c, 0, w - 1)].astype(np.float64)

    return ((1 - fv) * ((1 - fu) * at(v0, u0) + fu * at(v0, u0 + 1))
            + fv * ((1 - fu) * at(v0 + 1, u0) + fu * at(v0 + 1, u0 + 1)))


def tile_errors(pack: Path, rgb: np.ndarray, src_transform: Affine, shift=(0.0, 0.0)) -> np.ndarray:
    """|stored tile pixel - source at the pixel's world point| over every valid interior pixel of
    every tile; `shift` (source px) displaces the lookup, to show the check is sensitive."""
    errs = []
    inv = ~src_transform
    with Pack(pack) as p:
        for i in range(len(p)):
            tile = p.tile(i)
            rows, cols = np.nonzero(tile.mask)
            xs, ys = tile.transform @ (cols + 0.5, rows + 0.5)
            sc, sr = inv @ (xs, ys)
            sc, sr = sc + shift[0], sr + shift[1]
            inner = (sc > 2) & (sr > 2) & (sc < rgb.shape[1] - 2) & (sr < rgb.shape[0] - 2)
            expect = bilinear(rgb, sc[inner], sr[inner])
            errs.append(np.abs(tile.array[rows[inner], cols[inner]] - expect).ravel())
    return np.concatenate(errs)


# -- the index and the stored tiles ------------------------------------------------------------


def test_index_returns_each_tile_for_its_own_descriptor(reference):
    with Pack(reference) as p:
        desc = p.global_desc()
        idx = p.index()
        assert idx.ntotal == len(p) == desc.shape[0] >= 40
        assert p.manifest["index"] == {"kind": "flat", "ntotal": len(p)}
        np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
        scores, ids = faiss_index.search(idx, desc, 5)
    assert (ids[:, 0] == np.arange(len(desc))).all()
    np.testing.assert_allclose(scores[:, 0], 1.0, atol=1e-4)
    assert (scores[:, 1] < scores[:, 0]).all()  # no duplicate descriptors among distinct tiles


def test_stored_tiles_show_the_ground_their_transform_says(mosaic, reference):
    with rasterio.open(mosaic) as src:
        rgb, tr = src.read().transpose(1, 2, 0), src.transform
    errs = tile_errors(reference, rgb, tr)
    assert errs.size > 100_000
    assert errs.mean() < 1.5, errs.mean()  # JPEG q90 of a smooth image
    assert tile_errors(reference, rgb, tr, shift=(1.0, 0.0)).mean() > 2 * errs.mean()
    with Pack(reference) as p:
        assert p.crs.to_epsg() == 32633 and p.levels == [0.5]
        t = p.transforms()
        assert (t[:, 0] == 0.5).all() and (t[:, 4] == -0.5).all() and (t[:, [1, 3]] == 0).all()
        assert (p.valid() >= 0.5).all()
        assert (np.diff(p.candidates()) > 0).all()


def test_rotated_georeference_builds_and_verifies(tmp_path):
    rgb = smooth_texture(288, 5)
    tr = Affine.translation(500300.0, 5000100.0) @ Affine.rotation(25.0) @ Affine.scale(0.5, -0.5)
    src = write_tif(tmp_path / "rotated.tif", rgb, tr)
    pack = build([src], tmp_path / "rotated.h5", **ARGS)
    assert verify(pack) == []
    with Pack(pack) as p:
        assert len(p) >= 10 and p.crs.to_epsg() == 32633 and p.levels == [0.5]
        t = p.transforms()
        assert (t[:, [1, 3]] == 0).all()  # tiles are north-up in the working CRS
        # the rotated footprint leaves invalid corners in edge tiles
        assert p.valid().min() < 1.0 and p.mask(int(np.argmin(p.valid()))).sum() > 0
    errs = tile_errors(pack, rgb, tr)
    assert errs.size > 50_000 and errs.mean() < 1.5, errs.mean()
    assert tile_errors(pack, rgb, tr, shift=(0.0, 1.0)).mean() > 2 * errs.mean()


def test_inputs_outside_the_requested_area_are_refused(mosaic, tmp_path):
    out = tmp_path / "far.h5"
    with pytest.raises(GeorefError, match="do not overlap") as exc:
        build([mosaic], out, bounds_lonlat=(-80.0, 40.0, -79.9, 40.1), **ARGS)
    msg = str(exc.value)
    assert str(mosaic) in msg and "\n" not in msg
    assert not out.exists() and not partial_path(out).exists()


def test_bounds_inside_the_mosaic_keep_only_those_tiles(mosaic, reference, tmp_path):
    from mapdb import geo

    with Pack(reference) as p:
        full = len(p)
        crs = p.crs
    # lon/lat box around the mosaic's north-west quarter (x 500000..500096, y 4999904..5000000)
    lon, lat = geo.transform_xy(np.array([500000.0, 500096.0]), np.array([4999904.0, 5000000.0]),
                                crs, "EPSG:4326")
    bounds = (float(lon.min()), float(lat.min()), float(lon.max()), float(lat.max()))
    pack = build([mosaic], tmp_path / "clip.h5", bounds_lonlat=bounds, **ARGS)
    with Pack(pack) as p:
        assert 0 < len(p) < full
        b = p.bounds()
        assert (b[:, 0] < 500096.0 + 1).all() and (b[:, 3] > 4999904.0 - 1).all()
        assert p.manifest["build_args"]["bounds_lonlat"] == list(bounds)


# -- resume ------------------------------------------------------------------------------------

KILLER = """
import os, signal, sys
from pathlib import Path
import mapdb.pack as pk
from mapdb.build import build

src, out, n, where = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
calls = [0]
name = "append" if where == "after_commit" else "_commit"
orig = getattr(pk.PackWriter, name)

def killing(self, *args):
    if where == "after_commit":
        orig(self, *args)
    calls[0] += 1
    if calls[0] == n:  # the n-th batch: committed (after_commit) or flushed but uncommitted
        os.kill(os.getpid(), signal.SIGKILL)
    if where != "after_commit":
        orig(self, *args)

setattr(pk.PackWriter, name, killing)
build([Path(src)], Path(out), tile_px=128, batch_size=2, threads=1, progress=False)
"""


@pytest.mark.parametrize("where,committed", [("after_commit", 6), ("before_commit", 4)])
def test_resume_after_sigkill_equals_an_uninterrupted_build(mosaic, reference, tmp_path, caplog,
                                                            where, committed):
    out = tmp_path / "killed.h5"
    proc = subprocess.run([sys.executable, "-c", KILLER, str(mosaic), str(out), "3", where],
                          capture_output=True, text=True, timeout=240, cwd=ROOT,
                          check=False)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    part = partial_path(out)
    assert part.exists() and not out.exists()
    with h5py.File(part, "r") as f:
        assert f.attrs["state"] == "partial" and int(f.attrs["committed"]) == committed
        # before_commit: batch 3's rows are on disk beyond the committed count
        assert f["tiles/transform"].shape[0] == 6

    appended = []
    orig = PackWriter.append

    def counting(self, batch):
        appended.append(len(batch["jpeg"]))
        orig(self, batch)

    PackWriter.append = counting
    try:
        with caplog.at_level(logging.WARNING, logger="mapdb"):
            build([mosaic], out, **ARGS)
    finally:
        PackWriter.append = orig
    assert any(f"{committed} tiles already built" in r.getMessage() for r in caplog.records)
    with Pack(reference) as p:
        total = len(p)
    assert sum(appended) == total - committed  # resumed, not started over
    assert not part.exists()
    assert pack_content(out) == pack_content(reference)
    assert verify(out) == []


def test_full_disk_keeps_the_partial_and_rerun_resumes(mosaic, reference, tmp_path, monkeypatch):
    out = tmp_path / "full.h5"
    real_append = fill_disk_at(monkeypatch, 4)
    with pytest.raises(NoSpaceError, match="no space left") as exc:
        build([mosaic], out, **ARGS)
    assert str(partial_path(out)) in str(exc.value) and "resume" in str(exc.value)
    assert not out.exists()
    with h5py.File(partial_path(out), "r") as f:
        assert int(f.attrs["committed"]) == 6
    monkeypatch.setattr(PackWriter, "append", real_append)  # space freed
    build([mosaic], out, **ARGS)
    assert pack_content(out) == pack_content(reference)


STOP_MID_READ = """
import errno, sys, threading
from pathlib import Path
import mapdb.pack as pk
from mapdb.build import build
from mapdb.errors import NoSpaceError

def full(self, batch):
    raise OSError(errno.ENOSPC, "No space left on device")

pk.PackWriter.append = full
before = set(threading.enumerate())
for i in range(3):
    try:
        build([Path(sys.argv[1])], Path(sys.argv[2]) / f"p{i}.h5", tile_px=256, batch_size=1,
              threads=1, progress=False)
    except NoSpaceError:
        pass
    left = [t.name for t in set(threading.enumerate()) - before]
    assert not left, f"build {i} left threads running: {left}"
"""


def test_a_failed_write_stops_the_reader_thread_first(tmp_path):
    """The tile-reading thread must be finished before the build closes its rasters: GDAL crashes
    (SIGSEGV) when a dataset is closed under a read in another thread."""
    rgb = smooth_texture(1024, 2)
    tr = Affine.translation(500300.0, 5000100.0) @ Affine.rotation(25.0) @ Affine.scale(0.5, -0.5)
    src = write_tif(tmp_path / "big.tif", rgb, tr)  # ~100 candidates: reading outpaces the write
    proc = subprocess.run([sys.executable, "-c", STOP_MID_READ, str(src), str(tmp_path)],
                          capture_output=True, text=True, timeout=240, cwd=ROOT, check=False)
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-2000:])

def test_changed_settings_start_the_partial_over(mosaic, reference, tmp_path, caplog):
    out = tmp_path / "other.h5"
    orig = PackWriter.append

    def stop(self, batch):
        if self.committed >= 4:
            raise KeyboardInterrupt
        orig(self, batch)

    PackWriter.append = stop
    try:
        with pytest.raises(KeyboardInterrupt):
            build([mosaic], out, **{**ARGS, "batch_size": 4})  # another fingerprint
    finally:
        PackWriter.append = orig
    assert partial_path(out).exists()
    with caplog.at_level(logging.WARNING, logger="mapdb"):
        build([mosaic], out, **ARGS)
    assert any("starting the build over" in r.getMessage() for r in caplog.records)
    assert pack_content(out) == pack_content(reference)


# -- real GeoTIFFs -----------------------------------------------------------------------------

SHARED = {  # file -> (bands, working CRS name (prefix), min tiles)
    # 79.0..76.6 W: 4 deg west of UTM 18's meridian, k = 1.0016 there: a local transverse Mercator
    "landsat7_rgb_epsg32618_300m.tif": (None, "+proj=tmerc +lat_0=0 +lon_0=-77.8 ", 10),
    "neon_osbs_epsg32617_0.1m.tif": (None, "EPSG:32617", 4),
    "pix4d_bali_rgba_epsg32750_0.35m.tif": (None, "EPSG:32750", 10),
    "rgbn_epsg32618_5m.tif": (None, "EPSG:32618", 5),
    "usgs_hro_colorado_epsg26913_0.15m.tif": (None, "EPSG:32613", 2),
    "web_epsg3857.tif": ([1, 1, 1], "EPSG:32618", 5),
}


@pytest.mark.slow
def test_every_shared_geotiff_builds(shared_data, tmp_path):
    folder = shared_data / "geotiffs"
    names = sorted(p.name for p in folder.glob("*.tif"))
    assert set(SHARED) <= set(names), names
    for name in names:
        bands, crs, min_tiles = SHARED.get(name, (None, None, 1))
        pack = build([folder / name], tmp_path / f"{name}.h5", tile_px=256, bands=bands, threads=1,
                     progress=False)
        assert verify(pack) == [], name
        with Pack(pack) as p:
            assert len(p) >= min_tiles, (name, len(p))
            if crs is not None:
                assert p.manifest["crs"].startswith(crs), name
            assert p.manifest["inputs"][0]["sha256"] and p.manifest["area_km2"] > 0
            rgb = p.tile(int(np.argmax(p.valid()))).array
            assert rgb.std() > 2, name  # real imagery, not a blank fill
