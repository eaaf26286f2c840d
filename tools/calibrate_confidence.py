"""Fit the fix confidence model's place term on simulated flights over the sample maps.

The label is P(error < 25 m); on these low flights every fix at the right place is within a few
metres, so what the logistic model learns is P(right place). The query multiplies it by the
fix's own covariance mass within 25 m (`mapdb.query.confidence`), which is ~1 here.

    python tools/calibrate_confidence.py [--frames 12] [--out mapdb/data/confidence.json]

Only the bundled synthetic village is used (the benchmark flights are never seen). Two kinds of
samples, each an accepted fix: its features (`mapdb.query.confidence.FEATURES`) and whether it
lies within 25 m of the truth:
- inside: a pack of one season, flights rendered from the other over the same place, displaced
  by the smooth date-to-date warp of tools/calibrate_pose.py (some with small frames and heavy
  haze, blur and noise, so that right fixes with few inliers occur);
- outside: a pack of the village's western part only, flights over its eastern part, which the
  pack does not hold: every fix there is wrong. They teach what chance matches look like.
Acceptance is relaxed so that weak fixes occur at all (at least `RELAXED_INLIERS` inliers, twice
that for a swept yaw hypothesis, no ambiguity refusal, frames alone). Outside samples are weighted so that they carry
`WRONG_SHARE` of the total weight: roughly how often a frame's true place cannot be matched
(forest canopy, water, a map edge), a prior the probabilities inherit.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
WORK = REPO / "out" / "calibration"
RELAXED_INLIERS = 6
SUCCESS_M = 25.0
WRONG_SHARE = 0.15
WEST = 0.55  # the "outside" pack holds the western 55 % of the village
DATE_WARP = {"warp_m": 1.0, "warp_wavelength_m": 400.0}  # as tools/calibrate_pose.py


def crop(src_path: Path, dst: Path, col0: float, col1: float) -> Path:
    import rasterio
    from rasterio.windows import Window

    if dst.is_file():
        return dst
    with rasterio.open(src_path) as src:
        c0, c1 = int(col0 * src.width), int(col1 * src.width)
        win = Window(c0, 0, c1 - c0, src.height)
        prof = src.profile.copy()
        prof.update(width=c1 - c0, height=src.height, transform=src.window_transform(win))
        data = src.read(window=win)
        mask = src.dataset_mask(window=win)
    prof.pop("tiled", None)
    prof.pop("blockxsize", None)
    prof.pop("blockysize", None)
    with rasterio.open(dst, "w", **prof) as out:
        out.write(data)
        out.write_mask(mask)
    return dst


def flights(frames: int, root: Path, sample: Path) -> list[dict]:
    out = []
    for alt, seed in (((90.0, 140.0), 21), ((140.0, 220.0), 22), ((200.0, 320.0), 23)):
        for pack, world in (("summer", "autumn"), ("autumn", "summer")):
            out.append(dict(kind="inside", pack=pack, map=sample / f"sample_{world}.tif",
                            name=f"in-{world}-{int(alt[0])}", sim=dict(
                                pattern="random", n_frames=frames, alt_m=alt, hfov_deg=60.0,
                                size=(640, 480), tilt_deg=3.0, **DATE_WARP,
                                seed=seed + 10 * (pack == "autumn"))))
    # harder ones: small frames, heavy haze / blur / noise, so right fixes with few inliers occur
    hard = dict(gain=(0.6, 1.4), white_balance=(0.85, 1.15), haze=(0.2, 0.55), blur=(1.0, 2.5),
                noise=(4.0, 12.0))
    for alt, seed in (((120.0, 200.0), 31), ((200.0, 320.0), 32)):
        for pack, world in (("summer", "autumn"), ("autumn", "summer")):
            out.append(dict(kind="inside", pack=pack, map=sample / f"sample_{world}.tif",
                            name=f"hard-{world}-{int(alt[0])}", sim=dict(
                                pattern="random", n_frames=frames, alt_m=alt, hfov_deg=60.0,
                                size=(320, 240), tilt_deg=3.0, appearance=hard, **DATE_WARP,
                                seed=seed + 10 * (pack == "autumn"))))
    for alt, seed in (((60.0, 90.0), 41), ((80.0, 120.0), 42)):  # the east part is narrow
        for pack, world in (("west-summer", "autumn"), ("west-autumn", "summer")):
            east = crop(sample / f"sample_{world}.tif", root / f"east_{world}.tif", WEST, 1.0)
            out.append(dict(kind="outside", pack=pack, map=east, name=f"out-{world}-{int(alt[0])}",
                            sim=dict(pattern="random", n_frames=frames, alt_m=alt, hfov_deg=60.0,
                                     size=(640, 480), tilt_deg=3.0, seed=seed)))
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--out", type=Path, default=REPO / "mapdb" / "data" / "confidence.json")
    ap.add_argument("--workdir", type=Path, default=WORK)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args(argv)
    from mapdb import extract

    extract.set_threads(args.threads)
    t0 = time.perf_counter()
    args.workdir.mkdir(parents=True, exist_ok=True)
    # swept yaw hypotheses keep their doubled bar: the model sees which fixes were long shots
    relaxed = {"min_inliers": RELAXED_INLIERS, "distinct_ratio": 1.0, "independent": True}
    rows = samples(sample_packs(args.workdir), args.frames, args.workdir, relaxed)
    model = fit_model(rows, relaxed)
    model.update({
        "command": "python tools/calibrate_confidence.py " + " ".join(argv or sys.argv[1:]),
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "seconds": round(time.perf_counter() - t0, 1),
        "data": "bundled sample maps only (synthetic village, summer/autumn), simulated flights",
    })
    args.out.write_text(json.dumps(model, indent=1) + "\n")
    print(json.dumps(model, indent=1))
    return model


def sample_packs(root: Path) -> dict:
    """The sample maps' packs, each season whole and its western part only (built once)."""
    from mapdb.build import build
    from mapdb.demo import SAMPLE

    packs = {}
    for season in ("summer", "autumn"):
        for part, tif in (("", SAMPLE / f"sample_{season}.tif"),
                          ("west-", crop(SAMPLE / f"sample_{season}.tif",
                                         root / f"west_{season}.tif", 0.0, WEST))):
            p = root / f"sample_{part}{season}.h5"
            if not p.is_file():
                build([tif], p, overwrite=True, progress=False)
            packs[part + season] = p
    return packs


def samples(packs: dict, frames: int, root: Path, conf: dict) -> list[tuple]:
    """(kind, features, within SUCCESS_M) of every accepted fix of the simulated flights."""
    from pyproj import Geod

    from mapdb import flight
    from mapdb.demo import SAMPLE
    from mapdb.query import Localizer
    from mapdb.query.confidence import features
    from mapdb.simulate import simulate

    geod = Geod(ellps="WGS84")
    rows = []
    for f in flights(frames, root, SAMPLE):
        key = hashlib.sha256(json.dumps(f["sim"], sort_keys=True, default=str).encode()
                             ).hexdigest()[:8]
        d = root / "flights" / f"{f['name']}-{f['pack']}-{key}"  # new settings, new rendering
        if not (d / ".complete").is_file():
            simulate(f["map"], d, overwrite=True, **f["sim"])
            (d / ".complete").write_text("ok\n")
        truth = {r["image"]: r for r in csv.DictReader(open(d / "flight.csv", newline=""))}
        loc = Localizer(packs[f["pack"]], conf)
        for fr in flight.read_flight(d / "flight.csv"):
            fix = loc.localize(fr)
            if not fix.ok:
                continue
            t = truth[fr.name]
            err = geod.inv(float(t["lon"]), float(t["lat"]), fix.lon, fix.lat)[2]
            dec = loc.last_decision
            ratio = dec.rival.evidence / max(dec.best.evidence, 1e-9) if dec.rival else 0.0
            rows.append((f["kind"], features(fix.inliers, ratio, dec.best.factor > 1),
                         err < SUCCESS_M))
        print(f"{f['name']} ({f['kind']}): {len(rows)} samples so far, "
              f"{sum(not ok for _, _, ok in rows)} wrong", file=sys.stderr)
    return rows


def fit_model(rows: list[tuple], conf: dict) -> dict:
    """The logistic place model of the samples (made with the query `conf`), outside ones
    weighted to WRONG_SHARE."""
    from mapdb.evaluate import reliability
    from mapdb.query.confidence import FEATURES, fit

    kinds = np.array([k for k, _, _ in rows])
    x = np.array([v for _, v, _ in rows])
    y = np.array([ok for _, _, ok in rows], float)
    n_in, n_out = int((kinds == "inside").sum()), int((kinds == "outside").sum())
    w = np.where(kinds == "outside", WRONG_SHARE / (1 - WRONG_SHARE) * n_in / max(n_out, 1), 1.0)
    coef = fit(x, y, w)
    p = 1 / (1 + np.exp(-(x @ coef)))
    return {
        "features": list(FEATURES), "weights": [round(float(v), 6) for v in coef],
        "samples_inside": n_in, "samples_outside": n_out,
        "wrong_inside": int(((kinds == "inside") & (y == 0)).sum()),
        "wrong_outside": int(((kinds == "outside") & (y == 0)).sum()),
        "wrong_share": WRONG_SHARE, "relaxed_conf": conf, "success_m": SUCCESS_M,
        "training_reliability": reliability(p, y.astype(bool)),
    }

if __name__ == "__main__":
    main()
