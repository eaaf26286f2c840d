"""DJI SRT telemetry: the subtitle track DJI drones record beside each video.

Every model writes its own dialect (see the README table); the parser reads them all with one
tolerant grammar instead of one pattern per model:

- a block = an optional index line, an optional timecode `HH:MM:SS,mmm --> HH:MM:SS,mmm`, then
  telemetry lines; HTML tags (`<font ...>`) and degree signs are dropped;
- a date `YYYY-MM-DD HH:MM:SS[,mmm[,uuu]]` (also `.`-separated, single-digit fields), the
  aircraft's local time without a zone;
- `[key: value key2: value2]` brackets (Mavic 2 / Air / Mini 3 / Mavic 3 styles, including
  DJI's `longtitude`), `NAME(a, b, c)` tuples (`GPS`, `HOME`, `F.PRY`, `G.PRY`, with units
  `m`/`M`/`°`, `N/A` = no fix) and loose `key: value` / `key value` pairs (`BAROMETER:1.9`,
  `H 85.80m`, `Hb:1.9`).
A line that yields nothing, or ends in an unclosed `[` or `(` (a truncated file), is reported
in `SrtTrack.unread` with its line number; a block without timecode or date is dropped and
reported. Sample time = the subtitle's start (video seconds); files without timecodes use the
date lines, relative to the first.

`GPS(a, b, c)` order: DJI consumer models write (lon, lat, satellites); Matrice / enterprise
models, whose altitude carries an `M` unit (`GPS(36.6146,-6.1120,0.0M)`), write (lat, lon,
alt). A first value beyond +-90 is a longitude whatever the style.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Optional

import numpy as np

from mapdb.errors import FlightError
from mapdb.flight.sync import Track

logger = logging.getLogger(__name__)

_TIMECODE = re.compile(r"(\d+):(\d{2}):(\d{2})[,.](\d{1,3})\s*-->\s*(\d+):(\d{2}):(\d{2})[,.](\d{1,3})")
_DATE = re.compile(r"(\d{4})[-./](\d{1,2})[-./](\d{1,2})[ T](\d{1,2}):(\d{2}):(\d{2})"
                   r"(?:[.,:](\d{1,3}))?(?:[.,](\d{1,3}))?")
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)"
_BRACKET = re.compile(r"\[([^\[\]]*)\]")
_BRACKET_PAIR = re.compile(r"([A-Za-z_][\w.]*)\s*:\s*(" + _NUM + r"(?:/" + _NUM + r")?)")
_TUPLE = re.compile(r"([A-Za-z][\w.]*)\s*\(([^()]*)\)")
_LOOSE = re.compile(r"(?<![\w.])([A-Za-z][A-Za-z_.]*)\s*[:/ ]\s*(" + _NUM + r")")
_TAG = re.compile(r"<[^>]*>")

# output column -> source keys (lower case), first found wins
_REL_ALT = ("rel_alt", "h", "barometer", "hb")
_ABS_ALT = ("abs_alt", "altitude")
_GIMBAL = {"gimbal_pitch": "gb_pitch", "gimbal_roll": "gb_roll", "gimbal_yaw": "gb_yaw"}
COLUMNS = ("lat", "lon", "rel_alt_m", "abs_alt_m", "gimbal_pitch", "gimbal_roll", "gimbal_yaw",
           "flight_pitch", "flight_roll", "flight_yaw", "focal_35mm", "unix_s")
ANGLES = frozenset({"gimbal_yaw", "flight_yaw"})


@dataclass
class SrtTrack:
    """The telemetry of one SRT file on the video's clock (seconds)."""

    path: Path
    track: Track
    unread: list = field(default_factory=list)  # (line number, text, why)
    blocks: int = 0  # subtitle blocks in the file
    gps_order: str = ""  # 'lon,lat' / 'lat,lon' for GPS(...) tuples, '' when none
    time_source: str = "timecode"  # 'timecode' or 'date' (files without timecodes)

    @property
    def samples(self) -> int:
        return len(self.track)

    def fields(self) -> list[str]:
        return [c for c in COLUMNS if self.track.has(c)]

    def no_fix(self) -> int:
        """Samples without a position in a file that has positions (GPS 'N/A', 0, 0)."""
        lat = self.track.columns["lat"]
        return int((~np.isfinite(lat)).sum()) if np.isfinite(lat).any() else 0

    def summary(self) -> str:
        return (f"{self.path.name}: {self.samples} samples of {self.blocks} blocks, fields "
                f"{', '.join(self.fields()) or 'none'}, {self.no_fix()} without a GPS fix, "
                f"{len(self.unread)} lines not read")


def _number(text: str) -> float:
    """A number with an optional unit (m, M, deg); NaN for 'N/A' or text."""
    m = re.match(r"\s*(" + _NUM + r")", text)
    return float(m.group(1)) if m else math.nan


def _parse_line(line: str, sample: dict) -> Optional[str]:
    """Fields of one telemetry line into `sample`; returns why the line was not read, or None."""
    text = _TAG.sub(" ", line).replace("°", "").replace("\ufeff", "").strip()
    if not text:
        return None
    found = 0
    m = _DATE.search(text)
    if m:
        y, mo, d, hh, mm, ss = (int(v) for v in m.groups()[:6])
        ms, us = int((m.group(7) or "0").ljust(3, "0")), int((m.group(8) or "0").ljust(3, "0"))
        try:
            when = datetime(y, mo, d, hh, mm, ss, tzinfo=timezone.utc)
            sample["unix_s"] = when.timestamp() + ms / 1e3 + us / 1e6
            found += 1
        except ValueError:
            return f"bad date {m.group(0)!r}"
        text = text[:m.start()] + " " + text[m.end():]
    for b in _BRACKET.finditer(text):
        for key, value in _BRACKET_PAIR.findall(b.group(1)):
            sample[key.lower()] = _number(value)
            found += 1
    text = _BRACKET.sub(" ", text)
    for name, inner in _TUPLE.findall(text):
        parts = [p.strip() for p in inner.split(",")]
        sample[name.upper()] = ([_number(p) for p in parts], bool(re.search(r"\dM\s*$", inner)))
        found += 1
    text = _TUPLE.sub(" ", text)
    for key, value in _LOOSE.findall(text):
        sample.setdefault(key.lower(), _number(value))
        found += 1
    if "[" in text or "(" in text:
        return "truncated (unclosed bracket)"
    return None if found else "no telemetry field"


def _blocks(lines: list[str]):
    """(first line number, [(line number, text)]) per blank-line separated block."""
    block: list = []
    for i, line in enumerate(lines, 1):
        if line.strip():
            block.append((i, line))
        elif block:
            yield block
            block = []
    if block:
        yield block


def _gps_order(tuples: list[tuple[list[float], bool]]) -> str:
    if not tuples:
        return ""
    if any(abs(v[0]) > 90 for v, _ in tuples if len(v) >= 2 and np.isfinite(v[0])):
        return "lon,lat"
    if any(abs(v[1]) > 90 for v, _ in tuples if len(v) >= 2 and np.isfinite(v[1])):
        return "lat,lon"
    return "lat,lon" if any(unit_m for _, unit_m in tuples) else "lon,lat"


def _first(sample: dict, keys) -> float:
    return next((sample[k] for k in keys if k in sample and np.isfinite(sample[k])), math.nan)


def _columns(sample: dict, order: str) -> dict:
    """The SRT sample's raw keys -> output columns (NaN where absent)."""
    out = {c: math.nan for c in COLUMNS}
    out["lat"] = sample.get("latitude", math.nan)
    out["lon"] = sample.get("longitude", sample.get("longtitude", math.nan))
    gps = sample.get("GPS")
    if gps is not None and len(gps[0]) >= 2 and not np.isfinite(out["lat"]):
        a, b = gps[0][0], gps[0][1]
        out["lat"], out["lon"] = (a, b) if order == "lat,lon" else (b, a)
        if gps[1] and len(gps[0]) >= 3:
            out["abs_alt_m"] = gps[0][2]
    if out["lat"] == 0 and out["lon"] == 0:  # no fix
        out["lat"] = out["lon"] = math.nan
    out["rel_alt_m"] = _first(sample, _REL_ALT)
    if not np.isfinite(out["abs_alt_m"]):
        out["abs_alt_m"] = _first(sample, _ABS_ALT)
    for prefix, key in (("gimbal", "G.PRY"), ("flight", "F.PRY")):
        pry = sample.get(key)
        if pry is not None and len(pry[0]) >= 3:
            out[f"{prefix}_pitch"], out[f"{prefix}_roll"], out[f"{prefix}_yaw"] = pry[0][:3]
    for col, key in _GIMBAL.items():
        if not np.isfinite(out[col]) and key in sample:
            out[col] = sample[key]
    f = sample.get("focal_len", math.nan)
    out["focal_35mm"] = f / 10.0 if f >= 100 else f  # 240 = 24.0 mm (35 mm equivalent)
    out["unix_s"] = sample.get("unix_s", math.nan)
    return out


def parse_srt_text(text: str, path: Path) -> SrtTrack:
    """Parse the text of an SRT file (see the module docstring)."""
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    unread: list = []
    raw: list[tuple[Optional[float], dict]] = []
    n_blocks = 0
    for block in _blocks(lines):
        n_blocks += 1
        items = list(block)
        if items and re.fullmatch(r"\s*\ufeff?\d+\s*", items[0][1]):
            items = items[1:]  # the subtitle index
        t = None
        m = _TIMECODE.search(items[0][1]) if items else None
        if m:
            h, mi, sec, frac = m.group(1), m.group(2), m.group(3), m.group(4)
            t = int(h) * 3600 + int(mi) * 60 + int(sec) + int(frac.ljust(3, "0")) / 1e3
            items = items[1:]
        sample: dict = {}
        for n, line in items:
            why = _parse_line(line, sample)
            if why:
                unread.append((n, line.strip()[:120], why))
        if not items:
            unread.append((block[0][0], block[-1][1].strip()[:120], "block without telemetry"))
            continue
        raw.append((t, sample))
        last_line = block[-1][0]
    if len(raw) >= 2 and set(raw[-2][1]) - set(raw[-1][1]):  # the file was cut in its last block
        missing = sorted(set(raw[-2][1]) - set(raw[-1][1]))
        unread.append((last_line, "", f"last block truncated: no {', '.join(missing)}"))
    return _track(path, raw, unread, n_blocks)


def _track(path: Path, raw: list, unread: list, n_blocks: int) -> SrtTrack:
    order = _gps_order([s["GPS"] for _, s in raw if "GPS" in s])
    rows = [(t, _columns(s, order)) for t, s in raw]
    source = "timecode"
    if rows and all(t is None for t, _ in rows):  # no timecodes: times from the date lines
        dates = [c["unix_s"] for _, c in rows if np.isfinite(c["unix_s"])]
        source = "date"
        rows = [((c["unix_s"] - dates[0]) if dates and np.isfinite(c["unix_s"]) else None, c)
                for _, c in rows]
    kept = [(t, c) for t, c in rows if t is not None]
    if len(kept) < len(rows):
        unread.append((0, "", f"{len(rows) - len(kept)} blocks without a time (no timecode or "
                       "date): dropped"))
    t = np.array([t for t, _ in kept], np.float64)
    cols = {c: np.array([r[c] for _, r in kept], np.float64) for c in COLUMNS}
    return SrtTrack(path, Track(t, cols, ANGLES), unread, n_blocks, order, source)


def read_srt(path: Path) -> SrtTrack:
    """Parse a DJI SRT file; FlightError when it cannot be read or holds no telemetry at all."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8-sig", errors="replace")
    except OSError as exc:
        raise FlightError(f"{path}: cannot read the SRT ({exc})") from None
    srt = parse_srt_text(text, path)
    if srt.samples == 0:
        raise FlightError(f"{path}: no telemetry samples in this SRT ({len(srt.unread)} lines not "
                          "read); give the SRT the drone wrote with the video, or run without it")
    if srt.unread:
        first = "; ".join(f"line {n}: {why}" for n, _, why in srt.unread[:3])
        logger.warning("%s: %d lines not read (%s%s)", path, len(srt.unread), first,
                       ", ..." if len(srt.unread) > 3 else "")
    logger.info("%s", srt.summary())
    return srt
