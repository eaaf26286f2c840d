"""What a query writes: fixes.csv (streamed, resumable), GeoJSON / KML / GPX tracks, a summary.

fixes.csv (`schemas/fixes.schema.json`) is written as the flight goes: the header first, then
one row per frame, flushed, so an interrupted query keeps every fix it made and `--resume`
continues after the last complete row. Tracks are written whole, atomically (beside, then
renamed), from every row, at the end or on interruption.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path
from typing import Iterable, Mapping, Optional
from xml.sax.saxutils import escape

import numpy as np

from mapdb.errors import InputError
from mapdb.types import Fix, Position, Status

FIX_COLUMNS = ["image", "status", "lat", "lon", "x", "y", "crs", "yaw_deg", "inliers", "score",
               "tile", "ms_total", "alt_m", "roll_deg", "pitch_deg", "ground_lat", "ground_lon",
               "position", "sigma_e_m", "sigma_n_m", "cov_en_m2", "confidence", "alt_amsl_m"]
STAGES = ["load", "prepare", "retrieve", "rerank", "coarse", "tile", "fine", "pose"]
_DEG = "{:.8f}"


def columns(profile: bool) -> list[str]:
    return FIX_COLUMNS + ([f"ms_{s}" for s in STAGES] if profile else [])


def _num(v, fmt: str = "{}") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    return fmt.format(v)


def fix_row(fx: Fix, profile: bool = False) -> list[str]:
    """One fixes.csv row. Positions are written whenever the fix has one (an `ok` fix, or an
    `inconsistent` one kept for inspection)."""
    has = fx.lat is not None
    row = [fx.image, fx.status.value, _num(fx.lat, _DEG), _num(fx.lon, _DEG),
           _num(fx.x, "{:.3f}"), _num(fx.y, "{:.3f}"), (fx.crs or "") if has else "",
           _num(fx.yaw_deg), str(fx.inliers), _num(fx.score), str(fx.tile), _num(fx.ms_total),
           _num(fx.alt_m, "{:.2f}"), _num(fx.roll_deg, "{:.2f}"), _num(fx.pitch_deg, "{:.2f}"),
           _num(fx.ground_lat, _DEG), _num(fx.ground_lon, _DEG),
           fx.position.value if fx.position is not None else "",
           _num(fx.sigma_e_m, "{:.2f}"), _num(fx.sigma_n_m, "{:.2f}"),
           _num(fx.cov_en_m2, "{:.3f}"), _num(fx.confidence, "{:.3f}"),
           _num(fx.alt_amsl_m, "{:.2f}")]
    if profile:
        row += [str(round(fx.ms.get(s, 0.0), 1)) for s in STAGES]
    return row


def _float(text: str) -> Optional[float]:
    return float(text) if text.strip() else None


def parse_fix(row: dict) -> Fix:
    """A Fix back from a fixes.csv row (resume); stage timings are not kept."""
    try:
        pos = row.get("position") or ""
        return Fix(
            row["image"], Status(row["status"]), lat=_float(row["lat"]), lon=_float(row["lon"]),
            x=_float(row["x"]), y=_float(row["y"]), crs=row["crs"] or None,
            yaw_deg=_float(row["yaw_deg"]), inliers=int(row["inliers"] or 0),
            score=float(row["score"] or 0), tile=int(row["tile"] or -1),
            ms_total=float(row["ms_total"] or 0), alt_m=_float(row["alt_m"]),
            roll_deg=_float(row["roll_deg"]), pitch_deg=_float(row["pitch_deg"]),
            ground_lat=_float(row["ground_lat"]), ground_lon=_float(row["ground_lon"]),
            position=Position(pos) if pos else None, sigma_e_m=_float(row["sigma_e_m"]),
            sigma_n_m=_float(row["sigma_n_m"]), cov_en_m2=_float(row["cov_en_m2"]),
            confidence=_float(row["confidence"]), alt_amsl_m=_float(row["alt_amsl_m"]))
    except (KeyError, ValueError) as exc:
        raise InputError(f"bad fixes.csv row {row.get('image')!r} ({exc})") from None


class FixWriter:
    """fixes.csv as the flight goes. With `resume`, the rows already in the file are kept (a
    torn last line from a kill is dropped) and `done` names their frames."""

    def __init__(self, path: Path, profile: bool = False, resume: bool = False) -> None:
        self.path = Path(path)
        self.profile = profile
        self.rows: list[Fix] = []
        if resume and self.path.is_file() and self.path.stat().st_size > 0:
            self.rows = self._read_existing()
            self._f = open(self.path, "a", newline="", encoding="utf-8")
        else:
            self._f = open(self.path, "w", newline="", encoding="utf-8")
            self._write(columns(profile))
        self.done = {f.image for f in self.rows}

    def _read_existing(self) -> list[Fix]:
        data = self.path.read_bytes()
        if not data.endswith(b"\n"):  # a row cut by a kill: drop it, redo that frame
            data = data[:data.rfind(b"\n") + 1]
            with open(self.path, "r+b") as f:
                f.truncate(len(data))
        reader = csv.DictReader(io.StringIO(data.decode("utf-8")))
        if reader.fieldnames != columns(self.profile):
            raise InputError(f"{self.path}: written with other columns than this query writes "
                             f"(with{'out' if not self.profile else ''} --profile?); resume "
                             "with the same options or start over with --overwrite")
        return [parse_fix(r) for r in reader]

    def _write(self, cells: list[str]) -> None:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(cells)
        self._f.write(buf.getvalue())
        self._f.flush()

    def write(self, fix: Fix) -> None:
        self._write(fix_row(fix, self.profile))
        self.rows.append(fix)

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()

    def __enter__(self) -> "FixWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_fixes(fixes: Iterable[Fix], path: Path, profile: bool = False) -> None:
    """fixes.csv of a whole list of fixes, atomically (written beside, then renamed)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with FixWriter(tmp, profile) as w:
        for fx in fixes:
            w.write(fx)
    tmp.replace(path)


# -- what the flight learned ------------------------------------------------------------------
def learned_path(fixes_path: Path) -> Path:
    p = Path(fixes_path)
    return p.parent / f"{p.name}.learned.jsonl"  # (a folder given as -o is refused elsewhere)


def _row_key(fix: Fix) -> list[str]:
    """What ties a learned line to its fixes.csv row: image, status and position as written."""
    return fix_row(fix)[:6]


def _valid(learned) -> bool:
    def floats(v, n=None):
        return isinstance(v, list) and (n is None or len(v) == n) and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
            for x in v)

    return isinstance(learned, dict) and bool(learned) and set(learned) <= {"kappa", "tilt"} \
        and ("kappa" not in learned or floats(learned["kappa"], 6)) \
        and ("tilt" not in learned or floats(learned["tilt"]))


class LearnedLog:
    """Beside fixes.csv, `<fixes>.learned.jsonl`: per `ok` fix, what the pose learned from it
    (the flight's kappa and tilt-regime evidence, which no fixes.csv column holds), one JSON
    line, flushed before the fix's row. `--resume` reads it back so the flight goes on as if
    never stopped; without it (deleted, or another mapdb) they restart from the calibrated
    values. Each line names its row (image, status, position as written), so a line whose row
    is not the kept one (a frame re-run after a kill, a fixes.csv another run rewrote) is never
    used, and a resume rewrites the file with the kept rows' lines only. The file appears only
    once something is learned; a fresh run removes an old one."""

    def __init__(self, fixes_path: Path, resume: bool = False, kept: Iterable[Fix] = ()) -> None:
        self.path = learned_path(fixes_path)
        self.seen: dict[str, dict] = {}
        self._f = None
        if resume and self.path.is_file():
            lines = self._read()
            keys = {}
            for fix in kept:
                got = lines.get(fix.image)
                if got is not None and got[0] == _row_key(fix):
                    self.seen[fix.image], keys[fix.image] = got[1], got[0]
            self._rewrite(keys)
        else:
            self.path.unlink(missing_ok=True)

    def _read(self) -> dict[str, tuple[list, dict]]:
        out = {}
        for line in self.path.read_text("utf-8", errors="replace").splitlines():
            try:  # a damaged or torn line: that fix's evidence is lost, not the flight
                rec = json.loads(line)
                if _valid(rec["learned"]) and isinstance(rec["row"], list):
                    out[str(rec["image"])] = ([str(v) for v in rec["row"]], rec["learned"])
            except (ValueError, KeyError, TypeError):
                continue
        return out

    def _rewrite(self, keys: dict) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w", encoding="utf-8") as f:
            for image, learned in self.seen.items():
                f.write(self._line(image, keys[image], learned))
        tmp.replace(self.path)

    @staticmethod
    def _line(image: str, row: list, learned: dict) -> str:
        return json.dumps({"image": image, "row": row, "learned": learned}) + "\n"

    def get(self, image: str) -> Optional[dict]:
        return self.seen.get(image)

    def write(self, fix: Fix, learned: Optional[dict]) -> None:
        """The evidence of `fix`, before its row is written."""
        if not learned:
            return
        if self._f is None:
            self._f = open(self.path, "a", encoding="utf-8")
        self._f.write(self._line(fix.image, _row_key(fix), learned))
        self._f.flush()

    def close(self) -> None:
        if self._f is not None and not self._f.closed:
            self._f.close()

    def __enter__(self) -> "LearnedLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- the filtered track ----------------------------------------------------------------------
TRACK_COLUMNS = ["image", "t", "state", "x", "y", "lat", "lon", "vx_mps", "vy_mps", "sigma_e_m",
                 "sigma_n_m", "cov_en_m2"]


class TrackWriter:
    """track.csv (`--track`): the flight's filtered position after each frame, with its
    covariance, in the working CRS and WGS84; empty cells while the track is not locked. A
    separate output: fixes.csv stays one measured fix per frame. Without a path, nothing."""

    def __init__(self, path: Optional[Path], crs, resume: bool = False) -> None:
        self.crs = crs
        self._f = None
        if path is None:
            return
        path = Path(path)
        keep = resume and path.is_file() and path.stat().st_size > 0
        self._f = open(path, "a" if keep else "w", newline="", encoding="utf-8")
        if not keep:
            self._write(TRACK_COLUMNS)

    def _write(self, cells: list) -> None:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(cells)
        self._f.write(buf.getvalue())
        self._f.flush()

    def write(self, image: str, flight) -> None:
        if self._f is None:
            return
        from mapdb import geo

        tr = flight.track
        t = "" if flight.t_last is None else f"{flight.t_last:.3f}"
        if not tr.locked:
            self._write([image, t, tr.state.value] + [""] * (len(TRACK_COLUMNS) - 3))
            return
        x, y, vx, vy = (float(v) for v in tr.x)
        lon, lat = (float(v[0]) for v in geo.to_lonlat([x], [y], self.crs))
        p = tr.p
        self._write([image, t, tr.state.value, f"{x:.3f}", f"{y:.3f}", _DEG.format(lat),
                     _DEG.format(lon), f"{vx:.3f}", f"{vy:.3f}", f"{math.sqrt(p[0, 0]):.2f}",
                     f"{math.sqrt(p[1, 1]):.2f}", f"{p[0, 1]:.3f}"])

    def close(self) -> None:
        if self._f is not None and not self._f.closed:
            self._f.close()

    def __enter__(self) -> "TrackWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- tracks ----------------------------------------------------------------------------------
def _atomic_write(path: Path, text: str) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def _finite(v):
    """A JSON value OGR/QGIS types cleanly: NaN/inf (not JSON) become null."""
    return None if isinstance(v, float) and not math.isfinite(v) else v


_INT_PROPS = frozenset({"inliers", "tile"})


def _props(f: Fix) -> dict:
    keys = ("yaw_deg", "inliers", "score", "tile", "x", "y", "crs", "ms_total", "alt_m",
            "roll_deg", "pitch_deg", "ground_lat", "ground_lon", "sigma_e_m", "sigma_n_m",
            "cov_en_m2", "confidence")
    out = {"image": f.image, "status": f.status.value,
           "position": f.position.value if f.position is not None else None}
    # every property keeps one JSON type across the features (ints stay ints, reals are floats),
    # so QGIS / OGR give each field one type
    out.update({k: _finite(float(v) if k not in _INT_PROPS and isinstance(v, int) else v)
                for k in keys for v in [getattr(f, k)]})
    return out


def geojson(fixes: list[Fix]) -> dict:
    """A Point per ok fix (properties: the fixes.csv columns) and the track LineString."""
    ok = [f for f in fixes if f.ok]
    features = [{"type": "Feature", "geometry": {"type": "Point", "coordinates": [f.lon, f.lat]},
                 "properties": _props(f)} for f in ok]
    if len(ok) >= 2:
        features.append({"type": "Feature", "properties": {"name": "track", "frames": len(ok)},
                         "geometry": {"type": "LineString",
                                      "coordinates": [[f.lon, f.lat] for f in ok]}})
    return {"type": "FeatureCollection", "features": features}


def write_geojson(fixes: list[Fix], path: Path) -> None:
    _atomic_write(path, json.dumps(geojson(fixes), indent=1, allow_nan=False))


def write_kml(fixes: list[Fix], path: Path) -> None:
    ok = [f for f in fixes if f.ok]
    marks = "\n".join(
        f"<Placemark><name>{escape(f.image)}</name><description>inliers {f.inliers}</description>"
        f"<Point><coordinates>{f.lon:.8f},{f.lat:.8f},0</coordinates></Point></Placemark>" for f in ok)
    line = ""
    if len(ok) >= 2:
        coords = " ".join(f"{f.lon:.8f},{f.lat:.8f},0" for f in ok)
        line = (f"<Placemark><name>track</name><LineString><tessellate>1</tessellate>"
                f"<coordinates>{coords}</coordinates></LineString></Placemark>")
    _atomic_write(path, '<?xml version="1.0" encoding="UTF-8"?>\n'
                  '<kml xmlns="http://www.opengis.net/kml/2.2"><Document><name>mapdb track</name>\n'
                  f"{marks}\n{line}\n</Document></kml>\n")


GPX_NS = "http://www.topografix.com/GPX/1/1"
MAPDB_GPX_NS = "urn:mapdb:gpx:1"  # our trkpt extensions (OGR reads them with GPX_USE_EXTENSIONS)


def _gpx_time(unix_s: float) -> str:
    from datetime import datetime, timezone

    return datetime.fromtimestamp(unix_s, timezone.utc).isoformat(timespec="milliseconds") \
        .replace("+00:00", "Z")


def _gpx_point(f: Fix, when: Optional[float]) -> str:
    """One trkpt; children in the order GPX 1.1's wptType requires (time, name, desc, ...)."""
    parts = [f'<trkpt lat="{f.lat:.8f}" lon="{f.lon:.8f}">']
    if when is not None:
        parts.append(f"<time>{_gpx_time(when)}</time>")
    parts.append(f"<name>{escape(f.image)}</name>")
    sigma = "" if f.sigma_e_m is None or f.sigma_n_m is None else \
        f", sigma {f.sigma_e_m:.1f} m E / {f.sigma_n_m:.1f} m N"
    parts.append(f"<desc>inliers {f.inliers}{sigma}</desc>")
    ext = {"inliers": f.inliers, "yaw_deg": f.yaw_deg, "alt_m": f.alt_m, "sigma_e_m": f.sigma_e_m,
           "sigma_n_m": f.sigma_n_m, "confidence": f.confidence}
    ext_xml = "".join(f"<mapdb:{k}>{v}</mapdb:{k}>" for k, v in ext.items()
                      if v is not None and (not isinstance(v, float) or math.isfinite(v)))
    parts.append(f"<extensions>{ext_xml}</extensions></trkpt>")
    return "".join(parts)


def utc_times(frames: Iterable) -> dict[str, float]:
    """{frame name: UNIX seconds} of the frames whose timestamp names its UTC offset (ISO 8601
    with 'Z' or +hh:mm); a zone-less time (photo EXIF) is left out rather than guessed."""
    from datetime import datetime

    out = {}
    for fr in frames:
        try:
            d = datetime.fromisoformat(str(fr.timestamp).replace("Z", "+00:00"))
        except ValueError:
            continue
        if d.tzinfo is not None:
            out[fr.name] = d.timestamp()
    return out


def write_gpx(fixes: list[Fix], path: Path, times: Optional[Mapping[str, float]] = None) -> None:
    """A GPX 1.1 track of the ok fixes. `times`: image -> capture time (UNIX seconds, UTC) for
    the points' <time>; points without one have none (GPX times must be UTC, and photo EXIF
    times are usually local without a zone). No <ele>: a fix's height is above the map, not
    the geoid."""
    times = times or {}
    pts = "\n".join(_gpx_point(f, times.get(f.image)) for f in fixes if f.ok)
    _atomic_write(path, '<?xml version="1.0" encoding="UTF-8"?>\n'
                  f'<gpx version="1.1" creator="mapdb" xmlns="{GPX_NS}" '
                  f'xmlns:mapdb="{MAPDB_GPX_NS}">\n'
                  "<metadata><name>mapdb track</name></metadata>\n"
                  f"<trk><name>mapdb track</name><trkseg>\n{pts}\n</trkseg></trk>\n</gpx>\n")


def write_tracks(fixes: list[Fix], geojson_path: Optional[Path] = None,
                 kml_path: Optional[Path] = None, gpx_path: Optional[Path] = None,
                 times: Optional[Mapping[str, float]] = None) -> None:
    if geojson_path is not None:
        write_geojson(fixes, geojson_path)
    if kml_path is not None:
        write_kml(fixes, kml_path)
    if gpx_path is not None:
        write_gpx(fixes, gpx_path, times)


# -- summary ---------------------------------------------------------------------------------
def format_summary(result, profile: bool = False) -> str:
    """A few lines for the terminal from a `QueryResult`: how many frames were localized, how
    fast (frames this run localized), what failed, and the mean stage times with `profile`."""
    fixes, seconds = result.fixes, result.seconds
    n_ok = sum(f.ok for f in fixes)
    lines = [f"{result.fixes_path}: {n_ok}/{len(fixes)} frames localized in {seconds:.1f} s "
             f"({result.frames_run / max(seconds, 1e-9):.2f} frames/s)"]
    bad: dict = {}
    for f in fixes:
        if not f.ok:
            bad[f.status.value] = bad.get(f.status.value, 0) + 1
    if bad:
        lines.append("not localized: " + ", ".join(f"{k} {v}" for k, v in sorted(bad.items())))
    timed = [f for f in fixes if f.ms]
    if profile and timed:
        per = {s: np.mean([f.ms.get(s, 0.0) for f in timed]) for s in STAGES}
        total = np.mean([f.ms_total for f in timed])
        lines.append("mean ms/frame: " + ", ".join(f"{s} {v:.0f}" for s, v in per.items())
                     + f", total {total:.0f}")
    return "\n".join(lines)
