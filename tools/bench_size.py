"""The size table of #10 §3 (benchmarks/size.md): per storage encoding, MB/km² of the benchmark's
real-imagery pack (at 0.5 m/px) split by part, and SR_all per flight beside it.

Each encoding is one `tools/benchmark.py --build-opts JSON --workdir DIR` run; this reads the
runs' `DIR/report/results.json` and their packs:

    python tools/bench_size.py --run "today (float16, JPEG q90 4:4:4)=/tmp/size-bench-base" \\
        --run "int8=/tmp/size-bench-int8" ... [--method "mapdb full (top-k)"] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Optional

PARTS = ("dense", "imagery", "global", "index", "other")


def pack_row(pack: Path) -> dict:
    """MB/km² of a pack, in all and per part, and its encoding."""
    from mapdb.pack import info

    d = info(pack)
    area = d["area_km2"]
    return {"mb_km2": d["bytes"] / 1e6 / area, "area_km2": area, "tiles": d["tiles"],
            "levels": d["levels"], "encoding": d["encoding"],
            "parts": {k: v / 1e6 / area for k, v in d["storage"].items()}}


def run_row(workdir: Path, method: str, bench: str = "levir-austin") -> dict:
    report = json.loads((workdir / "report" / "results.json").read_text())
    b = report["benchmarks"][bench]
    per = b["methods"][method]["per_flight"]
    frames = {c: m["frames"] for c, m in per.items()}
    n = sum(len(f) for f in frames.values())
    ok = sum(1 for f in frames.values() for x in f
             if x.get("error_m") is not None and x["error_m"] < 25.0)
    row = pack_row(Path(b["pack"]))
    row["success"] = {f"{c}/{x['image']}": x.get("error_m") is not None and x["error_m"] < 25.0
                      for c, f in frames.items() for x in f}
    row.update(command=report["meta"]["command"], flights=list(per),
               sr={c: m.get("sr_all") for c, m in per.items()},
               mle={c: m.get("mle_paper_m") for c, m in per.items()},
               pooled_sr=ok / n if n else None, frames=n)
    return row


def _f(v: Optional[float], fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def table(rows: dict[str, dict]) -> str:
    first = next(iter(rows.values()))
    flights = first["flights"]
    head = ["option", "MB/km²", "dense / imagery / rest"] + flights + [
        "avg SR", "pooled SR", "avg MLE (m)", "frames won / lost"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in rows.items():
        p = r["parts"]
        rest = sum(p[k] for k in ("global", "index", "other"))
        srs = [r["sr"].get(c) for c in flights]
        mles = [v for v in (r["mle"].get(c) for c in flights) if v is not None]
        cells = [name, _f(r["mb_km2"]), f"{p['dense']:.2f} / {p['imagery']:.2f} / {rest:.2f}"]
        cells += [f"{_f(r['sr'].get(c))} / {_f(r['mle'].get(c), '.1f')}" for c in flights]
        cells += [_f(sum(s for s in srs if s is not None) / len(srs)), _f(r["pooled_sr"]),
                  _f(sum(mles) / len(mles) if mles else None, ".2f")]
        # frame by frame against the first row (today's default): which successes changed
        won = sum(1 for k, v in r["success"].items() if v and not first["success"].get(k))
        lost = sum(1 for k, v in r["success"].items() if not v and first["success"].get(k))
        cells.append(f"+{won} / -{lost}")
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def main(argv: Optional[list[str]] = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", action="append", required=True, metavar="NAME=WORKDIR")
    ap.add_argument("--method", default="mapdb full (top-k)")
    ap.add_argument("--benchmark", default="levir-austin")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here")
    args = ap.parse_args(argv)
    rows = {}
    for spec in args.run:
        name, _, wd = spec.rpartition("=")
        rows[name] = run_row(Path(wd), args.method, args.benchmark)
    print(table(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    print(file=sys.stderr)


if __name__ == "__main__":
    main()
