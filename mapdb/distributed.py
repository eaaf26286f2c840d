"""Distributed feature extraction for `mapdb build` on Dask (`--executor local|dask`).

The client (the `mapdb build` process) plans the tile grid and owns the one pack writer; the
workers do the expensive part. Work travels as chunks of `TileSpec`s (a few hundred bytes per
tile, never pixels): each worker opens the sources itself (a GeoTIFF / VRT path or a `/vsicurl/`
URL it can reach), reads and warps its tiles, drops the mostly-invalid ones, runs the backbone,
encodes the JPEGs and returns finished pack rows (`build.tile_rows`). The client appends the
chunks' rows in canonical candidate order, so the pack is the one an inline build writes and an
interrupted client resumes from the partial file as usual (the next run skips the committed
candidates). A worker that dies is Dask's business: the scheduler re-runs its tasks elsewhere
(and a LocalCluster's nanny restarts the process).

Per process, a worker keeps one backbone per (preset, weights, device) and, per thread, one
`TileReader` per build: a model loads once per worker, not once per task. At most
`IN_FLIGHT_PER_WORKER` chunks per worker are outstanding, which bounds the rows held in memory
(results wait on their worker until the client fetches them in order).

`--executor local --workers N` takes the same path through a `dask.distributed.LocalCluster` of
N processes with one thread each; `--executor dask --scheduler tcp://HOST:PORT` connects to a
running cluster (`dask scheduler` + `dask worker tcp://HOST:PORT --nthreads 1` on each machine,
each with mapdb and its weights installed). dask is imported only here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import threading
from dataclasses import dataclass, field
from typing import Callable, Iterator, Optional, Sequence

from mapdb.errors import ClusterError, InputError
from mapdb.types import TileSpec

logger = logging.getLogger(__name__)

CHUNK_BATCHES = 4  # candidates per task = CHUNK_BATCHES x batch size (small: fast rescheduling)
LOCAL_START_S = 120  # a LocalCluster's workers import torch: seconds on a busy 2-core machine
IN_FLIGHT_PER_WORKER = 3  # outstanding tasks per worker: keeps each busy while the client writes


@dataclass(frozen=True)
class Job:
    """Everything a worker needs to turn candidate specs into pack rows (pickled with each task;
    small: the mosaics' metadata, not their pixels)."""

    mosaics: tuple  # tiling.MosaicInfo per input
    crs_wkt: str
    gsds: tuple
    tile_px: int
    min_valid: float
    source_valid_px: dict  # (source, level) -> valid pixels of that source at that level
    preset: str
    weights: Optional[str]
    device: str
    pretrained: bool
    threads: Optional[int]  # torch/OpenCV threads per worker; None: mapdb's default there
    jpeg_quality: int
    dem: Optional[str]
    dem_scale: float
    batch_size: int
    models: dict = field(default_factory=dict)  # the client's manifest["models"]: checked
    encoding: dict = field(default_factory=dict)  # build.resolve_encoding: how rows are stored
    mapdb_version: str = ""

    @property
    def key(self) -> tuple:
        return (tuple(str(m.path) for m in self.mosaics), self.crs_wkt, self.gsds, self.tile_px,
                self.dem, self.dem_scale)


# -- worker side ----------------------------------------------------------------------------------
_MODELS: dict = {}
_MODELS_LOCK = threading.Lock()
_LOCAL = threading.local()  # per worker thread: {job key: (TileReader, dem)}


def _model(job: Job):
    """The backbone for `job`, loaded once per worker process."""
    key = (job.preset, job.weights, job.device, job.pretrained, job.threads)
    with _MODELS_LOCK:
        if key not in _MODELS:
            from mapdb import extract

            extract.set_threads(job.threads)
            _MODELS[key] = extract.load_backbone(job.preset, job.weights, device=job.device,
                                                 pretrained=job.pretrained)
        return _MODELS[key]


def _reader(job: Job):
    """This thread's TileReader (and DEM) for `job`; the last build's are closed (TileReader is
    not thread-safe, and a worker serves one build at a time in practice)."""
    from mapdb import tiling

    cache = getattr(_LOCAL, "readers", None)
    if cache is None:
        cache = _LOCAL.readers = {}
    if job.key not in cache:
        for reader, _ in cache.values():
            reader.close()
        cache.clear()
        dem = None
        if job.dem is not None:
            from pathlib import Path

            from mapdb import terrain

            dem = terrain.open_dem(Path(job.dem), job.dem_scale)
        cache[job.key] = (tiling.TileReader(job.mosaics, job.crs_wkt, job.gsds, job.tile_px), dem)
    return cache[job.key]


def run_chunk(job: Job, specs: Sequence[TileSpec]) -> dict:
    """On a worker: read `specs`, keep the valid ones, extract them. Returns {"batches": [pack
    rows, at most batch_size tiles each], "candidates": len(specs), "pid", "models", "version"}."""
    from rasterio.crs import CRS

    from mapdb import __version__
    from mapdb.build import keep_tile, tile_rows

    model, minfo = _model(job)
    reader, dem = _reader(job)
    crs = CRS.from_wkt(job.crs_wkt)
    kept = []
    for spec in specs:
        tile = reader.read(spec)
        if keep_tile(tile, job.min_valid, job.source_valid_px[(spec.source, spec.level)]):
            kept.append((spec.index, tile))
    bs = job.batch_size
    batches = [tile_rows(model, kept[i:i + bs], crs, job.device, job.encoding, dem)
               for i in range(0, len(kept), bs)]
    models = {"backbone": {k: minfo[k] for k in job.models.get("backbone", {})}}
    return {"batches": batches, "candidates": len(specs), "pid": os.getpid(), "models": models,
            "version": __version__}


# -- client side ----------------------------------------------------------------------------------
@dataclass
class Session:
    """A connected Dask client and, for --executor local, the LocalCluster it owns."""

    client: object
    cluster: object = None
    local_workers: Optional[int] = None  # --executor local: the machine's cores are shared

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def connect(executor: str, workers: Optional[int], scheduler: Optional[str],
            timeout: float) -> Session:
    """A Session for `executor`; one InputError / ClusterError line when it cannot be had."""
    if executor == "inline":
        raise InputError("--workers and --scheduler go with --executor local / dask")
    if executor not in ("local", "dask"):
        raise InputError(f"--executor must be inline, local or dask, got {executor!r}")
    if executor == "local" and scheduler is not None:
        raise InputError("--scheduler goes with --executor dask, not local")
    if executor == "dask" and not scheduler:
        raise InputError("--executor dask needs --scheduler tcp://HOST:PORT (the address "
                         "`dask scheduler` prints)")
    if executor == "dask" and workers is not None:
        raise InputError("--workers goes with --executor local; a Dask cluster has the workers "
                         "it was started with")
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise InputError("--executor local/dask needs dask.distributed: pip install "
                         "'mapdb[dask]' (or 'dask[distributed]')") from None
    if executor == "local":
        n = int(workers or 2)
        if n < 1:
            raise InputError(f"--workers must be >= 1, got {workers}")
        # One thread per worker process: the backbone's own threads are the parallelism inside
        # a worker, and TileReader is per thread.
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=":0", silence_logs=logging.WARNING)
        try:
            client = Client(cluster, timeout=timeout)
            client.wait_for_workers(n, timeout=LOCAL_START_S)
            return Session(client, cluster, n)
        except BaseException:
            cluster.close()
            raise
    try:
        return Session(Client(scheduler, timeout=timeout))
    except (OSError, TimeoutError, ValueError) as exc:
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ClusterError(f"cannot reach the Dask scheduler at {scheduler} within {timeout:g} s "
                           f"({why}); start it with `dask scheduler` and check the address, or "
                           f"raise --scheduler-timeout") from None


@contextlib.contextmanager
def session(executor: str, workers: Optional[int], scheduler: Optional[str],
            timeout: float) -> Iterator[Session]:
    s = connect(executor, workers, scheduler, timeout)
    try:
        yield s
    finally:
        s.close()


def _check_worker(res: dict, job: Job) -> None:
    """A worker with another mapdb or other weights would write rows the manifest does not
    describe: refuse it."""
    if res["version"] != job.mapdb_version:
        raise ClusterError(f"a Dask worker (pid {res['pid']}) runs mapdb {res['version']}, the "
                           f"client {job.mapdb_version}; install the same mapdb on every worker")
    if res["models"] != {"backbone": job.models.get("backbone", {})}:
        raise ClusterError(f"a Dask worker (pid {res['pid']}) loaded other model weights "
                           f"({res['models']}) than the client ({job.models}); give every "
                           f"worker the same weights file")


def run(sess: Session, job: Job, specs: Sequence[TileSpec], *,
        chunk_tiles: Optional[int] = None,
        on_done: Optional[Callable[[int], None]] = None) -> Iterator[dict]:
    """Pack rows of `specs`' kept tiles, in candidate order, extracted on the session's workers.

    Yields `PackWriter.append` batches; `on_done(n)` after each chunk of n candidates.
    """
    if sess.local_workers and job.threads is None:  # N workers share this machine's cores
        from mapdb.threads import available_cores

        job = dataclasses.replace(job, threads=max(1, available_cores() // sess.local_workers))
    client = sess.client
    n_workers = max(1, sum(client.nthreads().values()))  # worker threads, each runs one task
    size = int(chunk_tiles or CHUNK_BATCHES * job.batch_size)
    chunks = [list(specs[i:i + size]) for i in range(0, len(specs), size)]
    window = IN_FLIGHT_PER_WORKER * n_workers
    logger.info("%d candidates in %d chunks on %d Dask worker(s) at %s", len(specs), len(chunks),
                n_workers, client.scheduler.address)
    futures: dict = {}
    token = os.urandom(4).hex()

    def submit(i: int) -> None:
        if i < len(chunks):
            futures[i] = client.submit(run_chunk, job, chunks[i], pure=False,
                                       key=f"mapdb-tiles-{token}-{chunks[i][0].index}")

    try:
        for i in range(min(window, len(chunks))):
            submit(i)
        for i in range(len(chunks)):
            res = futures.pop(i).result()  # a worker's exception is re-raised here
            submit(i + window)
            _check_worker(res, job)
            logger.debug("chunk %d (candidates from %d) from worker pid %d: %d row batch(es)",
                         i, chunks[i][0].index, res["pid"], len(res["batches"]))
            yield from res["batches"]
            if on_done is not None:
                on_done(res["candidates"])
    finally:
        for f in futures.values():
            f.cancel()
