"""Calibrate the camera pose's uncertainty on simulated flights over the bundled sample maps.

    python tools/calibrate_pose.py [--frames 20] [--out benchmarks/calibration_pose.json]

Nothing here looks at the benchmark flights (LEVIR, NAIP, Brighton): the numbers are fitted on
the synthetic sample village in both seasons (a pack of one, frames rendered from the other),
then reported on the benchmark by tools/benchmark.py.

What is fitted:
- `pose_inflation` (kappa): cross-date matching errors are correlated (shadows, blur, seasonal
  texture), so N correspondences carry less information than N independent ones and the
  reprojection-based covariance is too small. kappa scales the predicted tilt covariance of
  poses solved *without* any attitude prior until their 95 % ellipse holds 95 % of the true
  tilts: kappa^2 = q95(d^2) / 5.991, d^2 = (roll error / sigma)^2 + (pitch error / sigma)^2. A
  navigation filter is hurt by the tails, so the tails set it (the median-based value is
  reported beside it). The pose then weighs its residuals at sigma x kappa against the
  attitude prior.
- The frames are rendered from a world displaced by a smooth 1 m RMS warp (DATE_WARP): the
  sample maps of two seasons are co-registered exactly, real maps of two dates are not (LEVIR-CD
  within ~2 px), and that disagreement is exactly what a pose misreads as tilt.
- `pose_floor_m`: the warp also *moves* the map under a frame (a local displacement of up to a
  metre that no residual shows); the floor f is the smallest (in 0.1 m steps) for which the 95 %
  ellipses of cov + f^2 I hold 95 % of the camera positions, pooled over the flights with a
  logged attitude (1 deg noise, trusted at 1 deg) and without one, run as the query runs by
  default (with a log, each flight re-learns kappa from its fixes: learn_inflation).
- Tilt regimes (`free_tilt_sigmas_deg` [3, 10], an option): flights without a logged attitude
  that bank like a fixed wing (up to 10 deg) or hold nadir like a gimbal (up to 1 deg), both
  seasons: the median position error with the regimes against the default single 3-degree nadir
  prior, and the regime each flight settled on. Reported, not fitted.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
WORK = REPO / "out" / "calibration"
CHI2_95_2D = 5.991
# Two real orthophotos of different dates disagree by a smooth warp (LEVIR-CD pairs are
# co-registered within ~2 px = 1 m; the sample maps agree exactly): the flights are rendered
# from a warped world so the calibration sees what cross-date matching sees.
DATE_WARP = {"warp_m": 1.0, "warp_wavelength_m": 400.0}


def flights(frames: int) -> list[dict]:
    """Simulated flights over the sample maps: (pack season, frame season) both ways, three
    altitude bands, tilt up to 4 deg; and the tilt-regime flights (up to 10 deg and 1 deg)."""
    out = []
    for i, (alt, seed) in enumerate([((80.0, 120.0), 11), ((120.0, 180.0), 12),
                                     ((160.0, 240.0), 13)]):
        for pack, world in (("summer", "autumn"), ("autumn", "summer")):
            out.append(dict(pack=pack, world=world, name=f"{world}-{int(alt[0])}-{seed}",
                            sim=dict(pattern="random", n_frames=frames, alt_m=alt, hfov_deg=60.0,
                                     size=(640, 480), seed=seed + 10 * (pack == "autumn"),
                                     tilt_deg=4.0, attitude_noise_deg=1.0, **DATE_WARP)))
    for tilt, seed in ((10.0, 41), (1.0, 42)):
        for pack, world in (("summer", "autumn"), ("autumn", "summer")):
            out.append(dict(pack=pack, world=world, regime=tilt,
                            name=f"tilt{int(tilt)}-{world}",
                            sim=dict(pattern="random", n_frames=frames, alt_m=(90.0, 200.0),
                                     hfov_deg=60.0, size=(640, 480),
                                     seed=seed + 10 * (pack == "autumn"), tilt_deg=tilt,
                                     attitude_noise_deg=1.0, **DATE_WARP)))
    return out


def ensure(work: Path, frames: int) -> tuple[dict, list]:
    from mapdb.build import build
    from mapdb.demo import SAMPLE
    from mapdb.simulate import simulate

    packs = {}
    for season in ("summer", "autumn"):
        p = work / f"sample_{season}.h5"
        if not p.is_file():
            build([SAMPLE / f"sample_{season}.tif"], p, overwrite=True, progress=False)
        packs[season] = p
    runs = []
    for f in flights(frames):
        key = hashlib.sha256(json.dumps(f["sim"], sort_keys=True).encode()).hexdigest()[:8]
        d = work / "flights" / f"{f['name']}-{f['pack']}-{key}"  # new settings, new rendering
        csv_path = d / "flight.csv"
        if not (d / ".complete").is_file():
            simulate(SAMPLE / f"sample_{f['world']}.tif", d, overwrite=True, **f["sim"])
            (d / ".complete").write_text("ok\n")
        runs.append((f, csv_path))
    return packs, runs


def collect(pack: Path, csv_path: Path, conf: dict, with_attitude: bool) -> list[dict]:
    """Per ok fix: position error (east, north metres), its covariance, tilt errors and sigmas."""
    import csv
    import dataclasses

    from mapdb import flight, geo
    from mapdb.query import Localizer

    truth = {r["image"]: r for r in csv.DictReader(open(csv_path, newline=""))}
    loc = Localizer(pack, conf)
    solve = loc.solver.solve

    def recording(shot, cand):  # keep the last solved pose: its tilt covariance is not a column
        cp, why = solve(shot, cand)
        loc.last_pose = cp
        return cp, why

    loc.solver.solve = recording
    out = []
    for fr in flight.read_flight(csv_path):
        if not with_attitude:
            fr = dataclasses.replace(fr, roll_deg=None, pitch_deg=None)
        loc.last_pose = None
        fix = loc.localize(fr)
        cp = loc.last_pose
        if not fix.ok or cp is None or fix.position is None or fix.position.value != "camera":
            continue
        t = truth[fr.name]
        tx, ty = (float(v) for v in geo.from_lonlat(float(t["lon"]), float(t["lat"]),
                                                    loc.pack.crs))
        from mapdb.query.pose import LocalFrame

        lf = LocalFrame.at(loc.pack.crs, tx, ty)
        err = lf.to_local(np.array([[fix.x, fix.y]]))[0]
        out.append(dict(image=fr.name, err=err.tolist(), cov=cp.cov_en.tolist(),
                        droll=cp.roll_deg - float(t["true_roll_deg"]),
                        dpitch=cp.pitch_deg - float(t["true_pitch_deg"]),
                        sroll=math.sqrt(cp.cov_tilt[0, 0]), spitch=math.sqrt(cp.cov_tilt[1, 1]),
                        alt=float(t["alt_agl_m"]), inliers=fix.inliers,
                        belief=loc.solver.tilt.belief()))
    return out


def d2_of(rows: list[dict], floor: float = 0.0) -> np.ndarray:
    """Mahalanobis d^2 of each true position under its fix's covariance + floor^2 I."""
    out = []
    for r in rows:
        e, c = np.array(r["err"]), np.array(r["cov"]) + floor ** 2 * np.eye(2)
        try:
            out.append(float(e @ np.linalg.solve(c, e)))
        except np.linalg.LinAlgError:
            continue
    return np.array(out)


def coverage(rows: list[dict], floor: float = 0.0) -> dict:
    d2 = d2_of(rows, floor)
    err = np.array([math.hypot(*r["err"]) for r in rows])
    return dict(n=len(rows), inside_95=float(np.mean(d2 < CHI2_95_2D)) if len(d2) else None,
                median_error_m=float(np.median(err)) if len(err) else None,
                p90_error_m=float(np.percentile(err, 90)) if len(err) else None)


def fit_floor(rows: list[dict], target: float = 0.95, step: float = 0.1,
              top: float = 10.0) -> float:
    """The smallest floor (metres, `step`s) whose ellipses hold `target` of the positions."""
    for f in np.arange(0.0, top + step / 2, step):
        if np.mean(d2_of(rows, float(f)) < CHI2_95_2D) >= target:
            return round(float(f), 2)
    return top


def fit_kappa(packs: dict, base: list) -> dict:
    """1. kappa from poses without any attitude prior: the 95 % tilt ellipse must hold 95 % of
    the tilts (the tails matter, not the median)."""
    free = {"pose_inflation": 1.0, "free_tilt_sigmas_deg": [90.0], "pose_floor_m": 0.0}
    d2 = []
    for f, csv_path in base:
        for r in collect(packs[f["pack"]], csv_path, free, with_attitude=False):
            d2.append((r["droll"] / r["sroll"]) ** 2 + (r["dpitch"] / r["spitch"]) ** 2)
    d2 = np.array(d2)
    kappa = float(np.sqrt(np.quantile(d2, 0.95) / CHI2_95_2D))
    kappa_median = float(np.sqrt(np.median(d2) / 1.386))  # chi-square(2) median, for reference
    print(f"kappa = {kappa:.2f} (median-based {kappa_median:.2f}) from {len(d2)} poses",
          file=sys.stderr)
    return {"kappa": kappa, "kappa_median": kappa_median,
            "pose_inflation": max(1.0, round(kappa, 1)), "n_poses": len(d2)}


def fit_floor_report(packs: dict, base: list, conf: dict) -> dict:
    """2. The floor over the pooled flights with and without a logged attitude, and each
    group's coverage with and without it."""
    groups = {}
    for label, att in (("logged attitude (1 deg noise)", True), ("no attitude", False)):
        groups[label] = []
        for f, csv_path in base:
            groups[label] += collect(packs[f["pack"]], csv_path, conf, with_attitude=att)
    pooled = groups["logged attitude (1 deg noise)"] + groups["no attitude"]
    floor = fit_floor(pooled)
    out = {"pose_floor_m": floor,
           "inside_95_by_floor": {f"{f:.1f}": coverage(pooled, f)["inside_95"]
                                  for f in (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)}}
    print(f"pose_floor_m = {floor}", file=sys.stderr)
    for label, rows in groups.items():
        out[label] = {**coverage(rows, floor), "inside_95_without_floor":
                      coverage(rows)["inside_95"]}
        print(f"{label}: {out[label]}", file=sys.stderr)
    return out


def compare_regimes(packs: dict, regime_runs: list, conf: dict, floor: float) -> dict:
    """3. Per tilt-regime flight (no logged attitude): the regimes [3, 10] vs the 3-degree
    nadir prior alone, and the regime the flight settled on. Reported, not fitted."""
    regimes = {}
    for f, csv_path in regime_runs:
        row = {}
        for label, extra in (("regimes [3, 10]", {"free_tilt_sigmas_deg": [3.0, 10.0]}),
                             ("nadir 3 deg only", {"free_tilt_sigmas_deg": [3.0]})):
            loc_conf = {**conf, "pose_floor_m": floor, **extra}
            rows = collect(packs[f["pack"]], csv_path, loc_conf, with_attitude=False)
            row[label] = coverage(rows, floor)
            if label.startswith("regimes") and rows:
                row["belief"] = rows[-1].get("belief")
        regimes[f["name"]] = row
        print(f"{f['name']}: {row}", file=sys.stderr)
    return regimes


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=20, help="frames per simulated flight")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "calibration_pose.json")
    ap.add_argument("--workdir", type=Path, default=WORK)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    from mapdb import extract

    extract.set_threads(args.threads)
    args.workdir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    packs, runs = ensure(args.workdir, args.frames)
    base = [(f, c) for f, c in runs if "regime" not in f]
    report = fit_kappa(packs, base)
    # 2. the floor, from the position ellipses with kappa, with and without a logged attitude,
    # as the query runs by default: kappa starts where fitted and, with a logged attitude, each
    # flight re-estimates it from its fixes (learn_inflation)
    conf = {"pose_inflation": report["pose_inflation"], "pose_floor_m": 0.0,
            "learn_inflation": True}
    report.update(fit_floor_report(packs, base, conf))
    # 3. tilt regimes against the single nadir prior, on flights without a logged attitude
    report["tilt regimes (no attitude)"] = compare_regimes(
        packs, [(f, c) for f, c in runs if "regime" in f], conf, report["pose_floor_m"])
    report["seconds"] = round(time.perf_counter() - t0, 1)
    report["command"] = "python tools/calibrate_pose.py " + " ".join(argv or sys.argv[1:])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()
