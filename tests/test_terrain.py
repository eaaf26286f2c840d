"""Terrain: DEMs read in any CRS and unit, per-tile height grids in the pack, the simulator's
ray-terrain intersection, and poses over relief end to end."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import rasterio
from rasterio.transform import from_origin

from mapdb.errors import GeorefError, InputError
from mapdb.terrain import GRID, Terrain, grid_height, open_dem, tile_grid_transform

CRS = "EPSG:32633"
X0, Y0 = 500000.0, 5000000.0


def hills(x, y):
    """Smooth relief, 30 m of amplitude over a few hundred metres, 100 m above the datum."""
    return 100.0 + 18.0 * np.sin((x - X0) / 90.0) * np.cos((y - Y0) / 70.0) + 0.02 * (x - X0)


def write_dem(path: Path, crs=CRS, res=4.0, size=160, origin=(X0 - 80, Y0 + 80), scale=1.0,
              nodata_box=None, fn=hills) -> Path:
    t = from_origin(origin[0], origin[1], res, res)
    cols, rows = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
    xs, ys = t @ (cols, rows)
    if crs != CRS:
        from mapdb.geo import transform_xy

        ux, uy = transform_xy(xs, ys, crs, CRS)
        z = fn(ux, uy)
    else:
        z = fn(xs, ys)
    z = (z / scale).astype(np.float32)
    if nodata_box is not None:
        r0, r1, c0, c1 = nodata_box
        z[r0:r1, c0:c1] = np.nan
    with rasterio.open(path, "w", driver="GTiff", height=size, width=size, count=1,
                       dtype="float32", crs=crs, transform=t, nodata=float("nan")) as dst:
        dst.write(z, 1)
    return path


def test_open_dem_refuses_what_is_not_metres_of_terrain(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        open_dem(tmp_path / "none.tif")
    feet = write_dem(tmp_path / "feet.tif", fn=lambda x, y: np.full_like(x, 14000.0))
    with pytest.raises(InputError, match="--dem-scale 0.3048"):
        open_dem(feet)
    assert open_dem(feet, 0.3048).scale == 0.3048
    with pytest.raises(InputError, match="--dem-scale"):
        open_dem(feet, -1.0)
    plain = tmp_path / "nocrs.tif"
    with rasterio.open(plain, "w", driver="GTiff", height=8, width=8, count=1,
                       dtype="float32") as dst:
        dst.write(np.zeros((8, 8), np.float32), 1)
    with pytest.raises(GeorefError, match="no CRS"):
        open_dem(plain)


@pytest.mark.parametrize("crs", [CRS, "EPSG:4326"])
def test_tile_grids_hold_the_terrain(tmp_path, make_geotiff, crs):
    from mapdb.build import build
    from mapdb.pack import Pack

    origin = (X0 - 80, Y0 + 80)
    if crs == "EPSG:4326":  # the same ground in degrees
        from mapdb.geo import transform_xy

        lon, lat = transform_xy(np.array([origin[0]]), np.array([origin[1]]), CRS, crs)
        dem = write_dem(tmp_path / "dem.tif", crs=crs, res=4.0 / 111000.0 * 1.2,
                        origin=(float(lon[0]), float(lat[0])), size=220)
    else:
        dem = write_dem(tmp_path / "dem.tif")
    m = make_geotiff(size=(512, 512), res=0.5, origin=(X0, Y0))
    pack = build([m], tmp_path / "p.h5", tile_px=128, dem=dem, pretrained=False, threads=1,
                 progress=False)
    with Pack(pack) as p:
        assert p.has_heights and p.manifest["dem"]["grid"] == GRID
        # heights since 2, CRC since 3, int8 dense features (the default) since 4
        assert p.manifest["schema_version"] == 4 and p.has_crc and p.dense_dtype == "int8"
        for i in (0, p.n // 2, p.n - 1):
            h = p.heights(i)
            spec = p.spec(i)
            t = tile_grid_transform(spec)
            cols, rows = np.meshgrid(np.arange(GRID) + 0.5, np.arange(GRID) + 0.5)
            xs, ys = t @ (cols, rows)
            assert np.allclose(h, hills(xs, ys), atol=0.6), i  # bilinear over 4 m cells
            # any pixel of the tile: its interpolated height
            px = np.array([[17.3, 90.1], [128.0, 0.0]])
            wx, wy = spec.transform @ (px[:, 0], px[:, 1])
            assert np.allclose(grid_height(h, spec.size, px), hills(wx, wy), atol=0.8)


def test_a_dem_that_misses_the_pack_is_refused(tmp_path, make_geotiff):
    from mapdb.build import build

    dem = write_dem(tmp_path / "far.tif", origin=(X0 + 5000, Y0 + 80))
    m = make_geotiff(size=(256, 256), res=0.5, origin=(X0, Y0))
    with pytest.raises(GeorefError, match="covers only 0% of the input area"):
        build([m], tmp_path / "p.h5", tile_px=128, dem=dem, pretrained=False, progress=False)
    assert not list(tmp_path.glob("p.h5*"))


def test_unknown_heights_stay_unknown(tmp_path, make_geotiff):
    from mapdb.build import build
    from mapdb.pack import Pack
    from mapdb.terrain import unknown_to_plane

    # nodata over the north-west of the map: those samples are NaN, never 0
    dem = write_dem(tmp_path / "holes.tif", nodata_box=(0, 60, 0, 60))
    m = make_geotiff(size=(512, 512), res=0.5, origin=(X0, Y0))
    pack = build([m], tmp_path / "p.h5", tile_px=128, dem=dem, pretrained=False, threads=1,
                 progress=False)
    with Pack(pack) as p:
        grids = [p.heights(i) for i in range(p.n)]
    assert np.isnan(grids[0]).all() and unknown_to_plane(grids[0]) is None  # in the hole
    edge = [h for h in grids if np.isnan(h).any() and np.isfinite(h).any()]
    assert edge and not any((h == 0).any() for h in grids)
    filled = unknown_to_plane(edge[0])
    assert np.isfinite(filled).all()
    assert np.allclose(filled[np.isfinite(edge[0])], edge[0][np.isfinite(edge[0])])


def test_terrain_sampler_and_ray_intersection(tmp_path):
    from mapdb import simulate as sm
    from mapdb.geo import enu_jacobian

    dem = open_dem(write_dem(tmp_path / "dem.tif"))
    terr = Terrain.from_dem(dem, CRS, (X0 - 40, Y0 - 300, X0 + 300, Y0 + 40), 2.0)
    xs, ys = np.array([X0 + 10.0, X0 + 150.0]), np.array([Y0 - 20.0, Y0 - 200.0])
    assert np.allclose(terr.height(xs, ys), hills(xs, ys), atol=0.3)
    assert np.isnan(terr.height(np.array([X0 + 5000.0]), np.array([Y0]))).all()
    cam = sm.Camera(64, 48, 70.0)
    pose = sm.Pose(X0 + 120.0, Y0 - 150.0, 60.0, 35.0, 8.0, -5.0)
    jac = enu_jacobian(CRS, pose.x, pose.y)
    gx, gy = sm.ground_hits(cam.rays(), pose, jac, terr)
    # every hit lies on the terrain along its own ray: z_ray(hit) == terrain(hit)
    top = hills(pose.x, pose.y) + pose.alt_m
    e, n = sm.ground_offsets(cam.rays(), pose)
    flat = np.hypot(e, n)
    dist = np.hypot(*np.linalg.solve(jac, np.stack([(gx - pose.x).ravel(),
                                                    (gy - pose.y).ravel()])))
    z_ray = top - pose.alt_m * dist / np.maximum(flat.ravel(), 1e-9)
    assert np.allclose(z_ray, hills(gx, gy).ravel(), atol=0.1)


@pytest.mark.slow
def test_poses_over_relief_end_to_end(tmp_path):
    """A flight over hills (36 m of relief under 90 m of altitude) rendered with the DEM, a pack
    built with it: the camera positions and heights above ground come out right."""
    from mapdb.build import build
    from mapdb.demo import SAMPLE
    from mapdb.query import query
    from mapdb.simulate import simulate

    r0, c0, n = 200, 200, 768
    with rasterio.open(SAMPLE / "sample_summer.tif") as src:
        rgb = src.read([1, 2, 3], window=((r0, r0 + n), (c0, c0 + n)))
    for name, img in (("map.tif", rgb), ("later.tif", np.clip(rgb * 1.05 + 4, 0, 255))):
        with rasterio.open(tmp_path / name, "w", driver="GTiff", height=n, width=n, count=3,
                           dtype="uint8", crs=CRS, transform=from_origin(X0, Y0, 0.5, 0.5)) as d:
            d.write(img.astype(np.uint8))
    dem = write_dem(tmp_path / "dem.tif", size=170)
    pack = build([tmp_path / "map.tif"], tmp_path / "p.h5", tile_px=256, dem=dem, threads=1,
                 progress=False)
    flight = simulate(tmp_path / "later.tif", tmp_path / "flight", pattern="random", n_frames=4,
                      alt_m=90.0, size=(320, 240), tilt_deg=2.0, seed=3, dem=dem)
    rows = list(csv.DictReader(open(flight, newline="")))
    assert all(float(r["alt_amsl_m"]) > 150 for r in rows)  # the camera is above the hills
    res = query(pack, flight, tmp_path / "fixes.csv", threads=1, progress=False)
    from pyproj import Geod

    geod = Geod(ellps="WGS84")
    ok = [(f, r) for f, r in zip(res.fixes, rows) if f.ok]
    assert len(ok) >= 3, [(f.status, f.message) for f in res.fixes]
    for f, r in ok:
        err = geod.inv(float(r["lon"]), float(r["lat"]), f.lon, f.lat)[2]
        assert err < 3.0, (f.image, err)
        assert f.alt_m == pytest.approx(float(r["alt_agl_m"]), rel=0.03), (f.image, f.alt_m)
        # the camera's height in the DEM's datum: terrain under it + its height above it
        assert f.alt_amsl_m == pytest.approx(float(r["alt_amsl_m"]), abs=3.0), f.image
        assert f.position.value == "camera"
    written = {r["image"]: r for r in csv.DictReader(open(tmp_path / "fixes.csv", newline=""))}
    assert all(float(written[f.image]["alt_amsl_m"]) == pytest.approx(f.alt_amsl_m, abs=0.01)
               for f, _ in ok)
