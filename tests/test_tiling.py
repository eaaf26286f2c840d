"""tiling.py: validation errors, working CRS/GSD, the tile plan, and warped reads whose georeference
round-trips to the source within half a pixel in many CRSs (rotated and sheared included)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import rasterio
from affine import Affine
from rasterio.transform import from_origin

from mapdb import geo, tiling
from mapdb.errors import GeorefError, InputError, MapdbError, RasterReadError
from mapdb.tiling import TileReader, native_gsd, open_mosaic, plan_tiles, working_crs

SIGMA = 2.0  # blob radius in source pixels
BG = 30.0


def blob_image(h: int, w: int, spacing: int = 40):
    """Smooth Gaussian blobs at known fractional source-pixel positions (x right, y down)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5  # pixel centres
    img = np.full((h, w), BG)
    pts = []
    for i, cy in enumerate(np.arange(spacing / 2, h - spacing / 3, spacing)):
        for j, cx in enumerate(np.arange(spacing / 2, w - spacing / 3, spacing)):
            p = (cx + 0.37 * ((i + j) % 3), cy + 0.29 * ((2 * i + j) % 3))
            pts.append(p)
            img += 200 * np.exp(-((xx - p[0]) ** 2 + (yy - p[1]) ** 2) / (2 * SIGMA ** 2))
    rgb = np.stack([img, img * 0.8 + 10, img * 0.6 + 20], -1)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8), np.array(pts)


def bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample (H, W, C) at continuous pixel coords (pixel centres at +0.5), edge-clamped."""
    u, v = x - 0.5, y - 0.5
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = (u - u0)[..., None], (v - v0)[..., None]
    h, w = img.shape[:2]

    def at(r, c):
        return img[np.clip(r, 0, h - 1), np.clip(c, 0, w - 1)].astype(np.float64)

    return ((1 - fv) * ((1 - fu) * at(v0, u0) + fu * at(v0, u0 + 1))
            + fv * ((1 - fu) * at(v0 + 1, u0) + fu * at(v0 + 1, u0 + 1)))


def rotated(angle, shear=(0.0, 0.0)):
    return (Affine.translation(500300.0, 5000100.0) @ Affine.rotation(angle)
            @ Affine.shear(*shear) @ Affine.scale(0.5, -0.5))


LAT0 = 45.3  # the EPSG:4326 case's georeference (test data only: ~0.5 m pixels)
CASES = {
    "utm33n": dict(crs="EPSG:32633", transform=from_origin(500000.13, 5000000.21, 0.5, 0.5)),
    "wgs84": dict(crs="EPSG:4326", transform=from_origin(15.2, LAT0, 0.5 / 78_500, 0.5 / 111_100)),
    "webmerc": dict(crs="EPSG:3857", transform=from_origin(1.69e6, 5.67e6, 0.7, 0.7)),
    "utm50s": dict(crs="EPSG:32750", transform=from_origin(300000.0, 9050000.0, 0.5, 0.5)),
    "rotated": dict(crs="EPSG:32633", transform=rotated(25.0)),
    "sheared": dict(crs="EPSG:32633", transform=rotated(-10.0, shear=(8.0, 4.0))),
}


def source_px(m, crs, xs, ys):
    """Working-CRS points -> continuous source pixel (col, row)."""
    sx, sy = geo.transform_xy(xs, ys, crs, m.crs)
    return ~m.transform @ (sx, sy)


@pytest.mark.parametrize("case", list(CASES))
def test_georeference_round_trip(make_geotiff, case):
    data, pts = blob_image(240, 240)
    path = make_geotiff(name=f"{case}.tif", size=(240, 240), data=data, **CASES[case])
    m = open_mosaic(path)
    crs = working_crs([m])
    assert geo.is_metric(crs)
    gsd = native_gsd([m], crs)
    assert gsd == pytest.approx(0.5)
    gsds = [gsd, 2 * gsd] if case == "utm33n" else [gsd]
    specs = plan_tiles([m], crs, gsds, tile_px=96, overlap=0.5)
    checked = {level: 0 for level in range(len(gsds))}
    value_errs = []
    with TileReader([m], crs, gsds, 96) as reader:
        for spec in specs:
            tile = reader.read(spec)
            if tile.valid_fraction < 0.3:
                continue
            inv = ~spec.transform
            # 1. geometry: each blob's centroid in the tile sits where the georeference says
            wx, wy = m.transform @ (pts[:, 0], pts[:, 1])
            wx, wy = geo.transform_xy(wx, wy, m.crs, crs)
            tc, tr = inv @ (wx, wy)
            rad = int(math.ceil(3 * SIGMA * m.res / spec.gsd)) + 1
            grey = tile.array[..., 0].astype(np.float64)
            for c, r in zip(tc, tr):
                c0, r0 = int(c) - rad, int(r) - rad
                if c0 < 0 or r0 < 0 or c0 + 2 * rad + 1 > spec.size or r0 + 2 * rad + 1 > spec.size:
                    continue
                win = np.s_[r0:r0 + 2 * rad + 1, c0:c0 + 2 * rad + 1]
                if not tile.mask[win].all():
                    continue
                wgt = np.clip(grey[win] - BG - 3, 0, None)
                yy, xx = np.mgrid[win] + 0.5
                cc, rr = (wgt * xx).sum() / wgt.sum(), (wgt * yy).sum() / wgt.sum()
                # the requirement is 0.5 px; GDAL's warp measures ~0.03 px here
                assert math.hypot(cc - c, rr - r) < 0.25, (case, spec.index, (c, r), (cc, rr))
                checked[spec.level] += 1
            # 2. values: every valid tile pixel equals the source sampled at its world point
            if spec.level == 0:
                rows, cols = np.nonzero(tile.mask)
                xs, ys = spec.transform @ (cols + 0.5, rows + 0.5)
                sc, sr = source_px(m, crs, xs, ys)
                inner = (sc > 1) & (sr > 1) & (sc < m.width - 1) & (sr < m.height - 1)
                expect = bilinear(data, sc[inner], sr[inner])
                value_errs.append(np.abs(tile.array[rows[inner], cols[inner]] - expect).ravel())
    assert all(n >= 4 for n in checked.values()), checked
    errs = np.concatenate(value_errs)
    assert errs.size > 10_000
    assert errs.mean() < 1.0 and np.percentile(errs, 99) < 6, (errs.mean(), errs.max())


def test_aligned_read_is_exact_and_edges_are_masked(make_geotiff):
    path = make_geotiff(size=(200, 160), res=0.5, origin=(500000.0, 5000064.0))
    m = open_mosaic(path)
    crs = working_crs([m])
    assert crs.to_epsg() == 32633 and m.scale is None and not m.has_alpha
    specs = plan_tiles([m], crs, [0.5], tile_px=64, overlap=0.5)
    with rasterio.open(path) as src:
        full = src.read().transpose(1, 2, 0)
    with TileReader([m], crs, [0.5], 64) as reader:
        for spec in specs:
            tile = reader.read(spec)
            col, row = ~m.transform @ (spec.transform.c, spec.transform.f)
            col, row = int(round(col)), int(round(row))
            expect_mask = np.zeros((64, 64), bool)
            r0, r1, c0, c1 = max(row, 0), min(row + 64, 200), max(col, 0), min(col + 64, 160)
            expect_mask[r0 - row:r1 - row, c0 - col:c1 - col] = True
            np.testing.assert_array_equal(tile.mask, expect_mask)
            inside = full[r0:r1, c0:c1].reshape(-1, 3)
            np.testing.assert_array_equal(tile.array[expect_mask], inside)
            assert not tile.array[~expect_mask].any()
            assert tile.valid_fraction == pytest.approx(expect_mask.mean())


def test_plan_grid_order_coverage_and_bounds(make_geotiff):
    path = make_geotiff(size=(512, 512), res=0.5, origin=(500000.0, 5000064.0))
    m = open_mosaic(path)
    crs = working_crs([m])
    specs = plan_tiles([m, m], crs, [0.5, 1.0], tile_px=128, overlap=0.5)
    keys = [(s.level, s.source, s.grid_row, s.grid_col) for s in specs]
    assert keys == sorted(keys) and [s.index for s in specs] == list(range(len(specs)))
    lvl0 = [s for s in specs if s.level == 0 and s.source == 0]
    assert len(lvl0) == 9 * 9  # 256 m side, 64 m tiles, 32 m stride, aligned: 9 per axis
    assert plan_tiles([m, m], crs, [0.5, 1.0], tile_px=128, overlap=0.5) == specs
    for level, g in enumerate([0.5, 1.0]):
        lvl = [s for s in specs if s.level == level and s.source == 1]
        assert all(s.gsd == g and s.size == 128 and s.transform.a == g for s in lvl)
        # stride is round(tile_px * (1 - overlap)) = 64 px of this level
        cols = sorted({s.grid_col for s in lvl})
        lefts = sorted({s.transform.c for s in lvl})
        assert np.allclose(np.diff(lefts), 64 * g) and cols == list(range(cols[0], cols[-1] + 1))
        # every source point is covered, and every tile meets the source
        xs = np.random.default_rng(level).uniform(500000, 500256, 200)
        ys = np.random.default_rng(level + 9).uniform(5000064 - 256, 5000064, 200)
        for x, y in zip(xs, ys):
            assert any(b[0] <= x <= b[2] and b[1] <= y <= b[3] for b in (s.bounds for s in lvl))
        for s in lvl:
            b = s.bounds
            assert b[0] < 500256 and b[2] > 500000 and b[1] < 5000064 and b[3] > 5000064 - 256
    # a requested area inside the mosaic gives only tiles that meet it
    lon, lat = geo.to_lonlat(np.array([500100.0, 500150.0]), np.array([4999900.0, 4999950.0]), crs)
    area = (lon.min(), lat.min(), lon.max(), lat.max())
    sub = plan_tiles([m], crs, [0.5], tile_px=128, overlap=0.5, bounds_lonlat=area)
    assert 0 < len(sub) < len(lvl0)
    for s in sub:
        b = s.bounds
        assert b[0] < 500150.5 and b[2] > 500099.5 and b[1] < 4999950.5 and b[3] > 4999899.5
    with pytest.raises(GeorefError, match="do not overlap the requested area"):
        plan_tiles([m], crs, [0.5], bounds_lonlat=(100.0, 10.0, 100.1, 10.1))
    with pytest.raises(InputError):
        plan_tiles([m], crs, [0.5], overlap=1.0)
    with pytest.raises(InputError):
        plan_tiles([m], crs, [0.0])


def test_nodata_region_is_masked(make_geotiff):
    data, _ = blob_image(128, 128)
    data[:, :40] = 0
    path = make_geotiff(size=(128, 128), data=data, nodata=0, origin=(500000.0, 5000064.0))
    m = open_mosaic(path)
    assert m.nodata == 0 and m.valid_fraction == pytest.approx(88 / 128)
    area = 128 * 128 * 0.25 * 88 / 128
    assert m.valid_area_m2 == pytest.approx(area / 0.9996 ** 2, rel=2e-3)
    tile = _single_tile(m, origin=(500000.0, 5000064.0), size=128)
    np.testing.assert_array_equal(tile.mask[:, :40], False)
    np.testing.assert_array_equal(tile.mask[:, 40:], True)
    assert tile.valid_fraction == pytest.approx(88 / 128)
    assert not tile.array[:, :40].any()


def test_alpha_band_is_the_mask(make_geotiff):
    path = make_geotiff(size=(128, 128), alpha=True, origin=(500000.0, 5000064.0))
    m = open_mosaic(path)
    assert m.has_alpha and m.count == 4 and m.bands == (1, 2, 3)
    assert m.valid_fraction == pytest.approx(0.75)
    tile = _single_tile(m, origin=(500000.0, 5000064.0), size=128)
    np.testing.assert_array_equal(tile.mask[:, :32], False)
    np.testing.assert_array_equal(tile.mask[:, 32:], True)
    assert tile.valid_fraction == pytest.approx(0.75)


def test_internal_mask_is_the_mask(tmp_path):
    path = tmp_path / "masked.tif"
    data, _ = blob_image(128, 128)
    with rasterio.Env(GDAL_TIFF_INTERNAL_MASK=True):
        with rasterio.open(path, "w", driver="GTiff", height=128, width=128, count=3, dtype="uint8",
                           crs="EPSG:32633", transform=from_origin(500000, 5000064, 0.5, 0.5)) as d:
            d.write(data.transpose(2, 0, 1))
            msk = np.full((128, 128), 255, np.uint8)
            msk[96:] = 0
            d.write_mask(msk)
    m = open_mosaic(path)
    assert m.valid_fraction == pytest.approx(0.75)
    tile = _single_tile(m, origin=(500000.0, 5000064.0), size=128)
    assert tile.mask[:96].all() and not tile.mask[96:].any()


def _single_tile(m, origin, size):
    """The tile of `m` (aligned test rasters) whose upper-left corner is `origin`."""
    crs = working_crs([m])
    specs = plan_tiles([m], crs, [0.5], tile_px=size, overlap=0.5)
    spec = next(s for s in specs if (s.transform.c, s.transform.f) == origin)
    with TileReader([m], crs, [0.5], size) as reader:
        return reader.read(spec)


def test_uint16_is_stretched_per_band(make_geotiff):
    path = make_geotiff(size=(128, 128), dtype="uint16", origin=(500000.0, 5000064.0), seed=3)
    with rasterio.open(path) as src:
        raw = src.read().astype(np.float64)
    m = open_mosaic(path)
    assert m.dtype == "uint16" and m.scale is not None and len(m.scale) == 3
    for band, (lo, hi) in zip(raw, m.scale):  # a 128 px raster: the decimated read is the raster
        assert (lo, hi) == pytest.approx(tuple(np.percentile(band, [2, 98])))
    tile = _single_tile(m, origin=(500000.0, 5000064.0), size=128)
    expect = np.stack([np.clip(np.rint((b - lo) * 255 / (hi - lo)), 0, 255)
                       for b, (lo, hi) in zip(raw, m.scale)], -1)
    assert np.abs(tile.array.astype(int) - expect).max() <= 1
    assert tile.array.min() == 0 and tile.array.max() == 255


def test_one_band_needs_grey_bands(make_geotiff):
    path = make_geotiff(size=(64, 64), bands=1)
    with pytest.raises(InputError, match=r"--bands 1,1,1") as exc:
        open_mosaic(path)
    assert str(path) in str(exc.value) and "\n" not in str(exc.value)
    m = open_mosaic(path, bands=[1, 1, 1])
    assert m.bands == (1, 1, 1)
    tile = _single_tile(m, origin=(500000.0, 5000000.0), size=64)
    assert tile.valid_fraction == 1.0
    assert (tile.array[..., 0] == tile.array[..., 1]).all() and tile.array[..., 0].std() > 5


def test_band_selection(make_geotiff):
    path = make_geotiff(size=(64, 64), bands=4)
    assert open_mosaic(path, bands=[3, 2, 1]).bands == (3, 2, 1)
    with pytest.raises(InputError, match="bands 1..4"):
        open_mosaic(path, bands=[1, 2, 5])
    with pytest.raises(InputError, match="exactly 3"):
        open_mosaic(path, bands=[1, 2])
    with pytest.raises(InputError, match="--bands"):
        open_mosaic(make_geotiff(name="two.tif", size=(64, 64), bands=2))


def test_error_without_crs(make_geotiff):
    path = make_geotiff(crs=None, size=(64, 64))
    with pytest.raises(GeorefError, match="no CRS") as exc:
        open_mosaic(path)
    assert str(path) in str(exc.value) and "-a_srs" in str(exc.value)


@pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")
def test_error_without_georeference(make_geotiff):
    path = make_geotiff(size=(64, 64), transform=Affine.identity())
    with pytest.raises(GeorefError, match="no georeference") as exc:
        open_mosaic(path)
    assert str(path) in str(exc.value)


def test_gcps_are_a_georeference(tmp_path):
    from rasterio.control import GroundControlPoint as G

    path = tmp_path / "gcps.tif"
    data, _ = blob_image(96, 96)
    gcps = [G(0, 0, 500016, 5000064), G(0, 96, 500064, 5000064), G(96, 0, 500016, 5000016),
            G(96, 96, 500064, 5000016)]  # (row, col, x, y): 0.5 m pixels on the 24 m tile grid
    with pytest.warns(rasterio.errors.NotGeoreferencedWarning):
        with rasterio.open(path, "w", driver="GTiff", height=96, width=96, count=3,
                           dtype="uint8") as d:
            d.write(data.transpose(2, 0, 1))
            d.gcps = (gcps, rasterio.crs.CRS.from_epsg(32633))
    m = open_mosaic(path)
    assert m.crs.to_epsg() == 32633
    assert m.transform.almost_equals(from_origin(500016, 5000064, 0.5, 0.5))
    tile = _single_tile(m, origin=(500016.0, 5000064.0), size=96)
    assert tile.valid_fraction == 1.0 and np.abs(tile.array.astype(int) - data).max() <= 1


def test_error_truncated_file(make_geotiff):
    path = make_geotiff(size=(256, 256))
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.truncate(size // 2)
    with pytest.raises(RasterReadError, match="truncated|not a readable") as exc:
        open_mosaic(path)
    assert str(path) in str(exc.value) and "\n" not in str(exc.value)


def test_error_unreadable_and_missing(tmp_path):
    bad = tmp_path / "notes.tif"
    bad.write_text("this is not a GeoTIFF")
    with pytest.raises(RasterReadError, match="not a readable raster") as exc:
        open_mosaic(bad)
    assert str(bad) in str(exc.value)
    with pytest.raises(RasterReadError, match="no such file"):
        open_mosaic(tmp_path / "missing.tif")
    with pytest.raises(RasterReadError, match="folder"):
        open_mosaic(tmp_path)
    assert issubclass(RasterReadError, MapdbError)


def test_working_crs_override_and_errors(make_geotiff):
    m = open_mosaic(make_geotiff(size=(64, 64)))  # 15 E, 45.2 N
    assert working_crs([m], "EPSG:3035").to_epsg() == 3035  # ETRS89 Europe LAEA covers it
    # a neighbouring UTM zone: outside its area of use and 0.23 % off scale there
    with pytest.raises(GeorefError, match=r"--crs EPSG:32634: its area of use \(18\.0000\.\.24"):
        working_crs([m], "EPSG:32634")
    with pytest.raises(InputError, match="projected CRS in metres"):
        working_crs([m], "EPSG:4326")
    with pytest.raises(InputError, match="not a CRS"):
        working_crs([m], "nonsense")
    with pytest.raises(InputError):
        working_crs([])


def test_working_crs_is_utm_of_centre_of_all_inputs(make_geotiff):
    # two rasters either side of the 15 E meridian (UTM 33 N centre), one south of the equator
    a = open_mosaic(make_geotiff(name="a.tif", crs="EPSG:4326", size=(32, 32),
                                 transform=from_origin(14.0, 1.0, 1e-3, 1e-3)))
    b = open_mosaic(make_geotiff(name="b.tif", crs="EPSG:4326", size=(32, 32),
                                 transform=from_origin(15.5, -0.9, 1e-3, 1e-3)))
    assert working_crs([a, b]).to_epsg() == 32633
    assert working_crs([b]).to_epsg() == 32733


@pytest.mark.parametrize("value,expect", [(0.517, 0.5), (0.15, 0.15), (4.93, 5.0), (0.353, 0.35),
                                          (300.04, 300.0), (0.1, 0.1), (0.0999, 0.1), (2.3, 2.5),
                                          (0.553, 0.55), (1.26, 1.5), (12.0, 10.0)])
def test_round_gsd(value, expect):
    assert tiling.round_gsd(value) == expect


def test_native_gsd_of_non_square_lonlat_pixels(make_geotiff):
    # LEVIR-like: 0.516 x 0.593 m pixels in EPSG:4326 at Austin -> the finer axis, rounded
    lat = 30.3
    lon_res = 0.516 / 96_200  # test data only; native_gsd itself measures through pyproj
    path = make_geotiff(crs="EPSG:4326", size=(64, 64),
                        transform=from_origin(-97.75, lat, lon_res, 0.593 / 110_860))
    m = open_mosaic(path)
    assert m.res == pytest.approx(0.516, rel=0.01)
    crs = working_crs([m])
    assert crs.to_epsg() == 32614 and native_gsd([m], crs) == 0.5


def test_decimated_reads_are_bounded():
    assert tiling._decimated_shape(20_000, 20_000) == (1000, 1000)
    assert max(tiling._decimated_shape(1_000_000, 3)) <= tiling.DECIMATED_PX
    assert tiling._decimated_shape(10, 7) == (10, 7)


@pytest.mark.slow
def test_every_shared_geotiff_yields_tiles(shared_data):
    files = sorted((shared_data / "geotiffs").glob("*.tif"))
    assert len(files) >= 6
    for path in files:
        try:
            m = open_mosaic(path)
        except InputError as exc:
            assert path.name == "web_epsg3857.tif" and "--bands 1,1,1" in str(exc)
            m = open_mosaic(path, bands=[1, 1, 1])
            assert m.scale is not None and m.dtype == "uint16"
        crs = working_crs([m])
        assert geo.is_metric(crs)
        gsd = native_gsd([m], crs)
        assert 0.5 < gsd / m.res < 1.5
        specs = plan_tiles([m], crs, [gsd], tile_px=256, overlap=0.5)
        with TileReader([m], crs, [gsd], 256) as reader:
            tiles = [reader.read(s) for s in specs]
        fractions = np.array([t.valid_fraction for t in tiles])
        assert fractions.max() > 0.5, path.name
        best = tiles[int(fractions.argmax())]
        assert best.array[best.mask].std() > 3, path.name  # real imagery, not fill
        # the tiles' valid pixels add up to the raster's valid area (each point ~4x at 50 % overlap)
        valid_m2 = sum(t.mask.sum() for t in tiles) * gsd * gsd / 4
        assert valid_m2 == pytest.approx(m.valid_area_m2, rel=0.15), path.name
    utm = {p.name: working_crs([open_mosaic(p, bands=[1, 1, 1])]).to_epsg() for p in files}
    assert utm["pix4d_bali_rgba_epsg32750_0.35m.tif"] == 32750
    assert utm["usgs_hro_colorado_epsg26913_0.15m.tif"] == 32613


@pytest.mark.slow
def test_levir_lonlat_mosaic(shared_data):
    path = shared_data / "levir-austin" / "test_1_A_EPSG4326.tif"
    if not path.exists():
        pytest.skip("levir-austin not present")
    m = open_mosaic(path)
    crs = working_crs([m])
    assert crs.to_epsg() == 32614 and native_gsd([m], crs) == 0.5
    specs = plan_tiles([m], crs, [0.5, 1.0], tile_px=512, overlap=0.5)
    assert {s.level for s in specs} == {0, 1}
    with TileReader([m], crs, [0.5, 1.0], 512) as reader:
        best = [max(reader.read(s).valid_fraction for s in specs if s.level == level)
                for level in (0, 1)]
    # 528 x 607 m: a 256 m tile fits inside, a 512 m tile on the 256 m grid covers most of it
    assert best[0] == 1.0 and best[1] > 0.6


def _write_vrt(path, parts, width, height, transform, crs="EPSG:32633"):
    """A hand-written mosaic VRT: `parts` = [(file, x_off, y_off, w, h)], 3 uint8 bands."""
    bands = []
    for b in (1, 2, 3):
        srcs = "".join(
            f"<SimpleSource><SourceFilename relativeToVRT='0'>{f}</SourceFilename>"
            f"<SourceBand>{b}</SourceBand><SrcRect xOff='0' yOff='0' xSize='{w}' ySize='{h}'/>"
            f"<DstRect xOff='{x}' yOff='{y}' xSize='{w}' ySize='{h}'/></SimpleSource>"
            for f, x, y, w, h in parts)
        bands.append(f"<VRTRasterBand dataType='Byte' band='{b}'><NoDataValue>0</NoDataValue>"
                     f"{srcs}</VRTRasterBand>")
    gt = ", ".join(repr(v) for v in transform.to_gdal())
    srs = rasterio.crs.CRS.from_user_input(crs).to_wkt()
    path.write_text(f"<VRTDataset rasterXSize='{width}' rasterYSize='{height}'><SRS>{srs}</SRS>"
                    f"<GeoTransform>{gt}</GeoTransform>{''.join(bands)}</VRTDataset>")
    return path


def test_vrt_mosaic_of_two_geotiffs(make_geotiff, tmp_path):
    a = make_geotiff(name="a.tif", size=(64, 64), origin=(500000.0, 5000064.0), seed=1)
    b = make_geotiff(name="b.tif", size=(64, 64), origin=(500032.0, 5000064.0), seed=2)
    vrt = _write_vrt(tmp_path / "ab.vrt", [(a, 0, 0, 64, 64), (b, 64, 0, 64, 64)], 160, 64,
                     from_origin(500000.0, 5000064.0, 0.5, 0.5))
    m = open_mosaic(vrt)
    assert (m.width, m.height) == (160, 64) and m.valid_fraction == pytest.approx(0.8)
    crs = working_crs([m])
    specs = plan_tiles([m], crs, [0.5], tile_px=64, overlap=0.5)
    with rasterio.open(a) as sa, rasterio.open(b) as sb:
        right = sb.read().transpose(1, 2, 0)
        left = sa.read().transpose(1, 2, 0)
    spec = next(s for s in specs if (s.transform.c, s.transform.f) == (500016.0, 5000064.0))
    with TileReader([m], crs, [0.5], 64) as reader:
        tile = reader.read(spec)
    np.testing.assert_array_equal(tile.array[:, :32], left[:, 32:])
    np.testing.assert_array_equal(tile.array[:, 32:], right[:, :32])
    assert tile.mask.all()


def test_vrt_with_missing_source_is_unreadable(tmp_path):
    vrt = _write_vrt(tmp_path / "gone.vrt", [(tmp_path / "gone.tif", 0, 0, 64, 64)], 64, 64,
                     from_origin(500000.0, 5000064.0, 0.5, 0.5))
    with pytest.raises(RasterReadError) as exc:
        open_mosaic(vrt)
    assert str(vrt) in str(exc.value) and "\n" not in str(exc.value)


def test_bounds_lonlat_hold_the_corners(make_geotiff):
    m = open_mosaic(make_geotiff(size=(100, 80), transform=rotated(30.0)))
    w, s, e, n = m.bounds_lonlat
    assert m.footprint == m.bounds_lonlat
    xs, ys = m.transform @ (np.array([0, 80, 80, 0]), np.array([0, 0, 100, 100]))
    lons, lats = geo.to_lonlat(xs, ys, m.crs)
    np.testing.assert_allclose([lons.min(), lats.min(), lons.max(), lats.max()], [w, s, e, n],
                               atol=1e-9)
    assert m.valid_area_m2 == pytest.approx(100 * 80 * 0.25 / 0.9996 ** 2, rel=2e-3)


def test_reads_from_a_worker_thread_match(make_geotiff):
    """build.py prefetches tiles in a background thread: the reader must work there too."""
    import threading

    m = open_mosaic(make_geotiff(size=(128, 128), crs="EPSG:3857",
                                 transform=from_origin(1.69e6, 5.67e6, 0.7, 0.7)))
    crs = working_crs([m])
    specs = plan_tiles([m], crs, [0.5, 1.0], tile_px=64, overlap=0.5)
    out = {}
    with TileReader([m], crs, [0.5, 1.0], 64) as reader:
        worker = threading.Thread(target=lambda: out.update(
            {s.index: reader.read(s) for s in specs}))
        worker.start()
        worker.join()
    with TileReader([m], crs, [0.5, 1.0], 64) as reader:
        for s in specs:
            tile = reader.read(s)
            np.testing.assert_array_equal(out[s.index].array, tile.array)
            np.testing.assert_array_equal(out[s.index].mask, tile.mask)
    assert max(t.valid_fraction for t in out.values()) > 0.9
