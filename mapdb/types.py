"""Typed records that travel between stages: pixels always travel with their georeference.

Records are plain frozen dataclasses (no heavy imports beyond numpy, affine and rasterio's CRS) so that
every module can use them without pulling torch, h5py or faiss.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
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


class Status(str, Enum):
    """Per-frame outcome of a query: one row of fixes.csv has exactly one. A `str` enum, so it
    is written and compared as its value ('ok', 'no_match', ...)."""

    OK = "ok"  # a verified fix
    NO_MATCH = "no_match"  # no candidate verified well enough
    AMBIGUOUS = "ambiguous"  # two places verified about equally well: a guess, not a fix
    INCONSISTENT = "inconsistent"  # verified, but contradicts the locked track (kept for inspection)
    IMPLAUSIBLE = "implausible"  # verified, but the camera pose it implies is impossible
    NO_SCALE = "no_scale"  # the frame's ground resolution is unknown or far from every pack level
    UNREADABLE = "unreadable"  # the image cannot be decoded (truncated, not an image)
    MISSING = "missing"  # the log names an image file that does not exist
    BAD_ROW = "bad_row"  # the log's row for this frame does not parse or is out of range
    ERROR = "error"  # an internal error on this frame (logged); the flight goes on

    def __str__(self) -> str:
        return self.value


class Position(str, Enum):
    """What a fix's lat/lon/x/y are."""

    CAMERA = "camera"  # the ground point vertically below the camera (the drone)
    CENTRE = "centre"  # the image centre's ground point (intrinsics unknown: the paper's answer)

    def __str__(self) -> str:
        return self.value


Distortion = Tuple[float, float, float, float, float]  # OpenCV (k1, k2, p1, p2, k3)


@dataclass(frozen=True)
class Frame:
    """One camera frame of a flight and what the log says about it.

    Ground truth (`gt_lat`, `gt_lon`) is carried for evaluation only; localization never reads it.
    A frame whose metadata could not be read has `status` set (UNREADABLE, MISSING, BAD_ROW) and
    `error` saying why; the query then reports that status for it.

    Camera attitude (`roll_deg`, `pitch_deg`, `yaw_deg`) is mapdb's nadir-relative convention
    (see `mapdb.camera`): yaw = heading of the image top, degrees clockwise from true north;
    pitch = tilt of the optical axis from nadir towards the image top (DJI gimbal pitch + 90);
    roll = tilt towards the image right. All are priors, not facts.
    """

    name: str  # as written in fixes.csv `image` column (path relative to the flight root)
    path: Path
    timestamp: Optional[str] = None
    alt_agl_m: Optional[float] = None  # height above ground (DJI RelativeAltitude)
    alt_amsl_m: Optional[float] = None  # height in the terrain model's datum (with a DEM pack)
    yaw_deg: Optional[float] = None  # camera heading, degrees clockwise from north (a prior)
    hfov_deg: Optional[float] = None  # horizontal field of view of the full image
    focal_px: Optional[float] = None  # focal length in pixels of the full image
    width: Optional[int] = None  # image size in pixels, when known from metadata
    height: Optional[int] = None
    gt_lat: Optional[float] = None
    gt_lon: Optional[float] = None
    roll_deg: Optional[float] = None  # camera attitude prior, mapdb convention (see above)
    pitch_deg: Optional[float] = None
    attitude_sigma_deg: Optional[float] = None  # the log's 1-sigma on roll/pitch (None: conf's)
    cx_px: Optional[float] = None  # principal point, full-image px (None: the image centre)
    cy_px: Optional[float] = None
    distortion: Optional[Distortion] = None  # OpenCV radial/tangential coefficients, full image
    prior_lat: Optional[float] = None  # a position prior for this frame (an INS estimate)
    prior_lon: Optional[float] = None
    prior_sigma_m: Optional[float] = None  # its 1-sigma horizontal uncertainty, metres
    status: Optional[Status] = None  # set when the frame cannot be localized at all
    error: Optional[str] = None  # why (names the file or row and the fix)
    video_time_s: Optional[float] = None  # a video frame: its time in `path`, seconds

    def hfov(self) -> Optional[float]:
        """Horizontal field of view in degrees from hfov or focal_px, None when unknown."""
        if self.hfov_deg is not None:
            return self.hfov_deg
        if self.focal_px is not None and self.width:
            return float(np.degrees(2 * np.arctan(self.width / (2 * self.focal_px))))
        return None

    def focal(self) -> Optional[float]:
        """Focal length in pixels of the full image from focal_px or hfov, None when unknown."""
        if self.focal_px is not None:
            return float(self.focal_px)
        if self.hfov_deg is not None and self.width:
            return float(self.width / (2 * np.tan(np.radians(self.hfov_deg) / 2)))
        return None

    def gsd(self) -> Optional[float]:
        """Nadir ground sampling distance of the full-resolution image in metres/pixel."""
        fov = self.hfov()
        if fov is None or self.alt_agl_m is None or not self.width or self.alt_agl_m <= 0:
            return None
        ground_w = 2 * self.alt_agl_m * np.tan(np.radians(fov) / 2)
        return float(ground_w / self.width)


@dataclass
class Fix:
    """The localization result of one frame: one row of fixes.csv (`schemas/fixes.schema.json`).

    With `position` CAMERA, lat/lon/x/y are the ground point vertically below the camera and
    ground_lat/ground_lon the image centre's ground point; with CENTRE (intrinsics unknown) both
    are the image centre's.
    """

    image: str
    status: Status
    lat: Optional[float] = None
    lon: Optional[float] = None
    x: Optional[float] = None  # working CRS
    y: Optional[float] = None
    crs: Optional[str] = None  # e.g. 'EPSG:32615'
    yaw_deg: Optional[float] = None  # estimated heading, degrees clockwise from true north
    inliers: int = 0
    score: float = 0.0
    tile: int = -1  # pack tile index of the verified match, -1 if none
    ms_total: float = 0.0
    alt_m: Optional[float] = None  # estimated camera height above the map surface
    roll_deg: Optional[float] = None  # estimated camera attitude, mapdb convention
    pitch_deg: Optional[float] = None
    ground_lat: Optional[float] = None  # the image centre's ground point
    ground_lon: Optional[float] = None
    position: Optional[Position] = None
    sigma_e_m: Optional[float] = None  # 1-sigma horizontal uncertainty of (x, y), metres
    sigma_n_m: Optional[float] = None
    cov_en_m2: Optional[float] = None  # east-north covariance, m^2
    confidence: Optional[float] = None  # probability that the fix is within 25 m
    alt_amsl_m: Optional[float] = None  # camera height in the DEM's datum (DEM packs only)
    ms: dict = field(default_factory=dict)  # per-stage milliseconds (written with --profile)
    message: str = ""  # human detail for a failure, logged, not a CSV column

    def __post_init__(self) -> None:
        self.status = Status(self.status)
        if self.position is not None:
            self.position = Position(self.position)

    @property
    def ok(self) -> bool:
        return self.status is Status.OK

    @property
    def cov_en(self) -> Optional[np.ndarray]:
        """The horizontal covariance (2 x 2, m^2; east, north), None without finite sigmas (an
        unknown or non-finite correlation counts as 0)."""
        se, sn = self.sigma_e_m, self.sigma_n_m
        if se is None or sn is None or not (np.isfinite(se) and np.isfinite(sn)):
            return None
        c = self.cov_en_m2 if self.cov_en_m2 is not None and np.isfinite(self.cov_en_m2) else 0.0
        return np.array([[se ** 2, c], [c, sn ** 2]])
