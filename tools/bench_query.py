"""Benchmark `mapdb query`: frames per second at default settings and per-stage milliseconds,
in both modes (default = with the track filter, `--independent` = every frame alone), optionally
beside competing CPU-bound processes (a companion computer also runs the autopilot bridge, the
camera driver, ...).

    python tools/bench_query.py PACK FLIGHT [--threads N] [--repeat 1] [--conf '{"top_k": 1}']
                                [--modes default,independent] [--load 1]

FLIGHT is a folder of photos or a flight CSV (e.g. one written by `mapdb simulate`). For each
mode the first frame is localized once untimed (model load, caches), then the whole flight is
timed end to end as `mapdb query` runs it (a new flight each repeat). `--load N` starts N busy
processes (pure-Python loops, one core each) for the whole run; `--threads` defaults to mapdb's
own choice.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np


def _busy() -> None:  # a competing CPU-bound process
    x = 0
    while True:
        x = (x * 1103515245 + 12345) % 2147483648


def run_mode(pack: Path, frames: list, conf: dict, repeat: int) -> dict:
    from mapdb.query import STAGES, Localizer

    loc = Localizer(pack, conf)
    loc.localize(frames[0])  # warm-up
    fixes = []
    t = time.perf_counter()
    for _ in range(repeat):
        loc.new_flight()  # the warm-up (or last repeat) taught nothing about this pass
        fixes += [loc.localize(fr) for fr in frames]
    secs = time.perf_counter() - t
    per = {s: float(np.mean([f.ms.get(s, 0.0) for f in fixes])) for s in STAGES}
    return {"frames": len(fixes), "seconds": round(secs, 2), "fps": round(len(fixes) / secs, 2),
            "ok": sum(f.ok for f in fixes), "mean_ms": {k: round(v, 1) for k, v in per.items()},
            "mean_ms_total": round(float(np.mean([f.ms_total for f in fixes])), 1),
            "dominant_stage": max(per, key=per.get)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pack", type=Path)
    ap.add_argument("flight", type=Path)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--conf", default="{}", help="query conf overrides as JSON")
    ap.add_argument("--modes", default="default,independent")
    ap.add_argument("--load", type=int, default=0, help="competing busy processes")
    args = ap.parse_args()

    from mapdb import extract, flight

    extract.set_threads(args.threads)
    frames = flight.read_flight(args.flight)
    base = json.loads(args.conf)
    busy = [mp.Process(target=_busy, daemon=True) for _ in range(args.load)]
    for p in busy:
        p.start()
    try:
        report = {"threads": extract.threads_in_use(), "load": args.load, "modes": {}}
        for mode in [m.strip() for m in args.modes.split(",") if m.strip()]:
            conf = {**base, **({"independent": True} if mode == "independent" else {})}
            report["modes"][mode] = run_mode(args.pack, frames, conf, args.repeat)
    finally:
        for p in busy:
            p.terminate()
    m = report["modes"]
    if "default" in m and "independent" in m:
        report["fps_ratio_default_vs_independent"] = round(m["default"]["fps"]
                                                           / m["independent"]["fps"], 2)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
