"""Geography at the edges of the map: rasters across the antimeridian (stored 170..190, -190..-170,
split either side of 180, or projected), at the poles, across UTM zones, inputs too far apart for
one working CRS, a --crs that does not cover the inputs, and float imagery whose NaN is invalid.

Test rasters are linear colour ramps (red along the columns, green along the rows): bilinear
resampling reproduces them exactly, so every valid tile pixel can be checked against the source
pixel its georeference points at. The slow end-to-end test places test_query's sample-map crop
across the antimeridian and at 87.5 S and localizes simulated frames with `mapdb query`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyproj
import pytest
from conftest import cli_run, one_error_line
from rasterio.transform import from_origin

from mapdb import geo
from mapdb.build import build
from mapdb.errors import GeorefError
from mapdb.pack import Pack
from mapdb.tiling import TileReader, native_gsd, open_mosaic, plan_tiles, working_crs

GEOD = pyproj.Geod(ellps="WGS84")
PX = 256  # raster side
UTM_FIJI = {32760, 32701}  # UTM zones either side of 180 deg at 17 S


def ramp(h: int = PX, w: int = PX) -> np.ndarray:
    rows, cols = np.mgrid[0:h, 0:w] + 0.5
    return np.stack([20 + 200 * cols / w, 20 + 200 * rows / h, np.full((h, w), 128.0)],
                    -1).round().astype(np.uint8)


def degrees_per_px(lat: float, res_m: float) -> tuple[float, float]:
    """(dlon, dlat) of a res_m ground pixel at latitude `lat`, measured with pyproj's geodesics."""
    lon2, _, _ = GEOD.fwd(0.0, lat, 90.0, res_m)
    _, lat2, _ = GEOD.fwd(0.0, lat, 0.0, res_m)
    return float(lon2), float(lat2 - lat)


def lonlat_tif(make_geotiff, name, west, north, lat, res_m=0.5, size=(PX, PX)):
    dlon, dlat = degrees_per_px(lat, res_m)
    return make_geotiff(name=name, crs="EPSG:4326", size=size, data=ramp(*size),
                        transform=from_origin(west, north, dlon, dlat))


def source_px(m, crs, xs, ys):
    """Working-CRS points -> continuous source pixel (col, row); lon/lat sources get longitudes
    in their own range (e.g. 181 rather than -179)."""
    if m.crs.is_geographic:
        lons, lats = geo.to_lonlat(xs, ys, crs)
        west = m.transform.c
        lons = west + (lons - west + 1.0) % 360.0 - 1.0
        return ~m.transform @ (lons, lats)
    return ~m.transform @ geo.transform_xy(xs, ys, crs, m.crs)


def read_and_check(mosaics, crs, gsd, tile_px=64):
    """Cut every source on one level without overlap, check every valid pixel against the ramp;
    returns (ground m^2 of valid pixels, lon of valid pixel centres)."""
    specs = plan_tiles(mosaics, crs, [gsd], tile_px=tile_px, overlap=0.0)
    area, lons, errs = 0.0, [], []
    with TileReader(mosaics, crs, [gsd], tile_px) as reader:
        for spec in specs:
            tile = reader.read(spec)
            rows, cols = np.nonzero(tile.mask)
            if rows.size == 0:
                continue
            xs, ys = spec.transform @ (cols + 0.5, rows + 0.5)
            k = geo.scale_range(crs, *geo.to_lonlat(xs[:1], ys[:1], crs))[1]
            area += rows.size * (gsd / k) ** 2
            lons.append(geo.to_lonlat(xs, ys, crs)[0])
            m = mosaics[spec.source]
            c, r = source_px(m, crs, xs, ys)
            inner = (c > 1) & (r > 1) & (c < m.width - 1) & (r < m.height - 1)
            expect = np.stack([20 + 200 * c / m.width, 20 + 200 * r / m.height], -1)[inner]
            errs.append(np.abs(tile.array[rows[inner], cols[inner], :2] - expect).ravel())
    errs = np.concatenate(errs)
    assert errs.size > 1000 and errs.mean() < 1.0 and np.percentile(errs, 99) < 3, errs.mean()
    return area, np.concatenate(lons)


# --------------------------------------------------------------------------------------------------
# the antimeridian


def antimeridian_inputs(make_geotiff, layout):
    dlon, dlat = degrees_per_px(-17.0, 0.5)
    north = -17.0 + PX / 2 * dlat
    if layout == "0..360":  # 179.9994..180.0006
        return [lonlat_tif(make_geotiff, "a.tif", 180.0 - PX / 2 * dlon, north, -17.0)]
    if layout == "-360..0":  # -180.0006..-179.9994
        return [lonlat_tif(make_geotiff, "a.tif", -180.0 - PX / 2 * dlon, north, -17.0)]
    if layout == "split":  # two files, each inside -180..180
        half = (PX, PX // 2)
        return [lonlat_tif(make_geotiff, "w.tif", 180.0 - PX / 2 * dlon, north, -17.0, size=half),
                lonlat_tif(make_geotiff, "e.tif", -180.0, north, -17.0, size=half)]
    x, y = geo.from_lonlat(180.0, -17.0, "EPSG:32760")  # projected, zone 60 S past its edge
    return [make_geotiff(name="a.tif", crs="EPSG:32760", data=ramp(), size=(PX, PX),
                         origin=(float(x) - PX / 4, float(y) + PX / 4))]


@pytest.mark.parametrize("layout", ["0..360", "-360..0", "split", "utm60"])
def test_antimeridian_raster_keeps_both_sides(make_geotiff, layout):
    mosaics = [open_mosaic(p) for p in antimeridian_inputs(make_geotiff, layout)]
    w, s, e, n = geo.union_bounds([m.bounds_lonlat for m in mosaics])
    assert w > e and 179.99 < w and e < -179.99  # RFC 7946: west > east across 180 deg
    assert all(-180 <= v <= 180 for m in mosaics for v in m.bounds_lonlat[::2])
    crs = working_crs(mosaics)
    assert crs.to_epsg() in UTM_FIJI  # 3 deg from zone 60's / zone 1's central meridian
    assert native_gsd(mosaics, crs) == 0.5
    area, lons = read_and_check(mosaics, crs, 0.5)
    assert area == pytest.approx(sum(m.valid_area_m2 for m in mosaics), rel=0.02)
    assert np.mean(lons < 0) == pytest.approx(0.5, abs=0.03)  # east of 180: half of it, not lost


def test_requested_area_across_the_antimeridian(make_geotiff):
    m = open_mosaic(antimeridian_inputs(make_geotiff, "0..360")[0])
    crs = working_crs([m])
    full = plan_tiles([m], crs, [0.5], tile_px=32, overlap=0.0)
    w, s, e, n = m.bounds_lonlat
    sub = plan_tiles([m], crs, [0.5], tile_px=32, overlap=0.0,
                     bounds_lonlat=(179.9998, s, -179.9998, n))  # the middle third, across 180
    assert 0 < len(sub) < len(full) / 2
    lons = np.array([geo.to_lonlat(*(t.transform @ (16, 16)), crs)[0] for t in sub])
    assert (lons > 179.9).any() and (lons < -179.9).any()


@pytest.mark.parametrize("lat,expect", [(70.0, "+proj=tmerc +lat_0=0 +lon_0=180 "), (-17.0, None)])
def test_antimeridian_170_to_190(make_geotiff, lat, expect):
    """20 deg of longitude: 760 km across at 70 N builds in a transverse Mercator on 180 deg;
    2100 km across at 17 S is refused (no single working CRS keeps the scale error small)."""
    path = make_geotiff(name="wide.tif", crs="EPSG:4326", size=(64, 64), data=ramp(64, 64),
                        transform=from_origin(170.0, lat + 0.5, 20.0 / 64, 1.0 / 64))
    m = open_mosaic(path)
    assert m.bounds_lonlat[::2] == pytest.approx((170.0, -170.0))
    if expect is None:
        with pytest.raises(GeorefError, match=r"up to 10\d\d km from their central meridian 180 E"
                                              r".* one pack per area or pass --crs"):
            working_crs([m])
        return
    crs = working_crs([m])
    assert geo.crs_name(crs).startswith(expect)
    gsd = native_gsd([m], crs)
    area, lons = read_and_check([m], crs, gsd, tile_px=16)
    assert area == pytest.approx(m.valid_area_m2, rel=0.03)
    assert np.mean(lons < 0) == pytest.approx(0.5, abs=0.05)


# --------------------------------------------------------------------------------------------------
# the poles


def polar_input(make_geotiff, case):
    if case == "ups_north_pole":  # a UPS raster centred on the pole
        return make_geotiff(name="p.tif", crs="EPSG:32661", data=ramp(), size=(PX, PX),
                            origin=(2_000_000.0 - PX / 4, 2_000_000.0 + PX / 4))
    if case == "ups_south_85":
        x, y = geo.from_lonlat(30.0, -85.0, "EPSG:32761")
        return make_geotiff(name="p.tif", crs="EPSG:32761", data=ramp(), size=(PX, PX),
                            origin=(float(x) - PX / 4, float(y) + PX / 4))
    dlon, dlat = degrees_per_px(-87.5, 0.5)  # lon/lat at 87.5 S, 100 E
    return lonlat_tif(make_geotiff, "p.tif", 100.0, -87.5 + PX / 2 * dlat, -87.5)


@pytest.mark.parametrize("case,prefix", [
    ("ups_north_pole", "EPSG:5041"),  # UPS North itself: the centre's meridian rounds to 0
    ("ups_south_85", "+proj=stere +lat_0=-90 +lon_0=30 +k=0.994 "),
    ("lonlat_87S", "+proj=stere +lat_0=-90 +lon_0=100 +k=0.994 "),
])
def test_polar_raster_builds_in_polar_stereographic(make_geotiff, case, prefix):
    m = open_mosaic(polar_input(make_geotiff, case))
    if case == "ups_north_pole":
        assert m.bounds_lonlat[2:] == (180.0, 90.0) and m.bounds_lonlat[0] == -180.0
    crs = working_crs([m])
    assert geo.crs_name(crs).startswith(prefix)
    if m.crs.is_projected:  # 0.5 m in UPS metres: 0.5 / k on the ground
        lon, lat = geo.to_lonlat(*(m.transform @ (PX / 2, PX / 2)), m.crs)
        assert m.res == pytest.approx(0.5 / geo.scale_range(m.crs, lon, lat)[1], rel=1e-4)
    else:
        assert m.res == pytest.approx(0.5, rel=1e-3)
    assert native_gsd([m], crs) == 0.5
    area, _ = read_and_check([m], crs, 0.5)
    assert area == pytest.approx(m.valid_area_m2, rel=0.02)
    if case != "ups_north_pole":  # grid north is true north at the raster (no convergence)
        lon, lat = geo.bounds_centre(m.bounds_lonlat)
        conv = pyproj.Proj(geo.to_pyproj(crs)).get_factors(lon, lat).meridian_convergence
        assert abs(conv) < 0.1


# --------------------------------------------------------------------------------------------------
# resolution levels and UTM zones


@pytest.mark.parametrize("lon,lat", [(15.2, 45.0), (-97.7, 30.3), (11.999, 60.0), (18.0, 0.0),
                                     (-179.9999, 51.8), (100.0, 86.0), (-60.0, -82.0)])
def test_half_metre_raster_gives_a_half_metre_level_anywhere(make_geotiff, lon, lat):
    m = open_mosaic(lonlat_tif(make_geotiff, "h.tif", lon, lat, lat, size=(64, 64)))
    assert m.res == pytest.approx(0.5, rel=1e-3)
    assert native_gsd([m], working_crs([m])) == 0.5


def test_half_metre_raster_in_a_neighbouring_zone(make_geotiff):
    # stored in UTM 34 N but lying at 15.2 E (zone 33): 0.5 m in zone-34 metres is 0.4988 m
    x, y = geo.from_lonlat(15.2, 45.0, "EPSG:32634")
    m = open_mosaic(make_geotiff(crs="EPSG:32634", size=(64, 64), origin=(float(x), float(y))))
    crs = working_crs([m])
    assert crs.to_epsg() == 32633 and native_gsd([m], crs) == 0.5


def test_inputs_across_two_zones_at_the_far_edge(make_geotiff, tmp_path):
    """A fine raster 400 km east of a coarse one, on the equator: UTM of the centre would be
    0.2 % off scale there, the local transverse Mercator measures it as 0.5 m."""
    coarse = open_mosaic(make_geotiff(name="c.tif", crs="EPSG:4326", size=(16, 16),
                                      transform=from_origin(14.0, 0.5, 1 / 16, 1 / 16)))
    fine = open_mosaic(lonlat_tif(make_geotiff, "f.tif", 21.5, 0.2, 0.2, size=(64, 64)))
    crs = working_crs([coarse, fine])
    assert geo.crs_name(crs).startswith("+proj=tmerc +lat_0=0 +lon_0=17.")
    assert native_gsd([coarse, fine], crs) == 0.5
    # UTM 33, the zone of the centre, would stretch the fine raster by 0.6 %
    assert geo.scale_range("EPSG:32633", [21.5], [0.2])[1] > 1.005
    assert geo.scale_range(crs, [14.0, 21.5], [0.0, 0.2])[1] < geo.LOCAL_MAX_SCALE


def test_inputs_on_two_continents_are_refused(make_geotiff, tmp_path):
    eu = lonlat_tif(make_geotiff, "eu.tif", 10.0, 50.0, 50.0, size=(32, 32))
    us = lonlat_tif(make_geotiff, "us.tif", -97.7, 30.3, 30.3, size=(32, 32))
    line = one_error_line(cli_run("-q", "build", eu, us, "-o", tmp_path / "x.h5"))
    assert "-97.7" in line and "10.0" in line and "one pack per area or pass --crs" in line
    assert not (tmp_path / "x.h5").exists()


# --------------------------------------------------------------------------------------------------
# --crs must cover the inputs


def test_crs_whose_area_of_use_misses_the_inputs_is_refused(make_geotiff, tmp_path):
    paths = antimeridian_inputs(make_geotiff, "0..360")
    line = one_error_line(cli_run("-q", "build", *paths, "-o", tmp_path / "x.h5",
                                  "--crs", "EPSG:32633"))
    assert "--crs EPSG:32633: its area of use (12.0000..18.0000 E, 0.0000..84.0000 N)" in line
    assert "does not cover the inputs (179.9994..-179.9994 E" in line
    assert "the automatic choice is EPSG:327" in line
    m = open_mosaic(paths[0])
    assert working_crs([m], "EPSG:32760").to_epsg() == 32760  # zone 60 S reaches 180 deg
    assert working_crs([m], "EPSG:32701").to_epsg() == 32701
    local = "+proj=tmerc +lat_0=0 +lon_0=180 +k=1 +x_0=0 +y_0=0 +datum=WGS84 +units=m"
    assert geo.crs_name(working_crs([m], local)).startswith(local)  # no area of use, 0 % off
    far = "+proj=tmerc +lat_0=0 +lon_0=170 +k=1 +x_0=0 +y_0=0 +datum=WGS84 +units=m"
    with pytest.raises(GeorefError, match=r"no area of use and its scale error over the inputs "
                                          r"\(179\.9994\.\.-179\.9994 E.* reaches 1\.\d %"):
        working_crs([m], far)


def test_crs_checks_at_the_pole_and_the_equator(make_geotiff):
    pole = open_mosaic(polar_input(make_geotiff, "ups_north_pole"))
    assert working_crs([pole], "EPSG:3413").to_epsg() == 3413  # NSIDC north: covers the Arctic
    with pytest.raises(GeorefError, match=r"--crs EPSG:3031: its area of use"):
        working_crs([pole], "EPSG:3031")
    # UTM 33 N a little south of the equator: outside its area of use, but no worse than UTM
    across = open_mosaic(make_geotiff(crs="EPSG:4326", size=(64, 64),
                                      transform=from_origin(15.0, 0.01, 1e-3, 1e-3)))
    assert working_crs([across], "EPSG:32633").to_epsg() == 32633


# --------------------------------------------------------------------------------------------------
# NaN is invalid


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_nan_is_invalid_without_a_nodata_tag(make_geotiff, dtype):
    data = ramp(128, 128).astype(dtype) / 255.0
    data[:, :80] = np.nan  # the western 80 columns
    data[100:, 100:, 1] = np.nan  # one band only: still invalid
    path = make_geotiff(size=(128, 128), dtype=dtype, data=data, origin=(500000.0, 5000064.0))
    m = open_mosaic(path)
    assert m.nodata is None
    assert m.valid_fraction == pytest.approx((48 * 128 - 28 * 28) / 128 ** 2)
    crs = working_crs([m])
    with TileReader([m], crs, [0.5], 64) as reader:
        for spec in plan_tiles([m], crs, [0.5], tile_px=64, overlap=0.0):
            tile = reader.read(spec)
            c0, r0 = int(spec.transform.c - 500000.0) * 2, int(5000064.0 - spec.transform.f) * 2
            cols, rows = np.arange(c0, c0 + 64), np.arange(r0, r0 + 64)
            nan = (cols[None, :] < 80) | ((rows[:, None] >= 100) & (cols[None, :] >= 100))
            inside = ((cols[None, :] >= 0) & (cols[None, :] < 128) & (rows[:, None] >= 0)
                      & (rows[:, None] < 128))
            assert not tile.mask[nan].any()
            if (inside & ~nan).sum() > 200:  # at most a pixel ring lost at NaN edges
                assert tile.mask[inside & ~nan].mean() > 0.9
            assert not tile.array[~tile.mask].any()


def test_mostly_nan_tiles_are_skipped_in_a_build(make_geotiff, tmp_path):
    data = ramp().astype("float32") / 255.0
    data[:, : PX // 2] = np.nan
    path = make_geotiff(size=(PX, PX), dtype="float32", data=data, origin=(500000.0, 5000128.0))
    pack = build([path], tmp_path / "nan.h5", tile_px=64, batch_size=4, threads=1, progress=False,
                 pretrained=False)
    with Pack(pack) as p:
        counts = p.manifest["counts"]
        assert counts["tiles"] > 0 and counts["skipped_invalid"] > counts["tiles"] / 2
        for i in range(len(p)):
            x0 = p.spec(i).transform.c
            cols = x0 + (np.arange(64) + 0.5) * 0.5  # world x of each tile column
            assert not p.mask(i)[:, cols < 500064.0].any()
            # kept (>= 50 % valid): its centre lies in the eastern, finite half
            assert p.tile(i).valid_fraction >= 0.5 and x0 + 16.0 >= 500064.0 - 0.5


# --------------------------------------------------------------------------------------------------
# packs at the edges: tile positions


def _check_pack_positions(pack_path, mosaics):
    with Pack(pack_path) as p:
        assert len(p) >= 4
        lonlat = p.lonlat()
        assert np.all(np.abs(lonlat[..., 0]) <= 180.0) and np.all(np.abs(lonlat[..., 1]) <= 90.0)
        crs = p.crs
        hits = 0
        for i in range(len(p)):
            tile = p.tile(i)
            spec = tile.spec
            s = spec.size
            corners = [(0, 0), (s, 0), (s, s), (0, s), (0, 0)]
            cx, cy = zip(*(spec.transform @ c for c in corners))
            np.testing.assert_allclose(lonlat[i], np.column_stack(geo.to_lonlat(cx, cy, crs)),
                                       atol=1e-9)
            # the tile's ground footprint: edges read the short way round, not round the world
            ground = geo.geodesic_area_m2(lonlat[i, :4, 0], lonlat[i, :4, 1])
            k = geo.scale_range(crs, lonlat[i, :4, 0], lonlat[i, :4, 1])[1]
            assert ground == pytest.approx((s * spec.gsd / k) ** 2, rel=0.01)
            # the tile centre goes back to the lon/lat of the source pixel shown there
            patch = np.s_[s // 2 - 2:s // 2 + 2, s // 2 - 2:s // 2 + 2]
            if not tile.mask[patch].all():
                continue
            x, y = spec.transform @ (s / 2, s / 2)
            m = mosaics[spec.source]
            c, r = source_px(m, crs, np.array([x]), np.array([y]))
            assert 0 <= c[0] <= m.width and 0 <= r[0] <= m.height
            expect = np.array([20 + 200 * c[0] / m.width, 20 + 200 * r[0] / m.height])
            seen = tile.array[patch][..., :2].mean(axis=(0, 1))
            assert np.abs(seen - expect).max() < 4, (i, seen, expect)  # JPEG
            hits += 1
        assert hits >= 4


@pytest.mark.parametrize("kind", ["antimeridian", "pole"])
def test_pack_tiles_are_placed_right(make_geotiff, tmp_path, kind):
    paths = antimeridian_inputs(make_geotiff, "split") if kind == "antimeridian" else \
        [polar_input(make_geotiff, "ups_north_pole")]
    pack = build(paths, tmp_path / f"{kind}.h5", tile_px=64, batch_size=8, threads=1,
                 progress=False, pretrained=False)
    mosaics = [open_mosaic(p) for p in paths]
    _check_pack_positions(pack, mosaics)
    with Pack(pack) as p:
        lons = p.lonlat()[..., 0]
        if kind == "antimeridian":
            assert (lons > 179.9).any() and (lons < -179.9).any()
            assert p.manifest["inputs"][1]["bounds_lonlat"][0] == -180.0
        else:
            assert p.manifest["crs"] == "EPSG:5041"


# --------------------------------------------------------------------------------------------------
# end to end: build (real weights), simulate, `mapdb query`, `mapdb eval` at the edges


SAMPLE = Path(__file__).resolve().parents[1] / "mapdb" / "data" / "sample_maps" / "sample_summer.tif"


def _place_sample(tmp_path, crs, transform):
    """The sample map crop of test_query (768 px at 0.5 m) and its colour-shifted copy, placed."""
    import rasterio

    with rasterio.open(SAMPLE) as src:
        rgb = src.read([1, 2, 3], window=((200, 968), (200, 968))).transpose(1, 2, 0)
    later = np.clip(rgb * np.array([1.08, 1.0, 0.9]) + 6, 0, 255).astype(np.uint8)
    for name, img in (("map.tif", rgb), ("later.tif", later)):
        with rasterio.open(tmp_path / name, "w", driver="GTiff", height=768, width=768, count=3,
                           dtype="uint8", crs=crs, transform=transform) as dst:
            dst.write(img.transpose(2, 0, 1))
    return tmp_path / "map.tif", tmp_path / "later.tif"


@pytest.mark.slow
@pytest.mark.parametrize("place", ["antimeridian", "87.5S"])
def test_query_at_the_edges(tmp_path, place):
    import csv
    import json

    from mapdb.simulate import simulate

    if place == "antimeridian":  # projected, so that the simulator renders it (see its note)
        x, y = geo.from_lonlat(180.0, -17.0, "EPSG:32760")
        crs, tr = "EPSG:32760", from_origin(float(x) - 192, float(y) + 192, 0.5, 0.5)
    else:  # lon/lat at 87.5 S, 100 E: a polar stereographic on 100 E, grid north = true north
        dlon, dlat = degrees_per_px(-87.5, 0.5)
        crs, tr = "EPSG:4326", from_origin(100.0, -87.5 + 384 * dlat, dlon, dlat)
    mosaic, later = _place_sample(tmp_path, crs, tr)
    pack = tmp_path / "area.h5"
    assert cli_run("-q", "build", mosaic, "-o", pack, "--tile-px", 256, "--threads", 1).exit_code == 0
    flight = simulate(later, tmp_path / "flight", pattern="random", n_frames=4, alt_m=100.0,
                      hfov_deg=60.0, size=(320, 240), tilt_deg=0.5, seed=1)
    fixes = tmp_path / "fixes.csv"
    assert cli_run("-q", "query", pack, flight, "-o", fixes, "--threads", 1).exit_code == 0
    ev = cli_run("-q", "eval", fixes, flight, "--json", tmp_path / "m.json")
    assert ev.exit_code == 0, ev.output
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["n_fixed"] == 4 and m["median_m"] < 2.0 and m["n_drift"] == 0
    with open(fixes, newline="") as f, open(flight, newline="") as g:
        for fix, truth in zip(csv.DictReader(f), csv.DictReader(g)):  # heading: true north
            assert abs((float(fix["yaw_deg"]) - float(truth["yaw_deg"]) + 180) % 360 - 180) < 5
