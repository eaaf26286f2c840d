"""The `mapdb` command line: a thin click layer over the library.

Commands parse options, call one library function and print. Heavy modules (torch, faiss, h5py) are
imported inside the commands so `mapdb --help` stays instant. Every `MapdbError` becomes one line on
stderr and exit status 1; Ctrl-C exits 130 without a traceback.
"""

from __future__ import annotations

import functools
import json
import logging
import signal
import sys
from pathlib import Path

import click

from mapdb import __version__
from mapdb.errors import MapdbError

logger = logging.getLogger("mapdb")


def configure_logging(verbosity: int) -> None:
    level = max(logging.DEBUG, logging.WARNING - 10 * verbosity)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("mapdb")
    root.handlers[:] = [handler]
    root.setLevel(level)


class Bounded(click.FloatRange):
    """click.FloatRange that also refuses NaN (it compares False with either bound)."""

    def convert(self, value, param, ctx):
        rv = super().convert(value, param, ctx)
        if rv != rv:
            self.fail(f"{value!r} is not a number in the range {self._describe_range()}", param,
                      ctx)
        return rv


RESUME_HINT = "the partial output is kept; run the same command again to resume"
NOTHING_WRITTEN = "nothing was written; run the same command again"


def _sigterm(signum, frame):  # a service manager's stop is an interruption like Ctrl-C
    raise KeyboardInterrupt


def _exit_now(message: str) -> None:
    """Print the error line and end without the exit handlers: HDF5's would try again to flush
    a file whose write failed, and crash (the committed batches are already on disk)."""
    import os

    click.echo(f"Error: {message}", err=True)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(1)


def clean_errors(fn=None, *, interrupted: str = NOTHING_WRITTEN):
    """Turn library errors into one clean line and a non-zero exit; Ctrl-C and SIGTERM into
    exit 130 with `interrupted` (what was kept and how to go on: true for that command)."""
    if fn is None:
        return functools.partial(clean_errors, interrupted=interrupted)

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        previous = signal.signal(signal.SIGTERM, _sigterm)
        try:
            return fn(*args, **kwargs)
        except MapdbError as exc:
            from mapdb.outputs import hdf5_unclosable

            if hdf5_unclosable() and _Program.as_program:
                _exit_now(str(exc))
            err = click.ClickException(str(exc))
            err.exit_code = exc.exit_code  # 3: a damaged pack (README, exit status)
            raise err from None
        except KeyboardInterrupt:
            click.echo(f"interrupted: {interrupted}", err=True)
            sys.exit(130)
        finally:
            signal.signal(signal.SIGTERM, previous)

    return wrapper


class _Program(click.Group):
    """The group; remembers whether it runs as the program (args from the command line, as
    `mapdb` and `python -m mapdb` do) or is invoked by a caller (a test's CliRunner passes args),
    whose process must never be ended early."""

    as_program = False

    def main(self, args=None, *a, **kw):
        _Program.as_program = args is None
        return super().main(args, *a, **kw)


def _floats(text: str | None) -> list[float] | None:
    if text is None:
        return None
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise click.BadParameter(f"expected comma-separated numbers, got {text!r}") from None
    if not vals or any(v <= 0 for v in vals):
        raise click.BadParameter(f"expected positive numbers, got {text!r}")
    return vals


def _ints(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise click.BadParameter(f"expected comma-separated band numbers, got {text!r}") from None


# -- bounded options: every number is range-checked at parse time (a usage error, exit status 2),
# against the range its help text states (click prints IntRange / FloatRange ranges in --help).
GSD_RANGE = (0.01, 10000.0)  # m/px: centimetre drone orthophotos to coarse satellite mosaics
MAX_LEVELS = 16
SIZE_RANGE = (32, 8192)  # simulated frame side, px
ALT_RANGE = (1.0, 10000.0)  # simulated height above ground, m
TIME_OFFSET = Bounded(-1e9, 1e9)  # s: a camera clock that was never set is years off
HFOV = Bounded(1, 179)
FOCAL_PX = Bounded(1, 1e6)


def _gsd_levels(ctx, param, text):
    if text is None:
        return None
    vals = _floats(text)
    lo, hi = GSD_RANGE
    bad = [v for v in vals if not lo <= v <= hi]
    if bad:
        raise click.BadParameter(f"each ground resolution must be in [{lo:g}, {hi:g}] m/px, got "
                                 f"{bad[0]:g}")
    if len(set(vals)) > MAX_LEVELS:
        raise click.BadParameter(f"at most {MAX_LEVELS} levels, got {len(set(vals))}")
    return sorted(set(vals))


def _tile_px(ctx, param, value):
    if value % 32:
        raise click.BadParameter(f"must be a multiple of 32, got {value}")
    return value


def _band_list(ctx, param, text):
    vals = _ints(text)
    if vals is not None and (not vals or any(not 1 <= v <= 1000 for v in vals)):
        raise click.BadParameter(f"expected band numbers >= 1, got {text!r}")
    return vals


def _fps_option(ctx, param, text):
    try:
        v = _fps(text)
    except click.BadParameter as exc:  # named by click as the option it checks
        raise click.BadParameter(exc.message) from None
    if isinstance(v, float) and v > 1000:
        raise click.BadParameter(f"expected at most 1000 frames per second, got {text!r}")
    return text


def _size(ctx, param, text):
    lo, hi = SIZE_RANGE
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"expected WxH, e.g. 640x480, got {text!r}") from None
    if not (lo <= w <= hi and lo <= h <= hi):
        raise click.BadParameter(f"width and height must be in [{lo}, {hi}] px, got {text!r}")
    return text


def _alt(ctx, param, text):
    lo, hi = ALT_RANGE
    try:
        vals = [float(v) for v in text.split(":")]
    except ValueError:
        vals = []
    if len(vals) not in (1, 2) or not all(lo <= v <= hi for v in vals) or vals != sorted(vals):
        raise click.BadParameter(f"expected metres M or MIN:MAX in [{lo:g}, {hi:g}], got {text!r}")
    return text


def _prior(ctx, param, text):
    if text is None:
        return None
    try:
        lat, lon, radius = (float(v) for v in text.split(","))
    except ValueError:
        lat = lon = radius = float("nan")
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and 0 < radius <= 1e6):
        raise click.BadParameter(f"expected LAT,LON,RADIUS_M (degrees, degrees, metres in "
                                 f"(0, 1e6]), got {text!r}")
    return text


device_opt = click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu",
                          show_default=True, help="Torch device for the networks.")
threads_opt = click.option("--threads", type=click.IntRange(1, 1024), default=None,
                           help="Threads of every compute pool (torch, OpenCV, faiss, BLAS); "
                           "default: the cores available minus one, or $MAPDB_THREADS.")
overwrite_opt = click.option("--overwrite", is_flag=True, help="Replace an existing output.")


@click.group(cls=_Program, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-v", "--verbose", count=True, help="More logging (-vv for debug).")
@click.option("-q", "--quiet", count=True, help="Less logging.")
@click.version_option(__version__, prog_name="mapdb")
def main(verbose: int, quiet: int) -> None:
    """mapdb: offline map packs and visual localization for GNSS-denied drones."""
    configure_logging(1 + verbose - quiet)
    if hasattr(signal, "SIGXFSZ"):  # a file size limit (ulimit -f) is a write error, not a kill
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)


@main.command()
@click.argument("inputs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("-o", "--output", "pack", required=True, type=click.Path(path_type=Path),
              help="Pack file to write (.h5).")
@click.option("--crs", default=None, help="Working CRS, e.g. EPSG:32615 (default: UTM when it fits, "
              "else polar stereographic or a local transverse Mercator; see DESIGN.md).")
@click.option("--gsd", default=None, callback=_gsd_levels,
              help="Ground resolution(s) in m/px, e.g. 0.5,1,2, each in [0.01, 10000], at most 16 "
              "levels (default: the input's native resolution, rounded).")
@click.option("--tile-px", type=click.IntRange(64, 4096), default=512, show_default=True,
              callback=_tile_px, help="Tile side in pixels, a multiple of 32.")
@click.option("--overlap", type=Bounded(0, 0.9), default=0.5, show_default=True,
              help="Tile overlap fraction.")
@click.option("--min-valid", type=Bounded(0, 1), default=0.5, show_default=True,
              help="Skip tiles with a smaller valid-pixel fraction.")
@click.option("--bands", default=None, callback=_band_list,
              help="RGB band numbers, e.g. 3,2,1 (default 1,2,3).")
@click.option("--preset", default="xfeat", show_default=True, help="Model preset (see `mapdb weights`).")
@click.option("--weights", type=click.Path(path_type=Path), default=None,
              help="Backbone weights file for presets whose weights the user supplies (DINOv2).")
@click.option("--index", "index_kind",
              type=click.Choice(["auto", "flat", "ivfflat", "ivfpq", "ivfpq-rerank", "hnsw"]),
              default="auto", show_default=True,
              help="FAISS index (auto: exact below 100k tiles, IVF-flat above; see mapdb/index.py).")
@click.option("--batch-size", type=click.IntRange(1, 256), default=8, show_default=True,
              help="Tiles through the backbone at once (memory grows with it).")
@click.option("--dem", type=click.Path(path_type=Path), default=None,
              help="Terrain model (GeoTIFF, any CRS, heights in metres): tiles store heights so "
              "camera poses are solved over relief.")
@click.option("--dem-scale", type=Bounded(0, 1e6, min_open=True), default=1.0,
              show_default=True, help="Multiply DEM values by this to get metres (0.3048 for feet).")
@click.option("--force", is_flag=True, help="Build even when the plan (printed first) does not "
              "fit the free disk or the available memory.")
@click.option("--compact", is_flag=True, help="Small pack: int4 features and 4:2:0 JPEG tiles at "
              "quality 75 (benchmarks/size.md: MB/km² and SR of each encoding); the options below "
              "override it.")
@click.option("--dense", "dense_dtype", type=click.Choice(["float16", "int8", "int4"]),
              default=None, help="Dense feature storage (default int8 with a per-cell scale; int4 "
              "halves it again; float16 as packs before schema 4).")
@click.option("--image-format", type=click.Choice(["jpeg", "webp"]), default=None,
              help="Tile imagery format (default jpeg).")
@click.option("--image-quality", type=click.IntRange(1, 100), default=None,
              help="Tile imagery encoder quality (default 90).")
@click.option("--chroma", type=click.Choice(["4:4:4", "4:2:0"]), default=None,
              help="JPEG chroma subsampling (default 4:4:4; WebP is always 4:2:0).")
@click.option("--shard", "shard_text", default=None, metavar="I/N",
              help="Build only shard I of N (0-based) of the tile grid; join them with `mapdb merge`.")
@click.option("--executor", type=click.Choice(["inline", "local", "dask"]), default="inline",
              show_default=True, help="Where tiles are read and extracted: this process, a local "
              "Dask cluster of --workers processes, or the Dask cluster at --scheduler.")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Worker processes of --executor local (default 2).")
@click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
              help="Dask scheduler address for --executor dask.")
@click.option("--scheduler-timeout", type=click.FloatRange(min=0, min_open=True), default=10.0,
              show_default=True, help="Seconds to wait for the Dask scheduler.")
@threads_opt
@device_opt
@overwrite_opt
@clean_errors(interrupted=RESUME_HINT)
def build(inputs, pack, crs, gsd, tile_px, overlap, min_valid, bands, preset, weights, index_kind,
          batch_size, dem, dem_scale, force, shard_text, executor, workers, scheduler,
          scheduler_timeout, threads, device, overwrite, compact=False, dense_dtype=None,
          image_format=None, image_quality=None, chroma=None):
    """Build a pack from GeoTIFF mosaics (or VRTs).

    \b
    Examples:
      $ mapdb build ortho.tif -o area.h5
      $ mapdb build a.tif b.tif -o area.h5 --gsd 0.5,1,2 --crs EPSG:32633
      $ mapdb build region.vrt -o region.h5 --executor dask --scheduler tcp://10.0.0.5:8786
      $ mapdb build region.vrt -o part0.h5 --shard 0/4     # then: mapdb merge part*.h5 -o region.h5
    """
    from mapdb.build import build as run_build
    from mapdb.pack import format_info, info

    out = run_build(list(inputs), pack, crs=crs, gsd=gsd, tile_px=tile_px, overlap=overlap,
                    min_valid=min_valid, bands=bands, preset=preset, weights=weights,
                    index=index_kind, batch_size=batch_size, threads=threads, device=device,
                    overwrite=overwrite, dem=dem, dem_scale=dem_scale, force=force,
                    shard=_shard(shard_text), executor=executor, workers=workers,
                    scheduler=scheduler, scheduler_timeout=scheduler_timeout,
                    compact=compact, dense_dtype=dense_dtype, image_format=image_format,
                    jpeg_quality=image_quality, chroma=chroma)
    click.echo(format_info(info(out)))


def _conf_file(text: str | None, outputs: dict) -> None:
    """A --conf file is an input too: no output may replace it."""
    if text is not None and not text.lstrip().startswith("{"):
        from mapdb.outputs import check_not_inputs

        try:
            check_not_inputs(outputs, [Path(text)])
        except MapdbError as exc:
            raise click.ClickException(str(exc)) from None


def _shard(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise click.BadParameter(f"expected I/N such as 0/4, got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise click.BadParameter(f"expected I/N with 0 <= I < N, got {text!r}")
    return i, n


def _conf_option(text: str | None) -> dict:
    """--conf: a JSON object, or the path of a JSON file holding one."""
    if text is None:
        return {}
    p = Path(text)
    try:
        raw = p.read_text(encoding="utf-8") if not text.lstrip().startswith("{") else text
        data = json.loads(raw)
    except (OSError, ValueError) as exc:
        raise click.BadParameter(f"{text!r}: not a JSON object or a readable JSON file ({exc})",
                                 param_hint="--conf") from None
    if not isinstance(data, dict):
        raise click.BadParameter(f"{text!r}: give a JSON object of query conf keys",
                                 param_hint="--conf")
    return data


# -- flight inputs: one set of options for `query` and `flight`, passed to mapdb.flight.read_flight
def _fps(text: str | None):
    if text is None or text.strip().lower() == "all":
        return None if text is None else "all"
    try:
        v = float(text)
    except ValueError:
        v = 0.0
    if not v > 0:
        raise click.BadParameter(f"expected a positive rate or 'all', got {text!r}",
                                 param_hint="--fps")
    return v


_FLIGHT_OPTIONS = [
    click.option("--flight-format", "kind", default=None,
                 type=click.Choice(["photos", "csv", "video", "ulog", "dataflash"]),
                 help="Input kind of FLIGHT (default: detected from the path)."),
    click.option("--srt", type=click.Path(path_type=Path), default=None,
                 help="DJI SRT telemetry of a video FLIGHT (default: the .SRT beside it)."),
    click.option("--images", type=click.Path(path_type=Path), default=None,
                 help="Folder of the photos of a ULog / DataFlash FLIGHT."),
    click.option("--fps", "fps_text", default=None, callback=_fps_option,
                 help="Video frames per second to use, in (0, 1000], or 'all' (default: 2, what "
                 "the query sustains on a CPU)."),
    click.option("--hfov", type=HFOV, default=None,
                 help="Horizontal field of view, degrees (fills or overrides the flight's)."),
    click.option("--focal-px", type=FOCAL_PX, default=None,
                 help="Focal length in pixels of the full frame (fills or overrides)."),
    click.option("--camera", "camera_file", type=click.Path(path_type=Path), default=None,
                 help="Camera calibration JSON (OpenCV layout: K, distortion, image size)."),
    click.option("--time-offset", type=TIME_OFFSET, default=None,
                 help="Seconds to add to the photos' EXIF times to get UTC (default: estimated)."),
]


def flight_options(fn):
    for opt in reversed(_FLIGHT_OPTIONS):
        fn = opt(fn)
    return fn


def _flight_kwargs(kind, srt, images, fps_text, hfov, focal_px, camera_file, time_offset) -> dict:
    return dict(kind=kind, srt=srt, images=images, fps=_fps(fps_text), hfov=hfov,
                focal_px=focal_px, camera=camera_file, time_offset=time_offset)


@main.command("flight")
@click.argument("flight_path", metavar="FLIGHT", type=click.Path(path_type=Path))
@click.option("-o", "--output", "out", required=True, type=click.Path(path_type=Path),
              help="Flight CSV to write.")
@flight_options
@overwrite_opt
@clean_errors
def flight_cmd(flight_path, out, kind, srt, images, fps_text, hfov, focal_px, camera_file,
               time_offset, overwrite):
    """Export FLIGHT (photos, CSV, video + SRT, ULog or DataFlash + photos) as a flight CSV.

    \b
    Examples:
      $ mapdb flight DJI_0042.MP4 -o flight.csv --fps 1 --hfov 82
      $ mapdb flight log.ulg --images photos/ -o flight.csv
      $ mapdb flight 00000042.BIN --images photos/ -o flight.csv --camera cam.json
    """
    from mapdb.flight import export_flight

    frames = export_flight(flight_path, out, overwrite=overwrite, **_flight_kwargs(
        kind, srt, images, fps_text, hfov, focal_px, camera_file, time_offset))
    bad = sum(f.status is not None for f in frames)
    located = sum(f.gt_lat is not None for f in frames)
    click.echo(f"wrote {out}: {len(frames)} frames, {located} with a position, {bad} with "
               "problems (see its 'problem' column)")


@main.command()
@click.argument("pack", type=click.Path(path_type=Path))
@click.argument("flight", type=click.Path(path_type=Path))
@click.option("-o", "--output", "fixes", required=True, type=click.Path(path_type=Path),
              help="fixes.csv to write (as the flight goes).")
@click.option("--geojson", type=click.Path(path_type=Path), default=None, help="Also write a GeoJSON track.")
@click.option("--kml", type=click.Path(path_type=Path), default=None, help="Also write a KML track.")
@click.option("--gpx", type=click.Path(path_type=Path), default=None, help="Also write a GPX track.")
@click.option("--top-k", type=click.IntRange(1, 100), default=None,
              help="Candidates verified per frame (1 = the paper).")
@click.option("--gsd", type=Bounded(0, 1000, min_open=True), default=None,
              help="Frame ground resolution override, m/px.")
@click.option("--min-inliers", type=click.IntRange(4, 10000), default=None,
              help="Inliers needed for an ok fix.")
@click.option("--rotations", type=click.IntRange(1, 72), default=None,
              help="Rotations swept when the yaw is unknown.")
@click.option("--sweep", type=click.Choice(["auto", "always", "never"]), default=None,
              help="With a logged yaw, sweep rotations beyond it and its opposite: auto = until a "
              "fix has verified the log's offset (default).")
@click.option("--coarse", type=click.Choice(["sascm", "none"]), default=None,
              help="Coarse matching (none = fine matching on the whole tile).")
@click.option("--head", type=click.Path(path_type=Path), default=None,
              help="Trained SASCM 4D-conv head weights (default: training-free SoftMNN).")
@click.option("--weights", type=click.Path(path_type=Path), default=None,
              help="Backbone weights file, for packs built with user-supplied weights (DINOv2).")
@click.option("--conf", "conf_text", default=None,
              help="More query settings as a JSON object or JSON file (see mapdb/query/conf.py); "
              "unknown keys are refused.")
@click.option("--resume", is_flag=True, help="Keep the rows already in the -o fixes.csv and "
              "localize only the frames after them.")
@click.option("--profile", is_flag=True, help="Per-stage milliseconds in fixes.csv and a summary.")
@click.option("--independent", is_flag=True, help="Localize every frame alone (the paper's "
              "mode): no track filter, no search prior, no gating.")
@click.option("--prior", "prior_text", default=None, metavar="LAT,LON,RADIUS_M", callback=_prior,
              help="Where the flight starts: the first frames are searched within RADIUS_M.")
@click.option("--track", "track_path", type=click.Path(path_type=Path), default=None,
              help="Also write the filtered track (CSV, position and covariance per frame).")
@flight_options
@threads_opt
@device_opt
@overwrite_opt
@clean_errors(interrupted="every fix made so far is in the -o fixes.csv; run the same command "
              "with --resume to continue")
def query(pack, flight, fixes, geojson, kml, gpx, top_k, gsd, min_inliers, rotations, sweep, coarse,
          head, weights, conf_text, resume, profile, independent, prior_text, track_path, kind, srt,
          images, fps_text, hfov, focal_px, camera_file, time_offset, threads, device,
          overwrite):
    """Localize every frame of FLIGHT (photos, a flight CSV, a video + SRT, a ULog or
    DataFlash log + --images) against PACK.

    \b
    Examples:
      $ mapdb query area.h5 photos/ -o fixes.csv --geojson track.geojson
      $ mapdb query area.h5 flight.csv -o fixes.csv --top-k 1 --profile
      $ mapdb query area.h5 flight.csv -o fixes.csv --resume   # after Ctrl-C
      $ mapdb query area.h5 DJI_0042.MP4 -o fixes.csv --fps 1 --hfov 82
      $ mapdb query area.h5 log.ulg --images photos/ -o fixes.csv
    """
    from mapdb.query import QueryConf, format_summary
    from mapdb.query import query as run_query
    from mapdb.query.track import StartPrior

    options = {k: v for k, v in dict(top_k=top_k, gsd=gsd, min_inliers=min_inliers,
                                      rotations=rotations, sweep=sweep, coarse=coarse, head=head,
                                      weights=weights).items() if v is not None}
    if independent:
        options["independent"] = True
    _conf_file(conf_text, {"-o": fixes, "--geojson": geojson, "--kml": kml, "--gpx": gpx,
                           "--track": track_path})
    conf = QueryConf.from_dict({**_conf_option(conf_text), **options})
    prior = StartPrior.parse(prior_text) if prior_text else None
    result = run_query(pack, flight, fixes, geojson=geojson, kml=kml, gpx=gpx, conf=conf,
                       profile=profile, threads=threads, device=device, overwrite=overwrite,
                       resume=resume, prior=prior, track=track_path,
                       flight_options=_flight_kwargs(kind, srt, images, fps_text, hfov, focal_px,
                                                     camera_file, time_offset))
    click.echo(format_summary(result, profile=profile))
    if result.damaged:  # every other frame got its answer; the exit status says the pack is bad
        from mapdb.query import damaged_error

        raise damaged_error(pack, result.damaged)


# -- mapdb run: live mode ----------------------------------------------------------------------
def _csv_floats(text: str) -> list[float]:
    """'a,b,c' -> floats; [] when any part is not a number (the caller names the format)."""
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        return []


def _latlon_alt(text: str | None) -> tuple | None:
    if text is None:
        return None
    vals = _csv_floats(text)
    if len(vals) not in (2, 3) or not (-90 <= vals[0] <= 90 and -180 <= vals[1] <= 180):
        raise click.BadParameter(f"expected LAT,LON[,ALT_AMSL_M] in degrees, got {text!r}",
                                 param_hint="--origin")
    return (vals[0], vals[1], vals[2] if len(vals) == 3 else 0.0)


def _messages(text: str) -> tuple:
    return tuple(m.strip().lower() for m in text.split(",") if m.strip())


@main.command("run")
@click.argument("pack", type=click.Path(path_type=Path))
@click.option("--source", required=True, help="A folder being written to, a video file (played "
              "at its real rate), or a camera / stream OpenCV opens (/dev/video0, rtsp://...).")
@click.option("--fixes", "fixes", type=click.Path(path_type=Path), default=None,
              help="Also write fixes.csv as the fixes come.")
@click.option("--geojson", type=click.Path(path_type=Path), default=None, help="GeoJSON track at the end.")
@click.option("--kml", type=click.Path(path_type=Path), default=None, help="KML track at the end.")
@click.option("--gpx", type=click.Path(path_type=Path), default=None, help="GPX track at the end.")
@click.option("--stats", "stats_path", type=click.Path(path_type=Path), default=None,
              help="JSON of every frame's capture -> output latency and the summary.")
@click.option("--mavlink", "mavlink_address", default=None, help="Send each fix to an autopilot: "
              "any pymavlink connection string (udpout:HOST:PORT, udpin:IP:PORT, tcp:HOST:PORT, "
              "/dev/ttyACM0,921600).")
@click.option("--mavlink-message", "mavlink_messages", default="gps_input", show_default=True,
              help="Comma-separated: gps_input, odometry, vision_position_estimate.")
@click.option("--mavlink-frame", type=click.Choice(["frd", "ned"]), default="frd",
              show_default=True, help="ODOMETRY frame_id: MAV_FRAME_LOCAL_FRD (ArduPilot, PX4) or "
              "MAV_FRAME_LOCAL_NED (PX4); axes north-aligned either way.")
@click.option("--mavlink-sysid", type=click.IntRange(1, 255), default=1, show_default=True,
              help="Our MAVLink system id (a companion computer uses the autopilot's).")
@click.option("--origin", "origin_text", default=None, help="LAT,LON[,ALT_AMSL] of the local "
              "frame for ODOMETRY / VISION (default: the autopilot's origin, else the first fix).")
@click.option("--ground-amsl", type=Bounded(-500, 9000), default=None,
              help="Height of the map surface above MSL, m: GPS_INPUT / GGA altitude.")
@click.option("--gps-satellites", type=click.IntRange(0, 60), default=10, show_default=True,
              help="Satellite count GPS_INPUT and GGA report (mapdb sees none; an EKF inflates "
              "the accuracy of a GPS with 5 or fewer).")
@click.option("--min-confidence", type=click.FloatRange(0, 1), default=0.5, show_default=True,
              help="Send only ok fixes at least this likely to be within 25 m (their confidence); "
              "the others still go to --fixes. 0 sends every ok fix.")
@click.option("--mount", type=click.Choice(["gimbal", "fixed"]), default="gimbal",
              show_default=True, help="Camera on a nadir gimbal (heading from the autopilot) or "
              "fixed to the body (its whole attitude).")
@click.option("--camera-yaw", type=Bounded(-360, 360), default=0.0, show_default=True,
              help="Heading of the image top relative to the vehicle's nose, degrees clockwise.")
@click.option("--no-priors", is_flag=True, help="Do not use the autopilot's attitude and "
              "altitude as frame priors.")
@click.option("--no-stream-request", is_flag=True, help="Do not ask the autopilot for ATTITUDE, "
              "GLOBAL_POSITION_INT and GPS_RAW_INT (MAV_CMD_SET_MESSAGE_INTERVAL): it already "
              "streams them on this link.")
@click.option("--autopilot-prior", "autopilot_prior_m", type=Bounded(0, 1e6, min_open=True),
              default=None, metavar="SIGMA_M", help="Also search each frame near the autopilot's "
              "own position estimate (GLOBAL_POSITION_INT), trusted to SIGMA_M: its dead "
              "reckoning's drift.")
@click.option("--nmea", default=None, help="Also send NMEA GGA + RMC: udp:HOST:PORT or a serial "
              "port /dev/ttyUSB0[:BAUD].")
@click.option("--srt", type=click.Path(path_type=Path), default=None,
              help="DJI SRT telemetry of a video SOURCE (default: the .SRT beside it).")
@click.option("--log", "log_path", type=click.Path(path_type=Path), default=None,
              help="PX4 ULog or ArduPilot DataFlash log whose attitude and height are the "
              "frames' priors (matched by time through its GPS clock).")
@click.option("--time-offset", type=TIME_OFFSET, default=None,
              help="Seconds to add to the photos' EXIF times to get UTC (with --log).")
@click.option("--hfov", type=HFOV, default=None,
              help="Horizontal field of view, degrees (fills or overrides the frames').")
@click.option("--focal-px", type=FOCAL_PX, default=None,
              help="Focal length in pixels of the full frame (fills or overrides).")
@click.option("--camera", "camera_file", type=click.Path(path_type=Path), default=None,
              help="Camera calibration JSON (OpenCV layout: K, distortion, image size).")
@click.option("--alt", "alt_m", type=Bounded(0, 100000, min_open=True), default=None,
              help="Height above the map, m, for frames neither their metadata nor the "
              "autopilot tells.")
@click.option("--existing", is_flag=True, help="Folder source: also localize the files already "
              "there at the start.")
@click.option("--keep-all", is_flag=True, help="Localize every frame (a replay) instead of "
              "dropping to the newest when frames come faster.")
@click.option("--stop-after-idle", "idle_stop_s", type=Bounded(0, 1e6), default=None,
              help="Folder source: stop after this many seconds without a new file.")
@click.option("--max-frames", type=click.IntRange(1, 10**9), default=None,
              help="Stop after localizing this many frames.")
@click.option("--top-k", type=click.IntRange(1, 100), default=None,
              help="Candidates verified per frame (1 = the paper).")
@click.option("--weights", type=click.Path(path_type=Path), default=None,
              help="Backbone weights file, for packs built with user-supplied weights (DINOv2).")
@click.option("--conf", "conf_text", default=None,
              help="More query settings as a JSON object or JSON file (see mapdb/query/conf.py).")
@click.option("--profile", is_flag=True, help="Per-stage milliseconds in --fixes.")
@click.option("--independent", is_flag=True, help="Localize every frame alone (the paper's "
              "mode): no track filter, no search prior, no gating.")
@click.option("--prior", "prior_text", default=None, metavar="LAT,LON,RADIUS_M", callback=_prior,
              help="Where the flight starts (e.g. where GNSS was lost): the first frames are "
              "searched within RADIUS_M.")
@threads_opt
@device_opt
@overwrite_opt
@clean_errors(interrupted="the outputs hold every fix made before the stop")
def run_cmd(pack, source, fixes, geojson, kml, gpx, stats_path, mavlink_address,
            mavlink_messages, mavlink_frame, mavlink_sysid, origin_text, ground_amsl,
            gps_satellites, min_confidence, mount,
            camera_yaw, no_priors, no_stream_request, autopilot_prior_m, nmea, srt, log_path, time_offset, hfov, focal_px, camera_file,
            alt_m, existing, keep_all, idle_stop_s, max_frames, top_k, weights, conf_text, profile,
            independent, prior_text, threads, device, overwrite):
    """Localize frames as they arrive from SOURCE and send each fix on (MAVLink, NMEA).

    Frames that arrive faster than the localizer keeps up are dropped (the newest wins); every
    fix's capture -> output latency is logged (-v) and summarized at the end. Ctrl-C stops.

    \b
    Examples:
      $ mapdb run area.h5 --source /mnt/camera/ --mavlink udpout:127.0.0.1:14550 --hfov 82
      $ mapdb run area.h5 --source rtsp://192.168.1.10/live --mavlink /dev/ttyAMA0,921600
      $ mapdb run area.h5 --source DJI_0042.MP4 --gpx track.gpx --nmea udp:127.0.0.1:10110
    """
    from mapdb.link import CameraOptions, MavlinkOptions, format_summary
    from mapdb.link import run as run_live
    from mapdb.query import QueryConf
    from mapdb.query.track import StartPrior

    options = {k: v for k, v in dict(top_k=top_k, weights=weights).items() if v is not None}
    if independent:
        options["independent"] = True
    _conf_file(conf_text, {"--fixes": fixes, "--geojson": geojson, "--kml": kml, "--gpx": gpx,
                           "--stats": stats_path})
    conf = QueryConf.from_dict({**_conf_option(conf_text), **options})
    if autopilot_prior_m is not None and (mavlink_address is None or no_priors):
        from mapdb.errors import InputError

        raise InputError("--autopilot-prior reads the autopilot's position over --mavlink: give "
                         "--mavlink, and not --no-priors")
    mav = None
    if mavlink_address is not None:
        mav = MavlinkOptions(mavlink_address, messages=_messages(mavlink_messages),
                             frame=mavlink_frame, sysid=mavlink_sysid,
                             origin=_latlon_alt(origin_text), mount=mount,
                             camera_yaw_deg=camera_yaw, priors=not no_priors,
                             position_prior_m=autopilot_prior_m,
                             request_streams=not no_stream_request)
    result = run_live(
        pack, source, conf=conf, camera=CameraOptions(hfov, focal_px, camera_file, alt_m),
        srt=srt, log=log_path, time_offset_s=time_offset, mavlink=mav, nmea=nmea,
        ground_amsl_m=ground_amsl, gps_satellites=gps_satellites,
        min_confidence=min_confidence, fixes_path=fixes, geojson=geojson, kml=kml, gpx=gpx,
        stats_path=stats_path, profile=profile, keep_all=keep_all, existing=existing,
        idle_stop_s=idle_stop_s, max_frames=max_frames,
        prior=StartPrior.parse(prior_text) if prior_text else None, threads=threads,
        device=device, overwrite=overwrite)
    click.echo(format_summary(result.summary))
    if result.damaged:
        from mapdb.query import damaged_error

        raise damaged_error(pack, result.damaged)


@main.command("eval")
@click.argument("fixes", type=click.Path(path_type=Path))
@click.argument("flights", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--json", "json_out", type=click.Path(path_type=Path), default=None,
              help="Write the metrics as JSON.")
@click.option("--plots", type=click.Path(path_type=Path), default=None,
              help="Directory for track, CDF and error-along-track plots.")
@click.option("--map", "map_path", type=click.Path(path_type=Path), default=None,
              help="GeoTIFF or pack to draw under the tracks.")
@clean_errors(interrupted="the results are incomplete; run the same command again")
def eval_cmd(fixes, flights, json_out, plots, map_path):
    """Score FIXES (fixes.csv) against the ground truth of FLIGHT (folder or CSV).

    \b
    Examples:
      $ mapdb eval fixes.csv photos/ --json metrics.json --plots plots/
    """
    from mapdb.evaluate import evaluate_files, format_metrics

    metrics = evaluate_files(fixes, list(flights), json_out=json_out, plots_dir=plots, map_path=map_path)
    click.echo(format_metrics(metrics))


@main.command()
@click.argument("geotiff", type=click.Path(path_type=Path))
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Folder for the frames and flight.csv.")
@click.option("--pattern", type=click.Choice(["straight", "lawnmower", "random"]), default="lawnmower",
              show_default=True)
@click.option("--length-m", type=Bounded(1, 1e6), default=None,
              help="Trajectory length, m (default: fits the map).")
@click.option("--frames", "n_frames", type=click.IntRange(1, 100000), default=None,
              help="Number of frames.")
@click.option("--alt", "alt_m", default="120", show_default=True, callback=_alt,
              help="Altitude AGL in m, or MIN:MAX for a varying altitude, in [1, 10000].")
@click.option("--hfov", type=Bounded(5, 150), default=60.0, show_default=True,
              help="Horizontal FOV, degrees.")
@click.option("--size", default="640x480", show_default=True, callback=_size,
              help="Image size WxH, each in [32, 8192] px.")
@click.option("--seed", type=click.IntRange(0, 2**32 - 1), default=0, show_default=True)
@click.option("--tilt", "tilt_deg", type=Bounded(0, 30), default=3.0, show_default=True,
              help="Camera roll and pitch drawn per frame in [-TILT, TILT] degrees (0 = nadir).")
@click.option("--pitch", "pitch_deg", type=Bounded(-45, 45), default=0.0, show_default=True,
              help="A constant camera pitch added to every frame, degrees (> 0 looks ahead of "
              "the image top; 30 = a DJI gimbal at -60): an oblique camera.")
@click.option("--attitude-noise", type=Bounded(0, 10), default=0.0, show_default=True,
              help="Noise (1-sigma, degrees) of the logged roll/pitch; the truth is kept too.")
@click.option("--dem", type=click.Path(path_type=Path), default=None,
              help="Render over this terrain model (heights in metres); --alt is above it.")
@click.option("--dem-scale", type=Bounded(0, 1e6, min_open=True), default=1.0,
              show_default=True, help="Multiply DEM values by this to get metres.")
@overwrite_opt
@clean_errors(interrupted="the frames rendered so far were removed; run the same command again")
def simulate(geotiff, out_dir, pattern, length_m, n_frames, alt_m, hfov, size, seed, tilt_deg,
             pitch_deg, attitude_noise, dem, dem_scale, overwrite):
    """Render the frames a downward camera would see over GEOTIFF, with ground truth.

    \b
    Examples:
      $ mapdb simulate later_date.tif -o flight/ --pattern lawnmower --alt 100:140 --seed 1
    """
    from mapdb.simulate import simulate as run_simulate

    try:
        w, h = (int(v) for v in size.lower().split("x"))
        alt = tuple(float(v) for v in alt_m.split(":"))
    except ValueError:
        raise click.BadParameter("expected --size WxH and --alt M or MIN:MAX") from None
    csv_path = run_simulate(geotiff, out_dir, pattern=pattern, length_m=length_m, n_frames=n_frames,
                            alt_m=alt if len(alt) > 1 else alt[0], hfov_deg=hfov, size=(w, h),
                            seed=seed, overwrite=overwrite, tilt_deg=tilt_deg,
                            pitch_deg=pitch_deg, attitude_noise_deg=attitude_noise, dem=dem,
                            dem_scale=dem_scale)
    click.echo(f"wrote {csv_path}")


@main.command("info")
@click.argument("pack", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@clean_errors
def info_cmd(pack, as_json):
    """Summarize a pack: area, tiles, levels, size per km², models."""
    from mapdb.pack import format_info, info

    data = info(pack)
    click.echo(json.dumps(data, indent=2, default=str) if as_json else format_info(data))


@main.command()
@click.argument("pack", type=click.Path(path_type=Path))
@clean_errors
def verify(pack):
    """Recompute every checksum and check the index against the descriptors."""
    from mapdb.pack import verify as run_verify

    from mapdb.errors import DamagedPackError

    problems = run_verify(pack)
    if problems:
        for p in problems:
            click.echo(f"FAIL {p}", err=True)
        raise DamagedPackError(f"{pack}: {len(problems)} problem(s); rebuild the pack")
    click.echo(f"{pack}: OK")


@main.command("merge")
@click.argument("shards", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("-o", "--output", "out", required=True, type=click.Path(path_type=Path),
              help="Pack file to write (.h5).")
@overwrite_opt
@clean_errors(interrupted="nothing was written; run the same command again")
def merge_cmd(shards, out, overwrite):
    """Join the shard packs of one build (`mapdb build --shard I/N`) into one pack.

    \b
    Examples:
      $ mapdb merge part0.h5 part1.h5 part2.h5 part3.h5 -o region.h5
    """
    from mapdb.pack import format_info, info
    from mapdb.packops import merge

    click.echo(format_info(info(merge(list(shards), out, overwrite=overwrite))))


def _bbox(text: str | None):
    if text is None:
        return None
    vals = _csv_floats(text)
    if len(vals) != 4:
        raise click.BadParameter(f"expected W,S,E,N in degrees, got {text!r}")
    return vals


@main.command("subset")
@click.argument("pack", type=click.Path(path_type=Path))
@click.option("-o", "--output", "out", required=True, type=click.Path(path_type=Path),
              help="Mission pack to write (.h5).")
@click.option("--bbox", "bbox_text", default=None, metavar="W,S,E,N",
              help="Area as lon/lat degrees (WGS84).")
@click.option("--geojson", type=click.Path(path_type=Path), default=None,
              help="Area as GeoJSON (Multi)Polygons in lon/lat.")
@click.option("--corridor", type=click.Path(path_type=Path), default=None,
              help="A GPX track (or route): keep the tiles within --width-m / 2 of it.")
@click.option("--width-m", type=click.FloatRange(min=0, min_open=True), default=500.0,
              show_default=True, help="Corridor width (total, metres).")
@click.option("--levels", "levels_text", default=None,
              help="Keep only these levels (m/px), e.g. 0.5,1.")
@overwrite_opt
@clean_errors(interrupted="nothing was written; run the same command again")
def subset_cmd(pack, out, bbox_text, geojson, corridor, width_m, levels_text, overwrite):
    """Cut a pack to a mission area, for the drone's storage (index rebuilt).

    A tile is kept when its footprint meets the area (or lies within half the corridor width of
    the track).

    \b
    Examples:
      $ mapdb subset region.h5 -o mission.h5 --bbox -97.75,30.25,-97.70,30.30
      $ mapdb subset region.h5 -o mission.h5 --corridor plan.gpx --width-m 500 --levels 0.5
    """
    from mapdb import packops
    from mapdb.pack import format_info, info

    given = [x for x in (bbox_text, geojson, corridor) if x is not None]
    if len(given) != 1:
        raise click.UsageError("give exactly one of --bbox, --geojson, --corridor")
    if bbox_text is not None:
        area = packops.bbox_area(*_bbox(bbox_text))
    elif geojson is not None:
        area = packops.geojson_area(geojson)
    else:
        area = packops.corridor_area(corridor, width_m)
    out = packops.subset(pack, out, area, levels=_floats(levels_text), overwrite=overwrite)
    click.echo(format_info(info(out)))


@main.command()
@clean_errors
def weights():
    """List the weight files mapdb knows and whether each is present."""
    from mapdb.weights import list_weights

    for w in list_weights():
        state = "present" if w["present"] else "MISSING"
        click.echo(f"{w['name']:<22} {state:<8} {w['path'] or '-'}")
        if not w["present"]:
            click.echo(f"{'':<22} obtain: {w['obtain']}")


@main.command()
@click.option("-o", "--workdir", type=click.Path(path_type=Path), default=Path("demo_out"),
              show_default=True, help="Where the sample pack, flight and fixes go.")
@threads_opt
@clean_errors(interrupted="run the same command again to start the demo over")
def demo(workdir, threads):
    """Build a pack from the bundled sample maps, fly a simulated flight over it, localize and score it."""
    from mapdb.demo import run_demo

    run_demo(workdir, threads=threads, echo=click.echo)


# ------------------------------------------------------------------------------------ train
@main.group()
def train():
    """Train the SASCM head or fine-tune the fine network on your own imagery (CPU-sized runs)."""


_train_common = [
    click.argument("sources", nargs=-1, required=True),
    click.option("-o", "--output", required=True, type=click.Path(path_type=Path),
                 help="Weights file to write (a PATH.run.json record goes beside it)."),
    click.option("--val", "val_sources", multiple=True,
                 help="Validation sources (named set or GeoTIFFs of one place), repeatable."),
    click.option("--steps", type=click.IntRange(min=1), default=None, help="Optimiser steps."),
    click.option("--minutes", type=click.FloatRange(min=0, min_open=True), default=None,
                 help="Stop training after this much wall time."),
    click.option("--seed", type=int, default=0, show_default=True),
    click.option("--data-root", type=click.Path(path_type=Path), default=None,
                 help="Folder of the named sets (default: $MAPDB_SHARED_DATA or ../shared/data)."),
    threads_opt,
    overwrite_opt,
]


def _train_options(fn):
    for opt in reversed(_train_common):
        fn = opt(fn)
    return fn


@train.command("sascm")
@_train_options
@click.option("--frames", type=click.IntRange(min=1), default=40, show_default=True,
              help="Frames per place, date pair and gsd factor (each with a positive and a "
              "negative tile).")
@click.option("--batch", type=click.IntRange(min=1), default=4, show_default=True)
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=5e-4, show_default=True)
@click.option("--epoch-steps", type=click.IntRange(min=1), default=100, show_default=True,
              help="Validate and log every this many steps.")
@click.option("--init", type=click.Path(path_type=Path), default=None,
              help="Start from this head (default: the training-free path, see DESIGN.md).")
@click.option("--preset", default="xfeat", show_default=True, help="Frozen backbone preset.")
@click.option("--weights", type=click.Path(path_type=Path), default=None,
              help="Backbone weights file (DINOv2 presets).")
@click.option("--cache", type=click.Path(path_type=Path), default=None,
              help="Keep rendered pairs' features here and reuse them.")
@clean_errors
def train_sascm_cmd(sources, output, val_sources, steps, minutes, seed, data_root, threads,
                    overwrite, frames, batch, lr, epoch_steps, init, preset, weights, cache):
    """Weakly supervised SASCM head: positive / negative (frame, tile) pairs of two dates.

    SOURCES: named sets ('train', 'val', or a place such as 'levir-test_1') or GeoTIFFs of >= 2
    co-registered dates of one place.

    \b
    Examples:
      mapdb train sascm train --val val -o head.pt --minutes 15
      mapdb train sascm early.tif late.tif -o head.pt --steps 500
      mapdb query pack.h5 flight.csv -o fixes.csv --head head.pt
    """
    from mapdb.extract import set_threads
    from mapdb.train import pairs, sascm
    from mapdb.train.run import train_sascm

    set_threads(threads)
    tc = sascm.TrainConf(steps=steps or 600, minutes=minutes, batch=batch, lr=lr,
                         epoch_steps=epoch_steps, seed=seed)
    rec = train_sascm(sources, output, val_sources, pairs.PairConf(frames=frames), tc,
                      preset=preset, weights=weights, cache_dir=cache, data_root=data_root,
                      overwrite=overwrite, init=init, command=sys.argv)
    click.echo(f"{output}: {rec['steps']} steps in {rec['train_seconds']:.0f} s")
    for name, v in rec.get("validation", {}).items():
        click.echo(f"  {name}: " + json.dumps(v))


@train.command("fine")
@_train_options
@click.option("--pairs", "n_pairs", type=click.IntRange(min=1), default=200, show_default=True,
              help="Warped training pairs.")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=1e-5, show_default=True)
@click.option("--epoch-steps", type=click.IntRange(min=1), default=50, show_default=True)
@click.option("--keep", type=click.Choice(["best", "last"]), default="best", show_default=True,
              help="Save the weights of the best validation NN accuracy (the official weights "
                   "when no step beats them; the last step's without --val) or of the last step.")
@click.option("--train", "train_part", type=click.Choice(["all", "heads"]), default="all",
              show_default=True, help="Train the whole network (but its keypoint head and fine "
                                      "MLP) or only the descriptor and reliability heads over a "
                                      "frozen backbone.")
@clean_errors
def train_fine_cmd(sources, output, val_sources, steps, minutes, seed, data_root, threads,
                   overwrite, n_pairs, lr, epoch_steps, keep, train_part):
    """Fine-tune XFeat (from the official weights) on synthetic warps of SOURCES.

    \b
    Examples:
      mapdb train fine train --val val -o fine.pt --steps 200
      mapdb query pack.h5 flight.csv -o fixes.csv --conf fine_weights=fine.pt
    """
    from mapdb.extract import set_threads
    from mapdb.train import fine
    from mapdb.train.run import train_fine

    set_threads(threads)
    tc = fine.FineTrainConf(steps=steps or 200, minutes=minutes, lr=lr, epoch_steps=epoch_steps,
                            seed=seed, keep=keep, train=train_part)
    rec = train_fine(sources, output, val_sources, n_pairs=n_pairs, train_conf=tc,
                     data_root=data_root, overwrite=overwrite, command=sys.argv)
    click.echo(f"{output}: {rec['steps']} steps in {rec['train_seconds']:.0f} s")
    if rec["epochs"] and rec["epochs"][-1].get("val"):
        click.echo(f"  val first: {json.dumps(rec['epochs'][0]['val'])}")
        click.echo(f"  val last:  {json.dumps(rec['epochs'][-1]['val'])}")
        kept = [e for e in rec["epochs"] if e.get("kept")]
        if kept:
            click.echo(f"  kept step {kept[0]['step']}: {json.dumps(kept[0]['val'])}")


if __name__ == "__main__":
    main()
