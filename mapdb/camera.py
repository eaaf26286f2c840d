"""Camera geometry shared by the simulator and the query: intrinsics, attitude conventions.

Axes. Camera frame (OpenCV): x = image right, y = image down, z = optical axis. World frame:
local east / north / up (ENU) at the camera; the pack's working CRS is treated as ENU up to its
meridian convergence, which `mapdb.geo.grid_convergence` supplies.

Attitude, mapdb convention (`yaw_deg`, `roll_deg`, `pitch_deg`; flight CSVs, fixes.csv):

    R_cam->ENU = N(yaw) . Ry(roll) . Rx(pitch)

- N(yaw): the nadir camera whose image top faces heading `yaw` (degrees clockwise from true
  north): image right -> heading yaw + 90, image down -> yaw + 180, optical axis -> down;
- pitch: the optical axis tilted from nadir towards the image top (a camera looking ahead of a
  drone whose image top faces forward has pitch > 0);
- roll: the optical axis tilted from nadir towards the image right.
The convention is regular at nadir, where most mapping cameras point (0, 0 = straight down).

DJI (XMP `GimbalYawDegree/GimbalPitchDegree/GimbalRollDegree`, SRT `G.PRY`) and autopilots use
aerospace Euler angles (Z-Y-X: yaw, pitch, roll) of a body whose x axis is the optical axis,
relative to north-east-down: pitch -90 = nadir. For a roll of 0 the two relate simply:
mapdb pitch = DJI pitch + 90, mapdb yaw = DJI yaw; in general go through the rotation matrix
(`from_aerospace`), which also composes a body attitude with a fixed camera mount.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

# camera axes (x right, y down, z optical) -> aerospace body axes (x optical, y right, z down)
_CAM_TO_BODY = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
_NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def _rx(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def nadir(yaw_deg: float) -> np.ndarray:
    """(3, 3) camera -> ENU rotation of a nadir camera whose image top faces heading `yaw`."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    return np.array([[c, -s, 0.0], [-s, -c, 0.0], [0.0, 0.0, -1.0]])


def tilt(roll_deg: float, pitch_deg: float) -> np.ndarray:
    """(3, 3) Ry(roll) Rx(pitch): tilted camera axes in the axes of the same camera at nadir."""
    return _ry(roll_deg) @ _rx(pitch_deg)


def camera_to_enu(yaw_deg: float, roll_deg: float = 0.0, pitch_deg: float = 0.0) -> np.ndarray:
    """(3, 3) rotation taking camera-frame vectors to ENU, mapdb convention (module docstring)."""
    return nadir(yaw_deg) @ tilt(roll_deg, pitch_deg)


def attitude(r_cam_to_enu: np.ndarray) -> tuple[float, float, float]:
    """(yaw, roll, pitch) degrees, mapdb convention, of a camera -> ENU rotation; yaw in
    [0, 360). Exact inverse of `camera_to_enu` for |roll|, |pitch| < 90."""
    r = np.asarray(r_cam_to_enu, np.float64)
    # N(yaw)^T R = Ry(roll) Rx(pitch), whose (1, 0) element is 0: that fixes yaw up to 180 deg
    yaw = math.degrees(math.atan2(-r[1, 0], r[0, 0]))
    a = nadir(yaw).T @ r
    if a[1, 1] < 0:  # the other branch: cos(pitch) must be positive
        yaw += 180.0
        a = nadir(yaw).T @ r
    pitch = math.degrees(math.atan2(-a[1, 2], a[1, 1]))
    roll = math.degrees(math.atan2(-a[2, 0], a[0, 0]))
    return yaw % 360.0, roll, pitch


def from_aerospace(yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0,
                   mount: Optional[np.ndarray] = None) -> np.ndarray:
    """camera -> ENU rotation from aerospace Z-Y-X Euler angles (NED, degrees).

    Without `mount` the angles are the camera's own (DJI gimbal angles: x = optical axis, pitch
    -90 = nadir). With `mount` (3, 3: camera axes -> body axes x forward, y right, z down) they
    are the vehicle body's (PX4 `vehicle_attitude`, ArduPilot `ATT`) and the camera is fixed to
    it, e.g. `MOUNT_DOWN` for a camera looking straight down with its image top forward.
    """
    body = _rz(yaw_deg) @ _ry(pitch_deg) @ _rx(roll_deg)
    return _NED_TO_ENU @ body @ (_CAM_TO_BODY if mount is None else np.asarray(mount))


# a downward camera on a level vehicle: optical axis = body down, image top = body forward
MOUNT_DOWN = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def from_dji(yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0) -> tuple[float, float, float]:
    """DJI gimbal (yaw, pitch, roll) -> mapdb (yaw, roll, pitch)."""
    return attitude(from_aerospace(yaw_deg, pitch_deg, roll_deg))


def tilt_deg(roll_deg: float, pitch_deg: float) -> float:
    """Angle between the optical axis and nadir."""
    z = tilt(roll_deg, pitch_deg)[:, 2]
    return math.degrees(math.acos(max(-1.0, min(1.0, z[2]))))


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera with OpenCV distortion, in pixels of an image of `width` x `height`.

    Pixel coordinates follow OpenCV: pixel centres at integers, so the image centre is at
    ((width - 1) / 2, (height - 1) / 2).
    """

    width: int
    height: int
    focal_px: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = ()  # (k1, k2, p1, p2[, k3]); () = none

    @classmethod
    def centred(cls, width: int, height: int, focal_px: float,
                distortion: Sequence[float] = ()) -> "Intrinsics":
        return cls(int(width), int(height), float(focal_px), (width - 1) / 2.0, (height - 1) / 2.0,
                   tuple(float(v) for v in distortion))

    def K(self) -> np.ndarray:
        return np.array([[self.focal_px, 0.0, self.cx], [0.0, self.focal_px, self.cy],
                         [0.0, 0.0, 1.0]])

    def dist(self) -> Optional[np.ndarray]:
        d = np.zeros(5)
        d[: len(self.distortion)] = self.distortion[:5]
        return d if np.any(d) else None

    def scaled(self, s: float) -> "Intrinsics":
        """The same camera for the image resized by `s` (e.g. decoded at a reduced size)."""
        return Intrinsics(max(1, round(self.width * s)), max(1, round(self.height * s)),
                          self.focal_px * s, (self.cx + 0.5) * s - 0.5, (self.cy + 0.5) * s - 0.5,
                          self.distortion)

    def undistort(self, px: np.ndarray) -> np.ndarray:
        """(N, 2) distorted pixel positions -> where an ideal pinhole would have seen them."""
        import cv2

        px = np.asarray(px, np.float64).reshape(-1, 1, 2)
        d = self.dist()
        if d is None or len(px) == 0:
            return px.reshape(-1, 2)
        k = self.K()
        return cv2.undistortPoints(px, k, d, P=k).reshape(-1, 2)
