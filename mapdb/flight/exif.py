"""Photos: camera, pose and ground truth from EXIF + DJI XMP headers; still-image loading.

A bad single photo never stops a flight: its `Frame.status` says what is wrong and `Frame.error`
why (`Status.UNREADABLE`: the image cannot be opened or is truncated). A readable photo without
EXIF is *not* an error: it is a usable frame whose altitude, yaw and field of view are unknown
(None), so the query can still localize it with a `--gsd` override and otherwise reports it as
having no scale. Missing GPS only means no ground truth.

Only Pillow and numpy are used; headers are read without decoding pixels, so reading a flight of
4000 px photos costs milliseconds per frame.
"""

from __future__ import annotations

import logging
import math
import re
from datetime import datetime
from pathlib import Path
from typing import Any, Optional

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from mapdb import camera
from mapdb.errors import FlightError, FrameError
from mapdb.types import Frame, Status

logger = logging.getLogger(__name__)

IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".tif", ".tiff"}
MAX_TILT_DEG = 80.0  # a camera tilted further from nadir than this sees the horizon

# Sensor widths (mm) of cameras whose photos span the full sensor width, keyed by EXIF Model.
# 16:9 photos of these cameras crop the sensor vertically, so the width still applies.
SENSOR_WIDTH_MM: dict[str, float] = {
    "FC300S": 6.16,  # Phantom 3 Advanced, 1/2.3"
    "FC300X": 6.16,  # Phantom 3 Professional, 1/2.3"
    "FC330": 6.16,  # Phantom 4, 1/2.3"
    "FC220": 6.17,  # Mavic Pro, 1/2.3"
    "FC3170": 6.4,  # Mavic Air 2, 1/2" (8000 px x 0.8 um)
    "FC6310": 13.2,  # Phantom 4 Pro, 1"
    "FC6310S": 13.2,  # Phantom 4 Pro V2, 1"
    "FC6310R": 13.2,  # Phantom 4 RTK, 1"
    "FC6510": 13.2,  # Zenmuse X4S, 1"
    "L1D-20C": 13.2,  # Mavic 2 Pro (Hasselblad), 1"
    "FC550": 17.3,  # Zenmuse X5, Micro Four Thirds
    "FC6520": 17.3,  # Zenmuse X5S, Micro Four Thirds
}
FULL_FRAME_DIAGONAL_MM = 43.27  # 36 x 24 mm; EXIF FocalLengthIn35mmFilm is diagonal-equivalent
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}  # EXIF FocalPlaneResolutionUnit -> mm

# EXIF tag numbers (Pillow exposes them as ints).
_IFD_EXIF, _IFD_GPS = 0x8769, 0x8825
_MAKE, _MODEL, _ORIENTATION, _DATETIME = 0x010F, 0x0110, 0x0112, 0x0132
_DT_ORIGINAL, _OFFSET_ORIGINAL, _SUBSEC_ORIGINAL = 0x9003, 0x9011, 0x9291
_FOCAL, _FOCAL_35 = 0x920A, 0xA405
_FP_XRES, _FP_UNIT = 0xA20E, 0xA210
_EXIF_W, _EXIF_H = 0xA002, 0xA003

# Heading offset of the displayed image's up direction from the stored one, per EXIF Orientation
# (6: stored top is displayed on the right, so displayed up is 90 degrees counter-clockwise).
_ORIENTATION_YAW = {3: 180.0, 6: -90.0, 8: 90.0}

_XMP_KEYS = {  # meta key -> drone-dji XMP names (first found wins)
    "rel_alt_m": ("RelativeAltitude",),
    "abs_alt_m": ("AbsoluteAltitude",),
    "gimbal_yaw_deg": ("GimbalYawDegree", "GimbalYaw"),
    "gimbal_pitch_deg": ("GimbalPitchDegree", "GimbalPitch"),
    "gimbal_roll_deg": ("GimbalRollDegree", "GimbalRoll"),
    "flight_yaw_deg": ("FlightYawDegree", "FlightYaw"),
    "flight_pitch_deg": ("FlightPitchDegree", "FlightPitch"),
    "flight_roll_deg": ("FlightRollDegree", "FlightRoll"),
    "calibrated_focal_px": ("CalibratedFocalLength",),  # px of the full image (DJI enterprise)
    "optical_center_x": ("CalibratedOpticalCenterX",),
    "optical_center_y": ("CalibratedOpticalCenterY",),
    "xmp_lat": ("GpsLatitude", "Latitude"),
    "xmp_lon": ("GpsLongitude", "GpsLongtitude", "Longitude"),  # DJI misspells it on some models
}
_NUMBER = rb"([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)"
_XMP_HEAD_BYTES = 1 << 20  # DJI writes the XMP packet in the first ~64 KiB


# Pillow signals broken files with any of these (SyntaxError for some corrupt headers).
_IMAGE_ERRORS = (OSError, UnidentifiedImageError, SyntaxError, ValueError,
                 Image.DecompressionBombError)


def _unreadable(path: Path, exc: BaseException) -> FrameError:
    return FrameError(Status.UNREADABLE,
                      f"{path}: {exc}; re-copy the file or remove it from the flight")


# --------------------------------------------------------------------------- metadata


def _num(value: Any) -> Optional[float]:
    """A finite float from an EXIF value (int, IFDRational, str), else None."""
    try:
        f = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return f if math.isfinite(f) else None


def _text(value: Any) -> Optional[str]:
    if value is None:
        return None
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    s = str(value).replace("\x00", "").strip()
    return s or None


def _dms(value: Any, ref: Any) -> Optional[float]:
    """EXIF (deg, min, sec) + N/S/E/W reference -> signed decimal degrees."""
    try:
        d, m, s = (_num(v) for v in value)
    except (TypeError, ValueError):
        return None
    if d is None or m is None or s is None:
        return None
    deg = d + m / 60.0 + s / 3600.0
    return -deg if _text(ref) in ("S", "W") else deg


def _xmp_packet(img: Image.Image, path: Path) -> bytes:
    for key in ("xmp", "XML:com.adobe.xmp"):
        data = img.info.get(key)
        if data:
            return data if isinstance(data, bytes) else str(data).encode("utf-8", "replace")
    with open(path, "rb") as f:  # formats where Pillow does not surface the packet
        head = f.read(_XMP_HEAD_BYTES)
    start = head.find(b"<x:xmpmeta")
    end = head.find(b"</x:xmpmeta>", start)
    return head[start:end] if start >= 0 and end > start else b""


def parse_xmp(packet: bytes) -> dict[str, Any]:
    """DJI `drone-dji:` numbers from an XMP packet, written as attributes or as elements."""
    out: dict[str, Optional[float]] = {}
    for key, names in _XMP_KEYS.items():
        out[key] = None
        for name in names:
            pat = rb"drone-dji:" + name.encode() + rb"""(?:\s*=\s*["']|\s*>)\s*""" + _NUMBER
            m = re.search(pat, packet)
            if m:
                out[key] = _num(m.group(1))
                break
    m = re.search(rb"""drone-dji:DewarpData(?:\s*=\s*["']|\s*>)([^"'<]*)""", packet)
    out["dewarp"] = _dewarp(m.group(1).decode("ascii", "replace")) if m else None
    return out


def _dewarp(text: str) -> Optional[tuple[float, ...]]:
    """DJI DewarpData 'date;fx,fy,cx,cy,k1,k2,p1,p2,k3' (cx, cy: offsets from the image centre)
    -> the 9 numbers, None when it does not parse."""
    vals = [_num(v) for v in text.split(";")[-1].split(",")]
    return tuple(vals) if len(vals) == 9 and None not in vals else None  # type: ignore[return-value]


def _iso_time(exif_time: Optional[str], offset: Optional[str],
              subsec: Optional[str] = None) -> Optional[str]:
    """EXIF 'YYYY:MM:DD HH:MM:SS' (+ SubSecTimeOriginal, + OffsetTimeOriginal) -> ISO 8601;
    other text kept as is."""
    if exif_time is None:
        return None
    try:
        iso = datetime.strptime(exif_time[:19], "%Y:%m:%d %H:%M:%S").isoformat()
    except ValueError:
        return exif_time
    if subsec and subsec.strip().isdigit():
        iso += "." + subsec.strip()
    return iso + (offset or "")


def read_photo_metadata(path: Path) -> dict:
    """Camera, pose and ground-truth metadata of one photo, read from its header only.

    Keys (None when absent): lat, lon, gps_alt_m (EXIF GPS, ground truth), rel_alt_m (DJI
    RelativeAltitude = height above the take-off point), abs_alt_m, gimbal_/flight_ yaw/pitch/
    roll_deg, focal_mm, focal_35mm, focal_plane_xres, focal_plane_unit, exif_width, make, model,
    datetime (ISO 8601), orientation, width/height (as displayed, after EXIF Orientation),
    raw_width/raw_height (as stored), format, has_exif (bool).
    Raises FrameError(UNREADABLE) when the file cannot be opened as an image.
    """
    path = Path(path)
    try:
        with Image.open(path) as img:
            exif = img.getexif()
            ifd = exif.get_ifd(_IFD_EXIF)
            gps = exif.get_ifd(_IFD_GPS)
            xmp = parse_xmp(_xmp_packet(img, path))
            raw_w, raw_h = img.size
            fmt = img.format
    except _IMAGE_ERRORS as exc:
        raise _unreadable(path, exc) from None
    orientation = int(_num(exif.get(_ORIENTATION)) or 1)
    swap = orientation in (5, 6, 7, 8)  # rotated 90 degrees when displayed
    lat = _dms(gps.get(2), gps.get(1)) if gps else None
    lon = _dms(gps.get(4), gps.get(3)) if gps else None
    if lat == 0.0 and lon == 0.0:  # receivers without a fix write 0, 0
        lat = lon = None
    if lat is None and lon is None and xmp["xmp_lat"] is not None:
        lat, lon = xmp["xmp_lat"], xmp["xmp_lon"]
    gps_alt = _num(gps.get(6)) if gps else None
    if gps_alt is not None and gps.get(5) in (1, b"\x01"):
        gps_alt = -gps_alt  # below sea level
    has_exif = bool(ifd) or bool(gps) or _text(exif.get(_MODEL)) is not None
    meta = dict(
        lat=lat, lon=lon, gps_alt_m=gps_alt,
        focal_mm=_num(ifd.get(_FOCAL)), focal_35mm=_num(ifd.get(_FOCAL_35)),
        focal_plane_xres=_num(ifd.get(_FP_XRES)), focal_plane_unit=_num(ifd.get(_FP_UNIT)),
        exif_width=_num(ifd.get(_EXIF_W)),
        make=_text(exif.get(_MAKE)), model=_text(exif.get(_MODEL)),
        datetime=_iso_time(_text(ifd.get(_DT_ORIGINAL)) or _text(exif.get(_DATETIME)),
                           _text(ifd.get(_OFFSET_ORIGINAL)),
                           _text(ifd.get(_SUBSEC_ORIGINAL)) if ifd.get(_DT_ORIGINAL) else None),
        orientation=orientation,
        width=raw_h if swap else raw_w, height=raw_w if swap else raw_h,
        raw_width=raw_w, raw_height=raw_h, format=fmt, has_exif=has_exif,
    )
    meta.update({k: v for k, v in xmp.items() if not k.startswith("xmp_")})
    meta.update(_principal_point(meta))
    return meta


def _principal_point(meta: dict) -> dict:
    """cx_px, cy_px, distortion of the stored image from DJI XMP calibration (orientation 1
    only: a rotated display would need them rotated too); {} when absent."""
    if meta["orientation"] != 1:
        return {}
    w, h = meta["raw_width"], meta["raw_height"]
    out: dict = {}
    dw = meta.get("dewarp")
    if meta.get("optical_center_x") is not None and meta.get("optical_center_y") is not None:
        out["cx_px"], out["cy_px"] = meta["optical_center_x"], meta["optical_center_y"]
    elif dw is not None:
        out["cx_px"], out["cy_px"] = (w - 1) / 2 + dw[2], (h - 1) / 2 + dw[3]
    if dw is not None:
        out["distortion"] = tuple(dw[4:9])
    return out


def camera_focal_px(meta: dict) -> Optional[float]:
    """Focal length in pixels of the stored image (orientation-independent), None when unknown.

    Order: DJI XMP CalibratedFocalLength, DewarpData fx; focal length + known sensor width of
    the camera Model; focal length + EXIF FocalPlaneXResolution; 35 mm-equivalent focal length (diagonal-based, 43.27 mm).
    """
    w, h = meta.get("raw_width"), meta.get("raw_height")
    if not w or not h:
        return None
    scale = w / meta["exif_width"] if meta.get("exif_width") else 1.0  # resized copies
    if meta.get("calibrated_focal_px"):
        return meta["calibrated_focal_px"] * scale
    if meta.get("dewarp"):
        return meta["dewarp"][0] * scale
    f_mm = meta.get("focal_mm")
    model = (meta.get("model") or "").upper()
    if f_mm and model in SENSOR_WIDTH_MM:
        return f_mm * w / SENSOR_WIDTH_MM[model]
    res, unit = meta.get("focal_plane_xres"), _UNIT_MM.get(int(meta.get("focal_plane_unit") or 0))
    if f_mm and res and unit:
        return f_mm * res / unit * scale
    f35 = meta.get("focal_35mm")
    if f35:
        return f35 * math.hypot(w, h) / FULL_FRAME_DIAGONAL_MM
    return None


def camera_hfov(meta: dict) -> Optional[float]:
    """Horizontal field of view (degrees) of the image as displayed, None when unknown."""
    f_px = camera_focal_px(meta)
    width = meta.get("width")
    if not f_px or not width:
        return None
    fov = math.degrees(2 * math.atan(width / (2 * f_px)))
    return fov if 1.0 < fov < 179.0 else None


# --------------------------------------------------------------------------- images


def _tail_ok(path: Path, fmt: Optional[str]) -> Optional[bool]:
    """Cheap truncation test from the file's last bytes; None when the format has no end marker."""
    if fmt not in ("JPEG", "MPO", "PNG"):
        return None
    with open(path, "rb") as f:
        f.seek(0, 2)
        f.seek(max(0, f.tell() - 64))
        tail = f.read().rstrip(b"\x00\r\n\t ")  # some writers pad after the end marker
    return tail.endswith(b"\xff\xd9") if fmt in ("JPEG", "MPO") else b"IEND" in tail[-12:]


def check_complete(path: Path) -> None:
    """Raise FrameError(UNREADABLE) if the image is truncated or does not decode.

    A file whose end marker is in place is accepted without decoding; otherwise (or for formats
    without one) a reduced-size decode decides, so real trailing junk does not reject a photo.
    """
    try:
        with Image.open(path) as img:
            if _tail_ok(path, img.format):
                return
            img.draft("RGB", (max(1, img.width // 8), max(1, img.height // 8)))
            img.load()
    except _IMAGE_ERRORS as exc:
        raise _unreadable(path, exc) from None


def load_photo(frame: Frame, max_side: Optional[int] = None) -> np.ndarray:
    """The photo's pixels as (H, W, 3) uint8 RGB, EXIF Orientation applied.

    max_side: downscale so the longer side is at most this many pixels; JPEGs are then decoded
    at a reduced DCT scale (Pillow draft) first, which makes 4000 px photos cheap.
    Raises FrameError(UNREADABLE) for a missing, truncated or undecodable file.
    """
    path = Path(frame.path)
    try:
        with Image.open(path) as img:
            img.seek(0)  # MPO / multi-page TIFF: the main image
            w, h = img.size
            scale = 1.0
            if max_side is not None and max(w, h) > max_side:
                scale = max_side / max(w, h)
                if img.format in ("JPEG", "MPO"):  # largest DCT reduction still >= the target
                    img.draft("RGB", (max(1, int(w * scale)), max(1, int(h * scale))))
            swap = img.getexif().get(_ORIENTATION) in (5, 6, 7, 8)  # displayed rotated 90 deg
            img.load()
            img = _to_rgb(ImageOps.exif_transpose(img))
            if scale < 1.0:
                ow, oh = (h, w) if swap else (w, h)
                size = (max(1, round(ow * scale)), max(1, round(oh * scale)))
                if img.size != size:
                    img = img.resize(size, Image.Resampling.BILINEAR, reducing_gap=2.0)
            arr = np.asarray(img, dtype=np.uint8)
    except _IMAGE_ERRORS as exc:
        raise _unreadable(path, exc) from None
    return np.ascontiguousarray(arr)


def _to_rgb(img: Image.Image) -> Image.Image:
    if img.mode == "RGB":
        return img
    if img.mode.startswith("I;16"):  # 16-bit grey: keep the top byte
        grey = (np.asarray(img, dtype=np.uint16) >> 8).astype(np.uint8)
        return Image.fromarray(grey, "L").convert("RGB")
    return img.convert("RGB")


# --------------------------------------------------------------------------- flights


def natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


# Displayed camera axes in stored camera axes, per EXIF Orientation (x right, y down, z optical).
_ORIENTATION_AXES = {
    3: np.diag([-1.0, -1.0, 1.0]),
    6: np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
    8: np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
}


def photo_attitude(meta: dict) -> tuple[Optional[float], Optional[float], Optional[float]]:
    """(yaw, roll, pitch) of the image as displayed, mapdb convention, from DJI XMP gimbal angles
    (flight yaw when the gimbal's is absent); None where unknown. Without a gimbal pitch the
    camera is assumed nadir-looking (roll and pitch unknown)."""
    yaw = meta["gimbal_yaw_deg"] if meta["gimbal_yaw_deg"] is not None else meta["flight_yaw_deg"]
    if yaw is None:
        return None, None, None
    pitch = meta["gimbal_pitch_deg"]
    q = _ORIENTATION_AXES.get(meta["orientation"], np.eye(3))
    if pitch is None:
        return camera.attitude(camera.camera_to_enu(yaw) @ q)[0], None, None
    r = camera.from_aerospace(yaw, pitch, meta["gimbal_roll_deg"] or 0.0) @ q
    return camera.attitude(r)


def photo_frame(path: Path, name: str) -> Frame:
    """A Frame from one photo's metadata; per-frame problems become Frame.status / error."""
    try:
        meta = read_photo_metadata(path)
        check_complete(path)
    except FrameError as exc:
        logger.warning("%s", exc)
        return Frame(name=name, path=path, status=exc.status, error=str(exc))
    if not meta["has_exif"]:
        logger.warning("%s: no EXIF; altitude, yaw and field of view unknown (pass --gsd or give a "
                       "flight CSV)", path)
    alt = meta["rel_alt_m"]
    if alt is not None and alt <= 0:
        logger.warning("%s: RelativeAltitude %.1f m is not above ground; altitude unknown",
                       path, alt)
        alt = None
    yaw, roll, pitch = photo_attitude(meta)
    if roll is not None and camera.tilt_deg(roll, pitch) > MAX_TILT_DEG:
        logger.warning("%s: the camera looks %.0f deg from nadir (gimbal pitch %s); attitude "
                       "ignored", path, camera.tilt_deg(roll, pitch), meta["gimbal_pitch_deg"])
        roll = pitch = None
    return Frame(
        name=name, path=path, timestamp=meta["datetime"], alt_agl_m=alt, yaw_deg=yaw,
        roll_deg=roll, pitch_deg=pitch,
        hfov_deg=camera_hfov(meta), focal_px=camera_focal_px(meta),
        cx_px=meta.get("cx_px"), cy_px=meta.get("cy_px"), distortion=meta.get("distortion"),
        width=meta["width"], height=meta["height"], gt_lat=meta["lat"], gt_lon=meta["lon"],
    )


def list_photos(folder: Path) -> list[Path]:
    """The photos of a folder sorted by name (numbers in names compare as numbers)."""
    photos = sorted((p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_EXTS
                     and p.is_file() and not p.name.startswith(".")),  # skip macOS ._ files
                    key=lambda p: natural_key(p.name))
    if not photos:
        raise FlightError(f"{folder}: no photos ({', '.join(sorted(IMAGE_EXTS))}) in this folder; "
                          "point at the folder holding the images or at a flight CSV")
    return photos


def read_photos(folder: Path) -> list[Frame]:
    """One Frame per photo of `folder`, in name order."""
    return [photo_frame(p, p.name) for p in list_photos(folder)]
