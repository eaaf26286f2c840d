"""Render the frames a downward drone camera would see over a GeoTIFF, with exact ground truth.

The GeoTIFF stands for the world at flight time (use imagery of another date than the pack's for a
realistic test). For each planned pose the renderer casts the ray of every output pixel through a
pinhole camera (optionally with radial distortion k1), tilted by a small roll/pitch, intersects it
with flat ground at the altitude above ground, and samples the map there:

    output pixel -> camera ray -> rotated to local east/north/up -> ground point (metres from the
    drone) -> working CRS (local Jacobian of the projection, from pyproj geodesics) -> source CRS
    (pyproj Transformer when they differ) -> source pixel (inverse affine) -> cv2.remap of a
    windowed (and, for coarse frames, decimated) read.

The working CRS is the GeoTIFF's when projected, else the UTM zone of its centre. Headings are true
(relative to true north, not grid north) and distances are true metres on the ellipsoid, whatever
the projection's convergence and scale. The whole raster is never read: each frame reads only the
window under its footprint.

Frames whose footprint leaves the imagery, or whose footprint is more than 1 % nodata/masked, are
not produced (counted in the log), never padded; the trajectory is planned inside the largest
rectangle of valid imagery, with a margin of one footprint radius, so most frames are valid.

Flight CSV (`flight.csv`, written with `mapdb.flight.write_flight_csv`), one row per produced frame:
- image: file name relative to the CSV's folder (`frame_00012.jpg`, numbered by planned pose, so
  gaps show skipped poses); timestamp: ISO 8601 UTC, `interval_s` apart per planned pose;
- alt_agl_m: camera height above the ground vertically below it (flat, or the DEM's relief);
- yaw_deg: TRUE heading of the image top, degrees clockwise from true north, in [0, 360): the
  direction on the ground that the top edge of the image faces. Same meaning as DJI GimbalYaw: the
  world appears rotated counter-clockwise by yaw in the image, so rotating the image *clockwise* by
  yaw_deg (OpenCV: `cv2.getRotationMatrix2D(c, -yaw_deg, 1)`) makes it north-up;
- hfov_deg, focal_px: the pinhole camera (full image width); k1 distorts around it;
- lat, lon: ground truth = the drone's position (the ground point straight below the camera), as
  GPS would log it. Localization is judged against this. With tilt the image centre sees another
  point: center_lat, center_lon (the image-centre ray's ground point);
- roll_deg, pitch_deg: the logged camera attitude, mapdb convention (`mapdb.camera`: pitch > 0
  turns the optical axis towards the image top, roll > 0 towards the image right; R_cam->ENU =
  N(yaw) Ry(roll) Rx(pitch)); with attitude_noise_deg the log's noise is added and
  true_roll_deg / true_pitch_deg hold the rendered attitude; attitude_sigma_deg: the accuracy
  the log states, that noise and no better than a good INS (`LOG_ATTITUDE_FLOOR_DEG`);
- extras: gsd_m (nadir ground sampling distance, m/px), k1, alt_amsl_m (with a DEM), and the
  appearance actually drawn: gain, wb_r, wb_g, wb_b, haze, blur_px, noise_dn, jpeg_quality.
"""

from __future__ import annotations

import contextlib
import logging
import math
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Optional, Tuple, Union

import cv2
import numpy as np

from mapdb.camera import camera_to_enu
from mapdb.geo import enu_jacobian
from mapdb.errors import GeorefError, InputError, RasterReadError

logger = logging.getLogger(__name__)

# Appearance changes, each drawn per frame uniformly from its range (pass `appearance` to override;
# `appearance={}` disables all; a dict enables exactly the effects it names):
DEFAULT_APPEARANCE: dict = {
    "gain": (0.7, 1.3),  # exposure: every channel multiplied by one factor
    "white_balance": (0.9, 1.1),  # per-channel factor, drawn independently for R, G, B
    "haze": (0.0, 0.3),  # blend weight towards HAZE_RGB (aerial perspective)
    "blur": (0.0, 1.2),  # Gaussian blur sigma in output pixels (defocus, motion)
    "noise": (0.0, 6.0),  # sensor noise sigma in DN, Gaussian per pixel and channel
}
HAZE_RGB = (178.0, 190.0, 206.0)  # grey-blue
JPEG_QUALITY = (70, 95)  # drawn per frame, inclusive
MAX_INVALID = 0.01  # frames with a larger nodata/masked fraction are not produced
MAX_DEFAULT_FRAMES = 300  # cap when neither length_m nor n_frames is given
SIDE_OVERLAP = 0.3  # lawnmower: across-track overlap of neighbouring legs
HEADING_RHO = 0.9  # heading noise is AR(1): smooth, like a gimbal/crab angle drifting
RANDOM_TURN_DEG = 12.0  # random walk: heading change per step, standard deviation
EPOCH = datetime(2024, 6, 1, 10, 0, 0, tzinfo=timezone.utc)
CSV_NAME = "flight.csv"
FRAME_FMT = "frame_{:05d}.jpg"
_STRIP = 256  # rows per block when computing ray maps (bounds memory for large frames)

Altitude = Union[float, Tuple[float, float]]


@dataclass(frozen=True)
class Camera:
    """Pinhole camera; `hfov_deg` sets the focal length over the full image width."""

    width: int
    height: int
    hfov_deg: float
    k1: float = 0.0  # radial distortion, OpenCV convention: x_d = x_u (1 + k1 r_u^2), normalized

    @property
    def focal_px(self) -> float:
        return self.width / 2.0 / math.tan(math.radians(self.hfov_deg) / 2.0)

    def gsd(self, alt_m: float) -> float:
        """Nadir ground sampling distance (m/px) at this height."""
        return alt_m / self.focal_px

    def rays(self, u=None, v=None) -> np.ndarray:
        """(..., 3) float64 camera-frame directions (x right, y down, z forward; z = 1),
        undistorted, of the pixel centres at column/row indices u, v (arrays of one shape;
        default: every pixel, shape (H, W, 3))."""
        if u is None or v is None:
            u, v = np.meshgrid(np.arange(self.width, dtype=float),
                               np.arange(self.height, dtype=float))
        f = self.focal_px
        xd = (np.asarray(u, float) + 0.5 - self.width / 2.0) / f
        yd = (np.asarray(v, float) + 0.5 - self.height / 2.0) / f
        if self.k1:
            xd, yd = _undistort(xd, yd, self.k1)
        return np.stack([xd, yd, np.ones_like(xd)], axis=-1)

    def corner_rays(self) -> np.ndarray:
        """(4, 3) undistorted rays of the image's outer corners."""
        f = self.focal_px
        x = np.array([-1, 1, 1, -1]) * self.width / 2.0 / f
        y = np.array([-1, -1, 1, 1]) * self.height / 2.0 / f
        if self.k1:
            x, y = _undistort(x, y, self.k1)
        return np.stack([x, y, np.ones_like(x)], axis=-1)


def _undistort(xd: np.ndarray, yd: np.ndarray, k1: float) -> tuple[np.ndarray, np.ndarray]:
    """Invert r_d = r_u (1 + k1 r_u^2) by Newton's method; raises when k1 folds the image."""
    rd = np.hypot(xd, yd)
    ru = rd.copy()
    for _ in range(12):
        g = ru + k1 * ru ** 3 - rd
        ru = ru - g / (1 + 3 * k1 * ru ** 2)
    bad = (1 + 3 * k1 * ru ** 2 <= 0) | (np.abs(ru + k1 * ru ** 3 - rd) > 1e-9) | (ru < 0)
    if np.any(bad):
        raise InputError(f"distortion_k1={k1} folds the image at this field of view; "
                         "use a smaller |k1|")
    scale = np.divide(ru, rd, out=np.ones_like(rd), where=rd > 0)
    return xd * scale, yd * scale


@dataclass(frozen=True)
class Pose:
    """Where the camera is: drone position in the working CRS, height and attitude."""

    x: float
    y: float
    alt_m: float  # above ground
    yaw_deg: float  # true heading of the image top, degrees clockwise from true north
    roll_deg: float = 0.0  # optical axis towards the image right
    pitch_deg: float = 0.0  # optical axis towards the image top


def ground_offsets(rays: np.ndarray, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """(east, north) metres from the drone of the ground points hit by camera-frame `rays`."""
    r = camera_to_enu(pose.yaw_deg, pose.roll_deg, pose.pitch_deg)
    x, y, z = rays[..., 0], rays[..., 1], rays[..., 2]
    de = r[0, 0] * x + r[0, 1] * y + r[0, 2] * z
    dn = r[1, 0] * x + r[1, 1] * y + r[1, 2] * z
    down = -(r[2, 0] * x + r[2, 1] * y + r[2, 2] * z)
    if np.any(down <= 1e-3 * np.sqrt(x * x + y * y + z * z)):
        raise InputError("camera rays reach the horizon: reduce the field of view or the tilt")
    t = pose.alt_m / down
    return t * de, t * dn


def working_crs(src):
    """The GeoTIFF's CRS when projected, else the working CRS `mapdb build` would choose for it
    (`geo.working_crs_for`: UTM, polar stereographic or a local transverse Mercator)."""
    from mapdb import geo

    if src.crs.is_projected:
        return src.crs
    return geo.working_crs_for([geo.outline(src.crs, src.transform, src.width, src.height,
                                            "EPSG:4326")])


class _Reprojector:
    """Working CRS -> source CRS over one footprint: a quadratic fitted to exact pyproj points.

    Over a footprint (metres to a few km) a reprojection is smooth to well below a millimetre of
    cubic residual, so a 2nd-order polynomial fitted to an exact 9 x 9 grid reproduces pyproj to far
    below 0.001 source px at a fraction of its cost. The fit is checked on a second, offset grid;
    when it is not that good, every point is transformed exactly.
    """

    def __init__(self, work_crs, src_crs, box: tuple[float, float, float, float], px_size: float):
        from mapdb.geo import transform_xy

        self.work, self.src = work_crs, src_crs
        x0, y0, x1, y1 = box
        self.c = ((x0 + x1) / 2, (y0 + y1) / 2)
        self.s = max(x1 - x0, y1 - y0, 1e-9) / 2
        self.coef = None
        t = np.linspace(-1, 1, 9)
        fit_x, fit_y = (a.ravel() for a in np.meshgrid(t, t))
        tc = (t[:-1] + t[1:]) / 2
        chk_x, chk_y = (a.ravel() for a in np.meshgrid(tc, tc))
        u = np.concatenate([fit_x, chk_x]) * self.s + self.c[0]
        v = np.concatenate([fit_y, chk_y]) * self.s + self.c[1]
        ex, ey = transform_xy(u, v, work_crs, src_crs)
        if not (np.isfinite(ex).all() and np.isfinite(ey).all()):
            return
        n = len(fit_x)
        a = self._design(u[:n], v[:n])
        coef, *_ = np.linalg.lstsq(a, np.stack([ex[:n], ey[:n]], axis=1), rcond=None)
        pred = self._design(u[n:], v[n:]) @ coef
        err = np.abs(pred - np.stack([ex[n:], ey[n:]], axis=1)).max()
        if err <= 1e-4 * px_size:
            self.coef = coef

    def _design(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        p, q = (x - self.c[0]) / self.s, (y - self.c[1]) / self.s
        return np.stack([np.ones_like(p), p, q, p * p, p * q, q * q], axis=-1)

    def __call__(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from mapdb.geo import transform_xy

        if self.coef is None:
            return transform_xy(x, y, self.work, self.src)
        out = self._design(x, y) @ self.coef
        return out[..., 0], out[..., 1]


TERRAIN_ITERS = 40  # fixed-point steps of the ray-terrain intersection
TERRAIN_TOL_M = 0.01


def _ground_xy(camera: Camera, pose: Pose, jac: np.ndarray, u, v,
               terrain=None) -> tuple[np.ndarray, np.ndarray]:
    return ground_hits(camera.rays(u, v), pose, jac, terrain)


def ground_hits(rays: np.ndarray, pose: Pose, jac: np.ndarray,
                terrain=None) -> tuple[np.ndarray, np.ndarray]:
    """Working-CRS (x, y) where camera-frame `rays` meet the ground: flat at the height under the
    drone, or `terrain` (a `mapdb.terrain.Terrain`), intersected by fixed-point iteration along
    each ray (the camera is `pose.alt_m` above the terrain vertically below it). NaN where the
    terrain is unknown or the iteration does not settle (a ray grazing a steep slope)."""
    e, n = ground_offsets(rays, pose)
    x, y = pose.x + jac[0, 0] * e + jac[0, 1] * n, pose.y + jac[1, 0] * e + jac[1, 1] * n
    if terrain is None:
        return x, y
    h0 = float(terrain.height(pose.x, pose.y))
    if not np.isfinite(h0):
        return np.full_like(x, np.nan), np.full_like(y, np.nan)
    top = h0 + pose.alt_m  # the camera's height
    t_flat = 1.0  # offsets scale with the ray parameter: t = 1 is the plane at h0
    t = np.full(np.shape(x), t_flat)
    for _ in range(TERRAIN_ITERS):
        gx, gy = pose.x + (x - pose.x) * t, pose.y + (y - pose.y) * t
        h = terrain.height(gx, gy)
        t_new = (top - h) / pose.alt_m
        done = np.nanmax(np.abs(t_new - t)) * pose.alt_m < TERRAIN_TOL_M if np.isfinite(
            t_new).any() else True
        t = t_new
        if done:
            break
    else:
        t = np.where(np.abs(t_new - t) * pose.alt_m < 10 * TERRAIN_TOL_M, t, np.nan)
    return pose.x + (x - pose.x) * t, pose.y + (y - pose.y) * t


@dataclass(frozen=True)
class Warp:
    """A smooth displacement of the world between the map and the flight: two orthophotos of
    different dates never agree exactly (LEVIR-CD pairs within ~2 px, NAIP within 0.5 px),
    and the disagreement varies slowly across the image. A sum of `N_WAVES` plane waves per
    axis with random directions and phases; RMS `rms_m` metres, wavelengths around
    `wavelength_m`."""

    rms_m: float
    wavelength_m: float
    seed: int = 0
    N_WAVES = 4

    def offsets(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rng = np.random.default_rng([self.seed, 7])
        out = []
        for _ in range(2):
            d = np.zeros(np.shape(x))
            for _ in range(self.N_WAVES):
                a = rng.uniform(0, 2 * np.pi)
                lam = self.wavelength_m * rng.uniform(0.7, 1.4)
                d += np.sin(2 * np.pi * (np.cos(a) * x + np.sin(a) * y) / lam
                            + rng.uniform(0, 2 * np.pi))
            out.append(d * self.rms_m * np.sqrt(2.0 / self.N_WAVES))
        return out[0], out[1]


def source_pixels(src, work_crs, pose: Pose, camera: Camera, exact: bool = False,
                  terrain=None, warp: Optional[Warp] = None) -> tuple[np.ndarray, np.ndarray]:
    """(cols, rows) float64 (H, W): source-raster pixel coordinates (rasterio convention, pixel
    (0, 0)'s upper-left corner at 0, 0) seen by each output pixel centre.

    Camera geometry is evaluated for every pixel; a reprojection to a different source CRS goes
    through `_Reprojector` (exact pyproj for every pixel with exact=True).
    """
    from mapdb.geo import transform_xy

    w, h = camera.width, camera.height
    jac = enu_jacobian(work_crs, pose.x, pose.y)
    inv = ~src.transform
    reproject = None
    if work_crs != src.crs:
        # the footprint's extreme ground points lie on the image border (monotonic mapping)
        bu = np.concatenate([np.arange(w), np.full(h, w - 1), np.arange(w), np.zeros(h)])
        bv = np.concatenate([np.zeros(w), np.arange(h), np.full(w, h - 1), np.arange(h)])
        bx, by = _ground_xy(camera, pose, jac, bu.astype(float), bv.astype(float), terrain)
        ok = np.isfinite(bx) & np.isfinite(by)
        bx, by = (bx[ok], by[ok]) if ok.any() else (np.array([pose.x]), np.array([pose.y]))
        px = math.sqrt(abs(src.transform.a * src.transform.e - src.transform.b * src.transform.d))
        reproject = (lambda x, y: transform_xy(x, y, work_crs, src.crs)) if exact else \
            _Reprojector(work_crs, src.crs, (bx.min(), by.min(), bx.max(), by.max()), px)
    cols = np.empty((h, w))
    rows = np.empty_like(cols)
    u_all = np.arange(w, dtype=float)
    for v0 in range(0, h, _STRIP):
        v1 = min(v0 + _STRIP, h)
        uu, vv = np.meshgrid(u_all, np.arange(v0, v1, dtype=float))
        gx, gy = _ground_xy(camera, pose, jac, uu, vv, terrain)
        if warp is not None:  # the world at flight time sits slightly elsewhere on the map
            dx, dy = warp.offsets(gx, gy)
            gx, gy = gx + dx, gy + dy
        sx, sy = (gx, gy) if reproject is None else reproject(gx, gy)
        cols[v0:v1], rows[v0:v1] = inv @ (sx, sy)
    return cols, rows


def ground_point(work_crs, pose: Pose, ray=(0.0, 0.0, 1.0), terrain=None) -> tuple[float, float]:
    """Working-CRS (x, y) of the ground point hit by one camera-frame ray (default: the centre)."""
    jac = enu_jacobian(work_crs, pose.x, pose.y)
    x, y = ground_hits(np.asarray(ray, float)[None], pose, jac, terrain)
    return float(x[0]), float(y[0])


# ------------------------------------------------------------------------------------ rendering
def _bands(src) -> list[int]:
    return [1, 2, 3] if src.count >= 3 else [1]


def _stretch(src) -> Optional[tuple[float, float]]:
    """(lo, hi) DN mapped to 0..255 for non-uint8 rasters (2-98 % of a decimated read)."""
    if src.dtypes[0] == "uint8":
        return None
    scale = max(src.width, src.height) / 512.0
    shape = (max(1, int(src.height / max(scale, 1))), max(1, int(src.width / max(scale, 1))))
    arr = src.read(_bands(src), out_shape=(len(_bands(src)),) + shape).astype(np.float64)
    valid = src.dataset_mask(out_shape=shape) > 0
    vals = arr[:, valid] if valid.any() else arr.reshape(len(arr), -1)
    lo, hi = np.percentile(vals, (2, 98))
    return float(lo), float(max(hi, lo + 1e-9))


def render_frame(src, work_crs, pose: Pose, camera: Camera,
                 stretch: Optional[tuple[float, float]] = None,
                 terrain=None, warp: Optional[Warp] = None) -> tuple[Optional[np.ndarray], str]:
    """(image (H, W, 3) float32 RGB in DN 0..255, '') or (None, reason) for a pose whose footprint
    leaves the raster ('outside') or is more than MAX_INVALID nodata ('nodata')."""
    from rasterio.enums import Resampling
    from rasterio.windows import Window

    cols, rows = source_pixels(src, work_crs, pose, camera, terrain=terrain, warp=warp)
    if not (np.isfinite(cols).all() and np.isfinite(rows).all()) or cols.min() < 0 \
            or rows.min() < 0 or cols.max() > src.width or rows.max() > src.height:
        return None, "outside"
    # source px per output px: read decimated (area average) when the frame is coarser
    step = np.hypot(np.diff(cols, axis=1), np.diff(rows, axis=1)) if camera.width > 1 else \
        np.hypot(np.diff(cols, axis=0), np.diff(rows, axis=0))
    dec = max(1, int(np.median(step))) if step.size else 1
    c0 = max(0, int(math.floor(cols.min())) - 1 - dec)
    r0 = max(0, int(math.floor(rows.min())) - 1 - dec)
    c1 = min(src.width, int(math.ceil(cols.max())) + 1 + dec)
    r1 = min(src.height, int(math.ceil(rows.max())) + 1 + dec)
    win = Window(c0, r0, c1 - c0, r1 - r0)
    oh, ow = max(1, math.ceil((r1 - r0) / dec)), max(1, math.ceil((c1 - c0) / dec))
    resampling = Resampling.average if dec > 1 else Resampling.nearest
    bands = _bands(src)
    try:
        data = src.read(bands, window=win, out_shape=(len(bands), oh, ow), resampling=resampling)
        mask = src.dataset_mask(window=win, out_shape=(oh, ow), resampling=resampling)
    except Exception as exc:  # rasterio raises RasterioIOError / CPLE_* for corrupt blocks
        raise RasterReadError(f"{src.name}: unreadable window {win} ({exc}); the file is "
                              "damaged or truncated") from None
    img = np.moveaxis(data, 0, -1).astype(np.float32)
    if img.shape[-1] == 1:
        img = np.repeat(img, 3, axis=-1)
    if stretch is not None:
        lo, hi = stretch
        img = (img - lo) * np.float32(255.0 / (hi - lo))
    fx, fy = (c1 - c0) / ow, (r1 - r0) / oh
    map_x = ((cols - c0) / fx - 0.5).astype(np.float32)
    map_y = ((rows - r0) / fy - 0.5).astype(np.float32)
    out = cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    valid = cv2.remap((mask == 255).astype(np.float32), map_x, map_y, cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REPLICATE)
    bad = float((valid < 0.999).mean())
    if bad > MAX_INVALID:
        return None, f"nodata {100 * bad:.1f}%"
    return np.clip(out, 0, 255), ""


# ------------------------------------------------------------------------------------ appearance
def _appearance_ranges(appearance: Optional[dict]) -> dict:
    ranges = DEFAULT_APPEARANCE if appearance is None else appearance
    unknown = set(ranges) - set(DEFAULT_APPEARANCE)
    if unknown:
        raise InputError(f"unknown appearance key(s) {sorted(unknown)}; known: "
                         f"{sorted(DEFAULT_APPEARANCE)}")
    out = {}
    for k, v in ranges.items():
        lo, hi = (float(v), float(v)) if np.isscalar(v) else (float(v[0]), float(v[1]))
        if not (0 <= lo <= hi) or (k == "haze" and hi > 1):
            raise InputError(f"appearance {k}={v!r}: give (min, max) with 0 <= min <= max"
                             + (" <= 1" if k == "haze" else ""))
        out[k] = (lo, hi)
    return out


def draw_appearance(rng: np.random.Generator, ranges: dict) -> dict:
    """One frame's appearance parameters, drawn uniformly from `ranges` (absent = identity)."""
    def u(k, default):
        return float(rng.uniform(*ranges[k])) if k in ranges else default

    gain = u("gain", 1.0)
    wb = [u("white_balance", 1.0) for _ in range(3)]
    return dict(gain=gain, wb_r=wb[0], wb_g=wb[1], wb_b=wb[2], haze=u("haze", 0.0),
                blur_px=u("blur", 0.0), noise_dn=u("noise", 0.0))


def apply_appearance(img: np.ndarray, p: dict, rng: np.random.Generator) -> np.ndarray:
    """Exposure and white balance, haze, blur, sensor noise; (H, W, 3) float32 -> uint8."""
    out = img * np.float32(p["gain"]) * np.array([p["wb_r"], p["wb_g"], p["wb_b"]], np.float32)
    if p["haze"] > 0:
        out = np.float32(1 - p["haze"]) * out + np.float32(p["haze"]) * np.array(HAZE_RGB,
                                                                                 np.float32)
    if p["blur_px"] > 0.05:
        out = cv2.GaussianBlur(out.astype(np.float32), (0, 0), p["blur_px"])
    if p["noise_dn"] > 0:
        out = out + rng.standard_normal(out.shape, dtype=np.float32) * np.float32(p["noise_dn"])
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------------ trajectory
def _largest_rectangle(mask: np.ndarray) -> tuple[int, int, int, int]:
    """(row0, col0, row1, col1), exclusive ends, of the largest all-True axis-aligned rectangle
    (the classic histogram-stack algorithm, O(rows x cols))."""
    h, w = mask.shape
    heights = np.zeros(w, int)
    best, box = 0, (0, 0, 0, 0)
    for r in range(h):
        heights = np.where(mask[r], heights + 1, 0)
        stack: list[int] = []
        for c in range(w + 1):
            cur = heights[c] if c < w else 0
            while stack and heights[stack[-1]] >= cur:
                top = stack.pop()
                left = stack[-1] + 1 if stack else 0
                area = int(heights[top]) * (c - left)
                if area > best:
                    best, box = area, (r + 1 - int(heights[top]), left, r + 1, c)
            stack.append(c)
    return box


def _valid_pixel_box(src) -> tuple[float, float, float, float]:
    """(col0, row0, col1, row1) of the largest rectangle of valid pixels, from a decimated dataset
    mask eroded by one cell (a decimated read samples, so a cell's neighbours may hide nodata)."""
    scale = max(1.0, max(src.width, src.height) / 256.0)
    shape = (max(1, int(src.height / scale)), max(1, int(src.width / scale)))
    mask = src.dataset_mask(out_shape=shape) > 0
    if scale > 1:  # the raster's own edges stay (the border counts as valid)
        mask = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8),
                         borderType=cv2.BORDER_CONSTANT, borderValue=1).astype(bool)
    if not mask.any():
        raise InputError(f"{src.name}: no fully valid area (nodata/masked everywhere at "
                         f"{scale:.0f}x decimation); give imagery with valid pixels")
    r0, c0, r1, c1 = _largest_rectangle(mask)
    sy, sx = src.height / shape[0], src.width / shape[1]
    return (c0 * sx, r0 * sy, c1 * sx, r1 * sy)


def _planning_area(src, work_crs, margin: float) -> tuple[float, float, float, float]:
    """Axis-aligned working-CRS rectangle inside the valid imagery, shrunk by `margin` (CRS
    units)."""
    from mapdb.geo import transform_xy

    c0, r0, c1, r1 = _valid_pixel_box(src)
    t = np.linspace(0, 1, 65)
    pc = np.concatenate([c0 + (c1 - c0) * t, np.full_like(t, c1), c1 - (c1 - c0) * t,
                         np.full_like(t, c0)])
    pr = np.concatenate([np.full_like(t, r0), r0 + (r1 - r0) * t, np.full_like(t, r1),
                         r1 - (r1 - r0) * t])
    sx, sy = src.transform @ (pc, pr)
    wx, wy = (sx, sy) if work_crs == src.crs else transform_xy(sx, sy, src.crs, work_crs)
    cx, cy = (wx.min() + wx.max()) / 2, (wy.min() + wy.max()) / 2
    hx, hy = (wx.max() - wx.min()) / 2, (wy.max() - wy.min()) / 2
    inv = ~src.transform

    def inside(s: float) -> bool:  # the rectangle's boundary maps inside the valid pixel box
        bx = np.concatenate([cx - s * hx + 2 * s * hx * t, np.full_like(t, cx + s * hx),
                             cx + s * hx - 2 * s * hx * t, np.full_like(t, cx - s * hx)])
        by = np.concatenate([np.full_like(t, cy - s * hy), cy - s * hy + 2 * s * hy * t,
                             np.full_like(t, cy + s * hy), cy + s * hy - 2 * s * hy * t])
        qx, qy = (bx, by) if work_crs == src.crs else transform_xy(bx, by, work_crs, src.crs)
        qc, qr = inv @ (qx, qy)
        eps = 1e-6 * max(c1 - c0, r1 - r0)
        return bool(np.all(np.isfinite(qc)) and qc.min() >= c0 - eps and qc.max() <= c1 + eps
                    and qr.min() >= r0 - eps and qr.max() <= r1 + eps)

    lo, hi = 0.0, 1.0
    if not inside(hi):
        for _ in range(40):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if inside(mid) else (lo, mid)
    else:
        lo = 1.0
    area = (cx - lo * hx + margin, cy - lo * hy + margin, cx + lo * hx - margin,
            cy + lo * hy - margin)
    if area[0] > area[2] or area[1] > area[3]:
        w_m, h_m = 2 * lo * hx, 2 * lo * hy
        raise InputError(f"{src.name}: the imagery ({w_m:.0f} x {h_m:.0f} CRS units) is too small "
                         f"for the camera footprint (margin {margin:.0f} each side); lower the "
                         "altitude or the field of view, or pass a smaller margin_m")
    return area


def _clip_line(area, c, d) -> tuple[float, float]:
    """Parameter range [t0, t1] of the line c + t d inside the rectangle."""
    t0, t1 = -np.inf, np.inf
    for i, (lo, hi) in enumerate([(area[0], area[2]), (area[1], area[3])]):
        if abs(d[i]) < 1e-12:
            continue
        a, b = (lo - c[i]) / d[i], (hi - c[i]) / d[i]
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
    return float(t0), float(t1)


def _path_straight(area, rng) -> np.ndarray:
    a = math.radians(rng.uniform(0.0, 180.0))
    d = np.array([math.sin(a), math.cos(a)])
    c = np.array([(area[0] + area[2]) / 2, (area[1] + area[3]) / 2])
    t0, t1 = _clip_line(area, c, d)
    path = np.array([c + t0 * d, c + t1 * d])
    return path[::-1] if rng.random() < 0.5 else path


def _path_lawnmower(area, rng, leg_spacing: float) -> np.ndarray:
    w, h = area[2] - area[0], area[3] - area[1]
    along, across = (0, 1) if w >= h else (1, 0)
    a_lo, a_hi = area[along], area[along + 2]
    x_lo, x_hi = area[across], area[across + 2]
    n_legs = max(1, int((x_hi - x_lo) / max(leg_spacing, 1e-9)) + 1)
    pos = np.linspace(x_lo, x_hi, n_legs) if n_legs > 1 else np.array([(x_lo + x_hi) / 2])
    if rng.random() < 0.5:
        pos = pos[::-1]
    forward = rng.random() < 0.5
    pts = []
    for i, p in enumerate(pos):
        ends = (a_lo, a_hi) if (i % 2 == 0) == forward else (a_hi, a_lo)
        for e in ends:
            pt = [0.0, 0.0]
            pt[along], pt[across] = e, p
            pts.append(pt)
    return np.array(pts)


def _path_random(area, rng, step: float, length: float) -> np.ndarray:
    """Random walk with smooth turns, reflected at the rectangle's sides."""
    p = np.array([rng.uniform(area[0], area[2]), rng.uniform(area[1], area[3])])
    h = rng.uniform(0.0, 360.0)
    pts = [p.copy()]
    n = max(1, int(math.ceil(length / max(step, 1e-9))))
    for _ in range(n):
        h += rng.normal(0.0, RANDOM_TURN_DEG)
        q = p + step * np.array([math.sin(math.radians(h)), math.cos(math.radians(h))])
        if not area[0] <= q[0] <= area[2]:
            h = -h
        if not area[1] <= q[1] <= area[3]:
            h = 180.0 - h
        q = p + step * np.array([math.sin(math.radians(h)), math.cos(math.radians(h))])
        p = np.clip(q, [area[0], area[1]], [area[2], area[3]])
        pts.append(p.copy())
    return np.array(pts)


def _path_length(path: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0


def _sample_path(path: np.ndarray, spacing: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n points `spacing` apart along the polyline (flown back and forth when it is too short),
    and the grid azimuth (degrees clockwise from +y) of travel at each."""
    need = spacing * max(n - 1, 0)
    if _path_length(path) <= 0:
        return np.repeat(path[:1], n, axis=0), np.zeros(n)
    while _path_length(path) < need - 1e-9:
        path = np.concatenate([path, path[::-1][1:]])
    seg = np.diff(path, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    keep = seg_len > 0
    starts, seg, seg_len = path[:-1][keep], seg[keep], seg_len[keep]
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    s = np.minimum(np.arange(n) * spacing, cum[-1])
    # a sample on a vertex belongs to the outgoing segment (the camera faces the new leg)
    i = np.clip(np.searchsorted(cum, s + 1e-9 * spacing, side="right") - 1, 0, len(seg) - 1)
    frac = (s - cum[i]) / seg_len[i]
    pts = starts[i] + frac[:, None] * seg[i]
    az = np.degrees(np.arctan2(seg[i, 0], seg[i, 1]))
    return pts, az


def _footprint_radius(camera: Camera, alt_max: float, tilt_deg: float,
                      pitch_deg: float = 0.0) -> float:
    """Largest ground distance (m) from the drone to a footprint corner, over all tilts (about
    a constant pitch `pitch_deg`)."""
    corners = camera.corner_rays()
    r = 0.0
    for roll in (-tilt_deg, 0.0, tilt_deg):
        for pitch in (pitch_deg - tilt_deg, pitch_deg, pitch_deg + tilt_deg):
            e, n = ground_offsets(corners, Pose(0.0, 0.0, alt_max, 0.0, roll, pitch))
            r = max(r, float(np.hypot(e, n).max()))
    return r


def _smooth_noise(rng, n: int, sigma: float, rho: float) -> np.ndarray:
    """AR(1) series with stationary standard deviation sigma."""
    out = np.zeros(n)
    if n == 0 or sigma <= 0:
        return out
    out[0] = rng.normal(0.0, sigma)
    for i in range(1, n):
        out[i] = rho * out[i - 1] + math.sqrt(1 - rho * rho) * rng.normal(0.0, sigma)
    return out


# ------------------------------------------------------------------------------------ main
def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise InputError(msg)


def _open(geotiff: Path):
    import rasterio

    if not Path(geotiff).is_file():
        raise InputError(f"{geotiff}: no such file; give the flight-time GeoTIFF")
    try:
        src = rasterio.open(geotiff)
    except Exception as exc:  # rasterio raises RasterioIOError for non-rasters
        raise RasterReadError(f"{geotiff}: cannot open as a raster ({exc}); give a GeoTIFF") \
            from None
    if src.crs is None or src.transform.is_identity:
        src.close()
        raise GeorefError(f"{geotiff}: no CRS/georeference; georeference it (e.g. gdal_translate "
                          "-a_srs -a_ullr) before simulating")
    return src


def _terrain(dem: Path, scale: float, work, box, src):
    """The DEM over the planning box (plus the footprint margin) in the working CRS, at about
    the imagery's resolution (at least 1 m)."""
    from mapdb.terrain import Terrain, open_dem

    res = max(1.0, float(min(abs(src.res[0]), abs(src.res[1]))))
    pad = max(box[2] - box[0], box[3] - box[1])  # frames near the edge look beyond the box
    d = open_dem(dem, scale)
    t = Terrain.from_dem(d, work, (box[0] - pad, box[1] - pad, box[2] + pad, box[3] + pad), res)
    if not np.isfinite(t.heights).any():
        raise InputError(f"--dem {dem}: no height over {src.name}; give a DEM covering it")
    return t


LOG_ATTITUDE_FLOOR_DEG = 0.1  # the best a log claims (a good INS): a noiseless one says this


def _truth_extras(pose: "Pose", noise: float, terrain) -> dict:
    out = {}
    if noise > 0:
        out.update(true_roll_deg=round(pose.roll_deg, 4), true_pitch_deg=round(pose.pitch_deg, 4))
    if terrain is not None:
        out["alt_amsl_m"] = round(float(terrain.height(pose.x, pose.y)) + pose.alt_m, 3)
    return out


def _old_flight(out_dir: Path) -> list[Path]:
    if not out_dir.is_dir():
        return []
    return sorted(out_dir.glob("frame_*.jpg")) + ([out_dir / CSV_NAME]
                                                  if (out_dir / CSV_NAME).exists() else [])


def _check_out(out_dir: Path, inputs: list, overwrite: bool) -> None:
    """-o checked before any work: a writable folder (made if missing), no input inside it under
    a name the flight writes, no earlier flight there unless --overwrite."""
    from mapdb.outputs import check_outputs

    check_outputs({"-o": out_dir}, inputs, folders={"-o": [CSV_NAME]})
    old = _old_flight(out_dir)
    if old and not overwrite:
        raise InputError(f"{out_dir}: holds a simulated flight ({len(old)} files); pass "
                         "--overwrite to replace it or choose another folder")


def _prepare_out(out_dir: Path) -> Optional[Path]:
    """Make `out_dir` (returns the top folder made, None if it existed) and remove the flight
    it holds (checked by `_check_out`)."""
    made = None
    if not out_dir.exists():
        made = out_dir
        while not made.parent.exists():
            made = made.parent
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        for p in _old_flight(out_dir):
            p.unlink()
    except OSError as exc:
        raise InputError(f"-o {out_dir}: {exc.strerror or exc}; choose another folder") from None
    return made


def _remove_partial(out_dir: Path, written: list, made: Optional[Path]) -> None:
    """A failed or interrupted render leaves nothing: its frames, its CSV, the folders it made."""
    for p in written + [out_dir / CSV_NAME]:
        with contextlib.suppress(OSError):
            p.unlink()
    if made is not None:
        with contextlib.suppress(OSError):
            d = out_dir
            while True:
                d.rmdir()  # only empty folders
                if d == made:
                    break
                d = d.parent


def _half_vfov(hfov_deg: float, size) -> float:
    """Half the vertical field of view (degrees) of a pinhole of `hfov_deg` across `size`."""
    f = size[0] / (2 * math.tan(math.radians(hfov_deg) / 2))
    return math.degrees(math.atan(size[1] / (2 * f)))


def _check_args(*, pattern, alt_m, alts, hfov_deg, size, speed_mps, interval_s, tilt_deg,
                pitch_deg, heading_noise_deg, distortion_k1, jpeg_quality, q, n_frames,
                length_m, margin_m, attitude_noise_deg, warp_m, warp_wavelength_m) -> None:
    """`simulate`'s arguments, refused with one line naming the bad one and its valid range."""
    _check(pattern in ("straight", "lawnmower", "random"),
           f"pattern={pattern!r}: use straight, lawnmower or random")
    _check(len(alts) == 2 and 0 < alts[0] <= alts[1],
           f"alt_m={alt_m!r}: give a positive height or (min, max) with min <= max")
    _check(5.0 <= hfov_deg <= 150.0, f"hfov_deg={hfov_deg}: use a field of view in 5..150 degrees")
    _check(len(size) == 2 and 8 <= size[0] <= 20000 and 8 <= size[1] <= 20000,
           f"size={size!r}: give (width, height) in pixels, 8..20000")
    _check(speed_mps > 0 and interval_s > 0, "speed_mps and interval_s must be positive")
    _check(0 <= tilt_deg <= 30, f"tilt_deg={tilt_deg}: use 0..30 degrees")
    _check(abs(pitch_deg) + tilt_deg <= 45, f"pitch_deg={pitch_deg}: the camera may look at most "
           "45 degrees off nadir (|pitch_deg| + tilt_deg)")
    _check(abs(pitch_deg) + tilt_deg + _half_vfov(hfov_deg, size) < 80,
           f"pitch_deg={pitch_deg}: the frame's top edge would look at the horizon; lower the "
           "pitch or the field of view")
    _check(heading_noise_deg >= 0, "heading_noise_deg must be >= 0")
    _check(-1.0 < distortion_k1 < 1.0, f"distortion_k1={distortion_k1}: use a value in (-1, 1)")
    _check(len(q) == 2 and 1 <= q[0] <= q[1] <= 100, f"jpeg_quality={jpeg_quality!r}: use 1..100")
    _check(n_frames is None or n_frames >= 1, f"n_frames={n_frames}: need at least one frame")
    _check(length_m is None or length_m >= 0, f"length_m={length_m}: must be >= 0")
    _check(margin_m is None or margin_m >= 0, f"margin_m={margin_m}: must be >= 0")
    _check(0 <= attitude_noise_deg <= 10, f"attitude_noise_deg={attitude_noise_deg}: use 0..10")
    _check(0 <= warp_m <= 100 and warp_wavelength_m > 0, "warp_m must be in 0..100 m and "
           "warp_wavelength_m positive")


def _frame_count(length_m, n_frames, natural_m: float, spacing_m: float, speed_mps: float,
                 interval_s: float) -> tuple[int, float, float]:
    """(frames, spacing m, interval s) as `simulate`'s docstring says for length_m / n_frames."""
    if length_m is None and n_frames is None:
        n = int(natural_m // spacing_m) + 1
        if n > MAX_DEFAULT_FRAMES:
            logger.info("path of %.0f m capped at %d frames; pass length_m or n_frames for "
                        "more", natural_m, MAX_DEFAULT_FRAMES)
            n = MAX_DEFAULT_FRAMES
    elif length_m is None:
        n = int(n_frames)
    elif n_frames is None:
        n = int(length_m // spacing_m) + 1
    else:
        n = int(n_frames)
        spacing_m = length_m / (n - 1) if n > 1 else spacing_m
        interval_s = spacing_m / speed_mps
    return n, spacing_m, interval_s


def _altitude_profile(rng, alts: tuple, n: int, spacing_m: float) -> np.ndarray:
    """Heights above ground of `n` frames: constant, or one smooth sine between (min, max)."""
    s_along = np.arange(n) * spacing_m
    if alts[1] > alts[0]:
        period = max(s_along[-1], spacing_m) / rng.uniform(0.75, 2.0)
        phase = rng.uniform(0, 2 * math.pi)
        alt = (alts[0] + alts[1]) / 2 + (alts[1] - alts[0]) / 2 * np.sin(
            2 * math.pi * s_along / period + phase)
    else:
        alt = np.full(n, alts[0])
    return alt


def _plan_path(pattern: str, area: tuple, rng, k: float, alt_low: float, hfov_deg: float,
               speed_mps: float, interval_s: float, length_m, n_frames):
    """(frame points, track azimuths, frames, spacing m, interval s) of the flight's pattern
    over `area` (working CRS; `k` CRS units per metre)."""
    spacing_m = speed_mps * interval_s
    leg_m = (1 - SIDE_OVERLAP) * 2 * alt_low * math.tan(math.radians(hfov_deg) / 2)
    perimeter_m = 2 * ((area[2] - area[0]) + (area[3] - area[1])) / k
    if pattern == "straight":
        path = _path_straight(area, rng)
    elif pattern == "lawnmower":
        path = _path_lawnmower(area, rng, leg_m * k)
    else:
        path = None
    natural_m = _path_length(path) / k if path is not None else perimeter_m
    n, spacing_m, interval_s = _frame_count(length_m, n_frames, natural_m, spacing_m,
                                            speed_mps, interval_s)
    if path is None:
        path = _path_random(area, rng, spacing_m * k, spacing_m * max(n - 1, 1) * k)
    pts, track_az = _sample_path(path, spacing_m * k, n)
    return pts, track_az, n, spacing_m, interval_s


def simulate(geotiff: Path, out_dir: Path, *, pattern: str = "lawnmower",
             length_m: Optional[float] = None, n_frames: Optional[int] = None,
             alt_m: Altitude = 120.0, hfov_deg: float = 60.0, size: tuple[int, int] = (640, 480),
             seed: int = 0, overwrite: bool = False, speed_mps: float = 10.0,
             interval_s: float = 1.0, heading_noise_deg: float = 5.0, tilt_deg: float = 3.0,
             pitch_deg: float = 0.0,
             distortion_k1: float = 0.0, appearance: Optional[dict] = None,
             jpeg_quality: Union[int, Tuple[int, int]] = JPEG_QUALITY,
             margin_m: Optional[float] = None, attitude_noise_deg: float = 0.0,
             dem: Optional[Path] = None, dem_scale: float = 1.0, warp_m: float = 0.0,
             warp_wavelength_m: float = 200.0) -> Path:
    """Render a flight over `geotiff` into `out_dir` (JPEG frames + flight.csv); returns the CSV.

    pattern: 'straight' (one leg across the area through its centre, seed-random direction),
      'lawnmower' (legs along the long side, spaced for 30 % side overlap), or 'random' (random
      walk with smooth turns). A path shorter than the requested length is flown back and forth.
    length_m / n_frames: frames are speed_mps * interval_s apart along the path. Neither given:
      the pattern's natural length (whole area), at most MAX_DEFAULT_FRAMES frames. Only n_frames:
      length = (n-1) * spacing. Both: n frames evenly over length_m (the interval follows).
    alt_m: constant height above ground, or (min, max) for a smoothly varying one.
    heading_noise_deg: std of a smooth (AR(1)) deviation of the camera heading from the track.
    tilt_deg: roll and pitch drawn per frame uniformly in [-tilt, tilt], rendered as true
      perspective. pitch_deg: a constant pitch added to every frame's (mapdb convention: > 0
      looks ahead of the image top; 30 = a DJI gimbal at -60), an oblique camera.
      distortion_k1: radial distortion (see Camera).
    appearance: None = DEFAULT_APPEARANCE, i.e. per frame, uniformly: gain 0.7-1.3 (exposure),
      white_balance 0.9-1.1 (per channel), haze 0-0.3 (blend to grey-blue), blur 0-1.2 px
      (Gaussian sigma), noise 0-6 DN (Gaussian sigma). A dict = exactly the effects it names, each
      a (min, max) range or one value ({} = none).
    jpeg_quality: one value or an inclusive (min, max) range drawn per frame (default 70-95).
    attitude_noise_deg: the logged roll_deg / pitch_deg are the rendered ones plus Gaussian noise
      of this sigma (true_roll_deg / true_pitch_deg keep the truth): a gimbal or autopilot log.
    warp_m / warp_wavelength_m: the flight-time imagery is displaced by a smooth random field of
      this RMS (metres) and wavelength (`Warp`): the misregistration between two dates' maps.
      The truth stays the camera's true position on the map.
    dem: render over this terrain (any CRS; heights in metres x dem_scale): alt_m is then the
      height above the terrain vertically below the camera, every pixel's ray meets the relief,
      and alt_amsl_m (the camera's height in the DEM's datum) is written too.
    margin_m: distance kept between the path and the imagery's edge (default: the footprint
      radius at the highest altitude and largest tilt, so frames stay inside the imagery).
    Deterministic: the same arguments give the same bytes.
    """
    from mapdb.flight import write_flight_csv
    from mapdb.geo import crs_name

    out_dir, geotiff = Path(out_dir), Path(geotiff)
    alts = (float(alt_m), float(alt_m)) if np.isscalar(alt_m) else tuple(float(a) for a in alt_m)
    q = (int(jpeg_quality),) * 2 if np.isscalar(jpeg_quality) else tuple(map(int, jpeg_quality))
    _check_args(pattern=pattern, alt_m=alt_m, alts=alts, hfov_deg=hfov_deg, size=size,
                speed_mps=speed_mps, interval_s=interval_s, tilt_deg=tilt_deg,
                pitch_deg=pitch_deg,
                heading_noise_deg=heading_noise_deg, distortion_k1=distortion_k1,
                jpeg_quality=jpeg_quality, q=q, n_frames=n_frames, length_m=length_m,
                margin_m=margin_m, attitude_noise_deg=attitude_noise_deg, warp_m=warp_m,
                warp_wavelength_m=warp_wavelength_m)
    _check_out(out_dir, [geotiff] + ([Path(dem)] if dem else []), overwrite)
    warp = Warp(warp_m, warp_wavelength_m, seed) if warp_m > 0 else None
    ranges = _appearance_ranges(appearance)
    camera = Camera(int(size[0]), int(size[1]), float(hfov_deg), float(distortion_k1))

    rng = np.random.default_rng([seed, 0])
    with _open(geotiff) as src:
        work = working_crs(src)
        stretch = _stretch(src)
        radius = _footprint_radius(camera, alts[1], tilt_deg, pitch_deg)
        margin = radius * 1.02 + 1.0 if margin_m is None else float(margin_m)
        # metres -> working-CRS units near the map centre, for planning only (poses use exact J)
        bx0, by0, bx1, by1 = _planning_area(src, work, 0.0)
        j0 = enu_jacobian(work, (bx0 + bx1) / 2, (by0 + by1) / 2)
        k = float(math.sqrt(abs(np.linalg.det(j0))))
        area = _planning_area(src, work, margin * float(np.linalg.norm(j0, 2)))
        terrain = _terrain(dem, dem_scale, work, (bx0, by0, bx1, by1), src) if dem else None

        pts, track_az, n, spacing_m, interval_s = _plan_path(
            pattern, area, rng, k, alts[0], hfov_deg, speed_mps, interval_s, length_m, n_frames)

        alt = _altitude_profile(rng, alts, n, spacing_m)
        heading_noise = _smooth_noise(rng, n, heading_noise_deg, HEADING_RHO)
        tilts = rng.uniform(-tilt_deg, tilt_deg, (n, 2)) if tilt_deg > 0 else np.zeros((n, 2))
        tilts[:, 1] += pitch_deg
        logged = tilts + (rng.normal(0.0, attitude_noise_deg, (n, 2)) if attitude_noise_deg > 0
                          else 0.0)

        made = _prepare_out(out_dir)
        written: list[Path] = []
        try:
            rows, skipped = _render(src, work, camera, stretch, terrain, warp, pts, track_az,
                                    alt, heading_noise, tilts, logged, ranges, q, seed,
                                    interval_s, attitude_noise_deg, out_dir, written)
            n_skip = sum(skipped.values())
            logger.info("%s: %d frames rendered over %s (working CRS %s), %d skipped (%d "
                        "outside the imagery, %d over %.0f%% nodata)", out_dir, len(rows),
                        geotiff.name, crs_name(work), n_skip, skipped["outside"],
                        skipped["nodata"], 100 * MAX_INVALID)
            if not rows:
                raise InputError(f"{geotiff}: none of the {n} planned frames lies within valid "
                                 "imagery; lower the altitude or the field of view, or use a "
                                 "larger map")
            csv_path = out_dir / CSV_NAME
            write_flight_csv(rows, csv_path)
        except OSError as exc:
            _remove_partial(out_dir, written, made)
            raise InputError(f"-o {out_dir}: cannot write the flight "
                             f"({exc.strerror or str(exc).splitlines()[0]}); free space or choose "
                             "another folder") from None
        except BaseException:
            _remove_partial(out_dir, written, made)
            raise
    return csv_path


def _render(src, work, camera, stretch, terrain, warp, pts, track_az, alt, heading_noise, tilts,
            logged, ranges, q, seed, interval_s, attitude_noise_deg, out_dir: Path,
            written: list) -> tuple[list, dict]:
    """Render and write every frame; `written` collects the files as they are written."""
    from mapdb.geo import to_lonlat

    n = len(pts)
    rows, skipped = [], {"outside": 0, "nodata": 0}
    for i in range(n):
        x, y = float(pts[i, 0]), float(pts[i, 1])
        jac = enu_jacobian(work, x, y)
        e, nn = np.linalg.solve(jac, [math.sin(math.radians(track_az[i])),
                                      math.cos(math.radians(track_az[i]))])
        yaw = float((math.degrees(math.atan2(e, nn)) + heading_noise[i]) % 360.0)
        pose = Pose(x, y, float(alt[i]), yaw, float(tilts[i, 0]), float(tilts[i, 1]))
        img, reason = render_frame(src, work, pose, camera, stretch, terrain, warp)
        if img is None:
            skipped["nodata" if reason.startswith("nodata") else "outside"] += 1
            logger.debug("pose %d not rendered: %s", i, reason)
            continue
        frng = np.random.default_rng([seed, 1, i])
        look = draw_appearance(frng, ranges)
        quality = int(frng.integers(q[0], q[1] + 1))
        rgb = apply_appearance(img, look, frng)
        name = FRAME_FMT.format(i)
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise InputError(f"{out_dir / name}: JPEG encoding failed")
        written.append(out_dir / name)
        (out_dir / name).write_bytes(buf.tobytes())
        lon, lat = (float(v) for v in to_lonlat(x, y, work))
        cx, cy = ground_point(work, pose, terrain=terrain)
        clon, clat = (float(v) for v in to_lonlat(cx, cy, work))
        t = EPOCH + timedelta(seconds=i * interval_s)
        rows.append(dict(
            image=name, timestamp=t.isoformat(timespec="milliseconds").replace("+00:00", "Z"),
            alt_agl_m=round(pose.alt_m, 3), yaw_deg=round(yaw, 4),
            hfov_deg=round(camera.hfov_deg, 6), focal_px=round(camera.focal_px, 4),
            lat=round(lat, 9), lon=round(lon, 9), center_lat=round(clat, 9),
            center_lon=round(clon, 9), roll_deg=round(float(logged[i, 0]), 4),
            pitch_deg=round(float(logged[i, 1]), 4),
            attitude_sigma_deg=max(attitude_noise_deg, LOG_ATTITUDE_FLOOR_DEG),
            gsd_m=round(camera.gsd(pose.alt_m), 6),
            **_truth_extras(pose, attitude_noise_deg, terrain),
            k1=camera.k1, **{k: round(float(v), 4) for k, v in look.items()},
            jpeg_quality=quality,
        ))
    return rows, skipped
