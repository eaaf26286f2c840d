"""Benchmark `mapdb query`: frames per second at default settings and per-stage milliseconds.

    python tools/bench_query.py PACK FLIGHT [--threads 2] [--repeat 1] [--conf '{"top_k": 1}']

FLIGHT is a folder of photos or a flight CSV (e.g. one written by `mapdb simulate`). The first frame
is localized once untimed (model load, caches); the rest are timed end to end, as `mapdb query`
runs them.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pack", type=Path)
    ap.add_argument("flight", type=Path)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--conf", default="{}", help="query conf overrides as JSON")
    args = ap.parse_args()

    from mapdb import extract, flight
    from mapdb.query import STAGES, Localizer

    extract.set_threads(args.threads)
    frames = flight.read_flight(args.flight)
    loc = Localizer(args.pack, json.loads(args.conf))
    loc.localize(frames[0])  # warm-up
    fixes = []
    t = time.perf_counter()
    for _ in range(args.repeat):
        loc.new_flight()  # the warm-up (or last repeat) taught nothing about this pass
        for fr in frames:
            fixes.append(loc.localize(fr))
    secs = time.perf_counter() - t
    per = {s: float(np.mean([f.ms.get(s, 0.0) for f in fixes])) for s in STAGES}
    report = {
        "frames": len(fixes), "seconds": round(secs, 2), "fps": round(len(fixes) / secs, 2),
        "ok": sum(f.status == "ok" for f in fixes), "threads": args.threads,
        "mean_ms": {k: round(v, 1) for k, v in per.items()},
        "mean_ms_total": round(float(np.mean([f.ms_total for f in fixes])), 1),
        "dominant_stage": max(per, key=per.get),
    }
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
