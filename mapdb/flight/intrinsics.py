"""Camera intrinsics that the user supplies: `--hfov DEG`, `--focal-px PX`, `--camera cam.json`.

They fill or override what a flight's metadata lacks, for every input kind. A camera file is an
OpenCV calibration: camera matrix K, distortion coefficients (k1, k2, p1, p2[, k3]) and the image
size it was calibrated at. Accepted layouts (JSON unless said otherwise):

- `{"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "dist": [k1, k2, p1, p2, k3], "width": W,
  "height": H}` (K may be flat, 9 numbers; `dist` may be named `D`, `distortion`,
  `dist_coeffs`; the size may be `image_size` / `size` / `resolution`: [W, H]);
- OpenCV / ROS style: `camera_matrix` (a 3x3 list, 9 numbers, or an `{"rows", "cols", "data"}`
  node as `cv2.FileStorage` and ROS camera_info write), `distortion_coefficients` (list or node),
  `image_width`, `image_height`;
- `{"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "width", "height"}`;
- the same keys in a `cv2.FileStorage` YAML or XML file (`.yml`, `.yaml`, `.xml`).
A camera calibrated at another resolution of the same aspect ratio is scaled to each frame.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Optional

import numpy as np

from mapdb.errors import FlightError, InputError
from mapdb.types import Frame

logger = logging.getLogger(__name__)

_K_KEYS = ("K", "camera_matrix", "cameraMatrix", "intrinsic_matrix", "mtx")
_D_KEYS = ("dist", "D", "distortion", "dist_coeffs", "distortion_coefficients", "distCoeffs")
_SIZE_KEYS = ("image_size", "size", "resolution", "imageSize")


@dataclass(frozen=True)
class CameraFile:
    """A calibration: pinhole K and OpenCV distortion at `width` x `height` pixels."""

    path: Path
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple  # (k1, k2, p1, p2, k3)

    def for_size(self, width: int, height: int) -> tuple[float, float, float]:
        """(focal_px, cx, cy) for an image of width x height (same aspect ratio)."""
        s = width / self.width
        if abs(height / self.height - s) > 0.01 * s:
            raise FlightError(f"{self.path}: calibrated at {self.width}x{self.height} but the "
                              f"frames are {width}x{height} (another aspect ratio); give the "
                              "calibration of this camera mode")
        return self.fx * s, (self.cx + 0.5) * s - 0.5, (self.cy + 0.5) * s - 0.5


def _matrix(node: Any) -> Optional[np.ndarray]:
    if node is None:
        return None
    if isinstance(node, dict):
        node = node.get("data")
    try:
        return np.asarray(node, np.float64).ravel()
    except (TypeError, ValueError):
        return None


def _first(data: dict, keys) -> Any:
    return next((data[k] for k in keys if k in data), None)


def _from_mapping(path: Path, data: dict) -> CameraFile:
    k = _matrix(_first(data, _K_KEYS))
    if k is None and all(key in data for key in ("fx", "cx", "cy")):
        fx = data["fx"]
        k = np.array([fx, 0, data["cx"], 0, data.get("fy", fx), data["cy"], 0, 0, 1], float)
    d = _matrix(_first(data, _D_KEYS))
    if d is None:
        d = np.array([float(data.get(n, 0.0)) for n in ("k1", "k2", "p1", "p2", "k3")])
    size = _first(data, _SIZE_KEYS)
    w = data.get("width", data.get("image_width", size[0] if size is not None else None))
    h = data.get("height", data.get("image_height", size[1] if size is not None else None))
    if k is None or k.size != 9:
        raise FlightError(f"{path}: no 3x3 camera matrix (looked for {', '.join(_K_KEYS)} or "
                          "fx/fy/cx/cy); see the README for the camera file layouts")
    if w is None or h is None:
        raise FlightError(f"{path}: no image size (width/height, image_width/image_height or "
                          "image_size); say at which resolution the camera was calibrated")
    k = k.reshape(3, 3)
    dist = tuple(float(v) for v in (list(d[:5]) + [0.0] * 5)[:5])
    if not (k[0, 0] > 0 and k[1, 1] > 0 and int(w) > 0 and int(h) > 0):
        raise FlightError(f"{path}: focal lengths and image size must be positive")
    return CameraFile(path, int(w), int(h), float(k[0, 0]), float(k[1, 1]), float(k[0, 2]),
                      float(k[1, 2]), dist)


def _read_filestorage(path: Path) -> dict:
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise FlightError(f"{path}: not a readable OpenCV YAML/XML file")
    out: dict = {}
    try:
        for key in _K_KEYS + _D_KEYS + ("image_width", "image_height", "width", "height"):
            node = fs.getNode(key)
            if node.empty():
                continue
            out[key] = node.real() if node.isInt() or node.isReal() else node.mat()
    finally:
        fs.release()
    return out


def load_camera(path: Path) -> CameraFile:
    """Read a camera file (module docstring); FlightError naming the file when it is unusable."""
    path = Path(path)
    if not path.is_file():
        raise FlightError(f"{path}: camera file not found; give an OpenCV calibration JSON")
    if path.suffix.lower() in (".yml", ".yaml", ".xml"):
        return _from_mapping(path, _read_filestorage(path))
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise FlightError(f"{path}: not a JSON camera file ({exc})") from None
    if not isinstance(data, dict):
        raise FlightError(f"{path}: a camera file is a JSON object (see the README)")
    return _from_mapping(path, data)


def apply(frames: list[Frame], hfov: Optional[float] = None, focal_px: Optional[float] = None,
          camera: Optional[Path] = None) -> list[Frame]:
    """Frames with the given intrinsics in place of their own: the camera file's focal length,
    principal point and distortion, then --hfov or --focal-px over its focal length."""
    if hfov is not None and focal_px is not None:
        raise InputError("give --hfov or --focal-px, not both")
    if hfov is not None and not 0 < hfov < 180:
        raise InputError(f"--hfov {hfov}: give a horizontal field of view in (0, 180) degrees")
    if focal_px is not None and not focal_px > 0:
        raise InputError(f"--focal-px {focal_px}: give a positive focal length in pixels")
    cam = load_camera(camera) if camera is not None else None
    if cam is None and hfov is None and focal_px is None:
        return frames
    if cam is not None and abs(cam.fx - cam.fy) > 0.01 * cam.fx:
        logger.warning("%s: fx %.1f and fy %.1f differ; mapdb uses fx", cam.path, cam.fx, cam.fy)
    out = []
    for f in frames:
        if f.status is not None:
            out.append(f)
            continue
        changes: dict = {}
        if cam is not None:
            w, h = f.width or cam.width, f.height or cam.height
            fpx, cx, cy = cam.for_size(w, h)
            changes = dict(focal_px=fpx, hfov_deg=None, cx_px=cx, cy_px=cy,
                           distortion=cam.distortion if any(cam.distortion) else None,
                           width=w, height=h)
        if hfov is not None:
            changes.update(hfov_deg=float(hfov), focal_px=None)
        if focal_px is not None:
            changes.update(focal_px=float(focal_px), hfov_deg=None)
        out.append(replace(f, **changes))
    return out
