"""`mapdb demo`: the whole job on the bundled sample, end to end, in about a minute.

Builds a pack from the summer sample map, renders a flight over the autumn map of the same place
(a cross-season query, like a real mission flown months after the imagery was taken), localizes
it and prints the metrics.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional

SAMPLE = Path(__file__).resolve().parent / "data" / "sample_maps"  # package data: wheels have it
MAP = "sample_summer.tif"  # pack imagery
FLIGHT_MAP = "sample_autumn.tif"  # flight-time imagery


def sample_paths() -> tuple[Path, Path]:
    from mapdb.errors import InputError

    a, b = SAMPLE / MAP, SAMPLE / FLIGHT_MAP
    if not (a.is_file() and b.is_file()):
        raise InputError(f"sample maps missing in {SAMPLE}; reinstall mapdb, or regenerate them "
                         "from a source checkout with python tools/make_sample_map.py")
    return a, b


def run_demo(workdir: Path, threads: Optional[int] = None, echo: Callable = print,
             n_frames: int = 20) -> dict:
    from mapdb.build import build
    from mapdb.errors import InputError
    from mapdb.evaluate import evaluate_files, format_metrics
    from mapdb.outputs import check_outputs
    from mapdb.pack import format_info, info
    from mapdb.query import format_summary, query
    from mapdb.simulate import simulate

    workdir = Path(workdir)
    map_a, map_b = sample_paths()
    check_outputs({"-o": workdir}, [map_a, map_b], folders={"-o": [
        "sample.h5", "fixes.csv", "track.geojson", "metrics.json", "flight"]})
    try:
        workdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"-o {workdir}: {exc.strerror or exc}; choose another folder") from None
    pack = workdir / "sample.h5"
    echo(f"1/4 build {pack} from {map_a.name}")
    build([map_a], pack, overwrite=True, threads=threads)
    echo(format_info(info(pack)))
    flight = workdir / "flight"
    echo(f"2/4 simulate {n_frames} frames over {map_b.name} (another season) -> {flight}")
    csv_path = simulate(map_b, flight, pattern="lawnmower", n_frames=n_frames, alt_m=(90.0, 130.0),
                        hfov_deg=60.0, size=(640, 480), seed=7, overwrite=True)
    fixes = workdir / "fixes.csv"
    echo(f"3/4 query -> {fixes}")
    result = query(pack, csv_path, fixes, geojson=workdir / "track.geojson", overwrite=True,
                   threads=threads, profile=True)
    echo(format_summary(result, profile=True))
    echo("4/4 eval")
    metrics = evaluate_files(fixes, [csv_path], json_out=workdir / "metrics.json")
    echo(format_metrics(metrics))
    return metrics
