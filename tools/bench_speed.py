"""The speed table of the track issue: `tools/bench_query.py` on several flights, both modes, idle and
beside competing busy processes, one Markdown table.

    python tools/bench_speed.py NAME=PACK:FLIGHT [NAME=PACK:FLIGHT ...] [--load 0,1] [--out benchmarks/speed]

Each (flight, load) pair runs in its own process (a fresh model load, no cache carried over), the
default mode (track) and `--independent` in the same process, as `bench_query.py` does. Writes
OUT.json (every report) and OUT.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path

HERE = Path(__file__).resolve().parent


def bench(pack: str, flight: str, load: int) -> dict:
    out = subprocess.run([sys.executable, str(HERE / "bench_query.py"), pack, flight,
                          "--modes", "default,independent", "--load", str(load)],
                         check=True, capture_output=True, text=True)
    return json.loads(out.stdout[out.stdout.index("{"):])


def table(rows: list[dict]) -> str:
    lines = ["| flight | load | threads | default fps | independent fps | ratio | ok (default / indep.) "
             "| dominant stage (default) |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        d, i = r["modes"]["default"], r["modes"]["independent"]
        lines.append(f"| {r['name']} | {r['load']} | {r['threads']} | {d['fps']:.2f} | {i['fps']:.2f} "
                     f"| {r['fps_ratio_default_vs_independent']:.2f} | {d['ok']}/{d['frames']} / "
                     f"{i['ok']}/{i['frames']} | {d['dominant_stage']} "
                     f"({d['mean_ms'][d['dominant_stage']]:.0f} of {d['mean_ms_total']:.0f} ms) |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("flights", nargs="+", help="NAME=PACK:FLIGHT")
    ap.add_argument("--load", default="0,1", help="competing busy processes, comma-separated")
    ap.add_argument("--out", type=Path, default=HERE.parent / "benchmarks" / "speed")
    args = ap.parse_args()
    rows = []
    for spec in args.flights:
        name, rest = spec.split("=", 1)
        pack, flight = rest.split(":", 1)
        for load in [int(x) for x in args.load.split(",")]:
            r = bench(pack, flight, load)
            r["name"] = name
            rows.append(r)
            print(table([r]).splitlines()[-1], flush=True)
    meta = {"when": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "cpus": os.cpu_count(), "machine": platform.machine(),
            "command": " ".join(["python", "tools/bench_speed.py", *sys.argv[1:]])}
    args.out.with_suffix(".json").write_text(json.dumps({**meta, "runs": rows}, indent=1) + "\n")
    args.out.with_suffix(".md").write_text(
        f"# Query speed\n\n`{meta['command']}` ({meta['when']}, {meta['cpus']} CPUs, {meta['machine']})."
        " fps = frames per second end to end at default settings, the first frame untimed (model"
        " load); load = competing busy processes (one core each).\n\n" + table(rows) + "\n")


if __name__ == "__main__":
    main()
