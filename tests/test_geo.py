"""geo.py: UTM zone choice, lon/lat round trips, tile polygons, areas, CRS names."""

from __future__ import annotations

import math

import numpy as np
import pytest
from affine import Affine
from rasterio.crs import CRS

from mapdb import geo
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
