"""Dask builds (mapdb.distributed): a 2-process LocalCluster writes the pack an inline build
writes (every non-feature dataset byte-identical, features within fp tolerance, same index); a
worker killed mid-build is replaced and the build still finishes equal; an unreachable scheduler
is one line within the timeout.

The cluster tests start real worker processes (`cluster` mark): ~15 s on 2 cores, most of it
the workers importing torch and loading XFeat once each."""

from __future__ import annotations

import logging
import os
import signal
import socket
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import cli_run, one_error_line, texture
from rasterio.transform import from_origin

from mapdb.build import build
from mapdb.pack import verify

pytest.importorskip("dask.distributed")

SIZE = 384
ARGS = {"tile_px": 128, "batch_size": 2, "threads": 1, "progress": False}  # 45 of 49 tiles
FEATURES = ("features/global", "features/dense")


def write_tif(path: Path) -> Path:
    import rasterio

    rgb = texture(SIZE, SIZE, 5)
    with rasterio.open(path, "w", driver="GTiff", height=SIZE, width=SIZE, count=3, dtype="uint8",
                       crs="EPSG:32633", transform=from_origin(500000.0, 5000000.0, 0.5, 0.5)) as d:
        d.write(rgb.transpose(2, 0, 1))
    return path


@pytest.fixture(scope="module")
def mosaic(tmp_path_factory) -> Path:
    return write_tif(tmp_path_factory.mktemp("dmosaic") / "area.tif")


@pytest.fixture(scope="module")
def reference(mosaic, tmp_path_factory) -> Path:
    return build([mosaic], tmp_path_factory.mktemp("dref") / "ref.h5", **ARGS)


@pytest.fixture(scope="module")
def cluster():
    """A LocalCluster of 2 worker processes (1 thread each), shared by the tests here."""
    from dask.distributed import LocalCluster

    c = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                     silence_logs=logging.WARNING)
    yield c
    c.close()


def assert_same_pack(a: Path, b: Path, atol: float = 2e-3) -> None:
    """Row-by-row equality: every dataset but the features (and the index and the per-tile CRCs
    computed from them, when the features differ in the last bits: `verify` checks each pack's
    CRCs against its own rows) byte-equal; features allclose (another batch
    composition moves a float16 feature by one unit in the last place, ~1e-4)."""
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        names = []
        fa.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
        other = []
        fb.visititems(lambda n, o: other.append(n) if isinstance(o, h5py.Dataset) else None)
        assert sorted(names) == sorted(other)
        feats_equal = all(np.array_equal(fa[n][()], fb[n][()]) for n in FEATURES)
        for n in names:
            x, y = fa[n][()], fb[n][()]
            assert x.shape == y.shape and x.dtype == y.dtype, n
            if n in FEATURES:
                np.testing.assert_allclose(x.astype(np.float32), y.astype(np.float32),
                                           atol=atol, rtol=0, err_msg=n)
            elif n not in ("index/faiss", "tiles/crc") or feats_equal:
                assert np.array_equal(x, y), n
        assert fa["index/faiss"].attrs["kind"] == fb["index/faiss"].attrs["kind"]


@pytest.mark.cluster
def test_dask_build_equals_inline_build_and_survives_a_killed_worker(mosaic, reference, cluster,
                                                                     tmp_path, caplog):
    """A build on the shared cluster whose first finished chunk triggers SIGKILL of the worker
    that produced it (its queued and running tasks are redone by the other worker and the
    nanny's replacement): the pack still equals the inline build."""
    killed: list[int] = []

    class KillFirstWorker(logging.Handler):
        def emit(self, record):
            if not killed and record.getMessage().startswith("chunk 0 "):
                pid = int(record.getMessage().split("worker pid ")[1].split(":")[0])
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)

    lg = logging.getLogger("mapdb.distributed")
    handler, level = KillFirstWorker(), lg.level
    lg.addHandler(handler)
    lg.setLevel(logging.DEBUG)
    try:
        out2 = build([mosaic], tmp_path / "dask_killed.h5", executor="dask",
                     scheduler=cluster.scheduler_address, chunk_tiles=3, **ARGS)
    finally:
        lg.removeHandler(handler)
        lg.setLevel(level)
    assert killed, "no chunk finished: the kill never happened"
    with pytest.raises(ProcessLookupError):
        os.kill(killed[0], 0)  # that worker process is gone
    assert verify(out2) == []
    assert_same_pack(reference, out2)


CLIENT_KILLER = """
import os, signal, sys
from pathlib import Path
import mapdb.pack as pk
from mapdb.build import build

src, out, address = sys.argv[1], sys.argv[2], sys.argv[3]
orig, calls = pk.PackWriter.append, [0]

def killing(self, batch):
    orig(self, batch)
    calls[0] += 1
    if calls[0] == 3:  # three batches committed
        os.kill(os.getpid(), signal.SIGKILL)

pk.PackWriter.append = killing
build([Path(src)], Path(out), executor="dask", scheduler=address, chunk_tiles=4, tile_px=128,
      batch_size=2, threads=1, progress=False)
"""


@pytest.mark.cluster
def test_killed_client_resumes_on_the_cluster(mosaic, reference, cluster, tmp_path, caplog):
    import subprocess
    import sys

    from mapdb.build import partial_path

    out = tmp_path / "killed.h5"
    proc = subprocess.run([sys.executable, "-c", CLIENT_KILLER, str(mosaic), str(out),
                           cluster.scheduler_address], capture_output=True, text=True,
                          timeout=240, check=False)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    with h5py.File(partial_path(out), "r") as f:
        committed = int(f.attrs["committed"])  # 3 batches of <= 2 tiles (chunks end batches)
    assert 3 <= committed <= 6
    with caplog.at_level(logging.WARNING, logger="mapdb"):
        build([mosaic], out, executor="dask", scheduler=cluster.scheduler_address, **ARGS)
    assert any(f"{committed} tiles already built" in r.getMessage() for r in caplog.records)
    assert verify(out) == []
    assert_same_pack(reference, out)


@pytest.mark.cluster
def test_cli_local_executor_with_two_workers(mosaic, reference, tmp_path):
    out = tmp_path / "local.h5"
    r = cli_run("-q", "build", mosaic, "-o", out, "--tile-px", 128, "--batch-size", 2,
                "--threads", 1, "--executor", "local", "--workers", 2)
    assert r.exit_code == 0, r.output
    assert_same_pack(reference, out)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_scheduler_is_one_line_within_the_timeout(mosaic, tmp_path):
    t = time.perf_counter()
    r = cli_run("-q", "build", mosaic, "-o", tmp_path / "x.h5", "--tile-px", 128, "--executor",
                "dask", "--scheduler", f"tcp://127.0.0.1:{_free_port()}", "--scheduler-timeout", 2)
    line = one_error_line(r)
    assert "cannot reach the Dask scheduler" in line and "--scheduler-timeout" in line
    assert time.perf_counter() - t < 30  # the 2 s timeout, plus loading the model
    assert not (tmp_path / "x.h5").exists()


def test_executor_options_that_do_not_go_together(mosaic, tmp_path):
    r = cli_run("-q", "build", mosaic, "-o", tmp_path / "x.h5", "--executor", "dask")
    assert "--scheduler tcp://HOST:PORT" in one_error_line(r)
    r = cli_run("-q", "build", mosaic, "-o", tmp_path / "x.h5", "--executor", "local",
                "--scheduler", "tcp://127.0.0.1:1")
    assert "--scheduler goes with --executor dask" in one_error_line(r)
