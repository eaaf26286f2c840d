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
scored with `mapdb.evaluate`; tables come from `mapdb.evaluate.markdown_table`. Packs and rendered
flights are cached in --workdir (keyed by their inputs, settings and the code that makes them);
fixes are recomputed every run.
"""

from __future__ import annotations

import argparse
import dataclasses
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

# name -> (short alias for --methods, query conf overrides). The paper's methods localize every
# frame alone (`independent`); "mapdb default" is what `mapdb query` does: the same matching
# with the track filter over the flight.
IND = {"independent": True}
METHODS: dict[str, tuple[str, dict]] = {
    "retrieval-only": ("retrieval", {"retrieval_only": True}),  # the retrieved tile's centre
    "SIFT + RANSAC": ("sift", {"matcher": "sift", "coarse": "none", **IND}),
    "mapdb w/o SASCM": ("no-sascm", {"coarse": "none", **IND}),
    "mapdb full (top-1)": ("top1", {"top_k": 1, **IND}),
    "mapdb full (top-k)": ("topk", IND),  # --independent: the paper's per-frame mode
    "mapdb default (track)": ("track", {}),  # mapdb query as shipped
    "mapdb full + LighterGlue": ("lighterglue", {"matcher": "lighterglue", **IND}),
    # #11: the head `mapdb train sascm` shipped (mapdb/weights/sascm_head.md), else as top-k
    "mapdb full + trained SASCM": ("trained-sascm",
                                   {"head": str(REPO / "mapdb" / "weights" / "sascm_head.pt"), **IND}),
    # ... on the query's full coarse grid (no pooling: 2^4 x the work), to see what pooling costs
    "mapdb full + trained SASCM, full grid": ("trained-sascm-full", {
        "head": str(REPO / "mapdb" / "weights" / "sascm_head.pt"), "head_pool": 1, **IND}),
    # #11: XFeat fine-tuned by `mapdb train fine`: $MAPDB_FINE_WEIGHTS (nothing ships yet)
    "mapdb full + fine-tuned XFeat": ("fine-tuned",
                                      {"fine_weights": os.environ.get("MAPDB_FINE_WEIGHTS", str(
                                          REPO / "mapdb" / "weights" / "xfeat_finetuned.pt")),
                                       **IND}),
}
OPTIONAL_METHODS = {"mapdb full + LighterGlue"}  # run only when their model loads
FILE_METHODS = {"mapdb full + fine-tuned XFeat": "fine_weights"}  # run only when the file exists
TRACK_METHODS = ("mapdb full (top-k)", "mapdb default (track)")  # the pose / track flights


# ------------------------------------------------------------------------------------ definitions
@dataclass(frozen=True)
class FlightSpec:
    """One column of a table: frames rendered from `source` (simulate kwargs) or real photos."""

    name: str
    source: Path  # GeoTIFF to render from, or the folder of photos
    simulate: Optional[dict] = None  # mapdb.simulate.simulate kwargs; None = real photos
    max_frames: Optional[int] = None  # real photos: use at most this many (evenly spaced)
    methods: Optional[tuple[str, ...]] = None  # run only these (None: every selected method)
    attitude: bool = True  # False: the logged roll/pitch are withheld from the query
    dem: Optional[str] = None  # the simulator renders over this benchmark DEM (see DEMS)


@dataclass(frozen=True)
class Benchmark:
    name: str
    description: str
    pack_inputs: tuple[Path, ...]
    build: dict = field(default_factory=dict)  # mapdb.build.build kwargs beyond the defaults
    flights: tuple[FlightSpec, ...] = ()
    dem: Optional[str] = None  # the pack is built with this benchmark DEM (see DEMS)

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
    # 4.67 x 3.6 km image; the path keeps the footprint radius from the edge. 30 m/s: a fixed
    # wing (the frame times follow; the track drops its lock over gaps above max_gap_s).
    return dict(pattern="lawnmower", n_frames=n, length_m=5000.0, alt_m=(1000.0, 1400.0),
                hfov_deg=60.0, size=(640, 480), seed=seed, tilt_deg=0.0, speed_mps=30.0)


def _tilted(flight: dict, tilt: float, noise: float = 0.5, **kw) -> dict:
    """A flight rendered with roll and pitch drawn in [-tilt, tilt] and logged with noise."""
    return {**flight, "tilt_deg": tilt, "attitude_noise_deg": noise, **kw}


def default_benchmarks(data: Path, frames: Optional[int] = None) -> list[Benchmark]:
    """The suite over `data` (../shared/data). `frames`: frames per flight (None: full run; real
    photo flights then use every photo). Tilted flights (camera pose) and long ones (the track)
    run the two mapdb modes only; long flights have LONG_FRAMES frames (4 x `frames` in a quick
    run)."""
    n = frames or FULL_FRAMES
    long_n = LONG_FRAMES if frames is None or frames > QUICK_FRAMES else frames * 4
    lev = data / "levir-austin"
    a = tuple(lev / f"test_{i}_A_EPSG4326.tif" for i in range(1, 5))
    b = tuple(lev / f"test_{i}_B_EPSG4326.tif" for i in range(1, 5))
    naip = data / "naip-northdakota"
    nd = {y: naip / f"m_4709963_se_14_1_{y}.tif" for y in ("20090818", "20120731", "20140720")}
    bri = data / "brighton"
    tm = TRACK_METHODS
    lev_fixed_wing = _tilted(_levir_flight(b[0], n, 31), 10.0,  # bank / pitch up to 10 deg
                             alt_m=(120.0, 160.0))  # lower: the tilted footprint fits the image
    lev_gimbal = _tilted(_levir_flight(b[1], n, 32), 2.0)  # gimbal wobble up to 2 deg
    # an oblique gimbal: pitched 30 deg forward (DJI -60), wobbling 2 deg; lower, so that the
    # footprint (up to 55 deg off nadir at its far edge) fits the 512 m image
    lev_oblique = _tilted(_levir_flight(b[3], n, 36), 2.0, alt_m=(110.0, 140.0), pitch_deg=30.0)
    naip_tilt = _tilted(_naip_flight(n, 33), 5.0, alt_m=(1000.0, 1800.0))
    return [
        Benchmark("levir-austin",
                  "pack: LEVIR-CD Austin test_1..4 A (earlier date), 0.5 m/px; flights rendered "
                  "from the B (later) images, 170-230 m AGL: nadir (test_1..4), tilted up to "
                  "10 deg (fixed wing, 120-160 m) and 2 deg (gimbal) with the attitude logged (0.5 deg "
                  "noise) or withheld, an oblique gimbal pitched 30 deg forward (110-140 m, "
                  "logged), and a long flight for the track",
                  a, {}, tuple(FlightSpec(f"test_{i + 1}", b[i], _levir_flight(b[i], n, i + 1))
                               for i in range(4)) + (
                      FlightSpec("tilt10 +att", b[0], lev_fixed_wing, methods=tm),
                      FlightSpec("tilt10 no att", b[0], lev_fixed_wing, methods=tm,
                                 attitude=False),
                      FlightSpec("wobble2 +att", b[1], lev_gimbal, methods=tm),
                      FlightSpec("wobble2 no att", b[1], lev_gimbal, methods=tm, attitude=False),
                      FlightSpec("oblique30 +att", b[3], lev_oblique, methods=tm),
                      FlightSpec(f"long {long_n}", b[2], {**_levir_flight(b[2], long_n, 34),
                                                          "length_m": 40.0 * (long_n - 1)},
                                 methods=tm))),
        Benchmark("naip-northdakota",
                  "pack: NAIP 2009-08-18, 5 m/px; flights rendered from 2012-07-31 and "
                  "2014-07-20, 1000-1400 m AGL nadir, 1000-1800 m tilted up to 5 deg (attitude "
                  "logged with 0.5 deg noise, or withheld), a long flight, and a control: the "
                  "tilted flight rendered from the pack's own 2009 image",
                  (nd["20090818"],), {},
                  (FlightSpec("2012", nd["20120731"], _naip_flight(n, 12)),
                   FlightSpec("2014", nd["20140720"], _naip_flight(n, 14)),
                   FlightSpec("tilt5 +att", nd["20120731"], naip_tilt, methods=tm),
                   FlightSpec("tilt5 no att", nd["20120731"], naip_tilt, methods=tm,
                              attitude=False),
                   FlightSpec(f"long {long_n}", nd["20140720"],
                              {**_naip_flight(long_n, 35), "length_m": 120.0 * (long_n - 1)},
                              methods=tm),
                   FlightSpec("tilt5 +att (2009)", nd["20090818"], naip_tilt, methods=tm))),
        Benchmark("relief",
                  "pack: LEVIR test_1 A built with a synthetic hilly DEM (60 m of relief); "
                  "flight: test_1 B rendered over the same DEM (ray-terrain intersection), "
                  "170-230 m above the ground below, tilt up to 3 deg logged",
                  (a[0],), {}, (FlightSpec("hills", b[0], {**_tilted(_levir_flight(
                      b[0], n, 36), 3.0), "length_m": 500.0}, methods=tm, dem="hills"),),
                  dem="hills"),
        Benchmark("brighton",
                  "pack: the OpenDroneMap orthophoto (default build); flight: the 18 real DJI "
                  "photos, ground truth = their EXIF GPS",
                  (bri / "orthophoto.tif",), {},
                  (FlightSpec("DJI", bri / "images", None, frames),)),
        Benchmark("same-date",
                  "control: the levir-austin pack and poses, frames rendered from the A images "
                  "the pack was built from (no date gap): nadir, and the tilted flights with "
                  "their attitude logged (0.5 deg noise)",
                  a, {}, tuple(FlightSpec(f"test_{i + 1} (A)", a[i], _levir_flight(a[i], n, i + 1))
                               for i in range(4)) + (
                      FlightSpec("tilt10 +att (A)", a[0], _tilted(_levir_flight(a[0], n, 31), 10.0,
                                                                  alt_m=(120.0, 160.0)), methods=tm),
                      FlightSpec("wobble2 +att (A)", a[1], _tilted(_levir_flight(a[1], n, 32), 2.0),
                                 methods=tm))),
    ]


LONG_FRAMES = 100
# Benchmark DEMs, generated (nothing like them ships in ../shared): name -> (raster it covers,
# peak-to-peak relief in metres, wavelength in metres)
DEMS = {"hills": ("levir-austin/test_1_A_EPSG4326.tif", 60.0, 350.0)}


def ensure_dem(name: str, data: Path, workdir: Path) -> Path:
    """A smooth synthetic relief over the named raster's footprint (its CRS, 4x coarser)."""
    import numpy as np
    import rasterio

    base, relief, wavelength = DEMS[name]
    out = workdir / "dem" / f"{name}.tif"
    if out.is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    with rasterio.open(data / base) as src:
        h, w = src.height // 4, src.width // 4
        t = src.transform * rasterio.Affine.scale(src.width / w, src.height / h)
        crs = src.crs
        res_m = 4 * 0.55  # LEVIR's ~0.55 m pixels, 4x coarser
    yy, xx = np.mgrid[0:h, 0:w] * res_m
    k = 2 * np.pi / wavelength
    z = 200.0 + relief / 2 * (0.6 * np.sin(k * xx) * np.cos(0.8 * k * yy)
                              + 0.4 * np.sin(0.5 * k * (xx + yy)))
    tmp = out.with_name(out.name + ".tmp.tif")
    with rasterio.open(tmp, "w", driver="GTiff", height=h, width=w, count=1, dtype="float32",
                       crs=crs, transform=t) as dst:
        dst.write(z.astype(np.float32), 1)
    tmp.replace(out)
    return out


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
PACK_CODE = ("build.py", "tiling.py", "extract.py", "pack.py", "store", "index.py", "geo.py", "models")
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
                log: Callable[[str], None], data: Path = DEFAULT_DATA) -> Path:
    """The benchmark's pack, built unless a pack of the same inputs and settings is cached."""
    from mapdb.build import build

    extra = {"dem": ensure_dem(bench.dem, data, workdir)} if bench.dem else {}
    key = _key({"inputs": list(bench.pack_inputs), "build": {**bench.build, **extra},
                "code": _code_hash(PACK_CODE)})
    pack = workdir / "packs" / f"{_slug(Path(bench.pack_inputs[0]).stem)}-{key}.h5"
    if pack.is_file():
        log(f"  pack {pack} (cached)")
        return pack
    pack.parent.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    build(list(bench.pack_inputs), pack, overwrite=True, threads=threads, device=device,
          progress=False, **bench.build, **extra)
    log(f"  pack {pack} built in {time.perf_counter() - t:.0f} s")
    return pack


def ensure_flight(spec: FlightSpec, workdir: Path, log: Callable[[str], None],
                  data: Path = DEFAULT_DATA) -> Path:
    """The flight (CSV or photo folder), rendered unless the same rendering is cached."""
    from mapdb.simulate import simulate

    if spec.simulate is None:
        return spec.source
    sim = {**spec.simulate, **({"dem": ensure_dem(spec.dem, data, workdir)} if spec.dem else {})}
    key = _key({"source": spec.source, "simulate": sim, "code": _code_hash(FLIGHT_CODE)})
    out = workdir / "flights" / f"{_slug(spec.source.stem)}-{key}"
    csv_path = out / "flight.csv"
    done = out / ".complete"  # written last: a rendering interrupted half-way is redone
    if done.is_file() and csv_path.is_file():
        return csv_path
    csv_path = simulate(spec.source, out, overwrite=True, **sim)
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
    """mapdb.evaluate metrics of one flight's fixes, the camera's position (lat/lon) scored
    against the truth (the drone), plus `centre`: the same fixes' image-centre ground points
    (what the paper reports) against the same truth, and `pose`: height and attitude errors
    where the flight logs the truth. `names`: only these frames have truth (a subset of the
    flight was run), so the frames left out do not count as missing."""
    from mapdb import evaluate

    truth = evaluate.ground_truth(flight)
    if names is not None:
        truth = {k: v for k, v in truth.items() if k in names}
    rows = evaluate.read_fixes(fixes_csv)
    per_frame = evaluate.frame_errors(rows, truth)
    m = evaluate.metrics(per_frame, rows)
    centre = evaluate.metrics(evaluate.frame_errors(rows, truth, position="centre"), rows)
    m["centre"] = {k: centre.get(k) for k in ("sr_all", "median_m", "p90_m", "n_drift",
                                                "n_fixed")}
    m["pose"] = pose_errors(rows, flight)
    m.update(fixes=str(fixes_csv), flights=[str(flight)], frames=per_frame)
    return m


def pose_errors(rows: list[dict], flight: Path) -> Optional[dict]:
    """Median height error (fraction of the true height above ground) and attitude error
    (degrees, roll and pitch) of the ok fixes with a solved pose, and the frames' median GSD;
    None for flights without that truth (real photos)."""
    import csv as _csv

    import numpy as np

    if not Path(flight).is_file():
        return None
    truth = {r["image"]: r for r in _csv.DictReader(open(flight, newline=""))}
    alt, att, gsd = [], [], []
    for r in rows:
        t = truth.get(str(r.get("image")))
        if t is None or r.get("status") != "ok" or r.get("alt_m") is None:
            continue
        if t.get("alt_agl_m"):
            alt.append(abs(r["alt_m"] / float(t["alt_agl_m"]) - 1))
        roll_t = t.get("true_roll_deg") or t.get("roll_deg")
        pitch_t = t.get("true_pitch_deg") or t.get("pitch_deg")
        if roll_t and pitch_t and r.get("roll_deg") is not None:
            att.append(float(np.hypot(r["roll_deg"] - float(roll_t),
                                      r["pitch_deg"] - float(pitch_t))))
        if t.get("gsd_m"):
            gsd.append(float(t["gsd_m"]))
    if not alt:
        return None
    return {"alt_err_median": float(np.median(alt)), "n": len(alt),
            "att_err_median_deg": float(np.median(att)) if att else None,
            "gsd_median_m": float(np.median(gsd)) if gsd else None}


def method_available(name: str, device: str) -> Optional[str]:
    """None when the method can run here, else why not (optional models only)."""
    if name in FILE_METHODS:
        path = Path(METHODS[name][1][FILE_METHODS[name]])
        return None if path.is_file() else f"{path} absent (set MAPDB_FINE_WEIGHTS)"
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
        if not frames:
            continue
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
                  log: Callable[[str], None] = print, data: Path = DEFAULT_DATA,
                  fixes_dir: Optional[Path] = None) -> dict:
    """Pack, flights and every method of one benchmark; a failing method is recorded, not raised.
    The fixes go to `fixes_dir`/METHOD/FLIGHT.csv (default: the workdir's, which the next run
    with other frames rewrites; `main` keeps them under the report's folder)."""
    log(f"[{bench.name}] {bench.description}")
    fixes_dir = fixes_dir if fixes_dir is not None else workdir / bench.name / "fixes"
    by_name = {f.name: f for f in bench.flights}
    pack = ensure_pack(bench, workdir, threads, device, log, data)
    flights: dict[str, tuple[Path, list, Optional[set]]] = {}
    flight_info: dict[str, dict] = {}
    for spec in bench.flights:
        path = ensure_flight(spec, workdir, log, data)
        every = _read(path)
        if not spec.attitude:  # the log withholds the camera's attitude
            every = [dataclasses.replace(f, roll_deg=None, pitch_deg=None, attitude_sigma_deg=None)
                     for f in every]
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
        mine = {c: v for c, v in flights.items()
                if by_name[c].methods is None or name in by_name[c].methods}
        if not mine:
            continue
        try:
            r = run_method(pack, mine, conf, fixes_dir / _slug(name), device=device)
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

    from mapdb.threads import cpu_model

    cpu = cpu_model()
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
        lines += _pose_section(b) + _track_section(b) + _calibration_section(b)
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


def _m(v, fmt=".2f") -> str:
    return "-" if v is None else f"{v:{fmt}}"


def _pose_section(b: dict) -> list[str]:
    """Camera position vs image centre, both scored against the drone, for mapdb's default."""
    r = b["methods"].get("mapdb default (track)")
    if not r:
        return []
    out = ["Camera position (`position=camera`, lat/lon) vs image centre (`position=centre`, "
           "ground_lat/lon) of the same fixes, both against the drone's true position "
           "(mapdb default):", "",
           "| flight | camera SR@25 / median / p90 (m) | centre SR@25 / median / p90 (m) | "
           "median / GSD | height err | attitude err |", "|---|---|---|---|---|---|"]
    for col, m in r["per_flight"].items():
        c, pz = m.get("centre") or {}, m.get("pose") or {}
        gsd = pz.get("gsd_median_m")
        ratio = m["median_m"] / gsd if gsd and m.get("median_m") is not None else None
        out.append(f"| {col} | {_m(m.get('sr_all'))} / {_m(m.get('median_m'), '.1f')} / "
                   f"{_m(m.get('p90_m'), '.1f')} | {_m(c.get('sr_all'))} / "
                   f"{_m(c.get('median_m'), '.1f')} / {_m(c.get('p90_m'), '.1f')} | "
                   f"{_m(ratio, '.1f')} | {_m(pz.get('alt_err_median'), '.1%')} | "
                   f"{_m(pz.get('att_err_median_deg'), '.1f')} deg |")
    return out + [""]


def _track_section(b: dict) -> list[str]:
    """Default (track) vs --independent: success over all frames and false fixes (> 50 m)."""
    d, i = b["methods"].get("mapdb default (track)"), b["methods"].get("mapdb full (top-k)")
    if not d or not i:
        return []
    out = ["Track (default) vs `--independent`: SR_all and false fixes (ok fixes > 50 m off; "
           "silent: of those, the ones whose truth lies outside their own 99 % ellipse):",
           "", "| flight | default SR_all | default false (silent) | independent SR_all | "
           "independent false (silent) |", "|---|---|---|---|---|"]
    for col, m in d["per_flight"].items():
        mi = i["per_flight"].get(col, {})
        out.append(f"| {col} | {_m(m.get('sr_all'))} | {m.get('n_drift', '-')} "
                   f"({m.get('n_silent', '-')}) | {_m(mi.get('sr_all'))} | "
                   f"{mi.get('n_drift', '-')} ({mi.get('n_silent', '-')}) |")
    return out + [""]


def _calibration_section(b: dict) -> list[str]:
    """Are the uncertainties honest? 95 % ellipse coverage and confidence reliability, pooled
    over the benchmark's flights, for mapdb's default."""
    from mapdb.evaluate import calibration

    r = b["methods"].get("mapdb default (track)")
    if not r:
        return []
    frames = [f for m in r["per_flight"].values() for f in m.get("frames", [])]
    cal = calibration(frames)
    if not cal:
        return []
    out = [f"Calibration (mapdb default, {len(frames)} frames): fixes inside their own 95 % "
           f"ellipse {_m(cal.get('inside_95'))} (of {cal.get('n_cov')}); confidence Brier "
           f"score {_m(cal.get('brier'), '.3f')} over {cal.get('n_conf', 0)} fixes.", ""]
    if cal.get("reliability"):
        out += ["| confidence bin | fixes | mean predicted | observed within 25 m |",
                "|---|---|---|---|"]
        out += [f"| {x['lo']:.1f}-{x['hi']:.1f} | {x['n']} | {x['predicted']:.2f} | "
                f"{x['observed']:.2f} |" for x in cal["reliability"]]
        out.append("")
    return out


def plot_reliability(report: dict, out_dir: Path) -> Optional[Path]:
    """benchmarks/reliability.png: confidence reliability per benchmark (predicted vs observed)."""
    from mapdb.evaluate import calibration

    curves = {}
    for bname, b in report["benchmarks"].items():
        r = b["methods"].get("mapdb default (track)")
        if r:
            cal = calibration([f for m in r["per_flight"].values() for f in m.get("frames", [])])
            if cal and cal.get("reliability"):
                curves[bname] = cal["reliability"]
    if not curves:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfectly calibrated")
    for name, rel in curves.items():
        ax.plot([x["predicted"] for x in rel], [x["observed"] for x in rel], "o-",
                label=f"{name} ({sum(x['n'] for x in rel)} fixes)")
    ax.set_xlabel("predicted P(error < 25 m) (confidence, binned)")
    ax.set_ylabel("observed fraction within 25 m")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_title("Fix confidence reliability (mapdb default)")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    path = out_dir / "reliability.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
    plot_reliability(report, out_dir)
    return md, js


def with_build_opts(benches: Sequence[Benchmark], text: str,
                    error: Callable[[str], None]) -> list[Benchmark]:
    """--build-opts: a JSON object of build() keyword arguments added to every benchmark's pack
    build (they enter the pack's cache key, so each setting gets its own pack)."""
    import inspect

    from mapdb.build import build, build_pack

    try:
        opts = json.loads(text)
    except ValueError as exc:
        error(f"--build-opts: not JSON ({exc})")
    if not isinstance(opts, dict):
        error("--build-opts: must be a JSON object of mapdb.build.build keyword arguments")
    known = {n for fn in (build, build_pack) for n, p in inspect.signature(fn).parameters.items()
             if p.kind is not p.VAR_KEYWORD} - {"inputs", "pack"}
    unknown = sorted(set(opts) - known)
    if unknown:
        error(f"--build-opts: unknown key(s) {', '.join(unknown)}; build() takes "
              f"{', '.join(sorted(known))}")
    return [dataclasses.replace(b, build={**b.build, **opts}) for b in benches]


def select_flights(benches: Sequence[Benchmark], text: str,
                   error: Callable[[str], None]) -> list[Benchmark]:
    """--flights: keep only the flights (columns) of these names; benchmarks left with none go."""
    want = {f.strip() for f in text.split(",") if f.strip()}
    out = [dataclasses.replace(b, flights=tuple(f for f in b.flights if f.name in want))
           for b in benches]
    out = [b for b in out if b.flights]
    if not out:
        error(f"--flights: no selected benchmark has a flight named {', '.join(sorted(want))}")
    return out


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
              log: Callable[[str], None] = print, data: Path = DEFAULT_DATA) -> dict:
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
        report["benchmarks"][bench.name] = run_benchmark(
            bench, runnable, workdir, threads=threads, device=device, log=log, data=data,
            fixes_dir=out_dir / "fixes" / bench.name)  # beside the report that cites them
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
    ap.add_argument("--benchmarks", default=None, help="comma-separated: levir-austin, relief, "
                    "naip-northdakota, brighton, same-date (default all)")
    ap.add_argument("--workdir", type=Path, default=DEFAULT_WORKDIR,
                    help="packs, flights and fixes (cached and reused)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="folder for results.md/json")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared data folder")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    ap.add_argument("--flights", default=None, help="comma-separated flight (column) names to "
                    "run, e.g. test_4,2012,2014 (default every flight)")
    ap.add_argument("--build-opts", default=None, metavar="JSON",
                    help='mapdb.build.build keyword arguments for every pack, e.g. '
                         '\'{"dense_dtype": "int8"}\' or \'{"compact": true}\' (benchmarks/size.md)')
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
    if args.flights:  # e.g. the training's validation places only (benchmarks/training.md)
        benches = select_flights(benches, args.flights, ap.error)
    if args.build_opts:
        benches = with_build_opts(benches, args.build_opts, ap.error)
    methods = resolve_methods(args.methods)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    argv_used = sys.argv[1:] if argv is None else argv
    command = "python tools/benchmark.py " + " ".join(shlex.quote(a) for a in argv_used)
    return run_suite(benches, methods, args.workdir, args.out, command=command.strip(),
                     frames=frames or FULL_FRAMES, quick=args.quick, threads=args.threads,
                     device=args.device, log=log, data=args.data)


if __name__ == "__main__":
    main()
