"""Misregistration probe: how far two dates' orthophotos of one place disagree, measured on the GeoTIFFs.

Independent of mapdb's query. Both dates are resampled (rasterio `WarpedVRT`, Lanczos) onto one metric
grid over their common footprint: the first image's own grid when it is projected, else the
working CRS `mapdb build` would choose (`geo.working_crs_for`: UTM here) at the resolution rasterio
proposes for it. A structure channel that survives colour change across dates (gradient magnitude of the
Gaussian-smoothed grey image) is cut into a grid of windows (`--window` px, stride half a window);
each window is normalised (zero mean, unit variance), tapered by a Hanning window and its sub-pixel
shift found by phase correlation: the correlation surface smoothed by a 1 px Gaussian (in frequency),
its integer peak refined on the upsampled DFT (Guizar-Sicairos et al. 2008) to 1/400 px, and the
other date's window re-cut at the integer part of the estimate until the residual is under half a
pixel. No image is resampled while measuring (plain slicing), so the estimate carries no
interpolation bias. `cv2.phaseCorrelate` (5 x 5 centroid) was the first choice; on the same-date
control below it is off by ~0.1 px (peak locking), so it is only reported beside it.

A window is kept when (a) its peak response is at least `MIN_RESPONSE`, (b) the shift is well inside
the window (|shift| <= window / 8), (c) forward (A -> B) and backward (B -> A, windows on B's grid)
shifts agree to `FB_TOL_PX`. Two controls run on every pair. The *same-date control* (A against A
shifted by a known sub-pixel amount through a Fourier phase ramp, then given the benchmark
simulator's photometric change (`simulate.apply_appearance`, one draw from its DEFAULT_APPEARANCE
ranges) and a JPEG round trip at the simulator's quality) must recover the shift to a few
hundredths of a pixel: it bounds the probe's own error, and shows that a true match through that
photometric change scores >= 0.7. The *null* (A against B rotated 180 degrees: same statistics,
unrelated content) gives the responses of chance peaks. Cross-date windows score between the two
(median 0.09-0.25), so the null, not the control, sets MIN_RESPONSE: it is above the null's p99 on
every pair, and with the other two tests no null window is kept on any pair.

Reported per pair (metres; shift = where a ground feature is in B minus where it is in A, east and
north): windows kept / total; median, p90, max |shift|; the mean shift vector (a global offset);
the spread after removing it and after removing a best-fit affine (local distortion); and the
difference of shifts between kept windows one frame footprint apart (`footprint_m`), which is what a
pose solver sees as tilt or scale; and the field's mean over a 4:3 frame footprint, which is what a
perfect matcher's fix would be off by. With `--bench-out` (tools/benchmark.py's work folder, e.g.
../main/out/benchmark) each benchmark frame's image-centre error is set against that prediction for
its own footprint. The field is also re-measured at other window sizes (`--sensitivity-windows`).

Usage:
    nice -n 10 env MAPDB_THREADS=1 python tools/probe_misregistration.py \
        [--data ../shared/data] [--out benchmarks/misregistration.md]
        [--png benchmarks/misregistration_levir1.png] [--window 128] [--only NAME]
        [--bench-out ../main/out/benchmark] [--sensitivity-windows 64,96,192]
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
import rasterio
import rasterio.transform
from affine import Affine
from rasterio.enums import Resampling
from rasterio.vrt import WarpedVRT
from rasterio.warp import calculate_default_transform, transform_bounds
from threadpoolctl import threadpool_limits

from mapdb import geo
from mapdb.errors import GeorefError

logger = logging.getLogger("mapdb.tools.probe_misregistration")

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data"
WINDOW = 128  # px at the working resolution: 64-70 m on LEVIR, 640 m on the 5 m NAIP copy
SMOOTH_SIGMA = 1.0  # px, Gaussian before the gradient: keeps JPEG blocks and noise out of it
MIN_RESPONSE = 0.15  # phase-correlation peak: above the null's p99 on every pair (see the docstring)
MAX_SHIFT_FRAC = 1.0 / 8.0  # of the window: a shift well inside it
FB_TOL_PX = 0.25  # |forward + backward| in px
REFINE_ITERS = 4  # integer re-centrings of the other date's window
SURFACE_SIGMA = 1.0  # px, Gaussian smoothing of the phase-correlation surface
CONTROL_SHIFT = (0.37, -0.81)  # px (x east, y south) applied to A for the same-date control
CONTROL_SEED = 7
JPEG_QUALITY = (70, 95)  # as the simulator's frames

# (name, image A (the pack's date), image B, frame footprint in m) under --data.
PAIRS: List[Tuple[str, str, str, float]] = (
    [(f"LEVIR test_{i}", f"levir-austin/test_{i}_A_EPSG4326.tif",
      f"levir-austin/test_{i}_B_EPSG4326.tif", 200.0) for i in range(1, 5)]
    + [(f"NAIP 2009 / {y[:4]}", "naip-northdakota/m_4709963_se_14_1_20090818.tif",
        f"naip-northdakota/m_4709963_se_14_1_{y}.tif", 1200.0)
       for y in ("20100629", "20120731", "20140720")])


@dataclass(frozen=True)
class PairImages:
    """Both dates on one metric grid: RGB float32 (H, W, 3), the pixels valid in both, the grid."""

    a: np.ndarray
    b: np.ndarray
    valid: np.ndarray
    res_m: float
    crs: object
    transform: Affine


@dataclass(frozen=True)
class Field:
    """Per-window results. centres (N, 2) px (x, y); fwd / bwd (N, 2) px shifts (x east, y south):
    fwd is B relative to A at A's window, bwd is A relative to B at B's window; response (N,)."""

    centres: np.ndarray
    fwd: np.ndarray
    bwd: np.ndarray
    response: np.ndarray
    window: int

    def kept(self, min_response: float = MIN_RESPONSE, fb_tol: float = FB_TOL_PX) -> np.ndarray:
        inside = np.linalg.norm(self.fwd, axis=1) <= MAX_SHIFT_FRAC * self.window
        fb = np.linalg.norm(self.fwd + self.bwd, axis=1) <= fb_tol
        return (self.response >= min_response) & inside & fb & np.isfinite(self.fwd).all(1)


# ------------------------------------------------------------------------------------------ I/O
def _grid(src_a, src_b, res: Optional[float]) -> Tuple[object, Affine, int, int]:
    """Working CRS and the common-footprint grid (transform, width, height)."""
    if src_a.crs is None or src_b.crs is None:
        raise GeorefError(f"{src_a.name if src_a.crs is None else src_b.name} has no CRS: "
                          "give a georeferenced GeoTIFF")
    if src_a.crs.is_projected:
        crs = src_a.crs
    else:
        crs = geo.working_crs_for([geo.outline(src_a.crs, src_a.transform, src_a.width,
                                               src_a.height, "EPSG:4326")])
    ba = transform_bounds(src_a.crs, crs, *src_a.bounds)
    bb = transform_bounds(src_b.crs, crs, *src_b.bounds)
    left, bottom = max(ba[0], bb[0]), max(ba[1], bb[1])
    right, top = min(ba[2], bb[2]), min(ba[3], bb[3])
    if right <= left or top <= bottom:
        raise GeorefError(f"{src_a.name} and {src_b.name} do not overlap")
    if crs == src_a.crs and res is None and src_a.transform.b == 0 and src_a.transform.d == 0:
        # A's own pixel lattice, cropped: A is then read without resampling.
        t = src_a.transform
        c0 = math.ceil((left - t.c) / t.a - 1e-6)
        c1 = math.floor((right - t.c) / t.a + 1e-6)
        r0 = math.ceil((top - t.f) / t.e - 1e-6)
        r1 = math.floor((bottom - t.f) / t.e + 1e-6)
        return crs, t @ Affine.translation(c0, r0), c1 - c0, r1 - r0
    if res is None:
        t, _, _ = calculate_default_transform(src_a.crs, crs, src_a.width, src_a.height,
                                              *src_a.bounds)
        res = abs(t.a)
    left, top = math.ceil(left / res) * res, math.floor(top / res) * res
    w, h = int((right - left) // res), int((top - bottom) // res)
    return crs, Affine(res, 0.0, left, 0.0, -res, top), w, h


def _read(src, crs, transform: Affine, w: int, h: int) -> Tuple[np.ndarray, np.ndarray]:
    with WarpedVRT(src, crs=crs, transform=transform, width=w, height=h,
                   resampling=Resampling.lanczos) as vrt:
        rgb = vrt.read([1, 2, 3]).transpose(1, 2, 0).astype(np.float32)
        mask = vrt.dataset_mask() > 0
    return rgb, mask


def load_pair(path_a: Path, path_b: Path, res: Optional[float] = None) -> PairImages:
    """Both dates resampled onto one metric grid over their common footprint."""
    with rasterio.open(path_a) as sa, rasterio.open(path_b) as sb:
        crs, t, w, h = _grid(sa, sb, res)
        a, ma = _read(sa, crs, t, w, h)
        b, mb = _read(sb, crs, t, w, h)
    # Drop a few px along every mask edge: the Lanczos kernel mixes nodata in there.
    valid = cv2.erode((ma & mb).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    return PairImages(a, b, valid, abs(t.a), crs, t)


# ------------------------------------------------------------------------------------------ math
def structure(rgb: np.ndarray) -> np.ndarray:
    """Gradient magnitude of the smoothed grey image, float32 (H, W): edges survive the colour and
    brightness changes between dates, flat colour does not matter."""
    grey = rgb[..., :3].astype(np.float32).mean(axis=2)
    grey = cv2.GaussianBlur(grey, (0, 0), SMOOTH_SIGMA)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    return cv2.magnitude(gx, gy)


def _normalise(w: np.ndarray) -> np.ndarray:
    w = w - w.mean()
    s = w.std()
    return w / s if s > 1e-6 else w


def _upsampled_peak(spec: np.ndarray, cy: float, cx: float, half: float,
                    step: float) -> Tuple[float, float, float]:
    """Maximum of the inverse DFT of `spec` on the grid (cy, cx) +/- half at `step` px (the
    matrix-multiply DFT of Guizar-Sicairos et al. 2008: exact band-limited interpolation of the
    correlation surface, no image is resampled)."""
    n, m = spec.shape
    k = np.arange(-half, half + step / 2, step)
    ky = np.exp(2j * np.pi * np.outer(cy + k, np.fft.fftfreq(n)))
    kx = np.exp(2j * np.pi * np.outer(np.fft.fftfreq(m), cx + k))
    surf = (ky @ spec @ kx).real / (n * m)
    i, j = np.unravel_index(int(np.argmax(surf)), surf.shape)
    return cy + k[i], cx + k[j], float(surf[i, j])


def phase_shift(a: np.ndarray, b: np.ndarray, taper: np.ndarray,
                weight: np.ndarray) -> Tuple[float, float, float]:
    """(dx, dy, response): b's content is a's moved by (dx, dy) px. Phase correlation of the
    tapered windows, its surface smoothed by `weight` (a Gaussian in frequency: the whitened high
    frequencies are mostly noise across dates), the integer peak refined to 1/400 px on the
    upsampled DFT. response: the peak height, 1 for identical windows, ~0 for unrelated ones."""
    fa = np.fft.fft2(_normalise(a) * taper)
    fb = np.fft.fft2(_normalise(b) * taper)
    cross = fb * np.conj(fa)
    spec = cross / np.maximum(np.abs(cross), 1e-12) * weight / weight.mean()
    surf = np.fft.ifft2(spec).real
    iy, ix = np.unravel_index(int(np.argmax(surf)), surf.shape)
    n, m = surf.shape
    iy, ix = (iy + n // 2) % n - n // 2, (ix + m // 2) % m - m // 2  # signed
    py, px, _ = _upsampled_peak(spec, float(iy), float(ix), 1.0, 0.05)
    py, px, peak = _upsampled_peak(spec, py, px, 0.05, 0.0025)
    return px, py, peak


def _cut(img: np.ndarray, r0: int, c0: int, n: int) -> np.ndarray:
    return img[r0:r0 + n, c0:c0 + n].astype(np.float64)


def window_shift(ref: np.ndarray, mov: np.ndarray, r0: int, c0: int, n: int, taper: np.ndarray,
                 weight: np.ndarray, estimator: str = "dft") -> Tuple[float, float, float]:
    """Shift (dx, dy) px of `mov`'s content relative to `ref`'s in the n x n window at (r0, c0),
    and the first estimate's response. Refined by re-cutting `mov` at the integer part of the
    estimate (plain slicing, no interpolation) so the final residual is under half a pixel, where
    the taper's edge effects vanish. estimator "cv2": `cv2.phaseCorrelate` instead (its 5 x 5
    centroid, kept for the control's comparison)."""
    a = _cut(ref, r0, c0, n)

    def est(oy: int, ox: int) -> Tuple[float, float, float]:
        b = _cut(mov, r0 + oy, c0 + ox, n)
        if estimator == "cv2":
            (ex, ey), r = cv2.phaseCorrelate(_normalise(a), _normalise(b), taper)
            return ex, ey, r
        return phase_shift(a, b, taper, weight)

    dx, dy, response = est(0, 0)
    h, w = mov.shape[:2]
    for _ in range(REFINE_ITERS):
        ox, oy = int(round(dx)), int(round(dy))
        if (ox == 0 and oy == 0) or not (0 <= r0 + oy <= h - n and 0 <= c0 + ox <= w - n):
            break
        ex, ey, _ = est(oy, ox)
        ndx, ndy = ox + ex, oy + ey
        converged = int(round(ndx)) == ox and int(round(ndy)) == oy
        dx, dy = ndx, ndy
        if converged:
            break
    return dx, dy, response


def window_grid(valid: np.ndarray, n: int, stride: Optional[int] = None) -> np.ndarray:
    """(N, 2) int (row, col) upper-left corners of the n x n windows, stride n // 2, lying with a
    margin of an eighth of a window (room for the shift) wholly in `valid`."""
    stride = stride or n // 2
    m = n // 8
    h, w = valid.shape
    integral = cv2.integral(valid.astype(np.uint8))
    out = []
    for r0 in range(m, h - n - m + 1, stride):
        for c0 in range(m, w - n - m + 1, stride):
            r1, c1, ra, ca = r0 + n + m, c0 + n + m, r0 - m, c0 - m
            total = integral[r1, c1] - integral[ra, c1] - integral[r1, ca] + integral[ra, ca]
            if total == (n + 2 * m) ** 2:
                out.append((r0, c0))
    return np.array(out, np.int64).reshape(-1, 2)


def freq_weight(n: int, sigma_px: float = SURFACE_SIGMA) -> np.ndarray:
    """Gaussian low-pass in frequency = the correlation surface smoothed by sigma_px."""
    f2 = np.fft.fftfreq(n)[:, None] ** 2 + np.fft.fftfreq(n)[None, :] ** 2
    return np.exp(-2.0 * np.pi ** 2 * sigma_px ** 2 * f2)


def measure_field(a_rgb: np.ndarray, b_rgb: np.ndarray, valid: np.ndarray,
                  window: int = WINDOW, estimator: str = "dft") -> Field:
    """The local displacement field of b relative to a (both (H, W, 3) on one grid)."""
    sa, sb = structure(a_rgb), structure(b_rgb)
    corners = window_grid(valid, window)
    taper = cv2.createHanningWindow((window, window), cv2.CV_64F)
    weight = freq_weight(window)
    fwd = np.full((len(corners), 2), np.nan)
    bwd = np.full((len(corners), 2), np.nan)
    resp = np.zeros(len(corners))
    # The DFT matrices are tiny: a BLAS pool only spins (10-20x slower on a shared 2-core box).
    with threadpool_limits(1, user_api="blas"):
        for i, (r0, c0) in enumerate(corners):
            dx, dy, resp[i] = window_shift(sa, sb, r0, c0, window, taper, weight, estimator)
            fwd[i] = dx, dy
            # Backward at the same corner: B's pixels are the reference and A is re-cut, so the
            # two directions correlate different pixel sets and an unstable peak disagrees.
            bx, by, _ = window_shift(sb, sa, r0, c0, window, taper, weight, estimator)
            bwd[i] = bx, by
    centres = corners[:, ::-1].astype(np.float64) + (window - 1) / 2.0
    return Field(centres, fwd, bwd, resp, window)


def fourier_shift(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """img (H, W, C) with its content moved by (dx, dy) px, exactly (a phase ramp), on a mirrored
    padding so the wrap-around stays outside the image."""
    h, w = img.shape[:2]
    p = np.concatenate([img, img[:, ::-1]], axis=1)
    p = np.concatenate([p, p[::-1]], axis=0)  # mirrored: periodic without a seam
    fy = np.fft.fftfreq(2 * h)[:, None]
    fx = np.fft.rfftfreq(2 * w)[None, :]
    ramp = np.exp(-2j * np.pi * (fx * dx + fy * dy))
    out = np.empty_like(p, dtype=np.float32)
    for c in range(p.shape[2]):
        out[..., c] = np.fft.irfft2(np.fft.rfft2(p[..., c]) * ramp, s=p.shape[:2])
    return out[:h, :w]


def control_image(a_rgb: np.ndarray, shift: Tuple[float, float], seed: int) -> np.ndarray:
    """A moved by `shift` px, then the simulator's photometric change (one draw from its default
    ranges) and a JPEG round trip at the simulator's quality: what the probe must see through."""
    from mapdb import simulate

    rng = np.random.default_rng(seed)
    moved = fourier_shift(a_rgb, *shift)
    p = simulate.draw_appearance(rng, simulate._appearance_ranges(None))
    img = simulate.apply_appearance(np.clip(moved, 0, 255), p, rng)
    q = int(rng.integers(JPEG_QUALITY[0], JPEG_QUALITY[1] + 1))
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])
    return cv2.imdecode(buf, cv2.IMREAD_UNCHANGED).astype(np.float32)


def footprint_pairs(centres: np.ndarray, spacing_px: float, tol: float = 0.15) -> np.ndarray:
    """(M, 2) index pairs of centres whose distance is within `tol` (fraction) of `spacing_px`."""
    d = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    i, j = np.nonzero(np.triu(np.abs(d - spacing_px) <= tol * spacing_px, 1))
    return np.stack([i, j], 1)


def _q(x: np.ndarray, q: float) -> float:
    return float(np.quantile(x, q)) if len(x) else float("nan")


def summarise(field: Field, keep: np.ndarray, res_m: float, footprint_m: float) -> Dict:
    """Metres, east/north. Shifts as (east, north) = (dx, -dy) * res."""
    en = field.fwd[keep] * np.array([1.0, -1.0]) * res_m
    mag = np.linalg.norm(en, axis=1)
    out: Dict = dict(n=int(len(keep)), kept=int(keep.sum()))
    if len(en) == 0:
        return out
    mean = en.mean(axis=0)
    resid = np.linalg.norm(en - mean, axis=1)
    xy = field.centres[keep] * res_m
    out.update(median=_q(mag, 0.5), p90=_q(mag, 0.9), max=float(mag.max()),
               mean_e=float(mean[0]), mean_n=float(mean[1]),
               spread_rms=float(np.sqrt(np.mean(resid ** 2))), spread_p90=_q(resid, 0.9))
    if len(en) >= 6:  # what no affine map (offset, scale, rotation, shear) explains
        design = np.column_stack([np.ones(len(xy)), xy - xy.mean(0)])
        coef, *_ = np.linalg.lstsq(design, en, rcond=None)
        out["affine_rms"] = float(np.sqrt(np.mean(np.sum((en - design @ coef) ** 2, axis=1))))
        out["affine_lin"] = coef[1:].T  # 2 x 2 displacement gradient (m per m)
    near = footprint_pairs(field.centres[keep], field.window / 2.0, tol=0.01)
    if len(near):  # adjacent windows (half overlapping): how noisy one window's estimate is
        out["nb_median"] = _q(np.linalg.norm(en[near[:, 0]] - en[near[:, 1]], axis=1), 0.5)
    # A frame's fix moves with the map under it: the mean of the field over a 4:3 footprint
    # (the frames are 640 x 480) centred on each kept window, from at least 3 windows.
    half = np.array([footprint_m / 2.0, footprint_m * 0.375])
    inside = np.all(np.abs(xy[:, None] - xy[None]) <= half, axis=2)
    counts = inside.sum(1)
    means = (inside[..., None] * en[None]).sum(1) / counts[:, None]
    fm = np.linalg.norm(means[counts >= 3], axis=1)
    if len(fm):
        out.update(frame_n=int(len(fm)), frame_median=_q(fm, 0.5), frame_p90=_q(fm, 0.9))
    pairs = footprint_pairs(field.centres[keep], footprint_m / res_m)
    if len(pairs):
        dd = np.linalg.norm(en[pairs[:, 0]] - en[pairs[:, 1]], axis=1)
        out.update(fp_pairs=int(len(pairs)), fp_median=_q(dd, 0.5), fp_p90=_q(dd, 0.9))
    return out


def control_stats(field: Field, keep: np.ndarray, shift: Tuple[float, float]) -> Dict:
    err = field.fwd[keep] - np.array(shift)
    e = np.linalg.norm(err, axis=1)
    return dict(n=int(len(keep)), kept=int(keep.sum()), median=_q(e, 0.5), p90=_q(e, 0.9),
                max=float(e.max()) if len(e) else float("nan"),
                bias_x=float(err[:, 0].mean()) if len(e) else float("nan"),
                bias_y=float(err[:, 1].mean()) if len(e) else float("nan"))


def probe_pair(path_a: Path, path_b: Path, window: int = WINDOW, footprint_m: float = 200.0,
               res: Optional[float] = None, control: bool = True,
               control_shift: Tuple[float, float] = CONTROL_SHIFT) -> Dict:
    """Everything for one pair: the cross-date field and summary, the same-date control's
    recovery of `control_shift`, and the null's (B rotated 180 degrees) responses."""
    imgs = load_pair(path_a, path_b, res)
    field = measure_field(imgs.a, imgs.b, imgs.valid, window)
    keep = field.kept()
    out = dict(res_m=imgs.res_m, crs=geo.crs_name(imgs.crs), crs_obj=imgs.crs,
               transform=imgs.transform, window=window,
               footprint_m=footprint_m, field=field, keep=keep,
               summary=summarise(field, keep, imgs.res_m, footprint_m))
    if control:
        ctrl = measure_field(imgs.a, control_image(imgs.a, control_shift, CONTROL_SEED),
                             imgs.valid, window)
        out["control"] = ctrl
        out["control_stats"] = control_stats(ctrl, ctrl.kept(), control_shift)
        null = measure_field(imgs.a, imgs.b[::-1, ::-1].copy(), imgs.valid & imgs.valid[::-1, ::-1],
                             window)
        out["null"] = null
        out["null_kept"] = int(null.kept().sum())
        cv = measure_field(imgs.a, control_image(imgs.a, control_shift, CONTROL_SEED),
                           imgs.valid, window, estimator="cv2")
        out["control_cv2_stats"] = control_stats(cv, cv.kept(min_response=0.0), control_shift)
    return out


# ------------------------------------------------------------------------------------------ per frame
# The benchmark's flights over each pair (tools/benchmark.py's fixes files, mapdb default), for the
# frame-by-frame comparison: (benchmark, fixes file stem, the B image the frames were rendered from).
BENCH_FLIGHTS: Dict[str, List[Tuple[str, str, str]]] = {
    "LEVIR test_1": [("levir-austin", "test-1", "test_1_B_EPSG4326"),
                     ("levir-austin", "tilt10--att", "test_1_B_EPSG4326")],
    "LEVIR test_2": [("levir-austin", "test-2", "test_2_B_EPSG4326"),
                     ("levir-austin", "wobble2--att", "test_2_B_EPSG4326")],
    "LEVIR test_3": [("levir-austin", "test-3", "test_3_B_EPSG4326"),
                     ("levir-austin", "long-100", "test_3_B_EPSG4326")],
    "LEVIR test_4": [("levir-austin", "test-4", "test_4_B_EPSG4326")],
    "NAIP 2009 / 2012": [("naip-northdakota", "2012", "m_4709963_se_14_1_20120731"),
                         ("naip-northdakota", "tilt5--att", "m_4709963_se_14_1_20120731")],
    "NAIP 2009 / 2014": [("naip-northdakota", "2014", "m_4709963_se_14_1_20140720"),
                         ("naip-northdakota", "long-100", "m_4709963_se_14_1_20140720")],
}
FIXES_METHOD = "mapdb-default--track"


def _slug(text: str) -> str:  # as tools/benchmark.py names its flight folders
    return "".join(c if c.isalnum() else "-" for c in text.lower()).strip("-")


def _rows(path: Path) -> List[Dict[str, str]]:
    import csv

    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _xy(rows: List[Dict[str, str]], lat: str, lon: str, crs) -> np.ndarray:
    x, y = geo.from_lonlat(np.array([float(r[lon]) for r in rows]),
                           np.array([float(r[lat]) for r in rows]), crs)
    return np.column_stack([x, y])


def frame_errors(fixes: Path, flights: Path, source_stem: str, crs):
    """(truth rows, image-centre error vectors (N, 2) m east/north, true centres (N, 2)) of the
    `ok` fixes, against the flight folder (among tools/benchmark.py's renderings of
    `source_stem`) with the same frames whose truth lies nearest the fixes."""
    fx = [r for r in _rows(fixes) if r["status"] == "ok"]
    if not fx:
        return None
    best = None
    for csv_path in sorted(flights.glob(f"{_slug(source_stem)}-*/flight.csv")):
        truth = {r["image"]: r for r in _rows(csv_path)}
        if not all(r["image"] in truth for r in fx):
            continue
        t = [truth[r["image"]] for r in fx]
        e = _xy(fx, "ground_lat", "ground_lon", crs) - _xy(t, "center_lat", "center_lon", crs)
        score = float(np.median(np.linalg.norm(e, axis=1)))
        if best is None or score < best[0]:
            best = (score, t, e, _xy(t, "center_lat", "center_lon", crs))
    return None if best is None else best[1:]


def per_frame(r: Dict, fixes: Path, flights: Path, source_stem: str) -> Optional[Dict]:
    """The fix error each frame would have if the matcher were perfect: minus the field's mean
    over the frame's footprint (the frame's content sits in the pack's map displaced by -shift),
    against the frame's actual image-centre error."""
    got = frame_errors(fixes, flights, source_stem, r["crs_obj"])
    if got is None:
        return None
    truth, err, centres = got
    f, keep = r["field"], r["keep"]
    t: Affine = r["transform"]
    wx, wy = rasterio.transform.xy(t, f.centres[keep, 1], f.centres[keep, 0], offset="center")
    wxy = np.column_stack([np.asarray(wx, float), np.asarray(wy, float)])
    en = f.fwd[keep] * np.array([1.0, -1.0]) * r["res_m"]
    pred, e_used = [], []
    for row, e, c in zip(truth, err, centres):
        width = 2.0 * float(row["alt_agl_m"]) * math.tan(math.radians(float(row["hfov_deg"])) / 2)
        yaw = math.radians(float(row["yaw_deg"]))
        d = wxy - c
        along = d[:, 0] * math.sin(yaw) + d[:, 1] * math.cos(yaw)
        across = d[:, 0] * math.cos(yaw) - d[:, 1] * math.sin(yaw)
        sel = (np.abs(across) <= width / 2) & (np.abs(along) <= 0.375 * width)  # 640 x 480
        if sel.sum() >= 2:
            pred.append(-en[sel].mean(axis=0))
            e_used.append(e)
    if not pred:
        return dict(n=0, ok=len(err))
    p, e = np.array(pred), np.array(e_used)
    return dict(n=len(p), ok=len(err), err=_q(np.linalg.norm(e, axis=1), 0.5),
                pred=_q(np.linalg.norm(p, axis=1), 0.5),
                resid=_q(np.linalg.norm(e - p, axis=1), 0.5),
                slope=float(np.sum(e * p) / max(np.sum(p * p), 1e-12)),
                better=float(np.mean(np.linalg.norm(e - p, axis=1) < np.linalg.norm(e, axis=1))))


# ------------------------------------------------------------------------------------------ report
def _f(x, nd=2) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{nd}f}"


def machine() -> str:
    from mapdb.threads import cpu_model

    cpu = cpu_model()
    try:
        commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                                capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "?"
    threads = os.environ.get("MAPDB_THREADS", "unset")
    return (f"nproc {os.cpu_count()}, {cpu}, one thread (MAPDB_THREADS={threads}); "
            f"opencv {cv2.__version__}, rasterio {rasterio.__version__}; commit {commit}")


def report(results: List[Tuple[str, Dict]], command: str, wall_s: float,
           frames: Optional[List[Tuple[str, str, Dict]]] = None, frames_note: str = "",
           sens: Optional[list] = None) -> str:
    lines = ["# Cross-date misregistration of the benchmark's map pairs", "",
             "Measured directly on the GeoTIFFs by `tools/probe_misregistration.py` (no mapdb query"
             " involved); method in the tool's docstring.", "",
             f"- command: `{command}`",
             f"- started: {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime(time.time() - wall_s))}"
             f" (UTC), wall time {wall_s:.0f} s",
             f"- machine: {machine()}",
             f"- kept: peak response >= {MIN_RESPONSE}, |shift| <= window/8, forward-backward "
             f"within {FB_TOL_PX} px; shifts are B relative to A (east, north)", "",
             "## Cross-date field", "",
             "| pair | grid | windows kept | median / p90 / max abs shift (m) | mean shift E, N (m)"
             " | spread after mean: RMS / p90 (m) | after affine: RMS (m) | adjacent windows: median"
             " diff (m) | over footprint: median / p90 (m) [pairs] | field mean over a frame: abs"
             " median / p90 (m) [frames] |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in results:
        s = r["summary"]
        lines.append(
            f"| {name} | {_f(r['res_m'], 3)} m/px, {r['window']} px windows |"
            f" {s['kept']} / {s['n']} |"
            f" {_f(s.get('median'))} / {_f(s.get('p90'))} / {_f(s.get('max'))} |"
            f" {_f(s.get('mean_e'))}, {_f(s.get('mean_n'))} |"
            f" {_f(s.get('spread_rms'))} / {_f(s.get('spread_p90'))} | {_f(s.get('affine_rms'))} |"
            f" {_f(s.get('nb_median'))} |"
            f" {_f(s.get('fp_median'))} / {_f(s.get('fp_p90'))} over {r['footprint_m']:.0f} m"
            f" [{s.get('fp_pairs', 0)}] | {_f(s.get('frame_median'))} / {_f(s.get('frame_p90'))}"
            f" [{s.get('frame_n', 0)}] |")
    lines += ["", "Same numbers in pixels of each grid: divide by the m/px column.", "",
              "## Same-date control and null", "",
              f"Control: A against A moved by ({CONTROL_SHIFT[0]}, {CONTROL_SHIFT[1]}) px (x east, "
              "y south; Fourier phase ramp), then one draw of the simulator's photometric change "
              "(gain, white balance, haze, blur, noise) and a JPEG round trip (quality 70-95). "
              "Null: A against B rotated 180 degrees (same image statistics, unrelated content).",
              "",
              "| pair (A) | control kept | control error median / p90 / max (px) | control bias"
              " x, y (px) | cv2.phaseCorrelate on the control: error median / p90 (px) |"
              " control response p5 / median | null kept | null response median / p99 / max |"
              " cross-date response p10 / median |",
              "|---|---|---|---|---|---|---|---|---|"]
    for name, r in results:
        c = r["control_stats"]
        cr, nr, xr = r["control"].response, r["null"].response, r["field"].response
        lines.append(
            f"| {name} | {c['kept']} / {c['n']} | {_f(c['median'], 3)} / {_f(c['p90'], 3)} /"
            f" {_f(c['max'], 3)} | {_f(c['bias_x'], 3)}, {_f(c['bias_y'], 3)} |"
            f" {_f(r['control_cv2_stats']['median'], 3)} / {_f(r['control_cv2_stats']['p90'], 3)} |"
            f" {_f(_q(cr, 0.05), 3)} / {_f(_q(cr, 0.5), 3)} | {r['null_kept']} / {len(nr)} |"
            f" {_f(_q(nr, 0.5), 3)} / {_f(_q(nr, 0.99), 3)} / {_f(float(nr.max()), 3)} |"
            f" {_f(_q(xr, 0.1), 3)} / {_f(_q(xr, 0.5), 3)} |")
    lines += ["", "## Sensitivity to the response threshold", "",
              "Cross-date median / p90 abs shift (m) and windows kept when only the response "
              "threshold changes (the other two tests as above):", "",
              "| pair | " + " | ".join(f">= {t}" for t in THRESHOLDS) + " |",
              "|---|" + "---|" * len(THRESHOLDS)]
    for name, r in results:
        cells = []
        for t in THRESHOLDS:
            s = summarise(r["field"], r["field"].kept(min_response=t), r["res_m"], r["footprint_m"])
            cells.append(f"{_f(s.get('median'))} / {_f(s.get('p90'))} ({s['kept']})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if frames:
        lines += ["", "## Per benchmark frame", "",
                  "Each benchmark frame's image-centre error (fix minus truth, mapdb default) against"
                  " the error a perfect matcher would make: minus the field's mean over the frame's "
                  "footprint (kept windows inside it, at least 2). residual = |error - predicted|;"
                  " slope: least-squares k in error = k x predicted (1: the field explains the "
                  "error's direction and size; 0: unrelated). " + frames_note, "",
                  "| pair | flight | frames (of ok fixes) | error median (m) | predicted median (m) |"
                  " residual median (m) | slope | frames the prediction brings closer |",
                  "|---|---|---|---|---|---|---|---|"]
        for name, flight, s in frames:
            if not s.get("n"):
                lines.append(f"| {name} | {flight} | 0 ({s.get('ok', 0)}) | - | - | - | - | - |")
                continue
            lines.append(f"| {name} | {flight} | {s['n']} ({s['ok']}) | {_f(s['err'])} |"
                         f" {_f(s['pred'])} | {_f(s['resid'])} | {_f(s['slope'])} |"
                         f" {_f(s['better'])} |")
    if sens:
        lines += ["", "## Sensitivity to the window size", "",
                  "The same probe at other window sizes (no controls); per frame: the pair's first "
                  "flight above.", "",
                  "| pair | window | windows kept | median / p90 abs shift (m) | mean shift E, N (m) |"
                  " field mean over a frame: median (m) | per frame: flight, residual median (m),"
                  " slope |", "|---|---|---|---|---|---|---|"]
        for name, w, res_m, s, pf in sorted(sens, key=lambda t: (t[0], t[1])):
            frame = "-"
            if pf is not None and pf[1] and pf[1].get("n"):
                frame = f"{pf[0]}: {_f(pf[1]['resid'])}, {_f(pf[1]['slope'])} ({pf[1]['n']} frames)"
            lines.append(f"| {name} | {w} px = {w * res_m:.0f} m | {s['kept']} / {s['n']} |"
                         f" {_f(s.get('median'))} / {_f(s.get('p90'))} |"
                         f" {_f(s.get('mean_e'))}, {_f(s.get('mean_n'))} |"
                         f" {_f(s.get('frame_median'))} | {frame} |")
    return "\n".join(lines) + "\n"


THRESHOLDS = (0.0, 0.1, MIN_RESPONSE, 0.2, 0.3)
READING = "## Reading"


def quiver_png(name: str, r: Dict, path: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        logger.warning("matplotlib not installed: no %s", path)
        return False
    f, keep, res = r["field"], r["keep"], r["res_m"]
    en = f.fwd * np.array([1.0, -1.0]) * res
    x, y = f.centres[:, 0] * res, -f.centres[:, 1] * res
    fig, ax = plt.subplots(figsize=(7, 7))
    q = ax.quiver(x[keep], y[keep], en[keep, 0], en[keep, 1], np.linalg.norm(en[keep], axis=1),
                  angles="xy", scale_units="xy", scale=1 / 10.0, cmap="viridis")
    fig.colorbar(q, ax=ax, shrink=0.7, label="|shift| (m)")
    ax.plot(x[~keep], y[~keep], "x", color="0.6", ms=4, label="rejected window")
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"{name}: B relative to A, arrows x10 (kept {int(keep.sum())} / {len(keep)})")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09))
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--window", type=int, default=WINDOW)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "misregistration.md")
    ap.add_argument("--png", default=str(REPO / "benchmarks" / "misregistration_levir1.png"),
                    help="quiver plot of the first LEVIR pair ('' for none)")
    ap.add_argument("--only", default=None, help="run only pairs whose name contains this")
    ap.add_argument("--sensitivity-windows", default="64,96,192",
                    help="other window sizes (px, comma-separated) to report beside --window")
    ap.add_argument("--bench-out", type=Path, default=REPO / "out" / "benchmark",
                    help="tools/benchmark.py's work folder: compare with its fixes frame by frame")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    cv2.setNumThreads(1)
    t0 = time.time()
    results = []
    for name, a, b, fp in PAIRS:
        if args.only and args.only not in name:
            continue
        pa, pb = args.data / a, args.data / b
        if not (pa.is_file() and pb.is_file()):
            logger.warning("skip %s: %s or %s missing", name, pa, pb)
            continue
        t1 = time.time()
        r = probe_pair(pa, pb, args.window, fp)
        s, c = r["summary"], r["control_stats"]
        logger.info("%s: kept %d/%d median %.2f m p90 %.2f m mean (%.2f, %.2f) | control err "
                    "median %.3f px p90 %.3f kept %d/%d | null kept %d, max resp %.3f (%.0f s)",
                    name, s["kept"], s["n"], s.get("median", float("nan")),
                    s.get("p90", float("nan")), s.get("mean_e", float("nan")),
                    s.get("mean_n", float("nan")), c["median"], c["p90"], c["kept"], c["n"],
                    r["null_kept"], float(r["null"].response.max()), time.time() - t1)
        r["paths"] = (pa, pb, fp)
        results.append((name, r))
    if not results:
        logger.error("no pair found under %s", args.data)
        return 1
    frames, stamps = [], []
    for name, r in results:
        for bench, stem, source in BENCH_FLIGHTS.get(name, []):
            fixes = args.bench_out / bench / "fixes" / FIXES_METHOD / f"{stem}.csv"
            if not fixes.is_file():
                continue
            s = per_frame(r, fixes, args.bench_out / "flights", source)
            if s is not None:
                frames.append((name, stem, s))
                stamps.append(fixes.stat().st_mtime)
    sens = []  # the field and the per-frame comparison at other window sizes
    for w in [args.window] + [int(v) for v in args.sensitivity_windows.split(",") if v.strip()]:
        for name, r in results:
            pa, pb, fp = r["paths"]
            rw = r if w == args.window else probe_pair(pa, pb, w, fp, control=False)
            pf = None
            for bench, stem, source in BENCH_FLIGHTS.get(name, [])[:1]:
                fixes = args.bench_out / bench / "fixes" / FIXES_METHOD / f"{stem}.csv"
                if fixes.is_file():
                    pf = (stem, per_frame(rw, fixes, args.bench_out / "flights", source))
            sens.append((name, w, rw["res_m"], rw["summary"], pf))
    stamp = lambda t, f: time.strftime(f, time.gmtime(t))  # noqa: E731
    note = (f"Fixes from `{args.bench_out}`, written {stamp(min(stamps), '%Y-%m-%d %H:%M')}-"
            f"{stamp(max(stamps), '%H:%M')} UTC." if stamps else "")
    command = "python tools/probe_misregistration.py " + " ".join(argv if argv is not None
                                                                  else sys.argv[1:])
    md = report(results, command.strip(), time.time() - t0, frames, note, sens)
    png = Path(args.png) if args.png else None
    if png and results[0][0].startswith("LEVIR") and quiver_png(*results[0], png):
        md += f"\n![{results[0][0]} field]({png.name})\n"
    # Keep the hand-written reading of an earlier run.
    if args.out.is_file():
        old = args.out.read_text()
        if READING in old:
            md += "\n" + old[old.index(READING):]
    args.out.write_text(md)
    logger.info("wrote %s", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
