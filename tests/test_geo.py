"""geo.py: UTM zone choice, lon/lat round trips, tile polygons, areas, CRS names."""

from __future__ import annotations

import math

import numpy as np
import pyproj
import pytest
from affine import Affine
from rasterio.crs import CRS

from mapdb import geo
from mapdb.errors import GeorefError
from mapdb.types import TileSpec


@pytest.mark.parametrize("lon,lat,epsg", [
    (-92.1, 46.8, 32615),   # Duluth, MN
    (115.16, -8.58, 32750),  # Bali, southern hemisphere
    (-0.14, 50.82, 32630),  # Brighton UK, just west of Greenwich
    (0.14, 50.82, 32631),
    (-97.74, 30.27, 32614),  # Austin, TX
    (-90.0, 10.0, 32616),  # on a zone boundary: the eastern zone
    (179.9, -45.0, 32760),
])
def test_utm_crs_known_points(lon, lat, epsg):
    crs = geo.utm_crs(lon, lat)
    assert isinstance(crs, CRS)
    assert crs.to_epsg() == epsg


def test_utm_crs_matches_zone_formula_everywhere():
    rng = np.random.default_rng(1)
    for lon, lat in zip(rng.uniform(-179.5, 179.5, 16), rng.uniform(-79.5, 83.5, 16)):
        if abs((lon + 180) % 6) < 1e-6:
            continue
        zone = int((lon + 180) // 6) + 1
        assert geo.utm_crs(lon, lat).to_epsg() == (32600 if lat >= 0 else 32700) + zone


def test_utm_crs_rejects_non_lonlat():
    with pytest.raises(ValueError):
        geo.utm_crs(500000.0, 5000000.0)


@pytest.mark.parametrize("crs", ["EPSG:32633", "EPSG:3857", "EPSG:32750", "EPSG:26913",
                                 CRS.from_epsg(32615), 32618])
def test_lonlat_round_trip(crs):
    rng = np.random.default_rng(0)
    x0, y0 = {"EPSG:32633": (500000, 5e6), "EPSG:3857": (1.7e6, 5.6e6),
              "EPSG:32750": (3e5, 9.05e6), "EPSG:26913": (5.2e5, 4.31e6)}.get(
        crs if isinstance(crs, str) else "", (4.5e5, 4.5e6))
    xs, ys = x0 + rng.uniform(-2e4, 2e4, 50), y0 + rng.uniform(-2e4, 2e4, 50)
    lons, lats = geo.to_lonlat(xs, ys, crs)
    assert lons.shape == (50,) and np.all(np.abs(lats) < 90)
    bx, by = geo.from_lonlat(lons, lats, crs)
    np.testing.assert_allclose(bx, xs, atol=1e-6)
    np.testing.assert_allclose(by, ys, atol=1e-6)


def test_known_projection_values():
    lon, lat = geo.to_lonlat(500000.0, 0.0, "EPSG:32633")  # central meridian on the equator
    assert float(lon) == pytest.approx(15.0, abs=1e-9) and float(lat) == pytest.approx(0, abs=1e-9)
    x, y = geo.from_lonlat(115.0, -8.5, "EPSG:32750")  # zone 50 S: central meridian 117 E
    assert float(x) < 500000 and 9.0e6 < float(y) < 1e7
    lon, lat = geo.to_lonlat(0.0, 0.0, "EPSG:3857")
    assert float(lon) == pytest.approx(0) and float(lat) == pytest.approx(0)


def test_tile_lonlat_polygon_corners():
    spec = TileSpec(index=0, level=0, gsd=0.5, source=0, grid_row=-3, grid_col=5, size=512,
                    transform=Affine(0.5, 0, 500128.0, 0, -0.5, 5000064.0))
    poly = geo.tile_lonlat_polygon(spec, "EPSG:32633")
    assert poly.shape == (5, 2)
    np.testing.assert_array_equal(poly[0], poly[4])
    corners = [(0, 0), (512, 0), (512, 512), (0, 512)]
    for (c, r), (lon, lat) in zip(corners, poly[:4]):
        x, y = spec.transform @ (c, r)
        bx, by = geo.from_lonlat(lon, lat, "EPSG:32633")
        assert float(bx) == pytest.approx(x, abs=1e-6) and float(by) == pytest.approx(y, abs=1e-6)
    # UL is north-west of LR
    assert poly[0, 0] < poly[2, 0] and poly[0, 1] > poly[2, 1]


def test_geodesic_area():
    # 1 x 1 degree at the equator: 12,308 km^2 on WGS84
    assert geo.geodesic_area_m2([0, 1, 1, 0], [0, 0, 1, 1]) == pytest.approx(1.2308e10, rel=1e-3)
    # a 1 km UTM square near the central meridian: (1 / 0.9996)^2 km^2 on the ground
    xs = np.array([500000, 501000, 501000, 500000.0])
    ys = np.array([5e6, 5e6, 5.001e6, 5.001e6])
    lons, lats = geo.to_lonlat(xs, ys, "EPSG:32633")
    assert geo.geodesic_area_m2(lons[::-1], lats[::-1]) == pytest.approx(1e6 / 0.9996 ** 2,
                                                                         rel=1e-4)


def test_is_metric():
    assert geo.is_metric("EPSG:32633") and geo.is_metric(CRS.from_epsg(3857))
    assert not geo.is_metric("EPSG:4326")
    assert not geo.is_metric("EPSG:2263")  # NY state plane, US feet


def test_crs_name():
    assert geo.crs_name(CRS.from_epsg(32615)) == "EPSG:32615"
    assert geo.crs_name("EPSG:4326") == "EPSG:4326"
    custom = CRS.from_proj4("+proj=tmerc +lat_0=0 +lon_0=10.3 +k=1 +x_0=0 +y_0=0 +ellps=WGS84 "
                            "+units=m +no_defs")
    name = geo.crs_name(custom)
    assert not name.startswith("EPSG:") and "10.3" in name
    assert math.isclose(float(geo.to_lonlat(0.0, 0.0, name)[0]), 10.3, abs_tol=1e-9)


# --------------------------------------------------------------------------------------------------
# lon/lat bounds across the antimeridian and round the poles


GEOD = pyproj.Geod(ellps="WGS84")


def _square_ring(lon, lat, half_m, n=16):
    """A closed lon/lat ring of consecutive points round (lon, lat), ~half_m metres out (geodesic)."""
    az = np.linspace(0.0, 360.0, 4 * n, endpoint=False)
    lons, lats, _ = GEOD.fwd(np.full(az.size, lon), np.full(az.size, lat), az,
                                  np.full(az.size, half_m))
    return np.asarray(lons), np.asarray(lats)


def test_ring_bounds_across_the_antimeridian_and_round_the_poles():
    assert geo.ring_bounds([10, 11, 11, 10], [45, 45, 46, 46]) == (10, 45, 11, 46)
    # the same ring written -180..180, 0..360 or -360..0: west > east across 180 deg
    for shift in (0.0, 360.0, -360.0):
        lons = np.array([179.5, -179.5, -179.5, 179.5]) + np.array([0, 360, 360, 0]) * (shift == 0)
        w, s, e, n = geo.ring_bounds(lons + shift * (shift != 0), [-17, -17, -16, -16])
        assert (w, e) == pytest.approx((179.5, -179.5)) and (s, n) == (-17, -16)
    w, s, e, n = geo.ring_bounds(*_square_ring(0.0, 89.9, 30_000))  # the ring winds round the pole
    assert (w, e, n) == (-180.0, 180.0, 90.0) and 89.6 < s < 89.7
    w, s, e, n = geo.ring_bounds(*_square_ring(120.0, -89.95, 30_000))
    assert (w, s, e) == (-180.0, -90.0, 180.0) and -89.75 < n < -89.65
    # near, not round, the pole: an ordinary box
    w, s, e, n = geo.ring_bounds(*_square_ring(100.0, 88.0, 30_000))
    assert 90 < w < e < 110 and 87.7 < s < n < 88.3


def test_union_bounds_joins_across_the_smallest_gap():
    west = (175.0, -18.0, 180.0, -16.0)
    east = (-180.0, -17.0, -176.0, -15.0)
    assert geo.union_bounds([west, east]) == (175.0, -18.0, -176.0, -15.0)
    assert geo.union_bounds([east, west]) == (175.0, -18.0, -176.0, -15.0)
    # Europe and Texas: the short way is over the Atlantic
    assert geo.union_bounds([(10, 50, 11, 51), (-98, 30, -97, 31)]) == (-98, 30, 11, 51)
    # a box across 180 swallowing another, a full-width box, arcs covering every longitude
    assert geo.union_bounds([(170, 0, -170, 1), (179, 0, -179, 1)]) == (170, 0, -170, 1)
    assert geo.union_bounds([(-180, 80, 180, 90), (5, 70, 6, 71)]) == (-180, 70, 180, 90)
    assert geo.union_bounds([(0, 0, 170, 1), (160, 0, 10, 1)])[::2] == (-180, 180)
    assert geo.bounds_centre((175.0, -18.0, -176.0, -16.0)) == pytest.approx((179.5, -17.0))
    assert geo.bounds_centre((170.0, 0.0, -170.0, 1.0)) == pytest.approx((-180.0, 0.5))


def test_bounds_cover():
    zone60 = (174.0, -80.0, 180.0, 0.0)
    assert geo.bounds_cover(zone60, (175, -18, 179, -16))
    assert not geo.bounds_cover(zone60, (175, -18, -179, -16))  # across 180
    assert not geo.bounds_cover(zone60, (175, -18, 179, 1))  # north of the equator
    fiji = (176.0, -20.0, -178.0, -12.0)  # an area of use across 180
    assert geo.bounds_cover(fiji, (179, -18, -179, -16)) and geo.bounds_cover(fiji, (176, -20, 177, -19))
    assert not geo.bounds_cover(fiji, (175, -18, -179, -16))
    assert geo.bounds_cover((-180, 60, 180, 90), (-180, 85, 180, 90))
    assert geo.bounds_cover((12.0, 0.0, 18.0, 84.0), (12.0, 0.0, 18.0, 84.0))


# --------------------------------------------------------------------------------------------------
# the working-CRS rule


def test_scale_range_known_values():
    assert geo.scale_range("EPSG:32633", [15.0], [45.0]) == pytest.approx((0.9996, 0.9996))
    k = geo.scale_range("EPSG:32633", [18.0], [0.0])[1]  # UTM's worst: a zone edge on the equator
    assert 1.0009 < k < geo.UTM_MAX_SCALE
    assert geo.scale_range(geo.polar_stereographic(0, 90), [0.0], [90.0]) == pytest.approx((0.994,) * 2)
    lo, hi = geo.scale_range("EPSG:3035", [10.0, 30.0], [52.0, 40.0])  # equal area: h != k
    assert lo < 1.0 < hi
    assert geo.scale_range(geo.local_tmerc(0.0), [90.0], [0.0]) == (0.0, math.inf)


@pytest.mark.parametrize("lon,lat,half_m,expect", [
    (-97.74, 30.27, 20_000, "EPSG:32614"),  # Austin: inside its zone
    (12.05, 60.0, 60_000, "EPSG:32633"),  # across the 12 E zone edge at 60 N: k <= 1.0003
    (18.0, 0.0, 100_000, "+proj=tmerc +lat_0=0 +lon_0=18 "),  # same on the equator: UTM k > 1.001
    (180.0, -17.0, 100_000, "+proj=tmerc +lat_0=0 +lon_0=180 "),  # across the antimeridian
    (179.99, 65.0, 30_000, "EPSG:32660"),
    (100.0, 87.0, 100_000, "+proj=stere +lat_0=90 +lon_0=100 +k=0.994 "),
    (0.0, 90.0, 300_000, "EPSG:5041"),  # round the pole: UPS itself (lon_0 = 0)
    (-60.0, -85.0, 200_000, "+proj=stere +lat_0=-90 +lon_0=-60 +k=0.994 "),
    (25.0, 83.9, 200_000, "EPSG:32635"),  # 34 deg of longitude wide, yet < 250 km from 27 E
    (0.0, 0.0, 450_000, "+proj=tmerc +lat_0=0 +lon_0=0 "),  # 900 km across: still one CRS
])
def test_working_crs_for_places(lon, lat, half_m, expect):
    ring = _square_ring(lon, lat, half_m)
    crs = geo.working_crs_for([ring])
    assert geo.crs_name(crs).startswith(expect) and geo.is_metric(crs)
    assert geo.scale_range(crs, *ring)[1] <= geo.LOCAL_MAX_SCALE
    # the ring comes back round its centre: nothing was cut at 180 deg or at a pole
    xs, ys = geo.from_lonlat(*ring, crs)
    back = geo.to_lonlat(xs.mean(), ys.mean(), crs)
    _, _, dist = GEOD.inv(lon, lat, float(back[0]), float(back[1]))
    assert dist < 0.01 * half_m


def test_working_crs_for_anywhere_on_earth():
    rng = np.random.default_rng(7)
    for lon, lat in zip(rng.uniform(-180, 180, 24), np.degrees(np.arcsin(rng.uniform(-1, 1, 24)))):
        ring = _square_ring(lon, lat, 25_000)
        crs = geo.working_crs_for([ring])
        assert geo.scale_range(crs, *ring)[1] <= geo.LOCAL_MAX_SCALE, (lon, lat)


def test_working_crs_for_refuses_inputs_too_far_apart():
    with pytest.raises(GeorefError, match=r"one pack per area or pass --crs") as exc:
        geo.working_crs_for([_square_ring(10.0, 50.0, 5000), _square_ring(-97.0, 30.0, 5000)])
    assert "\n" not in str(exc.value) and "-97.0" in str(exc.value)
    with pytest.raises(GeorefError, match=r"0\.3 %"):  # 1100 km across on the equator
        geo.working_crs_for([_square_ring(0.0, 0.0, 550_000)])
    with pytest.raises(GeorefError):
        geo.working_crs_for([])


def test_lon_wrapped_keeps_longitudes_past_180():
    x, y = geo.from_lonlat(181.0, -17.0, "EPSG:32660")
    assert float(geo.to_lonlat(x, y, "EPSG:32660")[0]) == pytest.approx(-179.0)
    wrapped = geo.lon_wrapped("EPSG:4326", 180.0)
    assert float(geo.transform_xy(x, y, "EPSG:32660", wrapped)[0]) == pytest.approx(181.0)
    assert float(geo.transform_xy(x, y, "EPSG:32660", geo.lon_wrapped(4326, -180.0))[0]) == \
        pytest.approx(-179.0)


def test_area_of_use_survives_rasterio():
    assert geo.area_of_use(CRS.from_epsg(32633)) == (12.0, 0.0, 18.0, 84.0)
    assert geo.area_of_use("EPSG:32661")[1] == 60.0
    assert geo.area_of_use(geo.local_tmerc(10.0)) is None


def test_tile_lonlat_polygon_across_the_antimeridian():
    crs = geo.local_tmerc(180.0)
    spec = TileSpec(index=0, level=0, gsd=0.5, source=0, grid_row=0, grid_col=0, size=512,
                    transform=Affine(0.5, 0, -128.0, 0, -0.5, -1_880_000.0))
    poly = geo.tile_lonlat_polygon(spec, crs)
    assert np.all(np.abs(poly[:, 0]) <= 180.0)
    assert poly[0, 0] > 179.99 and poly[1, 0] < -179.99  # UL west of 180, UR east of it
    # read the short way round (pyproj's geodesics), it is the 256 m square on the ground
    assert geo.geodesic_area_m2(poly[:4, 0], poly[:4, 1]) == pytest.approx(256.0 ** 2, rel=1e-3)
