"""From a verified homography to a position on Earth, and the checks that make a fix trustworthy.

frame px --H--> tile px --tile affine--> working CRS --pyproj--> WGS84.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np
from affine import Affine


def project(h: np.ndarray, xy) -> np.ndarray:
    """Apply a 3x3 homography to points (..., 2) (e.g. (N, 2) or one point (2,)) -> same shape,
    float64."""
    xy = np.asarray(xy, np.float64)
    pts = xy.reshape(-1, 2)
    p = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ np.asarray(h, np.float64).T
    return (p[:, :2] / p[:, 2:3]).reshape(xy.shape)


def tile_to_world(transform: Affine, xy) -> tuple[float, float]:
    """Tile pixel (x=col, y=row, continuous, 0 = pixel corner) -> working CRS."""
    x, y = transform @ (float(xy[0]), float(xy[1]))
    return float(x), float(y)


def similarity_of(h: np.ndarray, at: tuple[float, float]) -> tuple[float, float, float]:
    """Local scale, rotation (degrees, counter-clockwise in image axes) and anisotropy of `h` at `at`.

    Computed from the Jacobian of the homography at the point, so perspective is accounted for.
    """
    x, y = at
    h = np.asarray(h, np.float64)
    w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    u = (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w
    v = (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w
    jac = np.array([[h[0, 0] - u * h[2, 0], h[0, 1] - u * h[2, 1]],
                    [h[1, 0] - v * h[2, 0], h[1, 1] - v * h[2, 1]]]) / w
    sv = np.linalg.svd(jac, compute_uv=False)
    det = float(np.linalg.det(jac))
    scale = math.sqrt(abs(det))
    # Rotation of image axes; y points down, so this angle is clockwise on the ground.
    rot = math.degrees(math.atan2(jac[1, 0] - jac[0, 1], jac[0, 0] + jac[1, 1]))
    aniso = float(sv[0] / max(sv[1], 1e-12))
    if det <= 0:  # a mirror is never a real camera-to-map mapping
        aniso = float("inf")
    return scale, rot, aniso


def plausible(h: Optional[np.ndarray], at: tuple[float, float], scale_range: tuple[float, float],
              max_aniso: float = 2.0, max_rot_deg: float = 180.0) -> bool:
    """A homography from a nadir frame at about the right resolution and heading: no mirror,
    bounded scale, shear and residual rotation. Rejects the fits RANSAC finds among chance
    matches (the frame was already rotated to the hypothesis, so a large residual rotation means
    the matches do not belong to this hypothesis)."""
    if h is None or not np.all(np.isfinite(h)):
        return False
    scale, rot, aniso = similarity_of(h, at)
    return (scale_range[0] <= scale <= scale_range[1] and aniso <= max_aniso
            and abs(rot) <= max_rot_deg)


def estimated_yaw(applied_yaw: float, h: np.ndarray, at: tuple[float, float]) -> float:
    """Heading of the original image's top (clockwise from north) implied by a verified match.

    The frame was rotated clockwise by `applied_yaw`; any residual clockwise rotation the
    homography still needs to reach the north-up tile adds to it.
    """
    _, rot, _ = similarity_of(h, at)
    return float((applied_yaw + rot) % 360.0)
