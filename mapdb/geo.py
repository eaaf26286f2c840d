"""Pure geo math on pyproj: the working-CRS rule, working CRS <-> lon/lat, tile polygons, areas.

No I/O. Every function accepts a CRS as a rasterio `CRS`, a pyproj `CRS`, an 'EPSG:xxxx' string,
WKT or an EPSG integer. Coordinates are always (x, y) / (lon, lat) ordered (`always_xy`), whatever
axis order the CRS definition declares.

Lon/lat bounds are (west, south, east, north) in degrees with west and east in [-180, 180]; as in
GeoJSON (RFC 7946, section 5.2) west > east when they cross the antimeridian, and an outline that
goes round a pole reaches that pole's latitude with west = -180, east = 180.
"""

from __future__ import annotations

import functools
import logging
import math
import warnings
from typing import Any, Optional, Sequence, Tuple

import numpy as np
import pyproj
from pyproj.aoi import AreaOfInterest
from pyproj.database import query_utm_crs_info
from rasterio.crs import CRS

from mapdb.errors import GeorefError
from mapdb.types import BBox, TileSpec

logger = logging.getLogger(__name__)

CRSLike = Any  # rasterio CRS, pyproj CRS, str (EPSG:xxxx / WKT / PROJ) or int EPSG code
_WGS84 = "EPSG:4326"
_GEOD = pyproj.Geod(ellps="WGS84")
EDGE_PTS = 21  # points per raster edge when reprojecting outlines (edges curve in other CRSs)

# The working-CRS rule (`working_crs_for`, DESIGN.md). Every candidate is conformal and its scale
# factor k is smallest at its centre, so a candidate is judged by its largest k over the inputs.
UTM_LATS = (-80.0, 84.0)  # UTM's latitude band; UPS-like polar stereographic beyond it
UTM_MAX_SCALE = 1.001  # UTM's own k at a zone edge on the equator (0.9996 x 1.00137)
LOCAL_MAX_SCALE = 1.003  # 0.3 %: a transverse Mercator with k = 1 stays within it ~490 km from
# its central meridian (~1000 km across); polar stereographic k = 0.994 at the pole reaches it at 79 deg
UPS_K0, UPS_FALSE_M = 0.994, 2_000_000.0  # UPS's scale at the pole and false easting/northing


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


def outline(crs: CRSLike, transform, width: int, height: int, dst_crs: CRSLike,
            n: int = EDGE_PTS) -> Tuple[np.ndarray, np.ndarray]:
    """A raster's outline, UL -> UR -> LR -> LL with `n` points per edge (not closed), in `dst_crs`;
    points that cannot be projected there are dropped."""
    t = np.linspace(0.0, 1.0, n)[:-1]
    cols = np.concatenate([t * width, np.full_like(t, width), (1 - t) * width, np.zeros_like(t)])
    rows = np.concatenate([np.zeros_like(t), t * height, np.full_like(t, height), (1 - t) * height])
    xs, ys = transform @ (cols, rows)
    ox, oy = transform_xy(xs, ys, crs, dst_crs)
    ok = np.isfinite(ox) & np.isfinite(oy)
    return ox[ok], oy[ok]


# --------------------------------------------------------------------------------------------------
# lon/lat bounds across the antimeridian and round the poles


def lon_span(west: float, east: float) -> float:
    """Degrees of longitude from `west` eastwards to `east` (across the antimeridian when west > east)."""
    return east - west if east >= west else east - west + 360.0


def _arc(west: float, span: float) -> Tuple[float, float]:
    """(west, east) in [-180, 180] of the arc starting at any `west` and `span` degrees wide."""
    if span >= 360.0:
        return -180.0, 180.0
    w = (west + 180.0) % 360.0 - 180.0
    e = w + span
    return w, (e - 360.0 if e > 180.0 else e)


def ring_bounds(lons, lats) -> BBox:
    """Bounds of a closed outline of consecutive lon/lat points (less than 180 deg of longitude apart),
    in the module's convention: longitudes unwrap along the ring, so an outline across the
    antimeridian gives west > east and one that winds round a pole reaches that pole."""
    lons, lats = np.asarray(lons, np.float64), np.asarray(lats, np.float64)
    u = np.unwrap(np.append(lons, lons[:1]), period=360.0)
    south, north = float(lats.min()), float(lats.max())
    if abs(u[-1] - u[0]) > 180.0:  # the closed ring winds once round a pole: the one on its side
        return (-180.0, south, 180.0, 90.0) if lats.mean() > 0 else (-180.0, -90.0, 180.0, north)
    west, east = _arc(float(u.min()), float(u.max() - u.min()))
    return west, south, east, north


def union_bounds(boxes: Sequence[BBox]) -> BBox:
    """The smallest bounds holding all `boxes`: their longitude arcs joined across the largest gap
    between them (so inputs either side of 180 deg join across it, not round the world)."""
    arcs = [(b[0], lon_span(b[0], b[2])) for b in boxes]
    south, north = min(b[1] for b in boxes), max(b[3] for b in boxes)
    best = None  # (gap, east end before the gap)
    for w, span in arcs:
        end = w + span
        if any((end - w2) % 360.0 < s2 for w2, s2 in arcs):
            continue  # this end lies inside another arc: no gap starts here
        gap = min((w2 - end) % 360.0 for w2, _ in arcs) or 360.0
        if best is None or gap > best[0]:
            best = (gap, end)
    if best is None:  # the arcs cover every longitude
        return -180.0, south, 180.0, north
    gap, end = best
    west, east = _arc(end + gap, 360.0 - gap)
    return west, south, east, north


def bounds_centre(box: BBox) -> Tuple[float, float]:
    """(lon, lat) of the middle of the bounds' longitude arc and latitude range."""
    lon, _ = _arc(box[0] + lon_span(box[0], box[2]) / 2.0, 0.0)
    return lon, (box[1] + box[3]) / 2.0


def bounds_cover(outer: BBox, inner: BBox, tol: float = 1e-6) -> bool:
    """True when `inner` lies within `outer` (both in the module's bounds convention)."""
    if inner[1] < outer[1] - tol or inner[3] > outer[3] + tol:
        return False
    span = lon_span(outer[0], outer[2])
    if span >= 360.0 - tol:
        return True
    offset = (inner[0] - outer[0] + tol) % 360.0 - tol
    return offset + lon_span(inner[0], inner[2]) <= span + tol


def format_bounds(box: BBox) -> str:
    """'170.5000..-179.2000 E, -17.4000..-16.9000 N' (west > east: across the antimeridian)."""
    return f"{box[0]:.4f}..{box[2]:.4f} E, {box[1]:.4f}..{box[3]:.4f} N"


# --------------------------------------------------------------------------------------------------
# the working CRS


def scale_range(crs: CRSLike, lons, lats) -> Tuple[float, float]:
    """(smallest, largest) point scale factor of projected `crs` at these lon/lat points, over the
    meridian and the parallel directions (equal in a conformal CRS); (0, inf) if a point fails."""
    try:
        f = pyproj.Proj(to_pyproj(crs)).get_factors(np.asarray(lons, np.float64),
                                                    np.asarray(lats, np.float64))
    except (pyproj.exceptions.ProjError, pyproj.exceptions.CRSError):
        return 0.0, math.inf
    k = np.concatenate([np.ravel(f.meridional_scale), np.ravel(f.parallel_scale)])
    if k.size == 0 or not np.all(np.isfinite(k)):
        return 0.0, math.inf
    return float(k.min()), float(k.max())


def _lon0(lon: float) -> str:
    """A central meridian rounded to 0.1 deg (<= 5.5 km off): the same inputs give the same CRS."""
    lon0 = round(_arc(lon, 0.0)[0], 1) + 0.0
    return "180" if lon0 == -180.0 else f"{lon0:g}"


def local_tmerc(lon: float) -> CRS:
    """A transverse Mercator on WGS84 with true scale (k = 1) along the meridian `lon`."""
    return CRS.from_proj4(f"+proj=tmerc +lat_0=0 +lon_0={_lon0(lon)} +k=1 +x_0=0 +y_0=0 "
                          "+datum=WGS84 +units=m +no_defs")


def polar_stereographic(lon: float, lat: float) -> CRS:
    """UPS's polar stereographic (k = 0.994 at the pole, false origin 2000 km) for the pole on the
    side of `lat`, its grid north along the meridian `lon` instead of UPS's fixed 0 / 180 deg."""
    lat0 = 90 if lat > 0 else -90
    return CRS.from_proj4(f"+proj=stere +lat_0={lat0} +lon_0={_lon0(lon)} +k={UPS_K0} "
                          f"+x_0={UPS_FALSE_M:.0f} +y_0={UPS_FALSE_M:.0f} +datum=WGS84 +units=m "
                          "+no_defs")


def working_crs_for(rings: Sequence[Tuple[Any, Any]]) -> CRS:
    """The metric, conformal working CRS for inputs with these closed lon/lat outlines.

    From the centre of their joined bounds: the UTM zone there when its scale factor stays within
    UTM_MAX_SCALE over every outline point (UTM's own worst, at a zone edge on the equator); beyond
    UTM's 80 S..84 N a UPS-like polar stereographic on that meridian, within LOCAL_MAX_SCALE; else
    a transverse Mercator centred there, within LOCAL_MAX_SCALE. Raises GeorefError when none fits.
    """
    rings = [(np.asarray(lo, np.float64), np.asarray(la, np.float64)) for lo, la in rings]
    if not rings or any(lo.size == 0 for lo, _ in rings):
        raise GeorefError("no input outline in lon/lat to choose a working CRS from")
    box = union_bounds([ring_bounds(lo, la) for lo, la in rings])
    lon, lat = bounds_centre(box)
    lons = np.concatenate([lo for lo, _ in rings])
    lats = np.concatenate([la for _, la in rings])
    if UTM_LATS[0] <= lat <= UTM_LATS[1]:
        first = (utm_crs(lon, lat), UTM_MAX_SCALE, "UTM zone of the inputs' centre")
    else:
        first = (polar_stereographic(lon, lat), LOCAL_MAX_SCALE, "polar stereographic (UPS scale)")
    tmerc = local_tmerc(lon)
    for crs, k_max, why in (first, (tmerc, LOCAL_MAX_SCALE, "transverse Mercator on the inputs")):
        k = scale_range(crs, lons, lats)[1]
        if k <= k_max:
            logger.debug("working CRS %s: %s, scale factor <= %.5f", crs_name(crs), why, k)
            return crs
    xs, _ = from_lonlat(lons, lats, tmerc)
    reach = f"{np.abs(xs).max() / 1000.0:.0f}" if np.all(np.isfinite(xs)) else "over 10000"
    raise GeorefError(
        f"inputs span {format_bounds(box)}, up to {reach} km from their central meridian "
        f"{_lon0(lon)} E: one working CRS keeps the scale error within "
        f"{100 * (LOCAL_MAX_SCALE - 1):.1f} % only ~490 km either side of it; build one pack per "
        "area or pass --crs")


def area_of_use(crs: CRSLike) -> Optional[BBox]:
    """The CRS's area of use as bounds, from its own definition or else from the authority entry
    (e.g. EPSG) it matches, since a WKT1 round trip (rasterio) drops it; None when it has none."""
    p = to_pyproj(crs)
    aou = p.area_of_use
    if aou is None:
        auth = p.to_authority()
        aou = pyproj.CRS.from_authority(*auth).area_of_use if auth else None
    return None if aou is None else (aou.west, aou.south, aou.east, aou.north)


def lon_wrapped(crs: CRSLike, lon: float) -> CRS:
    """Geographic `crs` whose longitudes come out of transformations within `lon` +- 180 deg (PROJ
    +lon_wrap) instead of -180..180: the CRS of a raster stored with longitudes like 170..190."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        proj = to_pyproj(crs).to_proj4()
    return CRS.from_proj4(f"{proj} +lon_wrap={lon:.10g}")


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
    """'EPSG:32615' when the CRS has an EPSG code, else its PROJ string (one short line, e.g. the
    local transverse Mercator of `working_crs_for`), else its WKT."""
    if isinstance(crs, CRS):
        code = crs.to_epsg()
        if code is not None:
            return f"EPSG:{code}"
    p = to_pyproj(crs)
    code = p.to_epsg()
    if code is not None:
        return f"EPSG:{code}"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "you will likely lose ... information"
        proj = p.to_proj4()
    return proj if proj else p.to_wkt()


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
