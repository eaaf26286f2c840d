"""Score fixes.csv against a flight's ground truth: the paper's metrics and the ones a user needs.

Pure functions over plain records (dicts); no model, torch, faiss or h5py import, so evaluation
runs anywhere the fixes and the flight are.

Definitions (He et al., AerialVL, as used by the paper's Tables I-III):
- a frame's error is the geodesic distance (WGS84) between its fix and its ground truth;
- success: error < SUCCESS_M (25 m); drift: error > DRIFT_M (50 m); silent drift: a drift whose
  true position lies outside the fix's own 99 % ellipse (or that carries no covariance): wrong
  without saying so;
- the paper's success rate and mean localization error (MLE) are computed *within the non-drift
  frames*, i.e. frames with a fix and error <= 50 m: `sr_paper` = successes / non-drift frames,
  `mle_paper_m` = mean error of the non-drift frames. Both ignore frames without a fix and drift,
  so they can look good for a method that rarely answers;
- `sr_all` = successes / all frames (a frame without a fix or drifting counts as a failure). This is
  the figure a user relies on; report it beside the paper's.
- recall@r = fraction of all frames with error <= r metres ("within r m").
Errors are rounded to the micrometre so that boundary cases (exactly 25 or 50 m) are decided stably.
Undefined values (e.g. a success rate over zero frames) are None, never an exception.
"""

from __future__ import annotations

import csv
import json
import logging
import math
from pathlib import Path
from typing import Iterable, Optional, Sequence, Union

import numpy as np

from mapdb.errors import FlightError, InputError

logger = logging.getLogger(__name__)

SUCCESS_M = 25.0  # success: error strictly below
DRIFT_M = 50.0  # drift: error strictly above
RECALL_M = (5, 10, 25, 50)  # recall@r: error <= r
RETRIEVAL_K = (1, 5, 10)  # recall@k of candidate tiles, when candidates and true tiles are known
REQUIRED_COLUMNS = ("image", "status", "lat", "lon")
_FLOAT_COLS = ("lat", "lon", "x", "y", "yaw_deg", "score", "ms_total", "alt_m", "roll_deg",
               "pitch_deg", "ground_lat", "ground_lon", "sigma_e_m", "sigma_n_m", "cov_en_m2",
               "confidence")
CHI2_95_2D = 5.991  # a 2-D Gaussian's 95 % ellipse: Mahalanobis d^2 below this
CHI2_99_2D = 9.210  # ... its 99 % ellipse
_INT_COLS = ("inliers", "tile")

PathLike = Union[str, Path]


# ---------------------------------------------------------------------------------------- reading
def _tile_set(text: str) -> Optional[frozenset]:
    """'12' or '12;13 14' -> {12, 13, 14}; '' -> None (unknown)."""
    parts = [p for p in text.replace(",", ";").replace(" ", ";").split(";") if p.strip()]
    return frozenset(int(p) for p in parts) if parts else None


def _tile_list(text: str) -> Optional[list]:
    parts = [p for p in text.replace(",", ";").replace(" ", ";").split(";") if p.strip()]
    return [int(p) for p in parts] if parts else None


def _parse_row(raw: dict, path: Path, line: int) -> dict:
    row: dict = {k: (v or "").strip() for k, v in raw.items() if k is not None}
    try:
        for k in list(row):
            v = row[k]
            if k in _FLOAT_COLS or (k.startswith("ms_") and k != "ms_total"):
                row[k] = float(v) if v != "" else None
            elif k in _INT_COLS:
                row[k] = int(float(v)) if v != "" else None
            elif k == "gt_tile":
                row[k] = _tile_set(v)
            elif k == "candidates":
                row[k] = _tile_list(v)
    except ValueError as exc:
        raise InputError(f"{path}: line {line}: bad value ({exc}); is this a mapdb fixes.csv?") \
            from None
    return row


def read_fixes(path: PathLike) -> list[dict]:
    """Rows of a fixes.csv as dicts: numbers parsed (empty -> None), other columns kept as text.

    Optional columns understood: `gt_tile` (true tile ids, ';'-separated) and `candidates`
    (retrieved tile ids in rank order, ';'-separated) for retrieval recall.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: fixes file not found; write one with "
                         "`mapdb query PACK FLIGHT -o FIXES`")
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:  # Excel writes a BOM
            reader = csv.DictReader(f)
            cols = [c.strip() for c in reader.fieldnames or []]
            reader.fieldnames = cols
            missing = [c for c in REQUIRED_COLUMNS if c not in cols]
            if missing:
                raise InputError(f"{path}: not a fixes.csv (missing column(s) "
                                 f"{', '.join(missing)}); write one with `mapdb query`")
            return [_parse_row(r, path, i + 2) for i, r in enumerate(reader)]
    except UnicodeDecodeError:
        raise InputError(f"{path}: not UTF-8 text; is this a mapdb fixes.csv?") from None
    except csv.Error as exc:
        raise InputError(f"{path}: not a CSV file ({exc}); is this a mapdb fixes.csv?") from None


def ground_truth(flight: Path, frames: Optional[list] = None) -> dict[str, tuple[float, float]]:
    """{frame name: (lat, lon)} of the frames of a flight folder or CSV that have ground truth
    (`frames`: the flight, already read)."""
    from mapdb.flight import read_flight

    frames = read_flight(Path(flight)) if frames is None else frames
    truth = {f.name: (float(f.gt_lat), float(f.gt_lon)) for f in frames
             if f.gt_lat is not None and f.gt_lon is not None}
    if not truth:
        raise FlightError(f"{flight}: no frame has ground truth (EXIF GPS or lat/lon columns); "
                          "evaluation needs a flight with known positions")
    if len(truth) < len(frames):
        logger.info("%s: %d of %d frames have no ground truth and are not scored", flight,
                    len(frames) - len(truth), len(frames))
    return truth


def flight_times(flight: Path) -> dict[str, float]:
    """{frame name: seconds} of the frames of a flight that carry a timestamp (ISO 8601; a time
    without a zone is read as UTC, which is harmless: only differences are used)."""
    from datetime import datetime, timezone

    from mapdb.flight import read_flight

    out = {}
    for f in read_flight(Path(flight)):
        try:
            d = datetime.fromisoformat(str(f.timestamp).replace("Z", "+00:00"))
        except ValueError:
            continue
        out[f.name] = (d if d.tzinfo else d.replace(tzinfo=timezone.utc)).timestamp()
    return out


def _flight_gt_tiles(flight: Path) -> dict[str, frozenset]:
    """Optional `gt_tile` column of a flight CSV (folders have none)."""
    flight = Path(flight)
    if not flight.is_file():
        return {}
    with open(flight, newline="") as f:
        reader = csv.DictReader(f)
        if "gt_tile" not in (reader.fieldnames or []) or "image" not in (reader.fieldnames or []):
            return {}
        out = {}
        for r in reader:
            try:
                tiles = _tile_set((r.get("gt_tile") or "").strip())
            except ValueError:
                raise InputError(f"{flight}: bad gt_tile value {r.get('gt_tile')!r}; "
                                 "expected tile ids separated by ';'") from None
            if tiles is not None:
                out[(r.get("image") or "").strip()] = tiles
        return out


# ----------------------------------------------------------------------------------------- errors
def _match_names(names: Iterable[str], truth: dict) -> dict[str, str]:
    """fix image name -> truth name: exact match, else the unique truth name with that basename."""
    by_base: dict[str, list[str]] = {}
    for t in truth:
        by_base.setdefault(Path(t).name, []).append(t)
    out = {}
    for n in names:
        if n in truth:
            out[n] = n
        else:
            cand = by_base.get(Path(n).name, [])
            if len(cand) == 1:
                out[n] = cand[0]
    return out


def frame_errors(fixes: list[dict], truth: dict[str, tuple[float, float]],
                 gt_tiles: Optional[dict[str, frozenset]] = None,
                 position: str = "camera") -> list[dict]:
    """One record per ground-truth frame: the fix (if any) and its geodesic error in metres.

    Rows of `fixes` whose image has no ground truth are left out (logged). Truth frames with no row
    in `fixes` get status 'missing' and count as frames without a fix. A frame has a fix when its
    status is 'ok' and lat/lon are present; `error_m` is None otherwise.
    Keys: image, status, error_m, gt_lat, gt_lon, est_lat, est_lon, tile, ms_total, and gt_tile /
    candidates when known; with a fix, err_en (east, north metres of the fix from the truth),
    and cov_en (2 x 2, m^2) and confidence when the fix carries them.
    `position` "centre" scores the image centre's ground point (ground_lat / ground_lon, what
    the paper reports) instead of lat / lon (the camera) — both come from one fixes.csv.
    """
    from pyproj import Geod

    geod = Geod(ellps="WGS84")
    names = _match_names([str(r.get("image", "")) for r in fixes], truth)
    out, seen, unmatched = [], set(), 0
    for r in fixes:
        img = str(r.get("image", ""))
        key = names.get(img)
        if key is None:
            unmatched += 1
            continue
        if key in seen:
            logger.warning("frame %s appears twice in the fixes; scoring the first row", img)
            continue
        seen.add(key)
        gt_lat, gt_lon = truth[key]
        lat, lon = r.get("lat"), r.get("lon")
        if position == "centre" and r.get("ground_lat") is not None:
            lat, lon = r.get("ground_lat"), r.get("ground_lon")
        status = str(r.get("status") or "")
        err = None
        if status == "ok" and not valid_latlon(lat, lon):
            status = BAD_ROW  # an "ok" that says nowhere: not scored, counted
        if status == "ok":
            az, _, d = geod.inv(gt_lon, gt_lat, lon, lat)
            err = round(float(d), 6)
        rec = dict(image=img, status=status, error_m=err, gt_lat=gt_lat, gt_lon=gt_lon,
                   est_lat=lat if err is not None else None,
                   est_lon=lon if err is not None else None,
                   tile=r.get("tile"), ms_total=r.get("ms_total"))
        if err is not None:
            rec["err_en"] = (err * math.sin(math.radians(az)), err * math.cos(math.radians(az)))
            if r.get("sigma_e_m") is not None and r.get("sigma_n_m") is not None:
                c = r.get("cov_en_m2") or 0.0
                rec["cov_en"] = ((r["sigma_e_m"] ** 2, c), (c, r["sigma_n_m"] ** 2))
            if r.get("confidence") is not None:
                rec["confidence"] = r["confidence"]
        gtt = r.get("gt_tile") or (gt_tiles or {}).get(key)
        if gtt is not None:
            rec["gt_tile"] = frozenset(gtt)
        if r.get("candidates") is not None:
            rec["candidates"] = list(r["candidates"])
        out.append(rec)
    for key in sorted(set(truth) - seen):
        gt_lat, gt_lon = truth[key]
        rec = dict(image=key, status="missing", error_m=None, gt_lat=gt_lat, gt_lon=gt_lon,
                   est_lat=None, est_lon=None, tile=None, ms_total=None)
        if gt_tiles and key in gt_tiles:
            rec["gt_tile"] = gt_tiles[key]
        out.append(rec)
    if unmatched:
        logger.debug("%d fixes rows have no ground truth and are not scored", unmatched)
    return out


BAD_ROW = "bad_row"  # frame_errors' status of an "ok" row whose position is not a position


def valid_latlon(lat: Optional[float], lon: Optional[float]) -> bool:
    """A WGS84 position: both finite, |lat| <= 90, |lon| <= 180 (a fix at 0..360 is not one)."""
    return (lat is not None and lon is not None and math.isfinite(lat) and math.isfinite(lon)
            and -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0)


# ---------------------------------------------------------------------------------------- metrics
def _ratio(num: int, den: int) -> Optional[float]:
    return num / den if den else None


def _retrieval_recall(per_frame: list[dict]) -> Optional[dict]:
    """recall@k of the true tile among the candidates (or the verified tile as @1)."""
    rows = [p for p in per_frame if p.get("gt_tile")]
    if not rows:
        return None
    has_cands = any(p.get("candidates") for p in rows)
    ks = RETRIEVAL_K if has_cands else (1,)
    out = {}
    for k in ks:
        hits = 0
        for p in rows:
            cands = p.get("candidates") if has_cands else None
            if cands is None:
                cands = [p["tile"]] if p.get("tile") is not None and p["tile"] >= 0 else []
            hits += bool(set(cands[:k]) & set(p["gt_tile"]))
        out[str(k)] = hits / len(rows)
    return out


def _timing(rows: Sequence[dict]) -> dict:
    ms = [float(r["ms_total"]) for r in rows if r.get("ms_total") is not None and r["ms_total"] > 0]
    mean = float(np.mean(ms)) if ms else None
    stages = sorted({k for r in rows for k in r if k.startswith("ms_") and k != "ms_total"})
    per_stage = {}
    for k in stages:
        vals = [float(r[k]) for r in rows if r.get(k) is not None]
        if vals:
            per_stage[k[3:]] = float(np.mean(vals))
    return dict(ms_mean=mean, fps=1000.0 / mean if mean else None, ms_stages=per_stage)


def calibration(per_frame: list[dict], bins: int = 10) -> Optional[dict]:
    """How honest the fixes' uncertainty is: the fraction of fixes whose error lies inside their
    own 95 % ellipse (should be about 0.95), and the reliability of `confidence` (binned
    predicted probability of < 25 m vs the observed fraction). None when no fix carries either."""
    with_cov = [p for p in per_frame if p.get("cov_en") is not None]
    with_conf = [p for p in per_frame if p.get("confidence") is not None
                 and p.get("error_m") is not None]
    if not with_cov and not with_conf:
        return None
    d2 = []
    for p in with_cov:
        e, c = np.asarray(p["err_en"], float), np.asarray(p["cov_en"], float)
        try:
            d2.append(float(e @ np.linalg.solve(c, e)))
        except np.linalg.LinAlgError:
            continue
    out: dict = {"n_cov": len(d2),
                 "inside_95": float(np.mean(np.array(d2) < CHI2_95_2D)) if d2 else None}
    if with_conf:
        pred = np.array([p["confidence"] for p in with_conf], float)
        ok = np.array([p["error_m"] < SUCCESS_M for p in with_conf])
        out.update(n_conf=len(with_conf), reliability=reliability(pred, ok, bins),
                   brier=float(np.mean((pred - ok) ** 2)))
    return out


def silent_drift(p: dict) -> bool:
    """A drift (error > DRIFT_M) whose truth lies outside the fix's own 99 % ellipse, or that
    carries no covariance: a fix wrong without saying so."""
    if p.get("error_m") is None or p["error_m"] <= DRIFT_M:
        return False
    if p.get("cov_en") is None or p.get("err_en") is None:
        return True
    e, c = np.asarray(p["err_en"], float), np.asarray(p["cov_en"], float)
    try:
        return bool(float(e @ np.linalg.solve(c, e)) > CHI2_99_2D)
    except np.linalg.LinAlgError:
        return True


def reliability(pred: Sequence[float], correct: Sequence[bool], bins: int = 10) -> list[dict]:
    """Binned predicted probability vs observed frequency: [{lo, hi, n, predicted, observed}]
    for the non-empty bins."""
    pred, correct = np.asarray(pred, np.float64), np.asarray(correct, bool)
    edges = np.linspace(0, 1, bins + 1)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (pred >= lo) & ((pred < hi) if hi < 1 else (pred <= hi))
        if sel.any():
            out.append(dict(lo=float(lo), hi=float(hi), n=int(sel.sum()),
                            predicted=float(pred[sel].mean()), observed=float(correct[sel].mean())))
    return out


def metrics(per_frame: list[dict], fixes: Optional[list[dict]] = None) -> dict:
    """Metrics of `frame_errors` records (see the module docstring for the definitions).

    Keys: n_frames, n_fixed, n_nofix, n_missing, n_drift, n_silent, n_success, sr_all, sr_paper,
    mle_paper_m, mean_m, median_m, p90_m, recall {"5": .., "10": .., "25": .., "50": ..},
    ms_mean, fps, ms_stages, and retrieval_recall {"1": .., ...} when true tiles are known.
    Timings come from `fixes` when given (every processed frame), else from the records.
    """
    n = len(per_frame)
    errs = np.array([p["error_m"] for p in per_frame if p.get("error_m") is not None], float)
    nondrift = errs[errs <= DRIFT_M]
    n_success = int((errs < SUCCESS_M).sum())

    def stat(fn, arr):
        return float(fn(arr)) if len(arr) else None

    m = dict(
        n_frames=n,
        n_fixed=int(len(errs)),
        n_nofix=int(n - len(errs)),
        n_missing=sum(p.get("status") == "missing" for p in per_frame),
        n_drift=int((errs > DRIFT_M).sum()),
        n_silent=sum(silent_drift(p) for p in per_frame),
        n_success=n_success,
        sr_all=_ratio(n_success, n),
        sr_paper=_ratio(n_success, len(nondrift)),
        mle_paper_m=stat(np.mean, nondrift),
        mean_m=stat(np.mean, errs),
        median_m=stat(np.median, errs),
        p90_m=stat(lambda a: np.percentile(a, 90), errs),
        recall={str(r): _ratio(int((errs <= r).sum()), n) for r in RECALL_M},
    )
    m.update(_timing(fixes if fixes is not None else per_frame))
    cal = calibration(per_frame)
    if cal is not None:
        m["calibration"] = cal
    rr = _retrieval_recall(per_frame)
    if rr is not None:
        m["retrieval_recall"] = rr
    return m


# ---------------------------------------------------------------------------------------- files
def to_jsonable(obj):
    """Plain JSON types for metrics and reports: numpy scalars, paths, sets; NaN/inf -> None."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, (set, frozenset)):
        return sorted(to_jsonable(v) for v in obj)
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return None if not math.isfinite(float(obj)) else float(obj)
    return obj


def _truths(flights: list[Path], outputs: dict) -> tuple[dict, dict, dict, dict]:
    """Per flight its ground truth and tiles, and both merged over the flights (a frame in two
    flights with two positions is refused)."""
    from mapdb.flight import read_flight
    from mapdb.outputs import check_not_inputs

    truths, tiles = {}, {}
    merged: dict[str, tuple[float, float]] = {}
    gt_tiles: dict[str, frozenset] = {}
    for fl in flights:
        frames = read_flight(fl)
        check_not_inputs(outputs, [f.path for f in frames if f.path is not None],
                         what="one of the flight's photos")
        t = ground_truth(fl, frames)
        for name, ll in t.items():
            if name in merged and merged[name] != ll:
                raise FlightError(f"{fl}: frame {name} is also in another flight with another "
                                  "position; evaluate the flights separately")
        merged.update(t)
        truths[fl], tiles[fl] = t, _flight_gt_tiles(fl)
        gt_tiles.update(tiles[fl])
    return truths, tiles, merged, gt_tiles


def _per_flight(fixes: list[dict], flights: list[Path], truths: dict, tiles: dict) -> dict:
    per = {}
    for fl in flights:
        own = _match_names([str(r.get("image", "")) for r in fixes], truths[fl])
        rows = [r for r in fixes if str(r.get("image", "")) in own]
        per[str(fl)] = metrics(frame_errors(rows, truths[fl], tiles[fl]), rows)
    return per


def _add_times(per_frame: list[dict], flights: list[Path]) -> None:
    """Each frame's time in its flight (`t_s`), for the plots' time axes."""
    times: dict[str, float] = {}
    for fl in flights:
        times.update(flight_times(fl))
    names = _match_names([p["image"] for p in per_frame], times)
    for p in per_frame:
        p["t_s"] = times.get(names.get(p["image"], ""))


def _write_json(result: dict, json_out: Path) -> None:
    """`result` as JSON, atomically (a temporary file renamed over the old one)."""
    from mapdb.outputs import write_error

    tmp = json_out.with_name(json_out.name + ".tmp")
    try:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(to_jsonable(result), indent=2, allow_nan=False) + "\n")
        tmp.replace(json_out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise write_error(exc, json_out, InputError, then="run the same command again") \
            from None


def evaluate_files(fixes_csv: PathLike, flights: list[Path], json_out: Optional[PathLike] = None,
                   plots_dir: Optional[PathLike] = None,
                   map_path: Optional[PathLike] = None) -> dict:
    """Score one fixes.csv against one or more flights (ground truth merged by image name).

    Returns `metrics(...)` plus: fixes (path), flights (paths), n_unscored (fixes rows without
    ground truth), per_flight {flight: metrics} when several flights are given, frames (the
    per-frame records) and plots (written PNG paths). Writes the same as JSON to `json_out`.
    """
    from mapdb.outputs import check_outputs

    flights = [Path(f) for f in flights]
    if not flights:
        raise InputError("no flight given: pass the flight folder or CSV the fixes came from")
    outputs = {"--json": json_out, "--plots": plots_dir}
    # --json is replaced on every run (like the plots); it must not be an input or a plot
    check_outputs(outputs, [Path(fixes_csv), *flights] + ([Path(map_path)] if map_path else []),
                  folders={"--plots": PLOT_NAMES}, replace=["--json"],
                  parents=["--json"])
    fixes = read_fixes(fixes_csv)
    truths, tiles, merged, gt_tiles = _truths(flights, outputs)
    per_frame = frame_errors(fixes, merged, gt_tiles)
    matched = set(_match_names([str(r.get("image", "")) for r in fixes], merged))
    n_unscored = sum(str(r.get("image", "")) not in matched for r in fixes)
    if fixes and n_unscored == len(fixes):
        raise InputError(f"{fixes_csv}: no image name matches a frame of "
                         f"{', '.join(map(str, flights))}; are these the fixes of that flight?")
    if n_unscored:
        logger.warning("%s: %d of %d rows have no ground truth in %s and are not scored",
                       fixes_csv, n_unscored, len(fixes), ", ".join(map(str, flights)))
    n_bad = sum(p["status"] == BAD_ROW for p in per_frame)
    if n_bad:
        logger.warning("%s: %d 'ok' row(s) with an invalid position (empty, NaN or out of range "
                       "lat/lon) are counted as frames without a fix", fixes_csv, n_bad)
    result = metrics(per_frame, fixes)
    result.update(fixes=str(fixes_csv), flights=[str(f) for f in flights], n_unscored=n_unscored,
                  n_bad_rows=n_bad)
    if len(flights) > 1:
        result["per_flight"] = _per_flight(fixes, flights, truths, tiles)
    if plots_dir is not None:
        _add_times(per_frame, flights)
    result["plots"] = [str(p) for p in plot(per_frame, Path(plots_dir), map_path)] \
        if plots_dir is not None else []
    result["frames"] = per_frame
    if json_out is not None:
        _write_json(result, Path(json_out))
    return result


# ---------------------------------------------------------------------------------------- text
def _f(v: Optional[float], fmt: str = ".2f", unit: str = "") -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:{fmt}}{unit}"


def format_metrics(m: dict) -> str:
    """A few human lines: counts, success (all frames and the paper's), errors, recall, speed."""
    rec = m.get("recall", {})
    lines = [
        f"frames {m['n_frames']}: {m['n_fixed']} fixed, {m['n_nofix']} without a fix"
        + (f" ({m['n_missing']} missing from the fixes)" if m.get("n_missing") else "")
        + f", {m['n_drift']} drift (> {DRIFT_M:g} m)",
        f"success (< {SUCCESS_M:g} m) over all frames: {_f(m['sr_all'])}   "
        f"paper SR / MLE (non-drift frames): {_f(m['sr_paper'])} / "
        f"{_f(m['mle_paper_m'], unit=' m')}",
        f"error over fixed frames: median {_f(m['median_m'], '.1f', ' m')}, "
        f"p90 {_f(m['p90_m'], '.1f', ' m')}, mean {_f(m['mean_m'], '.1f', ' m')}",
        "recall " + ", ".join(f"@{r} m {_f(rec.get(str(r)))}" for r in RECALL_M),
    ]
    if m.get("retrieval_recall"):
        lines.append("tile recall " + ", ".join(f"@{k} {_f(v)}"
                                                 for k, v in m["retrieval_recall"].items()))
    if m.get("fps"):
        lines.append(f"speed {m['fps']:.2f} frames/s ({m['ms_mean']:.0f} ms/frame)")
    return "\n".join(lines)


def markdown_table(results: dict[str, dict[str, dict]], flights: list[str]) -> str:
    """A Markdown table like the paper's Tables I/II: rows = methods, columns = flights + Avg.

    `results[method][flight]` is a metrics dict. Each cell is "SR_all (SR_paper) / MLE": SR_all =
    success over all frames, SR_paper and MLE (m) = the paper's, within non-drift frames. Avg. is
    the mean of the per-flight values (as the paper averages trajectories); '-' where a flight is
    missing.
    """
    def cell(vals: tuple) -> str:
        sr_all, sr_p, mle = vals
        return f"{_f(sr_all)} ({_f(sr_p)}) / {_f(mle)}"

    def avg(xs: list) -> Optional[float]:
        xs = [x for x in xs if x is not None]
        return float(np.mean(xs)) if xs else None

    head = "| Method | " + " | ".join(str(f) for f in flights) + " | Avg. |"
    sep = "|" + "---|" * (len(flights) + 2)
    rows = [head, sep]
    for method, per in results.items():
        vals = [per.get(f) for f in flights]
        cells = [cell((v.get("sr_all"), v.get("sr_paper"), v.get("mle_paper_m"))) if v else "-"
                 for v in vals]
        if vals and all(vals):
            mean = cell(tuple(avg([v.get(k) for v in vals])
                              for k in ("sr_all", "sr_paper", "mle_paper_m")))
        else:
            mean = "-"
        rows.append(f"| {method} | " + " | ".join(cells) + f" | {mean} |")
    note = (f"\nCells: SR_all (SR_paper) / MLE in m. SR_all = frames with error < {SUCCESS_M:g} m "
            f"over all frames; SR_paper and MLE as in the paper, within non-drift frames "
            f"(error <= {DRIFT_M:g} m).")
    return "\n".join(rows) + "\n" + note


# ---------------------------------------------------------------------------------------- plots
PLOT_MAX_PX = 1400  # longest side of the imagery drawn under the tracks
COLOURS = {"ok": "#2ca02c", "mid": "#ff7f0e", "drift": "#d62728", "nofix": "#e377c2",
           "truth": "#1f77b4"}


def _is_pack(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(8) == b"\x89HDF\r\n\x1a\n"
    except OSError:
        return False


def _plot_crs(map_path: Optional[Path], lon: float, lat: float):
    """The metric CRS the track is drawn in: the pack's or GeoTIFF's when projected (its imagery
    then needs no warp), else the UTM zone at the track."""
    from mapdb.geo import is_metric, utm_crs

    if map_path is not None:
        try:
            if _is_pack(map_path):
                from mapdb.pack import Pack

                with Pack(map_path) as pk:
                    return pk.crs
            import rasterio

            with rasterio.open(map_path) as src:
                if src.crs is not None and is_metric(src.crs):
                    return src.crs
        except Exception as exc:  # unreadable: drawn without imagery (said by _background)
            logger.debug("%s: %s", map_path, exc)
    return utm_crs(lon, lat)


def _pack_background(path: Path, view: tuple):
    """(rgb, (left, right, bottom, top)) of the pack's finest tiles over `view` (its CRS)."""
    import cv2
    from affine import Affine

    from mapdb.pack import Pack

    x0, x1, y0, y1 = view
    with Pack(path) as pk:
        b, lv = pk.bounds(), pk.levels_col()
        best = int(np.argmin(pk.levels))
        ids = np.flatnonzero((lv == best) & (b[:, 0] < x1) & (b[:, 2] > x0) & (b[:, 1] < y1)
                             & (b[:, 3] > y0))
        if not len(ids):
            return None
        res = max((x1 - x0) / PLOT_MAX_PX, pk.levels[best])
        w, h = max(1, int(round((x1 - x0) / res))), max(1, int(round((y1 - y0) / res)))
        canvas = np.full((h, w, 3), 255, np.uint8)
        to_canvas = ~Affine(res, 0, x0, 0, -res, y1)
        for i in ids:
            t = pk.tile(int(i))
            c0, r0 = to_canvas @ (t.transform.c, t.transform.f)
            side = t.spec.size * t.transform.a / res
            size = max(1, int(round(side)))
            img = cv2.resize(t.array, (size, size), interpolation=cv2.INTER_AREA)
            m = cv2.resize(t.mask.astype(np.uint8), (size, size), interpolation=cv2.INTER_NEAREST)
            c0, r0 = int(round(c0)), int(round(r0))
            ca, ra, cb, rb = max(c0, 0), max(r0, 0), min(c0 + size, w), min(r0 + size, h)
            if ca >= cb or ra >= rb:
                continue
            sub, keep = img[ra - r0:rb - r0, ca - c0:cb - c0], m[ra - r0:rb - r0, ca - c0:cb - c0] > 0
            canvas[ra:rb, ca:cb][keep] = sub[keep]
    return canvas, (x0, x0 + w * res, y1 - h * res, y1)


def _tiff_background(path: Path, crs, view: tuple):
    """(rgb, extent) of a GeoTIFF over `view`, warped to `crs` (GDAL reads only what it needs);
    white outside the raster."""
    import rasterio
    from rasterio.enums import Resampling
    from rasterio.transform import from_origin
    from rasterio.warp import reproject

    x0, x1, y0, y1 = view
    res = max(x1 - x0, y1 - y0) / PLOT_MAX_PX
    w, h = max(1, int(round((x1 - x0) / res))), max(1, int(round((y1 - y0) / res)))
    with rasterio.open(path) as src:
        if src.crs is None:
            logger.warning("%s has no CRS; plotting without imagery", path)
            return None
        bands = [1, 2, 3] if src.count >= 3 else [1]
        out = np.full((len(bands), h, w), np.nan, np.float32)
        for k, b in enumerate(bands):
            reproject(rasterio.band(src, b), out[k], dst_transform=from_origin(x0, y1, res, res),
                      dst_crs=crs, dst_nodata=np.nan, resampling=Resampling.average)
        integer8 = src.dtypes[0] == "uint8"
    rgb = np.moveaxis(out, 0, -1)
    if rgb.shape[-1] == 1:
        rgb = np.repeat(rgb, 3, axis=-1)
    blank = ~np.isfinite(rgb).all(-1)
    if blank.all():
        return None
    if not integer8:  # 16-bit or float imagery: stretch to the 2-98 % range
        lo, hi = np.percentile(rgb[~blank], (2, 98))
        rgb = (rgb - lo) / max(hi - lo, 1e-9) * 255
    rgb = np.clip(np.nan_to_num(rgb, nan=255.0), 0, 255).astype(np.uint8)
    rgb[blank] = 255
    return rgb, (x0, x0 + w * res, y1 - h * res, y1)


def _background(map_path: Path, crs, view: tuple):
    """Imagery under the tracks, or None (logged) when the map is unreadable or elsewhere."""
    try:
        bg = _pack_background(map_path, view) if _is_pack(map_path) else \
            _tiff_background(map_path, crs, view)
    except Exception as exc:  # a corrupt pack or raster: the plot still comes
        logger.warning("%s: cannot draw it under the tracks (%s); plotting without imagery",
                       map_path, str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
        return None
    if bg is None:
        logger.warning("%s does not cover the track; plotting without imagery", map_path)
    return bg


def _view(xs: np.ndarray, ys: np.ndarray) -> tuple:
    """A square (x0, x1, y0, y1) around the points with a margin (a straight leg gets room)."""
    xs, ys = xs[np.isfinite(xs)], ys[np.isfinite(ys)]
    cx, cy = (xs.min() + xs.max()) / 2, (ys.min() + ys.max()) / 2
    half = max(np.ptp(xs), np.ptp(ys), 40.0) * 0.6 + 20.0
    return cx - half, cx + half, cy - half, cy + half


def _track_plot(per_frame: list[dict], err: np.ndarray, map_path: Optional[Path], plt):
    from mapdb.geo import crs_name, from_lonlat

    fixed = ~np.isnan(err)
    gt_lon = np.array([p["gt_lon"] for p in per_frame], float)
    gt_lat = np.array([p["gt_lat"] for p in per_frame], float)
    est_lon = np.array([p["est_lon"] if f else np.nan for f, p in zip(fixed, per_frame)], float)
    est_lat = np.array([p["est_lat"] if f else np.nan for f, p in zip(fixed, per_frame)], float)
    fig, ax = plt.subplots(figsize=(8.5, 8.5))
    crs = _plot_crs(map_path, float(np.mean(gt_lon)), float(np.mean(gt_lat)))
    gx, gy = (np.asarray(v, float) for v in from_lonlat(gt_lon, gt_lat, crs))
    ex, ey = (np.asarray(v, float) for v in from_lonlat(np.where(fixed, est_lon, gt_lon),
                                                         np.where(fixed, est_lat, gt_lat), crs))
    ex, ey = np.where(fixed, ex, np.nan), np.where(fixed, ey, np.nan)
    view = _view(np.concatenate([gx, ex]), np.concatenate([gy, ey]))
    ox, oy = round(view[0] / 10) * 10, round(view[2] / 10) * 10  # axes: metres from here
    bg = _background(Path(map_path), crs, view) if map_path else None
    if bg is not None:
        rgb, (left, right, bottom, top) = bg
        ax.imshow(rgb, extent=(left - ox, right - ox, bottom - oy, top - oy), origin="upper",
                  interpolation="bilinear")
    ax.plot(gx - ox, gy - oy, "-", color="white", lw=3.5, alpha=0.8)
    ax.plot(gx - ox, gy - oy, "-", color=COLOURS["truth"], lw=1.6, label="true track")
    ax.plot(gx[:1] - ox, gy[:1] - oy, "o", ms=9, mfc="none", mec=COLOURS["truth"], mew=2,
            label="start")
    with np.errstate(invalid="ignore"):
        classes = [(fixed & (err < SUCCESS_M), "ok", f"fix, error < {SUCCESS_M:g} m"),
                   (fixed & (err >= SUCCESS_M) & (err <= DRIFT_M), "mid",
                    f"fix, {SUCCESS_M:g}-{DRIFT_M:g} m"),
                   (fixed & (err > DRIFT_M), "drift", f"fix, drift > {DRIFT_M:g} m")]
    for sel, key, label in classes:
        if sel.any():
            ax.plot(np.vstack([gx[sel], ex[sel]]) - ox, np.vstack([gy[sel], ey[sel]]) - oy, "-",
                    color=COLOURS[key], lw=1.0)
            ax.scatter(ex[sel] - ox, ey[sel] - oy, s=28, color=COLOURS[key], edgecolors="black",
                       linewidths=0.5, zorder=3, label=label)
    if (~fixed).any():
        ax.scatter(gx[~fixed] - ox, gy[~fixed] - oy, s=40, marker="x", color=COLOURS["nofix"],
                   linewidths=2, zorder=3, label="no fix (true position)")
    ax.set_xlim(view[0] - ox, view[1] - ox)
    ax.set_ylim(view[2] - oy, view[3] - oy)
    ax.set_aspect("equal")
    ax.set_xlabel(f"east (m) from x = {ox:.0f}", fontsize=11)
    ax.set_ylabel(f"north (m) from y = {oy:.0f}", fontsize=11)
    ax.legend(loc="upper right", fontsize=9, framealpha=0.9)
    med = np.nanmedian(err) if fixed.any() else float("nan")
    sub = f", median error {med:.1f} m" if fixed.any() else ""
    ax.set_title(f"estimated vs true track: {int(fixed.sum())}/{len(per_frame)} frames fixed{sub}"
                 f"\n{crs_name(crs)}" + ("" if bg is not None else " (no imagery)"), fontsize=11)
    ax.grid(alpha=0.25)
    return fig


def _cdf_plot(err: np.ndarray, n: int, plt):
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    fixed = ~np.isnan(err)
    if n and fixed.any():
        e = np.sort(err[fixed])
        ax.step(np.concatenate([[0], e]), np.arange(len(e) + 1) / n, where="post", lw=2,
                color=COLOURS["truth"], label=f"fixes ({len(e)} of {n} frames)")
        med = float(np.median(e))
        ax.axvline(med, color=COLOURS["ok"], lw=1.2, label=f"median {med:.1f} m")
        _metre_axis(ax, "x", float(e[-1]))
        ax.axhline(len(e) / n, color="grey", lw=0.8, ls=":",
                   label=f"frames fixed: {len(e) / n:.0%}")
    else:
        ax.text(0.5, 0.5, "no fixes", ha="center", va="center", transform=ax.transAxes)
    ax.axvline(SUCCESS_M, color="grey", ls="--", lw=0.8, label=f"{SUCCESS_M:g} m success")
    ax.axvline(DRIFT_M, color=COLOURS["drift"], ls="--", lw=0.8, label=f"{DRIFT_M:g} m drift")
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("horizontal error (m)", fontsize=11)
    ax.set_ylabel("fraction of all frames within", fontsize=11)
    ax.set_title("error CDF (frames without a fix never count as within)", fontsize=11)
    ax.legend(loc="lower right", fontsize=9)
    ax.grid(alpha=0.3)
    return fig


def _time_plot(per_frame: list[dict], err: np.ndarray, plt):
    fig, ax = plt.subplots(figsize=(9.5, 4.3))
    n, fixed = len(per_frame), ~np.isnan(err)
    ts = [p.get("t_s") for p in per_frame]
    timed = n > 0 and all(t is not None for t in ts)
    x = np.array(ts, float) - min(ts) if timed else np.arange(n, dtype=float)
    order = np.argsort(x, kind="stable")  # frames missing from the fixes come last otherwise
    x, err, fixed = x[order], err[order], fixed[order]
    if n:
        ax.plot(x[fixed], err[fixed], ".-", lw=0.8, ms=6, color=COLOURS["truth"],
                label="error of the fix")
        if (~fixed).any():
            ax.plot(x[~fixed], np.zeros((~fixed).sum()), "x", ms=8, mew=2,
                    color=COLOURS["nofix"], label="no fix")
        ax.legend(loc="upper right", fontsize=9)
    else:
        ax.text(0.5, 0.5, "no frames", ha="center", va="center", transform=ax.transAxes)
    ax.axhline(SUCCESS_M, color="grey", ls="--", lw=0.8)
    ax.axhline(DRIFT_M, color=COLOURS["drift"], ls="--", lw=0.8)
    _metre_axis(ax, "y", float(np.nanmax(err)) if fixed.any() else DRIFT_M)
    ax.set_xlabel("time since the first frame (s)" if timed else "frame number", fontsize=11)
    ax.set_ylabel("horizontal error (m)", fontsize=11)
    ax.set_title("error over the flight (dashed: 25 m success, 50 m drift)", fontsize=11)
    ax.grid(alpha=0.3)
    return fig


PLOT_NAMES = ("track.png", "error_cdf.png", "error_along_track.png")


def plot(per_frame: list[dict], out_dir: PathLike,
         map_path: Optional[PathLike] = None) -> list[Path]:
    """Write track.png (estimated vs true track in metres, over the pack's or a GeoTIFF's
    imagery when given), error_cdf.png and error_along_track.png (error over time when the
    records carry `t_s`, else over frame number) to out_dir; returns their paths. Works for
    empty or fix-less records."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--plots {out_dir}: {exc.strerror or exc}; choose another folder") \
            from None
    err = np.array([np.nan if p.get("error_m") is None else p["error_m"] for p in per_frame], float)
    if per_frame:
        fig = _track_plot(per_frame, err, Path(map_path) if map_path else None, plt)
    else:
        fig, ax = plt.subplots(figsize=(8.5, 8.5))
        ax.text(0.5, 0.5, "no frames", ha="center", va="center", transform=ax.transAxes)
    figs = [fig, _cdf_plot(err, len(per_frame), plt), _time_plot(per_frame, err, plt)]
    try:
        return [_save(f, out_dir / name, plt) for f, name in zip(figs, PLOT_NAMES)]
    except OSError as exc:
        from mapdb.outputs import write_error

        raise write_error(exc, out_dir, InputError, then="run the same command again") from None
    finally:
        for f in figs:
            plt.close(f)


def _metre_axis(ax, which: str, top: float) -> None:
    """Symlog metres axis (linear below 10 m) with plain tick labels at the usual distances."""
    from matplotlib.ticker import FixedLocator, ScalarFormatter

    ticks = [t for t in (0, 1, 2, 5, 10, 25, 50, 100, 250, 500, 1000, 2500, 5000, 10000, 25000)
             if t <= max(top, DRIFT_M) * 1.5]
    axis = ax.xaxis if which == "x" else ax.yaxis
    (ax.set_xscale if which == "x" else ax.set_yscale)("symlog", linthresh=10)
    axis.set_major_locator(FixedLocator(ticks))
    axis.set_major_formatter(ScalarFormatter())
    (ax.set_xlim if which == "x" else ax.set_ylim)(0, max(top, DRIFT_M) * 1.3)


def _save(fig, path: Path, plt) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
