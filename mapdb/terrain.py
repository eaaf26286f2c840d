"""Terrain heights (rasterio): a DEM in any CRS and resolution, resampled where mapdb needs it.

- `build --dem`: each tile stores a small grid of heights (`GRID` x `GRID` samples on its pixel
  lattice, corners included) so the query knows the 3-D position of every matched map point;
- the simulator renders frames over relief (`Terrain.height` at any working-CRS point).
Heights are metres (`scale` converts a DEM in feet: 0.3048) above whatever datum the DEM uses; a
DEM's nodata and NaN are unknown heights (NaN), never zero.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
from affine import Affine

from mapdb.errors import GeorefError, InputError, RasterReadError
from mapdb.types import TileSpec

logger = logging.getLogger(__name__)

GRID = 17  # height samples per tile side (every 32 px of a 512 px tile)
MAX_ABS_HEIGHT_M = 12000.0  # beyond this a "height" is a unit or nodata mistake


@dataclass(frozen=True)
class Dem:
    """A validated DEM file."""

    path: Path
    scale: float  # multiply the stored values by this to get metres


def open_dem(path: Path, scale: float = 1.0) -> Dem:
    """Check that `path` is a single-band georeferenced raster of plausible heights."""
    import rasterio

    path = Path(path)
    if not path.is_file():
        raise InputError(f"--dem {path}: no such file; give a DEM GeoTIFF")
    if not (math.isfinite(scale) and scale > 0):
        raise InputError(f"--dem-scale {scale}: give a positive factor to metres (0.3048 for feet)")
    try:
        with rasterio.open(path) as src:
            if src.crs is None or src.transform.is_identity:
                raise GeorefError(f"--dem {path}: no CRS/georeference; georeference the DEM "
                                  "(e.g. gdal_translate -a_srs) or build without --dem")
            out = (src.height, src.width)
            step = max(1, max(out) // 512)
            sample = src.read(1, out_shape=(max(1, out[0] // step), max(1, out[1] // step)),
                              masked=True).astype(np.float64)
    except (GeorefError, InputError):
        raise
    except Exception as exc:  # rasterio raises several types for non-rasters
        raise RasterReadError(f"--dem {path}: cannot read as a raster ({exc}); give a DEM "
                              "GeoTIFF") from None
    vals = sample.compressed() * scale
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        raise InputError(f"--dem {path}: no valid height (all nodata); give another DEM")
    if np.abs(vals).max() > MAX_ABS_HEIGHT_M:
        raise InputError(f"--dem {path}: heights up to {np.abs(vals).max():.0f} m after scale "
                         f"{scale:g}; a DEM in feet needs --dem-scale 0.3048, and nodata must be "
                         "tagged")
    return Dem(path, float(scale))


def _resample(dem: Dem, crs, transform: Affine, shape: tuple[int, int]) -> np.ndarray:
    """The DEM bilinearly resampled onto a grid (`transform` gives pixel *centres* via +0.5),
    NaN where it has no data."""
    import rasterio
    from rasterio.warp import Resampling, reproject

    out = np.full(shape, np.nan, np.float32)
    with rasterio.open(dem.path) as src:
        nodata = src.nodata
        reproject(rasterio.band(src, 1), out, src_nodata=nodata, dst_nodata=np.nan,
                  dst_transform=transform, dst_crs=crs, resampling=Resampling.bilinear)
    out *= np.float32(dem.scale)
    out[np.abs(out) > MAX_ABS_HEIGHT_M] = np.nan
    return out


def tile_grid_transform(spec: TileSpec, grid: int = GRID) -> Affine:
    """Affine whose pixel j *centre* is tile pixel j * size / (grid - 1): samples on the tile's
    corners and every (size / (grid - 1)) px between them."""
    s = spec.size / (grid - 1)
    return spec.transform @ Affine.translation(-0.5 * s, -0.5 * s) @ Affine.scale(s)


def tile_heights(dem: Dem, crs, specs: list[TileSpec], grid: int = GRID) -> np.ndarray:
    """(len(specs), grid, grid) float32 heights of each tile's lattice samples."""
    return np.stack([_resample(dem, crs, tile_grid_transform(s, grid), (grid, grid))
                     for s in specs]).astype(np.float32)


def grid_height(heights: np.ndarray, size: int, px: np.ndarray) -> np.ndarray:
    """Bilinear heights of a tile's (grid, grid) samples at tile pixels `px` (N, 2) (x, y,
    pixel-corner convention), clamped to the tile; NaN where a neighbouring sample is unknown."""
    g = heights.shape[0]
    q = np.clip(np.asarray(px, np.float64) * (g - 1) / size, 0, g - 1 - 1e-9)
    i0 = np.floor(q).astype(int)
    f = q - i0
    x0, y0 = i0[:, 0], i0[:, 1]
    h = heights.astype(np.float64)
    top = h[y0, x0] * (1 - f[:, 0]) + h[y0, x0 + 1] * f[:, 0]
    bot = h[y0 + 1, x0] * (1 - f[:, 0]) + h[y0 + 1, x0 + 1] * f[:, 0]
    return top * (1 - f[:, 1]) + bot * f[:, 1]


class Terrain:
    """Heights on a regular working-CRS grid, sampled bilinearly anywhere inside it."""

    def __init__(self, heights: np.ndarray, transform: Affine) -> None:
        self.heights = np.asarray(heights, np.float32)  # (H, W), NaN = unknown
        self.transform = transform  # grid pixel corner -> working CRS (pixel centres at +0.5)

    @classmethod
    def from_dem(cls, dem: Dem, crs, bounds: tuple[float, float, float, float],
                 res: float) -> "Terrain":
        """The DEM over working-CRS `bounds` (left, bottom, right, top) at `res` metres."""
        left, bottom, right, top = bounds
        w = max(2, int(math.ceil((right - left) / res)) + 1)
        h = max(2, int(math.ceil((top - bottom) / res)) + 1)
        t = Affine.translation(left, top) @ Affine.scale(res, -res)
        return cls(_resample(dem, crs, t, (h, w)), t)

    @classmethod
    def flat(cls, height: float = 0.0) -> "Terrain":
        return cls(np.full((2, 2), height, np.float32), Affine.scale(1e9, -1e9)
                   @ Affine.translation(-0.5, -0.5))

    def height(self, x, y) -> np.ndarray:
        """Heights at working-CRS points (arrays of one shape); NaN outside or unknown."""
        import cv2

        col, row = ~self.transform @ (np.asarray(x, np.float64), np.asarray(y, np.float64))
        shape = np.shape(col)
        n = int(np.size(col))
        width = 1024  # OpenCV maps must stay below 32767 rows and columns
        pad = (-n) % width
        mx = np.pad(np.ravel(col) - 0.5, (0, pad)).astype(np.float32).reshape(-1, width)
        my = np.pad(np.ravel(row) - 0.5, (0, pad)).astype(np.float32).reshape(-1, width)
        out = cv2.remap(self.heights, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=float("nan"))
        return out.ravel()[:n].reshape(shape).astype(np.float64)


def check_covers(dem: Dem, crs, xs: np.ndarray, ys: np.ndarray,
                 min_fraction: float = 0.99) -> float:
    """Refuse a DEM whose extent does not hold the working-CRS points (samples of the inputs'
    footprints); returns the fraction of them with a known height (holes inside the DEM are
    unknown heights, logged, not refused)."""
    import rasterio

    from mapdb.geo import transform_xy

    xs, ys = np.asarray(xs, np.float64), np.asarray(ys, np.float64)
    if xs.size == 0:
        return 1.0
    with rasterio.open(dem.path) as src:
        dx, dy = transform_xy(xs, ys, crs, src.crs)
        cols, rows = ~src.transform @ (dx, dy)
        inside = (cols >= 0) & (rows >= 0) & (cols <= src.width) & (rows <= src.height)
    if inside.mean() < min_fraction:
        raise GeorefError(f"--dem {dem.path} covers only {inside.mean():.0%} of the input "
                          "area; give a DEM covering the whole input area, or build without "
                          "--dem")
    left, right, bottom, top = xs.min(), xs.max(), ys.min(), ys.max()
    res = max(1.0, max(right - left, top - bottom) / 1024)
    terr = Terrain.from_dem(dem, crs, (left - res, bottom - res, right + res, top + res), res)
    known = float(np.isfinite(terr.height(xs, ys)).mean())
    if known < 1.0:
        logger.warning("--dem %s: %.0f%% of the input area has no height (nodata); those "
                       "parts of the map are treated as a plane", dem.path, 100 * (1 - known))
    return known


def unknown_to_plane(heights: Optional[np.ndarray]) -> Optional[np.ndarray]:
    """A tile's grid with unknown samples filled by the mean of the known ones (None when none
    is known): matched points then sit on the local mean plane rather than at height 0."""
    if heights is None:
        return None
    known = np.isfinite(heights)
    if not known.any():
        return None
    out = heights.copy()
    out[~known] = float(heights[known].mean())
    return out
