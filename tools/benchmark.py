"""The benchmark suite: the paper's methods on real cross-date imagery, one process, one report.

    python tools/benchmark.py                       # every benchmark and method (full run)
    python tools/benchmark.py --quick               # 4 frames per flight: a smoke run
    python tools/benchmark.py --benchmarks levir-austin,same-date --methods top1,topk --frames 8

Benchmarks (data from ../shared/data beside the checkout, or --data; a benchmark whose files are
absent is skipped with a message):
- levir-austin: one pack of the four earlier (A) LEVIR-CD Austin images; one flight per image pair
  rendered with `mapdb.simulate` from the later (B) image: a cross-date query (5-14 years).
- naip-northdakota: a pack of the 2009 NAIP image (5 m/px); flights rendered from 2012 and 2014 at
  high altitude: cross-season over a larger area.
- brighton: the 18 real DJI photos (EXIF GPS is the ground truth) against a pack of the orthophoto
  built with default settings.
- same-date: the levir-austin pack and flights, the same poses, rendered from the A images the pack
  was built from: the matching difficulty without the date gap (compare column by column).

Methods are query conf overrides inside mapdb's own retrieval pipeline (see METHODS). Every frame is
scored with `mapdb.evaluate`; tables come from `mapdb.evaluate.markdown_table`. Packs, flights and
fixes are cached in --workdir and reused when their inputs and settings are unchanged.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shlex
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Optional, Sequence

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data"
DEFAULT_WORKDIR = REPO / "out" / "benchmark"
DEFAULT_OUT = REPO / "benchmarks"
FULL_FRAMES = 16  # frames per simulated flight in a full run (the paper's flights are longer)
QUICK_FRAMES = 4

# name -> (short alias for --methods, query conf overrides)
METHODS: dict[str, tuple[str, dict]] = {
    "retrieval-only": ("retrieval", {"retrieval_only": True}),  # the retrieved tile's centre
    "SIFT + RANSAC": ("sift", {"matcher": "sift", "coarse": "none"}),
    "mapdb w/o SASCM": ("no-sascm", {"coarse": "none"}),
    "mapdb full (top-1)": ("top1", {"top_k": 1}),
    "mapdb full (top-k)": ("topk", {}),  # default top_k, candidates re-ranked by verification
    "mapdb full + LighterGlue": ("lighterglue", {"matcher": "lighterglue"}),
}
OPTIONAL_METHODS = {"mapdb full + LighterGlue"}  # run only when their model loads


# ------------------------------------------------------------------------------------ definitions
@dataclass(frozen=True)
class FlightSpec:
    """One column of a table: frames rendered from `source` (simulate kwargs) or real photos."""

    name: str
    source: Path  # GeoTIFF to render from, or the folder of photos
    simulate: Optional[dict] = None  # mapdb.simulate.simulate kwargs; None = real photos
    max_frames: Optional[int] = None  # real photos: use at most this many (evenly spaced)


@dataclass(frozen=True)
class Benchmark:
    name: str
    description: str
    pack_inputs: tuple[Path, ...]
    build: dict = field(default_factory=dict)  # mapdb.build.build kwargs beyond the defaults
    flights: tuple[FlightSpec, ...] = ()

    def missing(self) -> list[Path]:
        paths = list(self.pack_inputs) + [f.source for f in self.flights]
        return [p for p in paths if not p.exists()]


# Simulated cameras are nadir (tilt_deg=0), as a gimballed drone camera is: mapdb reports the image
# centre's ground point while the flight's truth is the drone's position, and a tilt of t degrees
# puts them alt * tan(t) apart (3 deg: 10 m at 200 m AGL, 63 m at 1200 m), which would be scored
# as localization error.
def _levir_flight(src: Path, n: int, seed: int) -> dict:
    # 170-230 m AGL, 60 deg x 640 px: 196-266 m x 147-199 m footprints (0.31-0.42 m/px) inside the
    # ~528 x 607 m image; frames 40 m apart over two lawnmower legs and the turn between them.
    return dict(pattern="lawnmower", n_frames=n, length_m=600.0, alt_m=(170.0, 230.0),
                hfov_deg=60.0, size=(640, 480), seed=seed, tilt_deg=0.0)


def _naip_flight(n: int, seed: int) -> dict:
    # 1000-1400 m AGL: 1.15-1.62 km x 0.87-1.21 km footprints (1.8-2.5 m/px) inside the
    # 4.67 x 3.6 km image; the path keeps the footprint radius from the edge.
    return dict(pattern="lawnmower", n_frames=n, length_m=5000.0, alt_m=(1000.0, 1400.0),
                hfov_deg=60.0, size=(640, 480), seed=seed, tilt_deg=0.0)


def default_benchmarks(data: Path, frames: Optional[int] = None) -> list[Benchmark]:
    """The suite over `data` (../shared/data). `frames`: frames per flight (None: full run; real
    photo flights then use every photo)."""
    n = frames or FULL_FRAMES
    lev = data / "levir-austin"
    a = tuple(lev / f"test_{i}_A_EPSG4326.tif" for i in range(1, 5))
    b = tuple(lev / f"test_{i}_B_EPSG4326.tif" for i in range(1, 5))
    naip = data / "naip-northdakota"
    nd = {y: naip / f"m_4709963_se_14_1_{y}.tif" for y in ("20090818", "20120731", "20140720")}
    bri = data / "brighton"
    return [
        Benchmark("levir-austin",
                  "pack: LEVIR-CD Austin test_1..4 A (earlier date), 0.5 m/px; flights rendered "
                  "from the B (later) images, 170-230 m AGL, nadir camera",
                  a, {}, tuple(FlightSpec(f"test_{i + 1}", b[i], _levir_flight(b[i], n, i + 1))
                               for i in range(4))),
        Benchmark("naip-northdakota",
                  "pack: NAIP 2009-08-18, 5 m/px; flights rendered from 2012-07-31 and "
                  "2014-07-20, 1000-1400 m AGL, nadir camera",
                  (nd["20090818"],), {},
                  (FlightSpec("2012", nd["20120731"], _naip_flight(n, 12)),
                   FlightSpec("2014", nd["20140720"], _naip_flight(n, 14)))),
        Benchmark("brighton",
                  "pack: the OpenDroneMap orthophoto (default build); flight: the 18 real DJI "
                  "photos, ground truth = their EXIF GPS",
                  (bri / "orthophoto.tif",), {},
                  (FlightSpec("DJI", bri / "images", None, frames),)),
        Benchmark("same-date",
                  "control: the levir-austin pack and poses, frames rendered from the A images "
                  "the pack was built from (no date gap)",
                  a, {}, tuple(FlightSpec(f"test_{i + 1} (A)", a[i], _levir_flight(a[i], n, i + 1))
                               for i in range(4))),
    ]


# ------------------------------------------------------------------------------------ caching
def _key(obj) -> str:
    """Short hash of settings + the inputs' identity (path, size, mtime), for cache reuse."""
    def ident(v):
        if isinstance(v, Path):
            st = v.stat() if v.exists() else None
            return [str(v.resolve()), st.st_size if st else None, st.st_mtime_ns if st else None]
        if isinstance(v, dict):
            return {str(k): ident(x) for k, x in sorted(v.items())}
        if isinstance(v, (list, tuple)):
            return [ident(x) for x in v]
        return v

    text = json.dumps(ident(obj), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:10]


# mapdb sources whose code decides a pack's or a rendered flight's bytes: a cached artefact made by
# other code is rebuilt, so a report never mixes packs of an older extractor with newer queries.
PACK_CODE = ("build.py", "tiling.py", "extract.py", "pack.py", "index.py", "geo.py", "models")
FLIGHT_CODE = ("simulate.py", "flight", "geo.py")


def _code_hash(names: Sequence[str]) -> str:
    import mapdb

    root = Path(mapdb.__file__).parent
    h = hashlib.sha256()
    for name in names:
        p = root / name
        for f in sorted(p.rglob("*.py")) if p.is_dir() else [p]:
            h.update(f.relative_to(root).as_posix().encode())
            h.update(f.read_bytes() if f.is_file() else b"")
    return h.hexdigest()[:12]


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in text.lower()).strip("-")


def ensure_pack(bench: Benchmark, workdir: Path, threads: Optional[int], device: str,
                log: Callable[[str], None]) -> Path:
    """The benchmark's pack, built unless a pack of the same inputs and settings is cached."""
    from mapdb.build import build

    key = _key({"inputs": list(bench.pack_inputs), "build": bench.build,
                "code": _code_hash(PACK_CODE)})
    pack = workdir / "packs" / f"{_slug(Path(bench.pack_inputs[0]).stem)}-{key}.h5"
    if pack.is_file():
        log(f"  pack {pack} (cached)")
        return pack
    pack.parent.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    build(list(bench.pack_inputs), pack, overwrite=True, threads=threads, device=device,
          progress=False, **bench.build)
    log(f"  pack {pack} built in {time.perf_counter() - t:.0f} s")
    return pack


def ensure_flight(spec: FlightSpec, workdir: Path, log: Callable[[str], None]) -> Path:
    """The flight (CSV or photo folder), rendered unless the same rendering is cached."""
    from mapdb.simulate import simulate

    if spec.simulate is None:
        return spec.source
    key = _key({"source": spec.source, "simulate": spec.simulate,
                "code": _code_hash(FLIGHT_CODE)})
    out = workdir / "flights" / f"{_slug(spec.source.stem)}-{key}"
    csv_path = out / "flight.csv"
    done = out / ".complete"  # written last: a rendering interrupted half-way is redone
    if done.is_file() and csv_path.is_file():
        return csv_path
    csv_path = simulate(spec.source, out, overwrite=True, **spec.simulate)
    done.write_text("ok\n")
    log(f"  flight {spec.name}: rendered {csv_path}")
    return csv_path


def select_frames(frames: list, max_frames: Optional[int]) -> list:
    """At most `max_frames` evenly spaced frames (all when None or enough)."""
    if max_frames is None or max_frames >= len(frames):
        return list(frames)
    if max_frames <= 0:
        return []
    idx = sorted({round(i * (len(frames) - 1) / max(max_frames - 1, 1)) for i in range(max_frames)})
    return [frames[i] for i in idx]


# ------------------------------------------------------------------------------------ running
def score(fixes_csv: Path, flight: Path, names: Optional[set] = None) -> dict:
    """mapdb.evaluate metrics of one flight's fixes; `names`: only these frames have truth (a
    subset of the flight was run), so the frames left out do not count as missing."""
    from mapdb import evaluate

    if names is None:
        return evaluate.evaluate_files(fixes_csv, [flight])
    truth = {k: v for k, v in evaluate.ground_truth(flight).items() if k in names}
    rows = evaluate.read_fixes(fixes_csv)
    per_frame = evaluate.frame_errors(rows, truth)
    m = evaluate.metrics(per_frame, rows)
    m.update(fixes=str(fixes_csv), flights=[str(flight)], frames=per_frame)
    return m


def method_available(name: str, device: str) -> Optional[str]:
    """None when the method can run here, else why not (optional models only)."""
    if name not in OPTIONAL_METHODS:
        return None
    try:
        from mapdb.models import load_model

        load_model("lighterglue", device=device)
    except Exception as exc:  # any failure to import/load: skip the row, say why
        return f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    return None


def run_method(pack: Path, flights: dict[str, tuple[Path, list, Optional[set]]], conf: dict,
               out_dir: Path, device: str = "cpu") -> dict:
    """Localize every flight with one Localizer; fixes.csv per flight in out_dir; metrics.

    flights: {column: (flight path, frames to run, their names when they are a subset of the
    flight else None)}. Returns {"per_flight": {column: metrics},
    "load_s", "wall_s" (load + every frame), "frames", "fps" (frames / localization seconds)}.
    """
    from mapdb.query import Localizer, write_fixes

    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    loc = Localizer(pack, conf, device=device)
    load_s = time.perf_counter() - t0
    per, n, loc_s = {}, 0, 0.0
    for col, (flight, frames, subset) in flights.items():
        t = time.perf_counter()
        loc.new_flight()
        fixes = [loc.localize(fr) for fr in frames]
        loc_s += time.perf_counter() - t
        n += len(fixes)
        csv_path = out_dir / f"{_slug(col)}.csv"
        write_fixes(fixes, csv_path, profile=True)
        per[col] = score(csv_path, flight, subset)
    wall = time.perf_counter() - t0
    return dict(per_flight=per, load_s=round(load_s, 2), wall_s=round(wall, 2), frames=n,
                fps=round(n / loc_s, 3) if loc_s > 0 else None)


def _read(flight: Path) -> list:
    from mapdb.flight import read_flight

    return read_flight(flight)


def run_benchmark(bench: Benchmark, methods: Sequence[str], workdir: Path, *,
                  threads: Optional[int] = None, device: str = "cpu",
                  log: Callable[[str], None] = print) -> dict:
    """Pack, flights and every method of one benchmark; a failing method is recorded, not raised."""
    log(f"[{bench.name}] {bench.description}")
    bdir = workdir / bench.name
    pack = ensure_pack(bench, workdir, threads, device, log)
    flights: dict[str, tuple[Path, list, Optional[set]]] = {}
    flight_info: dict[str, dict] = {}
    for spec in bench.flights:
        path = ensure_flight(spec, workdir, log)
        every = _read(path)
        frames = select_frames(every, spec.max_frames)
        subset = {f.name for f in frames} if len(frames) < len(every) else None
        flights[spec.name] = (path, frames, subset)
        flight_info[spec.name] = dict(path=str(path), source=str(spec.source), frames=len(frames),
                                      simulate=spec.simulate)
    from mapdb.pack import info

    pinfo = info(pack)
    keys = ("tiles", "levels", "tile_px", "crs", "counts", "area_km2", "bytes", "index")
    result = dict(description=bench.description, pack=str(pack),
                  pack_info={k: pinfo[k] for k in keys if k in pinfo},
                  flights=flight_info, methods={}, errors={})
    for name in methods:
        _, conf = METHODS[name]
        try:
            r = run_method(pack, flights, conf, bdir / "fixes" / _slug(name), device=device)
        except Exception as exc:  # keep the other methods' results; the report says what failed
            log(f"  {name}: FAILED {type(exc).__name__}: {exc}")
            traceback.print_exc(file=sys.stderr)
            result["errors"][name] = f"{type(exc).__name__}: {exc}"
            continue
        r["conf"] = conf
        result["methods"][name] = r
        cells = ", ".join(f"{c} {_pct(m.get('sr_all'))}" for c, m in r["per_flight"].items())
        log(f"  {name}: SR_all {cells}; {r['frames']} frames in {r['wall_s']:.0f} s "
            f"({r['fps'] or 0:.2f} frames/s)")
    return result


def _pct(v) -> str:
    return "-" if v is None else f"{v:.2f}"


# ------------------------------------------------------------------------------------ report
def machine_info(threads: Optional[int], device: str) -> dict:
    import torch

    from mapdb import __version__

    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    commit = None
    try:  # read-only: which code produced the numbers
        commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                                capture_output=True, text=True, timeout=10).stdout.strip() or None
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--", "mapdb"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        if commit and dirty:
            commit += " (mapdb/ modified)"
    except (OSError, subprocess.SubprocessError):
        pass
    gpu = torch.cuda.get_device_name(0) if device == "cuda" and torch.cuda.is_available() else None
    return dict(nproc=os.cpu_count(), cpu=cpu, torch_threads=torch.get_num_threads(),
                threads_arg=threads, device=device, gpu=gpu, python=platform.python_version(),
                torch=torch.__version__, mapdb=__version__, commit=commit)


def render_markdown(report: dict) -> str:
    from mapdb.evaluate import markdown_table

    meta = report["meta"]
    m = meta["machine"]
    lines = [
        "# mapdb benchmark results", "",
        f"- command: `{meta['command']}`",
        f"- started: {meta['date']} (UTC), total wall time {meta['wall_s']:.0f} s",
        f"- machine: nproc {m['nproc']}, {m['cpu']}, torch threads {m['torch_threads']}, "
        f"device {m['device']}{' (' + m['gpu'] + ')' if m.get('gpu') else ''}; mapdb {m['mapdb']}"
        f"{', commit ' + m['commit'] if m.get('commit') else ''}",
        f"- frames per simulated flight: {meta['frames']}"
        + (" (--quick smoke run: too few frames for conclusions)" if meta["quick"] else ""),
        "",
    ]
    speed_rows = {}
    for bname, b in report["benchmarks"].items():
        lines += [f"## {bname}", "", b["description"], ""]
        pi = b.get("pack_info", {})
        counts = pi.get("counts") or {}
        lines.append(f"Pack: {Path(b['pack']).name}, {counts.get('tiles', '?')} tiles of "
                     f"{pi.get('tile_px', '?')} px at {pi.get('levels')} m/px in {pi.get('crs')}. "
                     "Flights: " + ", ".join(f"{c} {f['frames']} frames"
                                             for c, f in b["flights"].items()) + ".")
        lines.append("")
        cols = list(b["flights"])
        res = {name: r["per_flight"] for name, r in b["methods"].items()}
        if res:
            lines += [markdown_table(res, cols), ""]
        for name, err in b.get("errors", {}).items():
            lines.append(f"- {name}: FAILED ({err})")
        if b.get("errors"):
            lines.append("")
        for name, r in b["methods"].items():
            speed_rows.setdefault(name, {})[bname] = r
    if speed_rows:
        names = list(report["benchmarks"])
        lines += ["## Speed", "",
                  "Frames per second of localization (model loading excluded) and wall seconds "
                  "for the benchmark's frames (loading included).", "",
                  "| Method | " + " | ".join(names) + " |", "|" + "---|" * (len(names) + 1)]
        for name, per in speed_rows.items():
            cells = [f"{per[b]['fps']:.2f} fps / {per[b]['wall_s']:.0f} s ({per[b]['frames']} fr)"
                     if b in per and per[b].get("fps") else "-" for b in names]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    if report.get("skipped"):
        lines += ["## Skipped", ""] + [f"- {s}" for s in report["skipped"]] + [""]
    return "\n".join(lines)


def write_report(report: dict, out_dir: Path) -> tuple[Path, Path]:
    """results.json (everything, per-frame records included) and results.md (the tables)."""
    from mapdb.evaluate import to_jsonable

    out_dir.mkdir(parents=True, exist_ok=True)
    js, md = out_dir / "results.json", out_dir / "results.md"
    for path, text in ((js, json.dumps(to_jsonable(report), indent=1, allow_nan=False) + "\n"),
                       (md, render_markdown(report) + "\n")):
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text)
        tmp.replace(path)
    return md, js


def resolve_methods(text: Optional[str]) -> list[str]:
    """--methods: full names or aliases (comma separated, case-insensitive); None = all."""
    if not text:
        return list(METHODS)
    lookup = {n.lower(): n for n in METHODS} | {a.lower(): n for n, (a, _) in METHODS.items()}
    out = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        if part.lower() not in lookup:
            known = ", ".join(a for a, _ in METHODS.values())
            raise SystemExit(f"--methods: unknown method {part!r}; use one of {known}")
        out.append(lookup[part.lower()])
    return list(dict.fromkeys(out))


def run_suite(benchmarks: Sequence[Benchmark], methods: Sequence[str], workdir: Path,
              out_dir: Path, *, command: str, frames: int, quick: bool,
              threads: Optional[int] = None, device: str = "cpu",
              log: Callable[[str], None] = print) -> dict:
    """Every benchmark x method; writes results.md / results.json to out_dir; returns the report."""
    from mapdb import extract

    extract.set_threads(threads)
    t0 = time.perf_counter()
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    machine = machine_info(threads, device)  # before running: the commit that produced the numbers
    skipped, runnable = [], []
    for name in methods:
        why = method_available(name, device)
        if why is None:
            runnable.append(name)
        else:
            skipped.append(f"method {name}: its model does not load ({why})")
            log(f"skip method {name}: {why}")
    report: dict = {"benchmarks": {}, "skipped": skipped}
    for bench in benchmarks:
        missing = bench.missing()
        if missing:
            msg = f"benchmark {bench.name}: data absent ({', '.join(map(str, missing[:2]))}" \
                  f"{' ...' if len(missing) > 2 else ''})"
            log(f"skip {msg}")
            skipped.append(msg)
            continue
        report["benchmarks"][bench.name] = run_benchmark(bench, runnable, workdir,
                                                         threads=threads, device=device, log=log)
    report["meta"] = dict(command=command, date=started, wall_s=round(time.perf_counter() - t0, 1),
                          frames=frames, quick=quick, methods=list(runnable), workdir=str(workdir),
                          machine=machine, method_conf={n: METHODS[n][1] for n in runnable})
    md, js = write_report(report, out_dir)
    log(f"wrote {md} and {js} in {report['meta']['wall_s']:.0f} s")
    return report


def main(argv: Optional[list[str]] = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help=f"{QUICK_FRAMES} frames per flight")
    ap.add_argument("--frames", type=int, default=None,
                    help=f"frames per flight (default {FULL_FRAMES}; real photos: all)")
    ap.add_argument("--methods", default=None, help="comma-separated names or aliases: "
                    + ", ".join(a for a, _ in METHODS.values()))
    ap.add_argument("--benchmarks", default=None, help="comma-separated: levir-austin, "
                    "naip-northdakota, brighton, same-date (default all)")
    ap.add_argument("--workdir", type=Path, default=DEFAULT_WORKDIR,
                    help="packs, flights and fixes (cached and reused)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="folder for results.md/json")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared data folder")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    args = ap.parse_args(argv)
    if args.frames is not None and args.frames < 1:
        ap.error("--frames must be >= 1")
    frames = args.frames or (QUICK_FRAMES if args.quick else None)
    benches = default_benchmarks(args.data, frames)
    if args.benchmarks:
        want = [b.strip() for b in args.benchmarks.split(",") if b.strip()]
        unknown = sorted(set(want) - {b.name for b in benches})
        if unknown:
            ap.error(f"--benchmarks: unknown {', '.join(unknown)}; use "
                     + ", ".join(b.name for b in benches))
        benches = [b for b in benches if b.name in want]
    methods = resolve_methods(args.methods)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    argv_used = sys.argv[1:] if argv is None else argv
    command = "python tools/benchmark.py " + " ".join(shlex.quote(a) for a in argv_used)
    return run_suite(benches, methods, args.workdir, args.out, command=command.strip(),
                     frames=frames or FULL_FRAMES, quick=args.quick, threads=args.threads,
                     device=args.device, log=log)


if __name__ == "__main__":
    main()
