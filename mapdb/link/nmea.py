"""Fixes as NMEA 0183 GGA + RMC sentences, for receivers that want a GPS.

Targets (`--nmea`): `udp:HOST:PORT` (one datagram per fix, both sentences), or a serial port
`/dev/ttyUSB0[:BAUD]` / `serial:/dev/ttyUSB0:BAUD` / `COM3[:BAUD]` (pyserial; default 9600
baud). Talker GP; time = the frame's capture time (UTC); GGA quality 1 (a GPS fix, what
receivers expect; `quality=6` says 'estimated'), a nominal satellite count (10, as GPS_INPUT's:
an EKF inflates a GPS with few), HDOP = accuracy / 5 m, altitude
above MSL only when the map surface's height is given (`--ground-amsl`) or the pack's DEM gives
the camera's (`alt_amsl_m`); RMC status A, mode A, speed and course
empty (a single fix does not measure them). Only ok fixes are sent: a receiver sees a gap, not
a made-up position, when a frame cannot be localized. A failed write is logged, never raised.
"""

from __future__ import annotations

import logging
import socket
import time
from datetime import datetime, timezone
from typing import Optional

from mapdb.link.mavlink import (ERROR_LOG_S, HDOP_UERE_M, NOMINAL_SATELLITES, LinkError,
                                horizontal_accuracy)
from mapdb.types import Fix

logger = logging.getLogger(__name__)

DEFAULT_BAUD = 9600


def checksum(body: str) -> str:
    """XOR of the characters between '$' and '*', two upper-case hex digits."""
    c = 0
    for ch in body.encode("ascii"):
        c ^= ch
    return f"{c:02X}"


def sentence(body: str) -> str:
    return f"${body}*{checksum(body)}\r\n"


def _dm(value: float, deg_digits: int, pos: str, neg: str) -> tuple[str, str]:
    """ddmm.mmmmm (or dddmm.mmmmm) and hemisphere of a signed angle in degrees."""
    a = abs(value)
    deg = int(a)
    minutes = round((a - deg) * 60.0, 5)
    if minutes >= 60.0:  # rounding carried into the next degree
        deg, minutes = deg + 1, 0.0
    return f"{deg:0{deg_digits}d}{minutes:08.5f}", (pos if value >= 0 else neg)


def _utc(unix_s: float) -> datetime:
    return datetime.fromtimestamp(unix_s, timezone.utc)


def gga(fix: Fix, unix_s: float, accuracy_m: float, alt_msl_m: Optional[float] = None,
        quality: int = 1, satellites: int = NOMINAL_SATELLITES) -> str:
    t = _utc(unix_s)
    lat, ns = _dm(fix.lat, 2, "N", "S")
    lon, ew = _dm(fix.lon, 3, "E", "W")
    alt = "" if alt_msl_m is None else f"{alt_msl_m:.1f}"
    body = (f"GPGGA,{t:%H%M%S}.{t.microsecond // 10000:02d},{lat},{ns},{lon},{ew},{quality},{satellites:02d},"
            f"{accuracy_m / HDOP_UERE_M:.1f},{alt},{'M' if alt else ''},,,,")
    return sentence(body)


def rmc(fix: Fix, unix_s: float) -> str:
    t = _utc(unix_s)
    lat, ns = _dm(fix.lat, 2, "N", "S")
    lon, ew = _dm(fix.lon, 3, "E", "W")
    body = (f"GPRMC,{t:%H%M%S}.{t.microsecond // 10000:02d},A,{lat},{ns},{lon},{ew},,,"
            f"{t:%d%m%y},,,A")
    return sentence(body)


def sentences(fix: Fix, unix_s: float, unknown_accuracy_m: float = 25.0,
              ground_amsl_m: Optional[float] = None, quality: int = 1,
              satellites: int = NOMINAL_SATELLITES) -> str:
    """GGA + RMC of an ok fix."""
    alt = fix.alt_amsl_m if ground_amsl_m is None or fix.alt_m is None \
        else ground_amsl_m + fix.alt_m  # else the DEM pack's height of the camera, if any
    acc = horizontal_accuracy(fix, unknown_accuracy_m)
    return gga(fix, unix_s, acc, alt, quality, satellites) + rmc(fix, unix_s)


def parse_target(target: str) -> tuple[str, str, int]:
    """('udp', host, port) or ('serial', device, baud) of a --nmea target."""
    if target.startswith("udp:"):
        host, _, port = target[4:].rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise LinkError(f"--nmea {target}: expected udp:HOST:PORT with a port 1-65535")
        return "udp", host, int(port)
    dev = target[len("serial:"):] if target.startswith("serial:") else target
    head, sep, baud = dev.rpartition(":")
    if sep and baud.isdigit() and head:
        return "serial", head, int(baud)
    return "serial", dev, DEFAULT_BAUD


class NmeaOut:
    """An open NMEA target; `send(fix, capture_s)` writes GGA + RMC."""

    def __init__(self, target: str, unknown_accuracy_m: float = 25.0,
                 ground_amsl_m: Optional[float] = None, quality: int = 1,
                 satellites: int = NOMINAL_SATELLITES) -> None:
        self.target, self.satellites = target, satellites
        self.kind, where, n = parse_target(target)
        self.unknown_accuracy_m, self.ground_amsl_m, self.quality = \
            unknown_accuracy_m, ground_amsl_m, quality
        self.sent = self.errors = 0
        self._last_error_log = 0.0
        if self.kind == "udp":
            try:
                self._addr = (socket.gethostbyname(where), n)
            except OSError as exc:
                raise LinkError(f"--nmea {target}: cannot resolve host {where!r} ({exc})") from None
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        else:
            import serial

            try:
                self._port = serial.Serial(where, n, timeout=0, write_timeout=0.5)
            except (serial.SerialException, ValueError, OSError) as exc:
                raise LinkError(f"--nmea {target}: cannot open serial port {where} at {n} baud "
                                f"({exc}); check the device and that nothing else holds it") \
                    from None
        logger.info("NMEA %s: GGA + RMC per fix", target)

    def send(self, fix: Fix, capture_s: float) -> bool:
        if not fix.ok or fix.lat is None:
            return False
        data = sentences(fix, capture_s, self.unknown_accuracy_m, self.ground_amsl_m,
                         self.quality, self.satellites).encode("ascii")
        try:
            if self.kind == "udp":
                self._sock.sendto(data, self._addr)
            else:
                self._port.write(data)
        except Exception as exc:  # receiver gone, port unplugged: the localization goes on
            self.errors += 1
            now = time.monotonic()
            if now - self._last_error_log > ERROR_LOG_S:
                self._last_error_log = now
                logger.warning("NMEA %s: write failed (%s); localization goes on", self.target, exc)
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        try:
            (self._sock if self.kind == "udp" else self._port).close()
        except Exception:  # closing a dead port is not worth an error
            pass


__all__ = ["NmeaOut", "checksum", "gga", "parse_target", "rmc", "sentence", "sentences"]
