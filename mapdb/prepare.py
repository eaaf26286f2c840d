"""Frame preparation: bring a camera frame to a pack level's ground resolution, north-up.

The yaw in a flight log is a prior, not a fact (DJI photos of one pass can face the other way from
what their XMP says), so this module produces an ordered list of rotation hypotheses: the prior
first, its opposite next, then an even sweep. The query verifies each and keeps the best.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import cv2
import numpy as np


@dataclass(frozen=True)
class Prepared:
    """A frame resampled to `gsd` m/px and rotated by `yaw_deg` to (hypothetically) north-up."""

    image: np.ndarray  # (H, W, 3) uint8
    mask: np.ndarray  # (H, W) bool, True inside the rotated frame
    gsd: float  # m/px of `image`
    level: int  # pack level whose gsd this is
    yaw_deg: float  # heading of the original image's top, clockwise from north, as hypothesised
    center: tuple[float, float]  # (x, y) px in `image` of the original image centre
    to_prep: np.ndarray  # (3, 3) original image px -> `image` px (pixel-corner convention)


def nearest_level(frame_gsd: float, levels: Sequence[float]) -> int:
    """The pack level closest to the frame's ground resolution, in log scale."""
    return int(np.argmin([abs(math.log(frame_gsd / g)) for g in levels]))


def yaw_hypotheses(prior: Optional[float], n_sweep: int, first: Optional[float] = None,
                   tol_deg: float = 1e-6) -> list[float]:
    """Rotation hypotheses in the order they are tried: `first` (the prior corrected by an offset
    an earlier frame verified), the prior, prior+180, then an even sweep of n_sweep steps.

    Without a prior the sweep starts at north (or at `first`). A hypothesis within `tol_deg` of an
    earlier one is dropped. Angles are normalised to [0, 360).
    """
    n_sweep = max(int(n_sweep), 1)
    base = 0.0 if prior is None else float(prior)
    order = [] if first is None else [float(first)]
    order += [base] if prior is None else [base, base + 180.0]
    step = 360.0 / n_sweep
    start = base if first is None or prior is not None else float(first)
    order += [start + k * step for k in range(1, n_sweep)]
    out: list[float] = []
    for a in order:
        a = a % 360.0
        if all(min(abs(a - b), 360 - abs(a - b)) > tol_deg for b in out):
            out.append(a)
    return out


def rotate_scale(image: np.ndarray, yaw_deg: float, scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scale by `scale` and rotate clockwise by `yaw_deg` onto a canvas holding the whole frame.

    An image whose top points to heading θ (clockwise from north) shows the world rotated
    counter-clockwise by θ; rotating it clockwise by θ makes it north-up. Returns (image, mask,
    M) with M the 2x3 affine from input px to output px.
    """
    h, w = image.shape[:2]
    # OpenCV's positive angle is counter-clockwise, hence -yaw.
    m = cv2.getRotationMatrix2D((w / 2.0, h / 2.0), -yaw_deg, scale)
    corners = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], np.float64) @ m.T
    x0, y0 = np.floor(corners.min(0)).astype(int)
    x1, y1 = np.ceil(corners.max(0)).astype(int)
    m[:, 2] -= (x0, y0)
    out_w, out_h = int(x1 - x0), int(y1 - y0)
    m_cv = _centre_convention(m)
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    if abs(yaw_deg % 360) < 1e-9 and interp == cv2.INTER_AREA:
        out = cv2.resize(image, (out_w, out_h), interpolation=cv2.INTER_AREA)
        return out, np.ones(out.shape[:2], bool), m
    if scale < 0.5:  # antialias first: warpAffine only interpolates
        small = cv2.resize(image, (max(1, round(w * scale)), max(1, round(h * scale))),
                           interpolation=cv2.INTER_AREA)
        sx, sy = small.shape[1] / w, small.shape[0] / h
        pre = np.array([[sx, 0, 0], [0, sy, 0], [0, 0, 1]], np.float64)
        m_small = _centre_convention(m @ np.linalg.inv(pre))
        out = cv2.warpAffine(small, m_small, (out_w, out_h), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT)
        src_hw = small.shape[:2]
        m_mask = m_small
    else:
        out = cv2.warpAffine(image, m_cv, (out_w, out_h), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT)
        src_hw = (h, w)
        m_mask = m_cv
    mask = cv2.warpAffine(np.full(src_hw, 255, np.uint8), m_mask, (out_w, out_h),
                          flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT) > 0
    return out, mask, m


def _centre_convention(m: np.ndarray) -> np.ndarray:
    """The 2x3 affine `m` (pixel corners, pixel (0, 0) spans [0, 1)) as OpenCV's warps read it
    (pixel centres at integer coordinates): x_cv = m(x_cv + 0.5) - 0.5."""
    out = m.copy()
    if m.shape == (3, 3):  # a homography: conjugate by the half-pixel shift
        t = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
        return np.linalg.inv(t) @ m @ t
    out[:, 2] += m[:, :2] @ np.array([0.5, 0.5]) - 0.5
    return out


def nadir_homography(k, roll_deg: float, pitch_deg: float) -> np.ndarray:
    """(3, 3) homography (pixel-corner convention) from an image taken with a camera tilted by
    (roll, pitch) (mapdb convention) to the view of the same camera looking straight down from
    the same point, yaw kept: K Ry(roll) Rx(pitch) K^-1. Over flat ground the result is a true
    orthographic map at the nadir ground resolution (height / focal)."""
    from mapdb import camera

    kk = k.K()
    h = kk @ camera.tilt(roll_deg, pitch_deg) @ np.linalg.inv(kk)
    t = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])  # OpenCV -> corners
    return t @ h @ np.linalg.inv(t)


MAX_RECTIFIED_SIDE = 3.0  # a rectified canvas spans at most this x the nadir frame's diagonal


def warp_rotate_scale(image: np.ndarray, yaw_deg: float, scale: float,
                      pre: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`rotate_scale` after the perspective `pre` (3x3, pixel corners): rectify, then scale and
    rotate north-up. The canvas holds the whole warped frame, clipped where a strongly tilted
    frame would stretch towards its horizon. Returns (image, mask, M) with M the 3x3 homography
    from input px to output px."""
    h, w = image.shape[:2]
    rot = np.vstack([cv2.getRotationMatrix2D((w / 2.0, h / 2.0), -yaw_deg, scale), [0, 0, 1]])
    m = rot @ pre
    corners = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], np.float64) @ m.T
    if np.any(corners[:, 2] <= 1e-9):
        raise ValueError("the tilt puts part of the frame above the horizon")
    corners = corners[:, :2] / corners[:, 2:]
    c = m @ np.array([w / 2.0, h / 2.0, 1.0])
    c = c[:2] / c[2]
    half = MAX_RECTIFIED_SIDE * scale * np.hypot(w, h) / 2
    lo = np.maximum(np.floor(corners.min(0)), np.floor(c - half))
    hi = np.minimum(np.ceil(corners.max(0)), np.ceil(c + half))
    m = np.array([[1.0, 0.0, -lo[0]], [0.0, 1.0, -lo[1]], [0.0, 0.0, 1.0]]) @ m
    out_w, out_h = int(hi[0] - lo[0]), int(hi[1] - lo[1])
    src = image
    if scale < 0.5:  # antialias first: warpPerspective only interpolates
        src = cv2.resize(image, (max(1, round(w * 2 * scale)), max(1, round(h * 2 * scale))),
                         interpolation=cv2.INTER_AREA)
    pre_s = np.diag([src.shape[1] / w, src.shape[0] / h, 1.0])
    m_cv = _centre_convention(m @ np.linalg.inv(pre_s))
    out = cv2.warpPerspective(src, m_cv, (out_w, out_h), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT)
    mask = cv2.warpPerspective(np.full(src.shape[:2], 255, np.uint8), m_cv, (out_w, out_h),
                               flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT) > 0
    return out, mask, m


def prepare(image: np.ndarray, image_gsd: float, level: int, level_gsd: float,
            yaw_deg: float, rectify: Optional[np.ndarray] = None) -> Prepared:
    """Resample `image` (nadir ground resolution `image_gsd` m/px) to `level_gsd` and rotate it
    north-up; with `rectify` (a `nadir_homography`) warp a tilted frame to a nadir view first."""
    scale = image_gsd / level_gsd
    h, w = image.shape[:2]
    if rectify is None:
        out, mask, m = rotate_scale(image, yaw_deg, scale)
        m = np.vstack([m, [0.0, 0.0, 1.0]])
    else:
        out, mask, m = warp_rotate_scale(image, yaw_deg, scale, rectify)
    c = m @ np.array([w / 2.0, h / 2.0, 1.0])
    return Prepared(out, mask, level_gsd, level, yaw_deg % 360.0,
                    (float(c[0] / c[2]), float(c[1] / c[2])), m)


def center_crop(prep: Prepared, size: int) -> tuple[np.ndarray, tuple[int, int]]:
    """A `size` x `size` crop centred on the frame centre (zero-padded), and its (x0, y0) offset."""
    h, w = prep.image.shape[:2]
    cx, cy = prep.center
    x0, y0 = int(round(cx - size / 2)), int(round(cy - size / 2))
    out = np.zeros((size, size, 3), np.uint8)
    sx0, sy0 = max(x0, 0), max(y0, 0)
    sx1, sy1 = min(x0 + size, w), min(y0 + size, h)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = prep.image[sy0:sy1, sx0:sx1]
    return out, (x0, y0)


def crop_mask(mask: np.ndarray, offset: tuple[int, int], size: int) -> np.ndarray:
    """The `size` x `size` crop of `mask` at `offset` (x0, y0), False outside it (as
    `center_crop` pads the image)."""
    ox, oy = offset
    out = np.zeros((size, size), bool)
    h, w = mask.shape
    sx0, sy0, sx1, sy1 = max(ox, 0), max(oy, 0), min(ox + size, w), min(oy + size, h)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - oy:sy1 - oy, sx0 - ox:sx1 - ox] = mask[sy0:sy1, sx0:sx1]
    return out
