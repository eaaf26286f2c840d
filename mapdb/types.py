"""Typed records that travel between stages: pixels always travel with their georeference.

Records are plain frozen dataclasses (no heavy imports beyond numpy, affine and rasterio's CRS) so that
every module can use them without pulling torch, h5py or faiss.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Tuple

import numpy as np
from affine import Affine
from rasterio.crs import CRS

BBox = Tuple[float, float, float, float]  # (left, bottom, right, top) in the record's CRS


@dataclass(frozen=True)
class TileSpec:
    """Where a tile sits, without pixels: one row of the pack's tile table.

    `transform` maps tile pixel (col, row) to working-CRS (x, y); pixel (0, 0) is the upper-left
    corner of the upper-left pixel (rasterio convention).
    """

    index: int  # row in the pack, 0..N-1, deterministic order
    level: int  # index into the pack's GSD levels
    gsd: float  # metres per pixel of this level
    source: int  # index into the build's input files
    grid_row: int  # tile row/col in the level's tile grid
    grid_col: int
    size: int  # tile side in pixels
    transform: Affine  # tile pixel -> working CRS

    @property
    def bounds(self) -> BBox:
        t = self.transform
        xs = [t.c, t.c + t.a * self.size]
        ys = [t.f, t.f + t.e * self.size]
        return (min(xs), min(ys), max(xs), max(ys))

    @property
    def center(self) -> Tuple[float, float]:
        return self.transform @ (self.size / 2.0, self.size / 2.0)


@dataclass(frozen=True)
class Tile:
    """A tile's pixels with their georeference."""

    spec: TileSpec
    crs: CRS  # working CRS
    array: np.ndarray  # (size, size, 3) uint8 RGB
    mask: np.ndarray  # (size, size) bool, True = valid pixel

    def __post_init__(self) -> None:
        s = self.spec.size
        if self.array.shape != (s, s, 3) or self.array.dtype != np.uint8:
            raise ValueError(f"tile array must be ({s},{s},3) uint8, got {self.array.shape} {self.array.dtype}")
        if self.mask.shape != (s, s) or self.mask.dtype != bool:
            raise ValueError(f"tile mask must be ({s},{s}) bool, got {self.mask.shape} {self.mask.dtype}")

    @property
    def transform(self) -> Affine:
        return self.spec.transform

    @property
    def valid_fraction(self) -> float:
        return float(self.mask.mean())


@dataclass(frozen=True)
class Frame:
    """One camera frame of a flight and what the log says about it.

    Ground truth (`gt_lat`, `gt_lon`) is carried for evaluation only; localization never reads it.
    `error` is set when the frame's metadata could not be read; the frame then gets that status.
    """

    name: str  # as written in fixes.csv `image` column (path relative to the flight root)
    path: Path
    timestamp: Optional[str] = None
    alt_agl_m: Optional[float] = None  # height above ground (DJI RelativeAltitude)
    yaw_deg: Optional[float] = None  # camera heading, degrees clockwise from north (a prior)
    hfov_deg: Optional[float] = None  # horizontal field of view of the full image
    focal_px: Optional[float] = None  # focal length in pixels of the full image
    width: Optional[int] = None  # image size in pixels, when known from metadata
    height: Optional[int] = None
    gt_lat: Optional[float] = None
    gt_lon: Optional[float] = None
    error: Optional[str] = None  # short status ('unreadable', 'no_exif', ...) + message after ':'

    def hfov(self) -> Optional[float]:
        """Horizontal field of view in degrees from hfov or focal_px, None when unknown."""
        if self.hfov_deg is not None:
            return self.hfov_deg
        if self.focal_px is not None and self.width:
            return float(np.degrees(2 * np.arctan(self.width / (2 * self.focal_px))))
        return None

    def gsd(self) -> Optional[float]:
        """Ground sampling distance of the full-resolution image in metres/pixel."""
        fov = self.hfov()
        if fov is None or self.alt_agl_m is None or not self.width or self.alt_agl_m <= 0:
            return None
        ground_w = 2 * self.alt_agl_m * np.tan(np.radians(fov) / 2)
        return float(ground_w / self.width)


@dataclass
class Fix:
    """The localization result of one frame: one row of fixes.csv."""

    image: str
    status: str  # 'ok' or a short reason: no_match, unreadable, no_scale, ...
    lat: Optional[float] = None
    lon: Optional[float] = None
    x: Optional[float] = None  # working CRS
    y: Optional[float] = None
    crs: Optional[str] = None  # e.g. 'EPSG:32615'
    yaw_deg: Optional[float] = None  # estimated heading, degrees clockwise from north
    inliers: int = 0
    score: float = 0.0
    tile: int = -1  # pack tile index of the verified match, -1 if none
    ms_total: float = 0.0
    ms: dict = field(default_factory=dict)  # per-stage milliseconds (written with --profile)
    message: str = ""  # human detail for a failure, logged, not a CSV column
