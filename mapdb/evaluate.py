"""Score fixes.csv against a flight's ground truth: the paper's metrics and the ones a user needs.

Pure functions over plain records (dicts); no model, torch, faiss or h5py import, so evaluation
runs anywhere the fixes and the flight are.

Definitions (He et al., AerialVL, as used by the paper's Tables I-III):
- a frame's error is the geodesic distance (WGS84) between its fix and its ground truth;
- success: error < SUCCESS_M (25 m); drift: error > DRIFT_M (50 m);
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
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        cols = reader.fieldnames or []
        missing = [c for c in REQUIRED_COLUMNS if c not in cols]
        if missing:
            raise InputError(f"{path}: not a fixes.csv (missing column(s) {', '.join(missing)}); "
                             "write one with `mapdb query`")
        return [_parse_row(r, path, i + 2) for i, r in enumerate(reader)]


def ground_truth(flight: Path) -> dict[str, tuple[float, float]]:
    """{frame name: (lat, lon)} of the frames of a flight folder or CSV that have ground truth."""
    from mapdb.flight import read_flight

    frames = read_flight(Path(flight))
    truth = {f.name: (float(f.gt_lat), float(f.gt_lon)) for f in frames
             if f.gt_lat is not None and f.gt_lon is not None}
    if not truth:
        raise FlightError(f"{flight}: no frame has ground truth (EXIF GPS or lat/lon columns); "
                          "evaluation needs a flight with known positions")
    if len(truth) < len(frames):
        logger.info("%s: %d of %d frames have no ground truth and are not scored", flight,
                    len(frames) - len(truth), len(frames))
    return truth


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
        if status == "ok" and lat is not None and lon is not None:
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
        edges = np.linspace(0, 1, bins + 1)
        rel = []
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (pred >= lo) & ((pred < hi) if hi < 1 else (pred <= hi))
            if sel.any():
                rel.append(dict(lo=float(lo), hi=float(hi), n=int(sel.sum()),
                                predicted=float(pred[sel].mean()), observed=float(ok[sel].mean())))
        out.update(n_conf=len(with_conf), reliability=rel,
                   brier=float(np.mean((pred - ok) ** 2)))
    return out


def metrics(per_frame: list[dict], fixes: Optional[list[dict]] = None) -> dict:
    """Metrics of `frame_errors` records (see the module docstring for the definitions).

    Keys: n_frames, n_fixed, n_nofix, n_missing, n_drift, n_success, sr_all, sr_paper,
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


def evaluate_files(fixes_csv: PathLike, flights: list[Path], json_out: Optional[PathLike] = None,
                   plots_dir: Optional[PathLike] = None,
                   map_path: Optional[PathLike] = None) -> dict:
    """Score one fixes.csv against one or more flights (ground truth merged by image name).

    Returns `metrics(...)` plus: fixes (path), flights (paths), n_unscored (fixes rows without
    ground truth), per_flight {flight: metrics} when several flights are given, frames (the
    per-frame records) and plots (written PNG paths). Writes the same as JSON to `json_out`.
    """
    flights = [Path(f) for f in flights]
    if not flights:
        raise InputError("no flight given: pass the flight folder or CSV the fixes came from")
    fixes = read_fixes(fixes_csv)
    truths, tiles = {}, {}
    merged: dict[str, tuple[float, float]] = {}
    gt_tiles: dict[str, frozenset] = {}
    for fl in flights:
        t = ground_truth(fl)
        for name, ll in t.items():
            if name in merged and merged[name] != ll:
                raise FlightError(f"{fl}: frame {name} is also in another flight with another "
                                  "position; evaluate the flights separately")
        merged.update(t)
        truths[fl], tiles[fl] = t, _flight_gt_tiles(fl)
        gt_tiles.update(tiles[fl])
    per_frame = frame_errors(fixes, merged, gt_tiles)
    matched = set(_match_names([str(r.get("image", "")) for r in fixes], merged))
    n_unscored = sum(str(r.get("image", "")) not in matched for r in fixes)
    if n_unscored:
        logger.warning("%s: %d of %d rows have no ground truth in %s and are not scored",
                       fixes_csv, n_unscored, len(fixes), ", ".join(map(str, flights)))
    if fixes and n_unscored == len(fixes):
        raise InputError(f"{fixes_csv}: no image name matches a frame of "
                         f"{', '.join(map(str, flights))}; are these the fixes of that flight?")
    result = metrics(per_frame, fixes)
    result.update(fixes=str(fixes_csv), flights=[str(f) for f in flights], n_unscored=n_unscored)
    if len(flights) > 1:
        per = {}
        for fl in flights:
            own = _match_names([str(r.get("image", "")) for r in fixes], truths[fl])
            rows = [r for r in fixes if str(r.get("image", "")) in own]
            per[str(fl)] = metrics(frame_errors(rows, truths[fl], tiles[fl]), rows)
        result["per_flight"] = per
    result["plots"] = [str(p) for p in plot(per_frame, Path(plots_dir), map_path)] \
        if plots_dir is not None else []
    result["frames"] = per_frame
    if json_out is not None:
        json_out = Path(json_out)
        json_out.parent.mkdir(parents=True, exist_ok=True)
        tmp = json_out.with_name(json_out.name + ".tmp")
        tmp.write_text(json.dumps(to_jsonable(result), indent=2, allow_nan=False) + "\n")
        tmp.replace(json_out)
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
def _map_background(map_path: Path, lons: np.ndarray, lats: np.ndarray, max_px: int = 1200):
    """(rgb, extent, to_xy) for the map around the track, decimated, or None when unreadable.

    extent is in the map's CRS (lon/lat when geographic); to_xy maps lon/lat arrays into it.
    """
    import rasterio
    from pyproj import Transformer
    from rasterio.windows import Window, from_bounds

    try:
        src = rasterio.open(map_path)
    except Exception as exc:  # a pack (HDF5) or unreadable file: plot without imagery
        logger.warning("%s: cannot draw it under the tracks (%s); plotting without imagery",
                       map_path, str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
        return None
    with src:
        if src.crs is None:
            logger.warning("%s has no CRS; plotting without imagery", map_path)
            return None
        tr = Transformer.from_crs("EPSG:4326", src.crs, always_xy=True)
        xs, ys = tr.transform(lons, lats)
        to_xy = (lambda lo, la: tr.transform(lo, la))
        if not len(xs):
            win = Window(0, 0, src.width, src.height)
        else:
            pad = max(np.ptp(xs), np.ptp(ys), 1e-9) * 0.15 + 1e-9
            win = from_bounds(min(xs) - pad, min(ys) - pad, max(xs) + pad, max(ys) + pad,
                              src.transform)
            win = win.intersection(Window(0, 0, src.width, src.height)) \
                if _overlaps(win, src) else None
            if win is None:
                logger.warning("%s does not cover the track; plotting without imagery", map_path)
                return None
        win = win.round_offsets().round_lengths()
        scale = max(win.width, win.height) / max_px
        shape = (max(1, int(win.height / max(scale, 1))), max(1, int(win.width / max(scale, 1))))
        bands = [1, 2, 3] if src.count >= 3 else [1]
        arr = src.read(bands, window=win, out_shape=(len(bands),) + shape).astype(np.float32)
        arr = np.moveaxis(arr, 0, -1)
        if arr.shape[-1] == 1:
            arr = np.repeat(arr, 3, axis=-1)
        if src.dtypes[0] != "uint8":
            lo, hi = np.percentile(arr, (2, 98))
            arr = (arr - lo) / max(hi - lo, 1e-9) * 255
        rgb = np.clip(arr, 0, 255).astype(np.uint8)
        left, bottom, right, top = rasterio.windows.bounds(win, src.transform)
        return rgb, (left, right, bottom, top), to_xy, src.crs.is_geographic


def _overlaps(win, src) -> bool:
    return (win.col_off < src.width and win.row_off < src.height
            and win.col_off + win.width > 0 and win.row_off + win.height > 0)


def plot(per_frame: list[dict], out_dir: PathLike,
         map_path: Optional[PathLike] = None) -> list[Path]:
    """Write track.png (estimated vs true track, over the map when given), error_cdf.png and
    error_along_track.png to out_dir; returns their paths. Works for empty or fix-less records."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    n = len(per_frame)
    err = np.array([np.nan if p.get("error_m") is None else p["error_m"] for p in per_frame], float)
    fixed = ~np.isnan(err)
    gt_lon = np.array([p["gt_lon"] for p in per_frame], float)
    gt_lat = np.array([p["gt_lat"] for p in per_frame], float)
    est_lon = np.array([p["est_lon"] if f else np.nan for f, p in zip(fixed, per_frame)], float)
    est_lat = np.array([p["est_lat"] if f else np.nan for f, p in zip(fixed, per_frame)], float)
    paths = []

    # track
    fig, ax = plt.subplots(figsize=(8, 8))
    bg = _map_background(Path(map_path), np.concatenate([gt_lon, est_lon[fixed]]),
                         np.concatenate([gt_lat, est_lat[fixed]])) if map_path else None
    if bg is not None:
        rgb, extent, to_xy, geographic = bg
        ax.imshow(rgb, extent=extent, origin="upper", interpolation="bilinear")
        gx, gy = (np.asarray(v, float) for v in to_xy(gt_lon, gt_lat))
        ex, ey = (np.asarray(v, float) for v in to_xy(np.where(fixed, est_lon, gt_lon),
                                                      np.where(fixed, est_lat, gt_lat)))
        ex, ey = np.where(fixed, ex, np.nan), np.where(fixed, ey, np.nan)
        ax.set_xlabel("lon" if geographic else "x (m, map CRS)")
        ax.set_ylabel("lat" if geographic else "y (m, map CRS)")
    else:
        gx, gy, ex, ey = gt_lon, gt_lat, est_lon, est_lat
        ax.set_xlabel("lon")
        ax.set_ylabel("lat")
    if n:
        ax.plot(gx, gy, "-", color="white" if bg else "black", lw=2.5, alpha=0.6)
        ax.plot(gx, gy, "-", color="tab:blue", lw=1.2, label="true track")
        with np.errstate(invalid="ignore"):
            classes = [(fixed & (err < SUCCESS_M), "limegreen", f"fix < {SUCCESS_M:g} m"),
                       (fixed & (err >= SUCCESS_M) & (err <= DRIFT_M), "orange",
                        f"{SUCCESS_M:g}-{DRIFT_M:g} m"),
                       (fixed & (err > DRIFT_M), "red", f"drift > {DRIFT_M:g} m")]
        for sel, colour, label in classes:
            if sel.any():
                ax.plot(np.vstack([gx[sel], ex[sel]]), np.vstack([gy[sel], ey[sel]]), "-",
                        color=colour, lw=0.6, alpha=0.7)
                ax.scatter(ex[sel], ey[sel], s=14, color=colour, edgecolors="black",
                           linewidths=0.3, zorder=3, label=label)
        if (~fixed).any():
            ax.scatter(gx[~fixed], gy[~fixed], s=18, marker="x", color="magenta", zorder=3,
                       label="no fix (true position)")
        ax.legend(loc="best", fontsize=8)
        if bg is None:
            ax.set_aspect(1 / max(math.cos(math.radians(float(np.nanmean(gt_lat)))), 1e-6))
    else:
        ax.text(0.5, 0.5, "no frames", ha="center", va="center", transform=ax.transAxes)
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.xaxis.set_major_locator(MaxNLocator(5))
    ax.tick_params(axis="x", labelrotation=20)
    ax.set_title(f"track: {int(fixed.sum())}/{n} frames fixed")
    paths.append(_save(fig, out_dir / "track.png", plt))

    # CDF over all frames (frames without a fix never reach 1)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    if n and fixed.any():
        e = np.sort(err[fixed])
        ax.step(np.concatenate([[0], e]), np.arange(len(e) + 1) / n, where="post")
        _metre_axis(ax, "x", float(e[-1]))
    else:
        ax.text(0.5, 0.5, "no fixes", ha="center", va="center", transform=ax.transAxes)
    for x in (SUCCESS_M, DRIFT_M):
        ax.axvline(x, color="grey", ls="--", lw=0.8)
    ax.set_ylim(0, 1)
    ax.set_xlabel("error (m)")
    ax.set_ylabel("fraction of all frames")
    ax.set_title("error CDF")
    ax.grid(alpha=0.3)
    paths.append(_save(fig, out_dir / "error_cdf.png", plt))

    # error along the track
    fig, ax = plt.subplots(figsize=(9, 4))
    idx = np.arange(n)
    if n:
        ax.plot(idx[fixed], err[fixed], ".-", lw=0.6, ms=4, label="error")
        if (~fixed).any():
            ax.plot(idx[~fixed], np.zeros((~fixed).sum()), "x", color="magenta", label="no fix")
        ax.legend(loc="best", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no frames", ha="center", va="center", transform=ax.transAxes)
    for y in (SUCCESS_M, DRIFT_M):
        ax.axhline(y, color="grey", ls="--", lw=0.8)
    _metre_axis(ax, "y", float(np.nanmax(err)) if fixed.any() else DRIFT_M)
    ax.set_xlabel("frame")
    ax.set_ylabel("error (m)")
    ax.set_title("error along the track")
    ax.grid(alpha=0.3)
    paths.append(_save(fig, out_dir / "error_along_track.png", plt))
    return paths


def _metre_axis(ax, which: str, top: float) -> None:
    """Symlog metres axis (linear below 10 m) with plain tick labels at the usual distances."""
    from matplotlib.ticker import FixedLocator, ScalarFormatter

    ticks = [t for t in (0, 5, 10, 25, 50, 100, 250, 500, 1000, 2500, 5000, 10000, 25000)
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
