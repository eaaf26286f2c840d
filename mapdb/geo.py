"""Pure geo math on pyproj: UTM zone choice, working CRS <-> lon/lat, tile polygons, areas.

No I/O. Every function accepts a CRS as a rasterio `CRS`, a pyproj `CRS`, an 'EPSG:xxxx' string,
WKT or an EPSG integer. Coordinates are always (x, y) / (lon, lat) ordered (`always_xy`), whatever
axis order the CRS definition declares.
"""

from __future__ import annotations

import functools
from typing import Any, Tuple

import numpy as np
import pyproj
from pyproj.aoi import AreaOfInterest
from pyproj.database import query_utm_crs_info
from rasterio.crs import CRS

from mapdb.types import TileSpec

CRSLike = Any  # rasterio CRS, pyproj CRS, str (EPSG:xxxx / WKT / PROJ) or int EPSG code
_WGS84 = "EPSG:4326"
_GEOD = pyproj.Geod(ellps="WGS84")


def to_pyproj(crs: CRSLike) -> pyproj.CRS:
    """Any accepted CRS form as a pyproj CRS (rasterio CRS objects go through their WKT)."""
    if isinstance(crs, pyproj.CRS):
        return crs
    if isinstance(crs, CRS):
        return pyproj.CRS.from_wkt(crs.to_wkt())
    return pyproj.CRS.from_user_input(crs)


def _key(crs: CRSLike) -> str:
    """A hashable, exact identity of a CRS for caching transformers."""
    if isinstance(crs, str):
        return crs
    if isinstance(crs, int):
        return f"EPSG:{crs}"
    return to_pyproj(crs).to_wkt()


@functools.lru_cache(maxsize=64)
def _transformer(src: str, dst: str) -> pyproj.Transformer:
    return pyproj.Transformer.from_crs(to_pyproj(src), to_pyproj(dst), always_xy=True)


def transform_xy(xs, ys, src_crs: CRSLike, dst_crs: CRSLike) -> Tuple[np.ndarray, np.ndarray]:
    """Points from one CRS to another, (x, y) ordered; float64 arrays shaped like the input."""
    xs = np.asarray(xs, dtype=np.float64)
    ys = np.asarray(ys, dtype=np.float64)
    ox, oy = _transformer(_key(src_crs), _key(dst_crs)).transform(xs, ys)
    return np.asarray(ox, dtype=np.float64), np.asarray(oy, dtype=np.float64)


def to_lonlat(xs, ys, crs: CRSLike) -> Tuple[np.ndarray, np.ndarray]:
    """Working-CRS (x, y) -> WGS84 (lon, lat) in degrees."""
    return transform_xy(xs, ys, crs, _WGS84)


def from_lonlat(lons, lats, crs: CRSLike) -> Tuple[np.ndarray, np.ndarray]:
    """WGS84 (lon, lat) in degrees -> (x, y) in `crs`."""
    return transform_xy(lons, lats, _WGS84, crs)


@functools.lru_cache(maxsize=256)  # the database query takes ~0.1 s
def utm_crs(lon: float, lat: float) -> CRS:
    """The WGS84 UTM zone (north or south) holding the point, as a rasterio CRS.

    pyproj's database lists every zone whose area of use contains the point; on a zone boundary
    several do, and the one whose central meridian is nearest wins (ties: the eastern zone, as in
    the usual zone = floor((lon + 180) / 6) + 1).
    """
    if not (-180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0):
        raise ValueError(f"not a lon/lat point: ({lon}, {lat})")
    aoi = AreaOfInterest(lon, lat, lon, lat)
    infos = [i for i in query_utm_crs_info(datum_name="WGS 84", area_of_interest=aoi)
             if i.auth_name == "EPSG" and i.code[:3] in ("326", "327")]
    want = "326" if lat >= 0 else "327"
    infos = [i for i in infos if i.code.startswith(want)] or infos
    if not infos:
        raise ValueError(f"no UTM zone found for ({lon}, {lat})")

    def meridian_gap(info) -> Tuple[float, int]:
        zone = int(info.code[3:])
        central = -183.0 + 6.0 * zone
        return (abs((lon - central + 180.0) % 360.0 - 180.0), -int(info.code))

    return CRS.from_epsg(int(min(infos, key=meridian_gap).code))


def is_metric(crs: CRSLike) -> bool:
    """True for a projected CRS whose horizontal axes are in metres."""
    p = to_pyproj(crs)
    if not p.is_projected:
        return False
    units = {a.unit_name for a in p.axis_info[:2]}
    return units <= {"metre", "meter", "m"}


def tile_lonlat_polygon(spec: TileSpec, crs: CRSLike) -> np.ndarray:
    """(5, 2) float64 lon, lat of the tile's 4 outer corners (UL, UR, LR, LL) and the closing UL."""
    s = spec.size
    corners = [(0, 0), (s, 0), (s, s), (0, s), (0, 0)]
    xs, ys = zip(*(spec.transform @ c for c in corners))
    lons, lats = to_lonlat(np.array(xs), np.array(ys), crs)
    return np.column_stack([lons, lats])


def geodesic_area_m2(lons, lats) -> float:
    """Area in m^2 on the WGS84 ellipsoid of the polygon with these vertices (either winding)."""
    lons, lats = np.asarray(lons, np.float64), np.asarray(lats, np.float64)
    area, _ = _GEOD.polygon_area_perimeter(lons, lats)
    return float(abs(area))


def crs_name(crs: CRSLike) -> str:
    """'EPSG:32615' when the CRS has an EPSG code, else its WKT."""
    if isinstance(crs, CRS):
        code = crs.to_epsg()
        return f"EPSG:{code}" if code is not None else crs.to_wkt()
    p = to_pyproj(crs)
    code = p.to_epsg()
    return f"EPSG:{code}" if code is not None else p.to_wkt()


ENU_PROBE_M = 5.0  # geodesic step for the local projection Jacobian


def enu_jacobian(crs: CRSLike, x: float, y: float) -> np.ndarray:
    """(2, 2) d(x, y in `crs`) / d(east, north metres) at (x, y), by geodesic probes.

    It carries the projection's meridian convergence and scale (and, for non-conformal CRSs, its
    shear) so that true headings and true metres land right in the working CRS.
    """
    lon, lat = (float(v) for v in to_lonlat(x, y, crs))
    cols = []
    for az in (90.0, 0.0):  # east, north
        lo, la, _ = _GEOD.fwd([lon, lon], [lat, lat], [az, az + 180.0],
                              [ENU_PROBE_M, ENU_PROBE_M])
        px, py = from_lonlat(np.array(lo), np.array(la), crs)
        cols.append(((px[0] - px[1]) / (2 * ENU_PROBE_M), (py[0] - py[1]) / (2 * ENU_PROBE_M)))
    return np.array(cols).T
