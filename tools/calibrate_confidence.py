"""Fit the fix confidence model (P(error < 25 m)) on simulated flights over the sample maps.

    python tools/calibrate_confidence.py [--frames 16] [--out mapdb/data/confidence.json]

Only the bundled synthetic village is used (a pack of one season, frames rendered from the
other); the benchmark flights are never seen. To see wrong fixes at all, acceptance is relaxed:
every candidate that the homography checks pass with at least `RELAXED_INLIERS` inliers counts,
ambiguity is not refused, frames are localized alone, and half the flights log neither yaw nor
altitude (so every scale and heading is searched). Each accepted fix is a sample: its features
(`mapdb.query.confidence.FEATURES`) and whether it lies within 25 m of the truth.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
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


def flights(frames: int) -> list[dict]:
    out = []
    for alt, seed in (((90.0, 140.0), 21), ((140.0, 220.0), 22), ((200.0, 320.0), 23)):
        for pack, world in (("summer", "autumn"), ("autumn", "summer")):
            for blind in (False, True):
                out.append(dict(pack=pack, world=world, blind=blind,
                                name=f"conf-{world}-{int(alt[0])}-{seed}",
                                sim=dict(pattern="random", n_frames=frames, alt_m=alt,
                                         hfov_deg=60.0, size=(640, 480), tilt_deg=3.0,
                                         seed=seed + 10 * (pack == "autumn"))))
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--out", type=Path, default=REPO / "mapdb" / "data" / "confidence.json")
    ap.add_argument("--workdir", type=Path, default=WORK)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)

    from pyproj import Geod

    from mapdb import extract, flight
    from mapdb.build import build
    from mapdb.demo import SAMPLE
    from mapdb.query import Localizer
    from mapdb.query.confidence import FEATURES, features, fit, reliability
    from mapdb.simulate import simulate

    extract.set_threads(args.threads)
    geod = Geod(ellps="WGS84")
    t0 = time.perf_counter()
    args.workdir.mkdir(parents=True, exist_ok=True)
    packs = {}
    for season in ("summer", "autumn"):
        p = args.workdir / f"sample_{season}.h5"
        if not p.is_file():
            build([SAMPLE / f"sample_{season}.tif"], p, overwrite=True, progress=False)
        packs[season] = p
    relaxed = {"min_inliers": RELAXED_INLIERS, "distinct_ratio": 1.0, "independent": True,
               "sweep_factor": 1.0}
    xs, ys = [], []
    for f in flights(args.frames):
        d = args.workdir / "flights" / f"{f['name']}-{f['pack']}"
        if not (d / ".complete").is_file():
            simulate(SAMPLE / f"sample_{f['world']}.tif", d, overwrite=True, **f["sim"])
            (d / ".complete").write_text("ok\n")
        truth = {r["image"]: r for r in csv.DictReader(open(d / "flight.csv", newline=""))}
        loc = Localizer(packs[f["pack"]], relaxed)
        for fr in flight.read_flight(d / "flight.csv"):
            if f["blind"]:
                fr = dataclasses.replace(fr, yaw_deg=None, alt_agl_m=None)
            fix = loc.localize(fr)
            if not fix.ok:
                continue
            t = truth[fr.name]
            err = geod.inv(float(t["lon"]), float(t["lat"]), fix.lon, fix.lat)[2]
            d_ = loc.last_decision
            ratio = d_.rival.evidence / max(d_.best.evidence, 1e-9) if d_.rival else 0.0
            xs.append(features(fix.inliers, ratio, d_.best.factor > 1))
            ys.append(err < SUCCESS_M)
        print(f"{f['name']} {f['pack']} blind={f['blind']}: {len(ys)} samples, "
              f"{int(len(ys) - np.sum(ys))} wrong", file=sys.stderr)
    x, y = np.array(xs), np.array(ys, float)
    w = fit(x, y)
    p = 1 / (1 + np.exp(-(x @ w)))
    model = {
        "features": list(FEATURES), "weights": [round(float(v), 6) for v in w],
        "samples": int(len(y)), "wrong": int(len(y) - y.sum()),
        "relaxed_conf": relaxed, "success_m": SUCCESS_M,
        "training_reliability": reliability(p, y.astype(bool)),
        "command": "python tools/calibrate_confidence.py " + " ".join(argv or sys.argv[1:]),
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "seconds": round(time.perf_counter() - t0, 1),
        "data": "bundled sample maps only (synthetic village, summer/autumn), simulated flights",
    }
    args.out.write_text(json.dumps(model, indent=1) + "\n")
    print(json.dumps(model, indent=1))
    return model


if __name__ == "__main__":
    main()
