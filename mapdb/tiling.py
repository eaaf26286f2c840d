"""Tiling stage of `mapdb build`: validate mosaics, working CRS and GSD, tile grid, warped reads.

rasterio is the only heavy dependency. Inputs are GeoTIFFs or VRTs in any CRS (rotated/sheared
georeferences included), uint8 or any other real dtype (stretched to uint8 per band), with nodata,
internal masks or an alpha band (NaN is always invalid). The working CRS, one for all inputs, is
`geo.working_crs_for`'s: UTM, polar stereographic or a local transverse Mercator. Nothing ever
reads a full-resolution raster at once: validation and statistics use one decimated read (at most
`DECIMATED_PX` on the long side, overviews when present), and tiles are windowed reads of a
`WarpedVRT` that reprojects on the fly to the level grid.

The tile grid of a level with ground resolution `g` and stride `s = round(tile_px * (1 - overlap))`
is anchored at the working CRS origin: tile (grid_row, grid_col) has its upper-left corner at
x = grid_col * s * g, y = -grid_row * s * g (rows grow southwards, so northern rows are negative).
Every input therefore shares one pixel lattice per level, and a tile's place does not depend on
which other inputs were given.
"""

from __future__ import annotations

import contextlib
import logging
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence, Tuple, Union

import numpy as np
import rasterio
from affine import Affine
from rasterio.crs import CRS
from rasterio.enums import ColorInterp, Resampling
from rasterio.errors import CRSError, NotGeoreferencedWarning, RasterioError
from rasterio.transform import from_gcps
from rasterio.vrt import WarpedVRT
from rasterio.warp import transform_bounds
from rasterio.windows import Window

from mapdb import geo
from mapdb.errors import GeorefError, InputError, RasterReadError
from mapdb.types import BBox, Tile, TileSpec

logger = logging.getLogger(__name__)

DECIMATED_PX = 1024  # long side of the one decimated read used for stats and the valid area
STRETCH_PERCENTILES = (2.0, 98.0)  # per-band stretch of non-uint8 inputs to 0..255
GDAL_CACHE_BYTES = 256 * 2**20  # GDAL block cache while we read: keeps RSS bounded on big mosaics

PathLike = Union[str, Path]


@dataclass(frozen=True)
class MosaicInfo:
    """A validated input raster: its georeference, the bands used as RGB and how to scale them."""

    path: Path
    crs: CRS  # the raster's own CRS (from its GCPs when it has no geotransform)
    transform: Affine  # pixel -> raster CRS (an affine fit of the GCPs when georeferenced by GCPs)
    width: int
    height: int
    count: int
    dtype: str
    nodata: Optional[float]
    bands: Tuple[int, int, int]  # 1-based band indexes read as R, G, B
    has_alpha: bool
    res: float  # native pixel size on the ground in metres (finer axis) at the raster's centre
    scale: Optional[Tuple[Tuple[float, float], ...]]  # per band (lo, hi) -> (0, 255); None: uint8
    bounds_lonlat: BBox  # footprint (west, south, east, north), EPSG:4326 degrees, geo's convention
    valid_area_m2: float  # geodesic footprint area x valid fraction of the decimated mask
    valid_fraction: float = 1.0  # valid fraction of the decimated mask

    @property
    def footprint(self) -> BBox:
        """Alias of `bounds_lonlat`."""
        return self.bounds_lonlat


# --------------------------------------------------------------------------------------------------
# small pure helpers


def _outline(info_crs, transform: Affine, width: int, height: int, dst_crs
             ) -> Tuple[np.ndarray, np.ndarray]:
    """The raster outline, densified, in `dst_crs` (non-finite points dropped)."""
    return geo.outline(info_crs, transform, width, height, dst_crs)


def _extent(info: MosaicInfo, crs) -> BBox:
    """(xmin, ymin, xmax, ymax) of the whole raster outline in `crs`."""
    xs, ys = _outline(info.crs, info.transform, info.width, info.height, crs)
    if xs.size == 0:
        raise GeorefError(f"{info.path}: cannot be projected to {geo.crs_name(crs)}; "
                          "choose a working CRS that covers it with --crs")
    return float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max())


def pixel_size(crs, transform: Affine, width: int, height: int, dst_crs) -> Tuple[float, float]:
    """Ground size (along columns, along rows) of the centre pixel measured in metric `dst_crs`."""
    cx, cy = width / 2.0, height / 2.0
    cols = np.array([cx - 0.5, cx + 0.5, cx, cx])
    rows = np.array([cy, cy, cy - 0.5, cy + 0.5])
    xs, ys = transform @ (cols, rows)
    ox, oy = geo.transform_xy(xs, ys, crs, dst_crs)
    return float(math.hypot(ox[1] - ox[0], oy[1] - oy[0])), float(math.hypot(ox[3] - ox[2],
                                                                               oy[3] - oy[2]))


def round_gsd(value: float) -> float:
    """Round a resolution to the nearest half step of its leading digit.

    The step is 0.5 * 10**floor(log10(value)): 0.517 -> 0.5, 0.553 -> 0.55, 0.15 -> 0.15,
    0.353 -> 0.35, 4.93 -> 5, 300.04 -> 300, 424.6 -> 400. The relative change is at most 25 %
    (for leading digit 1) and usually a few percent, and round numbers make levels comparable.
    """
    if not (value > 0 and math.isfinite(value)):
        raise ValueError(f"resolution must be positive, got {value}")
    step = 0.5 * 10.0 ** math.floor(math.log10(value))
    return float(f"{max(1, round(value / step)) * step:.10g}")


def _why(exc: BaseException) -> str:
    """The most specific one-line reason in a rasterio exception chain."""
    cause = exc.__cause__ or exc.__context__
    text = str(cause) if cause is not None and str(cause) else str(exc)
    return " ".join(text.split())[:200]


# --------------------------------------------------------------------------------------------------
# opening and validating inputs


def _georef(src, path: Path) -> Tuple[CRS, Affine]:
    gcps, gcp_crs = src.gcps
    transform, crs = src.transform, src.crs
    if transform.is_identity and gcps:
        transform, crs = from_gcps(gcps), crs or gcp_crs
    if crs is None:
        raise GeorefError(f"{path}: has no CRS; assign one, e.g. "
                          f"`gdal_edit.py -a_srs EPSG:32633 {path}`")
    if transform.is_identity:
        raise GeorefError(f"{path}: has no georeference (identity transform, no GCPs); "
                          f"georeference it, e.g. `gdal_edit.py -a_ullr ulx uly lrx lry {path}`")
    if abs(transform.determinant) == 0 or not all(map(math.isfinite, transform[:6])):
        raise GeorefError(f"{path}: has a degenerate geotransform {tuple(transform[:6])}; fix its "
                          "georeference")
    return crs, transform


def _select_bands(src, path: Path, bands: Optional[Sequence[int]]) -> Tuple[int, int, int]:
    if bands is None:
        if src.count < 3:
            grey = ",".join(["1"] * 3)
            raise InputError(f"{path}: has {src.count} band(s), RGB needs 3; pass --bands {grey} "
                             "to use band 1 as grey")
        return (1, 2, 3)
    sel = tuple(int(b) for b in bands)
    if len(sel) != 3:
        raise InputError(f"--bands needs exactly 3 band numbers (R,G,B), got {list(sel)}")
    bad = [b for b in sel if not 1 <= b <= src.count]
    if bad:
        raise InputError(f"{path}: has bands 1..{src.count}, --bands asks for {bad}; "
                         "choose band numbers that exist")
    return sel  # type: ignore[return-value]


def _decimated_shape(height: int, width: int) -> Tuple[int, int]:
    f = max(1, math.ceil(max(height, width) / DECIMATED_PX))
    return max(1, math.ceil(height / f)), max(1, math.ceil(width / f))


def _stretch_stats(data: np.ndarray, valid: np.ndarray) -> Tuple[Tuple[float, float], ...]:
    """Per-band (lo, hi) percentiles of the valid, finite pixels of a decimated read."""
    out = []
    for band in data:
        vals = band[valid].astype(np.float64)
        vals = vals[np.isfinite(vals)]
        if vals.size == 0:
            out.append((0.0, 1.0))
            continue
        lo, hi = np.percentile(vals, STRETCH_PERCENTILES)
        out.append((float(lo), float(hi) if hi > lo else float(lo) + 1.0))
    return tuple(out)


def open_mosaic(path: PathLike, bands: Optional[Sequence[int]] = None) -> MosaicInfo:
    """Open and validate one input raster; one decimated read gives its stats and valid area.

    Raises RasterReadError (missing, unreadable or truncated file), GeorefError (no CRS or no
    georeference) or InputError (fewer than 3 bands without `bands`, bad band numbers, dtype).
    """
    path = Path(path)
    if not str(path).startswith("/vsi"):
        if not path.exists():
            raise RasterReadError(f"{path}: no such file; check the path")
        if path.is_dir():
            raise RasterReadError(f"{path}: is a folder; pass GeoTIFF or VRT files")
    with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_BYTES), warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        try:
            src = rasterio.open(path)
        except RasterioError as exc:
            raise RasterReadError(f"{path}: not a readable raster ({_why(exc)}); check it is a "
                                  "complete GeoTIFF or VRT") from None
        with src:
            return _inspect(src, path, bands)


def _inspect(src, path: Path, bands: Optional[Sequence[int]]) -> MosaicInfo:
    crs, transform = _georef(src, path)
    sel = _select_bands(src, path, bands)
    dtype = np.dtype(src.dtypes[sel[0] - 1])
    if dtype.kind not in "uif":
        raise InputError(f"{path}: has {dtype} pixels; convert it to uint8 or uint16")
    try:
        # Truncation shows in the last row; the decimated read then touches the whole file.
        src.read(window=Window(0, src.height - 1, src.width, 1))
        shape = (3,) + _decimated_shape(src.height, src.width)
        data = src.read(list(sel), out_shape=shape, masked=True, resampling=Resampling.nearest)
    except RasterioError as exc:
        raise RasterReadError(f"{path}: unreadable or truncated ({_why(exc)}); re-copy or "
                              "re-export the file") from None
    valid = ~np.ma.getmaskarray(data).all(axis=0)
    raw = np.ma.getdata(data)
    if dtype.kind == "f":
        valid &= np.isfinite(raw).all(axis=0)
    fraction = float(valid.mean())
    if fraction == 0:
        logger.warning("%s: no valid pixel in a decimated read; it will give no tiles", path)
    scale = None if dtype == np.uint8 else _stretch_stats(raw, valid)

    lons, lats = _outline(crs, transform, src.width, src.height, "EPSG:4326")
    if lons.size == 0:
        raise GeorefError(f"{path}: its outline cannot be converted to lon/lat; check its CRS")
    footprint = geo.ring_bounds(lons, lats)
    clon, _ = geo.to_lonlat(*(transform @ (src.width / 2.0, src.height / 2.0)), crs)
    res = min(pixel_size(crs, transform, src.width, src.height, geo.local_tmerc(float(clon))))
    area = geo.geodesic_area_m2(lons, lats) * fraction
    has_alpha = ColorInterp.alpha in src.colorinterp
    info = MosaicInfo(path=path, crs=crs, transform=transform, width=src.width, height=src.height,
                      count=src.count, dtype=str(dtype), nodata=src.nodata, bands=sel,
                      has_alpha=has_alpha, res=res, scale=scale, bounds_lonlat=footprint,
                      valid_area_m2=area, valid_fraction=fraction)
    logger.info("%s: %dx%d px, %d band(s) %s, %s, %.3g m/px, %.1f%% valid, RGB bands %s%s", path,
                src.width, src.height, src.count, dtype, geo.crs_name(crs), res, 100 * fraction,
                sel, f", stretch {scale}" if scale else "")
    return info


# --------------------------------------------------------------------------------------------------
# working CRS, resolution, tile plan


def _lonlat_rings(mosaics: Sequence[MosaicInfo]) -> list:
    return [_outline(m.crs, m.transform, m.width, m.height, "EPSG:4326") for m in mosaics]


def working_crs(mosaics: Sequence[MosaicInfo], crs: Optional[str] = None) -> CRS:
    """The metric CRS tiles are cut in: `crs` when given (checked against the inputs), else
    `geo.working_crs_for` their outlines: UTM when it fits, polar stereographic beyond UTM's
    latitudes, a local transverse Mercator otherwise; GeorefError when the inputs are too far apart."""
    if crs is not None:
        try:
            out = CRS.from_user_input(crs)
        except CRSError:
            raise InputError(f"--crs {crs!r}: not a CRS; use e.g. EPSG:32633") from None
        if not geo.is_metric(out):
            raise InputError(f"--crs {crs!r}: not a projected CRS in metres; use a UTM zone, "
                             "e.g. EPSG:32633")
        if mosaics:
            _check_covers(out, crs, mosaics)
        return out
    if not mosaics:
        raise InputError("no input rasters given; pass at least one GeoTIFF or VRT")
    out = geo.working_crs_for(_lonlat_rings(mosaics))
    logger.info("working CRS %s", geo.crs_name(out))
    return out


def _check_covers(out: CRS, name: str, mosaics: Sequence[MosaicInfo]) -> None:
    """Refuse a --crs whose area of use (pyproj) does not hold the inputs' bounds, unless it distorts
    them no more than UTM does inside a zone (a UTM zone just across the equator or a zone edge).
    A CRS without an area of use must keep the automatic rule's scale bound instead."""
    rings = _lonlat_rings(mosaics)
    box = geo.union_bounds([geo.ring_bounds(lo, la) for lo, la in rings])
    lons, lats = np.concatenate([r[0] for r in rings]), np.concatenate([r[1] for r in rings])
    k_lo, k_hi = geo.scale_range(out, lons, lats)
    error = max(1.0 - k_lo, k_hi - 1.0)
    aou_box = geo.area_of_use(out)
    inputs = f"the inputs ({geo.format_bounds(box)})"
    if aou_box is not None:
        if geo.bounds_cover(aou_box, box) or error <= geo.UTM_MAX_SCALE - 1.0:
            return
        why = f"its area of use ({geo.format_bounds(aou_box)}) does not cover {inputs}"
    elif error <= geo.LOCAL_MAX_SCALE - 1.0:
        return
    else:
        why = (f"it has no area of use and its scale error over {inputs} reaches {100 * error:.2g} % "
               f"(more than {100 * (geo.LOCAL_MAX_SCALE - 1):.1f} %)")
    try:
        hint = f"leave --crs out (the automatic choice is {geo.crs_name(geo.working_crs_for(rings))})"
    except GeorefError:
        hint = "build one pack per area"
    raise GeorefError(f"--crs {name}: {why}; {hint} or choose a CRS made for this area")


def native_gsd(mosaics: Sequence[MosaicInfo], crs) -> float:
    """Finest native ground resolution among the inputs, measured at each raster's centre pixel in
    the working CRS (finer pixel axis), rounded with `round_gsd`."""
    if not mosaics:
        raise InputError("no input rasters given; pass at least one GeoTIFF or VRT")
    sizes = [min(pixel_size(m.crs, m.transform, m.width, m.height, crs)) for m in mosaics]
    return round_gsd(min(sizes))


def stride_px(tile_px: int, overlap: float) -> int:
    """Tile stride in pixels: round(tile_px * (1 - overlap)), checked."""
    if tile_px < 16:
        raise InputError(f"--tile-px must be at least 16, got {tile_px}")
    if not 0.0 <= overlap < 1.0:
        raise InputError(f"--overlap must be in [0, 1), got {overlap}")
    stride = int(round(tile_px * (1.0 - overlap)))
    if stride < 1:
        raise InputError(f"--overlap {overlap} leaves no stride for {tile_px}-px tiles; lower it")
    return stride


def _tile_range(lo: float, hi: float, g: float, tile_px: int, stride: int) -> range:
    """Grid indexes k of tiles [k*stride, k*stride + tile_px] (lattice px) meeting (lo, hi) (metres,
    along an axis that grows with k) with positive length; float noise never adds a sliver tile."""
    eps = 1e-9
    k0 = math.floor((lo / g - tile_px) / stride + eps) + 1
    k1 = math.ceil(hi / g / stride - eps) - 1
    return range(k0, k1 + 1)


def _plan_extents(mosaics: Sequence[MosaicInfo], crs, gsds: Sequence[float],
                  bounds_lonlat: Optional[BBox]) -> list:
    """Each source's extent in the working CRS clipped to `bounds_lonlat` (None: outside it)."""
    if not gsds or any(not (g > 0 and math.isfinite(g)) for g in gsds):
        raise InputError(f"--gsd must be positive numbers, got {list(gsds)}")
    area = None
    if bounds_lonlat is not None:
        w, s, e, n = bounds_lonlat
        if not (w != e and s < n):  # west > east: across the antimeridian (RFC 7946)
            raise InputError(f"bounds {tuple(bounds_lonlat)} must be west,south,east,north "
                             "with west != east and south < north")
        area = transform_bounds("EPSG:4326", crs, w, s, e, n, densify_pts=geo.EDGE_PTS)
    extents = []
    for m in mosaics:
        x0, y0, x1, y1 = _extent(m, crs)
        if area is not None:
            x0, y0, x1, y1 = max(x0, area[0]), max(y0, area[1]), min(x1, area[2]), min(y1, area[3])
        extents.append((x0, y0, x1, y1) if x0 < x1 and y0 < y1 else None)
    if all(ext is None for ext in extents):
        names = ", ".join(str(m.path) for m in mosaics)
        raise GeorefError(f"inputs do not overlap the requested area {tuple(bounds_lonlat or ())}: "
                          f"{names}; check the bounds (lon/lat west,south,east,north) and inputs")
    return extents


def count_tiles(mosaics: Sequence[MosaicInfo], crs, gsds: Sequence[float], tile_px: int = 512,
                overlap: float = 0.5, bounds_lonlat: Optional[BBox] = None) -> list[int]:
    """Candidate tiles per level, as `plan_tiles` would enumerate them, counted arithmetically
    (a plan of billions of tiles is refused before any is made)."""
    stride = stride_px(tile_px, overlap)
    extents = _plan_extents(mosaics, crs, gsds, bounds_lonlat)
    return [sum(len(_tile_range(-e[3], -e[1], g, tile_px, stride))
                * len(_tile_range(e[0], e[2], g, tile_px, stride)) for e in extents if e is not None)
            for g in gsds]


def plan_tiles(mosaics: Sequence[MosaicInfo], crs, gsds: Sequence[float], tile_px: int = 512,
               overlap: float = 0.5, bounds_lonlat: Optional[BBox] = None) -> list[TileSpec]:
    """Every candidate tile, ordered by (level, source, grid_row, grid_col); index = ordinal.

    Per level and source the tiles are the cells of the level grid (module docstring) that meet the
    source's reprojected extent, edges included; `bounds_lonlat` (west, south, east, north) clips
    that extent. Raises GeorefError when no input overlaps `bounds_lonlat`.
    """
    stride = stride_px(tile_px, overlap)
    extents = _plan_extents(mosaics, crs, gsds, bounds_lonlat)
    specs: list[TileSpec] = []
    for level, g in enumerate(gsds):
        step = stride * g
        for source, ext in enumerate(extents):
            if ext is None:
                continue
            x0, y0, x1, y1 = ext
            for row in _tile_range(-y1, -y0, g, tile_px, stride):
                for col in _tile_range(x0, x1, g, tile_px, stride):
                    tr = Affine(g, 0.0, col * step, 0.0, -g, -row * step)
                    specs.append(TileSpec(index=len(specs), level=level, gsd=float(g),
                                          source=source, grid_row=row, grid_col=col,
                                          size=tile_px, transform=tr))
        logger.info("level %d: %.3g m/px, %d candidate tiles so far", level, g, len(specs))
    return specs


# --------------------------------------------------------------------------------------------------
# reading tiles


def _to_uint8(data: np.ndarray, scale: Optional[Tuple[Tuple[float, float], ...]]) -> np.ndarray:
    """(3, h, w) raw band values -> (3, h, w) uint8, stretching with per-band (lo, hi)."""
    if scale is None:
        return data.astype(np.uint8, copy=False)
    out = np.empty(data.shape, np.uint8)
    for b, (lo, hi) in enumerate(scale):
        v = (data[b].astype(np.float32) - np.float32(lo)) * np.float32(255.0 / (hi - lo))
        out[b] = np.clip(np.rint(np.nan_to_num(v, nan=0.0)), 0, 255).astype(np.uint8)
    return out


def _source_crs(m: MosaicInfo) -> CRS:
    """The raster's CRS for the warper. GDAL maps each working-CRS pixel back to lon/lat in
    -180..180, so a lon/lat raster stored beyond that (170..190, 0..360) would lose its part
    past 180 deg: such a raster gets its CRS with longitudes wrapped around its own centre."""
    if not m.crs.is_geographic:
        return m.crs
    xs, _ = m.transform @ (np.array([0, m.width, m.width, 0]), np.array([0, 0, m.height, m.height]))
    if xs.min() >= -180.0 and xs.max() <= 180.0:
        return m.crs
    return geo.lon_wrapped(m.crs, float(xs.min() + xs.max()) / 2.0)


class TileReader:
    """Reads `TileSpec`s as `Tile`s: each source opened once, one WarpedVRT per (source, level).

    A WarpedVRT covers the source's extent on the level's pixel lattice (bilinear resampling, an
    alpha band marking valid pixels: nodata, internal masks, alpha and outside the source all give
    False; so does NaN in a float raster, nodata tag or not). Tiles read the part of their window
    inside that VRT; the rest is mask False. GDAL's block cache is capped at `GDAL_CACHE_BYTES`
    while the reader is open. Not thread-safe: use it from one thread at a time (a prefetch worker
    thread is fine).
    """

    def __init__(self, mosaics: Sequence[MosaicInfo], crs, gsds: Sequence[float], tile_px: int):
        self.mosaics = list(mosaics)
        self.crs = CRS.from_user_input(crs)
        self.gsds = [float(g) for g in gsds]
        self.tile_px = int(tile_px)
        self._stack = contextlib.ExitStack()
        self._vrts: dict = {}
        self._srcs = []
        try:
            self._stack.enter_context(rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_BYTES))
            for m in self.mosaics:
                try:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore", NotGeoreferencedWarning)
                        src = rasterio.open(m.path)
                    self._srcs.append(self._stack.enter_context(src))
                except RasterioError as exc:
                    raise RasterReadError(f"{m.path}: not readable any more ({_why(exc)}); "
                                          "check the file") from None
        except BaseException:
            self._stack.close()
            raise

    def __enter__(self) -> "TileReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._vrts.clear()
        self._stack.close()

    def _vrt(self, source: int, level: int):
        key = (source, level)
        if key not in self._vrts:
            m, src, g = self.mosaics[source], self._srcs[source], self.gsds[level]
            x0, y0, x1, y1 = _extent(m, self.crs)
            col0, col1 = math.floor(x0 / g) - 1, math.ceil(x1 / g) + 1
            row0, row1 = math.floor(-y1 / g) - 1, math.ceil(-y0 / g) + 1
            alpha = [i + 1 for i, c in enumerate(src.colorinterp) if c == ColorInterp.alpha]
            vrt = self._stack.enter_context(WarpedVRT(
                src, src_crs=_source_crs(m), src_transform=m.transform, crs=self.crs,
                transform=Affine(g, 0.0, col0 * g, 0.0, -g, -row0 * g),
                width=col1 - col0, height=row1 - row0, resampling=Resampling.bilinear,
                add_alpha=not alpha))
            alpha_band = alpha[0] if alpha else vrt.count
            self._vrts[key] = (vrt, col0, row0, alpha_band)
        return self._vrts[key]

    def read(self, spec: TileSpec) -> Tile:
        """The tile's uint8 RGB pixels and valid mask, reprojected onto `spec.transform`."""
        g, size = self.gsds[spec.level], spec.size
        t = spec.transform
        on_level = all(math.isclose(u, v, rel_tol=1e-9, abs_tol=1e-12)
                       for u, v in zip((spec.gsd, t.a, t.b, t.d, t.e), (g, g, 0.0, 0.0, -g)))
        if not on_level:
            raise ValueError(f"tile {spec.index} is not on level {spec.level}'s grid ({g} m/px)")
        col, row = t.c / g, -t.f / g
        if abs(col - round(col)) > 1e-6 or abs(row - round(row)) > 1e-6:
            raise ValueError(f"tile {spec.index} is off level {spec.level}'s pixel lattice")
        vrt, col0, row0, alpha_band = self._vrt(spec.source, spec.level)
        c0, r0 = int(round(col)) - col0, int(round(row)) - row0
        cc0, rr0 = max(c0, 0), max(r0, 0)
        cc1, rr1 = min(c0 + size, vrt.width), min(r0 + size, vrt.height)
        array = np.zeros((size, size, 3), np.uint8)
        mask = np.zeros((size, size), bool)
        if cc1 > cc0 and rr1 > rr0:
            m = self.mosaics[spec.source]
            win = Window(cc0, rr0, cc1 - cc0, rr1 - rr0)
            try:
                data = vrt.read(indexes=list(m.bands) + [alpha_band], window=win)
            except RasterioError as exc:
                raise RasterReadError(f"{m.path}: read failed for tile {spec.index} ({_why(exc)}); "
                                      "the file may be damaged, re-copy it") from None
            valid = data[3] > 0
            if data.dtype.kind == "f":  # NaN is invalid even without a nodata tag
                valid &= np.isfinite(data[:3]).all(axis=0)
            rgb = _to_uint8(data[:3], m.scale)
            rgb[:, ~valid] = 0
            sl = (slice(rr0 - r0, rr1 - r0), slice(cc0 - c0, cc1 - c0))
            array[sl] = rgb.transpose(1, 2, 0)
            mask[sl] = valid
        return Tile(spec=spec, crs=self.crs, array=array, mask=mask)
