"""Faults in the middle of the work (#12 §1): Ctrl-C and SIGTERM during a query, then --resume;
a file size limit (`ulimit -f`, what a full disk does to a writer) during a build, then the same
command again; the same limit during a query and a simulation. Real processes, real signals,
real limits: nothing is patched in the process under test except where noted.

What each shows: the one line the process prints is true (what was kept, how to go on), nothing
is lost or repeated (every frame once, in flight order; the resumed pack has the datasets of an
uninterrupted build), the exit status says what happened and no crash on the way out.
"""

from __future__ import annotations

import csv
import json
import resource
import signal
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from .conftest import ROOT, cli, frames_of, mapdb_process, process_error_line

QUERY_CONF = '{"retrieval_only": true}'  # the fastest real query: the stream, not the matching
N_FRAMES = 40
INTERRUPTED = ("interrupted: every fix made so far is in the -o fixes.csv; run the same command "
               "with --resume to continue")


def _limit(nbytes: int):
    def pre():  # in the child: a file size limit, and EFBIG instead of a kill past it
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))
    return pre


@pytest.fixture(scope="module")
def long_flight(world, tmp_path_factory):
    from mapdb.simulate import simulate

    return simulate(world.tif, tmp_path_factory.mktemp("long") / "flight", n_frames=N_FRAMES,
                    alt_m=40.0, size=(320, 240), tilt_deg=0.0, seed=5)


def _query_args(world, flight, out: Path, *more):
    return ["query", world.pack, flight, "-o", out, "--independent", "--conf", QUERY_CONF,
            "--threads", 1, *more]


@pytest.fixture(scope="module")
def uninterrupted(world, long_flight, tmp_path_factory):
    """fixes.csv of the same query run without interruption (in-process)."""
    out = tmp_path_factory.mktemp("whole") / "fixes.csv"
    r = cli(*_query_args(world, long_flight, out))
    assert r.exit_code == 0, r.output
    return out


def _rows(path: Path) -> list[dict]:
    rows = list(csv.DictReader(open(path, encoding="utf-8")))
    for r in rows:
        r.pop("ms_total")  # timings differ run to run
    return rows


def _wait_rows(path: Path, n: int, proc, timeout_s: float = 120.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if path.exists() and path.read_bytes().count(b"\n") >= n + 1:  # header + n rows
            return
        if proc.poll() is not None:
            pytest.fail(f"the query ended before {n} fixes: {proc.communicate()[1]}")
        time.sleep(0.005)
    pytest.fail("no fixes written")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM],
                         ids=["query.interrupt.sigint-then-resume",
                              "query.interrupt.sigterm-then-resume"])
def test_interrupted_query_resumes_without_losing_or_repeating_a_frame(
        sig, world, long_flight, uninterrupted, tmp_path):
    out, gj, track = tmp_path / "fixes.csv", tmp_path / "t.geojson", tmp_path / "track.csv"
    args = _query_args(world, long_flight, out, "--geojson", gj, "--track", track)
    proc = mapdb_process(*args)
    try:
        _wait_rows(out, 3, proc)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert [ln for ln in err.splitlines() if ln.strip()] == [INTERRUPTED], err
    kept = out.read_bytes()
    n_kept = len(frames_of(out))
    assert 3 <= n_kept < N_FRAMES, "the signal came after the flight ended"
    assert len(json.loads(gj.read_text())["features"]) >= 1  # tracks hold the fixes so far

    r = cli(*args, "--resume")  # the command the message names
    assert r.exit_code == 0, r.output
    assert out.read_bytes().startswith(kept)  # the kept rows, byte for byte
    frames = frames_of(out)
    assert frames == [row["image"] for row in csv.DictReader(open(long_flight))]  # once each
    assert _rows(out) == _rows(uninterrupted)
    assert frames_of(track) == frames
    n_ok = sum(r["status"] == "ok" for r in _rows(out))
    assert len(json.loads(gj.read_text())["features"]) >= n_ok  # rewritten from every row


@pytest.mark.parametrize("case_id", ["query.writefail.ulimit-then-resume"])
def test_query_on_a_full_disk_keeps_its_fixes_and_resumes(case_id, world, long_flight,
                                                          uninterrupted, tmp_path):
    out = tmp_path / "fixes.csv"
    args = _query_args(world, long_flight, out)
    proc = mapdb_process(*args, preexec_fn=_limit(1500))  # header + a handful of rows
    _, err = proc.communicate(timeout=120)
    line = process_error_line(proc.returncode, err)
    assert "file size limit reached" in line and str(out) in line and "--resume" in line
    n_kept = len(frames_of(out))
    assert 1 <= n_kept < N_FRAMES
    r = cli(*args, "--resume")
    assert r.exit_code == 0, r.output
    assert _rows(out) == _rows(uninterrupted)


# -- build ------------------------------------------------------------------------------------
BUILD = ["--tile-px", 128, "--batch-size", 2, "--threads", 1]


def _datasets(path: Path) -> dict:
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda n, o: out.__setitem__(n, o[()]) if isinstance(o, h5py.Dataset)
                     else None)
    return out


def _same_datasets(a: Path, b: Path) -> None:
    da, db = _datasets(a), _datasets(b)
    assert sorted(da) == sorted(db)
    for name in da:
        assert da[name].dtype == db[name].dtype and np.array_equal(da[name], db[name]), name


@pytest.mark.parametrize("limit", [1_400_000, 2_000],
                         ids=["build.writefail.ulimit-mid-build-then-resume",
                              "build.writefail.ulimit-at-creation-then-rerun"])
def test_build_write_failure_keeps_committed_batches_and_resumes(limit, world, tmp_path):
    from mapdb.build import partial_path

    pack = tmp_path / "p.h5"
    proc = mapdb_process("build", world.tif, "-o", pack, *BUILD, preexec_fn=_limit(limit))
    _, err = proc.communicate(timeout=120)
    line = process_error_line(proc.returncode, err)  # exit 1, not a crash in cleanup
    assert str(partial_path(pack)) in line and "run the same command again to resume" in line
    assert not pack.exists()
    if limit > 100_000:  # batches were committed and the partial pack opens
        with h5py.File(partial_path(pack), "r") as f:
            committed = int(f.attrs["committed"])
            assert f.attrs["state"] == "partial" and 0 < committed < 45
    r = cli("build", world.tif, "-o", pack, *BUILD)  # the same command, no limit now
    assert r.exit_code == 0, r.output
    if limit > 100_000:
        assert f"{committed} tiles already built" in r.stderr  # resumed, not started over
    assert not partial_path(pack).exists()
    _same_datasets(pack, world.pack)  # world.pack: the same build, uninterrupted
    assert cli("verify", pack).exit_code == 0


SLOW_APPEND = """
import signal, sys, time
import mapdb.pack as pk
from mapdb.cli import main
orig, calls = pk.PackWriter.append, [0]
def append(self, batch):  # the build stops between batches, long enough for a signal
    orig(self, batch)
    calls[0] += 1
    if calls[0] == 2:
        print("COMMITTED", self.committed, flush=True)
        time.sleep(60)
pk.PackWriter.append = append
main(sys.argv[1:], prog_name="mapdb")
"""


@pytest.mark.parametrize("case_id", ["build.interrupt.sigterm-then-resume"])
def test_sigterm_during_a_build_then_resume(case_id, world, tmp_path):
    import os
    import subprocess

    pack = tmp_path / "p.h5"
    args = ["build", str(world.tif), "-o", str(pack), *map(str, BUILD)]
    proc = subprocess.Popen([sys.executable, "-c", SLOW_APPEND, "-q", *args], cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert proc.stdout.readline().startswith("COMMITTED 4")
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130
    assert [ln for ln in err.splitlines() if ln.strip()] == [
        "interrupted: the partial output is kept; run the same command again to resume"], err
    r = cli(*args)
    assert r.exit_code == 0 and "4 tiles already built" in r.stderr, r.output
    _same_datasets(pack, world.pack)


# -- simulate ---------------------------------------------------------------------------------
@pytest.mark.parametrize("case_id", ["simulate.writefail.ulimit-leaves-nothing"])
def test_simulate_on_a_full_disk_leaves_nothing(case_id, world, tmp_path):
    out = tmp_path / "new" / "flight"
    proc = mapdb_process("simulate", world.tif, "-o", out, "--frames", 8, "--alt", 40,
                         "--size", "320x240", preexec_fn=_limit(4_000))  # a frame is ~20 kB
    _, err = proc.communicate(timeout=120)
    line = process_error_line(proc.returncode, err)
    assert str(out) in line and "cannot write" in line
    assert list(tmp_path.iterdir()) == []  # the folders it made are gone too


@pytest.mark.parametrize("case_id", ["simulate.interrupt.ctrl-c-leaves-nothing"])
def test_simulate_interrupted_leaves_nothing(case_id, world, tmp_path, monkeypatch):
    import mapdb.simulate as sim

    real, calls = sim.render_frame, [0]

    def render(*a, **kw):  # Ctrl-C on the third frame (KeyboardInterrupt is what SIGINT raises)
        calls[0] += 1
        if calls[0] == 3:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(sim, "render_frame", render)
    out = tmp_path / "fl"
    r = cli("simulate", world.tif, "-o", out, "--frames", 6, "--alt", 40, "--size", "320x240")
    assert r.exit_code == 130
    assert r.stderr.strip() == ("interrupted: the frames rendered so far were removed; run the "
                                "same command again")
    assert not out.exists()


@pytest.mark.parametrize("case_id", ["eval.writefail.json-on-a-full-disk"])
def test_eval_json_on_a_full_disk(case_id, world, tmp_path):
    out = tmp_path / "m.json"
    proc = mapdb_process("eval", world.fixes, world.flight, "--json", out,
                         preexec_fn=_limit(200))
    _, err = proc.communicate(timeout=120)
    line = process_error_line(proc.returncode, err)
    assert str(out) in line and "file size limit" in line
    assert list(tmp_path.iterdir()) == []


@pytest.fixture
def small_fs(tmp_path):
    """A 1.4 MB tmpfs (a real full disk, ENOSPC); grow(size) frees space. Skips where the
    machine does not let this process mount one."""
    import subprocess

    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1400k", "tmpfs", str(mnt)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a small tmpfs here (needs root / CAP_SYS_ADMIN)")

    def grow(size: str) -> None:
        subprocess.run(["mount", "-o", f"remount,size={size}", str(mnt)], check=True)

    yield mnt, grow
    subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


@pytest.mark.parametrize("case_id", ["build.writefail.small-filesystem-then-resume"])
def test_build_on_a_full_filesystem_resumes_once_space_is_freed(case_id, world, small_fs):
    from mapdb.build import partial_path

    mnt, grow = small_fs
    pack = mnt / "p.h5"
    proc = mapdb_process("build", world.tif, "-o", pack, *BUILD)
    _, err = proc.communicate(timeout=120)
    line = process_error_line(proc.returncode, err)
    assert line == (f"Error: no space left on device writing {partial_path(pack)}; free space and "
                    "run the same command again to resume")
    with h5py.File(partial_path(pack), "r") as f:
        committed = int(f.attrs["committed"])
    assert committed > 0
    grow("8m")
    r = cli("build", world.tif, "-o", pack, *BUILD)
    assert r.exit_code == 0 and f"{committed} tiles already built" in r.stderr, r.output
    _same_datasets(pack, world.pack)
