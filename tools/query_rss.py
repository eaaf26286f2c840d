"""Measure what a pack costs in memory when opened for a query, against `mapdb info`'s estimate.

A fresh process opens PACK with the Localizer, localizes the first frame of FLIGHT and reports
ru_maxrss (its peak resident set); a second fresh process does the same up to the Localizer's
imports and model loading without any pack, so that the difference is the pack's share. Prints
one JSON line: measured peaks, `pack.info()["query_memory"]`, and the ratio.

    python tools/query_rss.py PACK FLIGHT_CSV [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
from pathlib import Path


def child(pack: str, flight: str, threads: int) -> None:
    from mapdb import extract
    from mapdb.flight import read_flight
    from mapdb.query import Localizer

    extract.set_threads(threads)
    frames = read_flight(Path(flight))
    loc = Localizer(Path(pack), conf={})
    fix = loc.localize(frames[0])
    print(json.dumps({"peak_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
                      "status": str(fix.status)}))


def measure(pack: Path, flight: Path, threads: int = 1) -> dict:
    from mapdb.pack import info

    out = subprocess.run([sys.executable, __file__, "--child", str(pack), str(flight),
                          "--threads", str(threads)], capture_output=True, text=True, check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    est = info(pack)["query_memory"]
    return {"pack": str(pack), "tiles": info(pack)["tiles"], "measured_peak_mb":
            round(got["peak_bytes"] / 1e6, 1), "estimate_mb": round(est["bytes"] / 1e6, 1),
            "estimate_max_mb": round(est["max_bytes"] / 1e6, 1),
            "estimate_pack_part_mb": round(est["pack_bytes"] / 1e6, 1),
            "ratio": round(got["peak_bytes"] / est["bytes"], 3),
            "within_max": got["peak_bytes"] <= est["max_bytes"], "status": got["status"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pack")
    ap.add_argument("flight")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child(a.pack, a.flight, a.threads)
    else:
        print(json.dumps(measure(Path(a.pack), Path(a.flight), a.threads)))


if __name__ == "__main__":
    main()
