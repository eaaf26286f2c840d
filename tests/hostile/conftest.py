"""The hostile-input suite's helpers: one tiny world per session, the CLI in-process or as a
real process, and the assertions every case makes.

Every case asserts one of two outcomes:
- refused: a non-zero exit, exactly one `Error: ...` line on stderr (the CLI runs with -q), no
  traceback, nothing left behind and no existing file changed (`Snapshot` hashes every file of
  the folders involved before and after);
- or a correct result (exit 0 and the output checked).

Case ids read `command.class.detail` (e.g. `query.outputs.geojson-is-o`) so that
`python tests/hostile/count_cases.py` tables the suite by command and by class (README.md).
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Iterable

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


# -- running mapdb ---------------------------------------------------------------------------
def cli(*args):
    """`mapdb -q ARGS` in-process (click's CliRunner); a crash propagates as a test failure."""
    from click.testing import CliRunner

    from mapdb.cli import main

    return CliRunner().invoke(main, ["-q", *map(str, args)], catch_exceptions=False)


def mapdb_process(*args, preexec_fn=None, **popen):
    """`python -m mapdb -q ARGS` as a real process (signals, resource limits); stdout and
    stderr piped as text."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MAPDB_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "mapdb", "-q", *map(str, args)], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=preexec_fn, **popen)


def error_line(result) -> str:
    """A refusal: exit 1, no traceback, stderr exactly one `Error: ...` line; returns it."""
    out = result.output  # stdout and stderr as a terminal shows them
    assert result.exit_code == 1, (result.exit_code, out)
    assert "Traceback" not in out
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.stderr
    return lines[0]


def process_error_line(rc: int, err: str) -> str:
    """The same for a finished process (exit status and stderr)."""
    assert rc == 1, (rc, err)
    assert "Traceback" not in err and "Segmentation" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error: "), err
    return lines[0]


# -- nothing left behind, nothing changed ------------------------------------------------------
def _hash(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


class Snapshot:
    """Every file (and folder) under `roots` with its sha256, to compare before and after."""

    def __init__(self, *roots: Path) -> None:
        self.roots = [Path(r) for r in roots]
        self.before = self._take()

    def _take(self) -> dict:
        out = {}
        for root in self.roots:
            if not root.exists():
                continue
            for dirpath, dirnames, filenames in os.walk(root):
                d = Path(dirpath)
                out[str(d)] = "dir"
                for name in filenames:
                    p = d / name
                    out[str(p)] = "link->" + os.readlink(p) if p.is_symlink() and not p.exists() \
                        else _hash(p)
        return out

    def assert_unchanged(self) -> None:
        after = self._take()
        added = sorted(set(after) - set(self.before))
        removed = sorted(set(self.before) - set(after))
        changed = sorted(k for k in set(after) & set(self.before) if after[k] != self.before[k])
        assert not (added or removed or changed), dict(left_behind=added, removed=removed,
                                                       changed=changed)


def refused(snapshot: Snapshot, *args) -> str:
    """Run `mapdb ARGS`, assert a clean one-line refusal that left everything as it was."""
    line = error_line(cli(*args))
    snapshot.assert_unchanged()
    return line


# -- unwritable places, even for root -----------------------------------------------------------
def _chattr(flag: str, path: Path) -> bool:
    if shutil.which("chattr") is None:
        return False
    return subprocess.run(["chattr", flag, str(path)], capture_output=True).returncode == 0


@pytest.fixture
def locked(tmp_path):
    """Factory: lock(path) makes a file or folder unwritable (immutable for root via chattr,
    else read-only by mode); undone at teardown. Skips where neither works."""
    done: list[tuple[Path, int]] = []

    def lock(path: Path) -> Path:
        mode = path.stat().st_mode
        if os.geteuid() == 0:
            if not _chattr("+i", path):
                pytest.skip("root without chattr +i: no way to make a folder unwritable")
        else:
            path.chmod(0o555 if path.is_dir() else 0o444)
        done.append((path, mode))
        return path

    yield lock
    for path, mode in reversed(done):
        if os.geteuid() == 0:
            _chattr("-i", path)
        else:
            path.chmod(mode)


# -- the world: one tiny map, pack and flight per session ----------------------------------------
MAP_PX = 384


def write_map(path: Path, seed: int = 7) -> Path:
    import rasterio
    from rasterio.transform import from_origin

    sys.path.insert(0, str(ROOT / "tests"))
    from conftest import texture  # tests/conftest.py

    with rasterio.open(path, "w", driver="GTiff", height=MAP_PX, width=MAP_PX, count=3,
                       dtype="uint8", crs="EPSG:32633",
                       transform=from_origin(500000.0, 5000000.0, 0.5, 0.5)) as d:
        d.write(texture(MAP_PX, MAP_PX, seed).transpose(2, 0, 1))
    return path


class World:
    """A 192 m map (area.tif), its pack (area.h5, 128 px tiles, 45 tiles), a simulated flight
    (flight/flight.csv + frame JPEGs) and a fixes.csv made from its truth (fixes.csv)."""

    def __init__(self, root: Path) -> None:
        from mapdb.build import build
        from mapdb.simulate import simulate

        self.root = root
        self.tif = write_map(root / "area.tif")
        # the arguments of `mapdb build area.tif --tile-px 128 --batch-size 2 --threads 1`
        self.pack = build([self.tif], root / "area.h5", tile_px=128, batch_size=2, threads=1,
                          progress=False)
        self.flight = simulate(self.tif, root / "flight", n_frames=6, alt_m=40.0,
                               size=(320, 240), tilt_deg=0.0, seed=3)
        self.rows = list(csv.DictReader(open(self.flight, encoding="utf-8")))
        self.photo = self.flight.parent / self.rows[0]["image"]
        self.fixes = root / "fixes.csv"
        write_fixes(self.fixes, [(r["image"], "ok", r["lat"], r["lon"]) for r in self.rows])

    def files(self) -> list[Path]:
        return [p for p in self.root.rglob("*") if p.is_file()]


FIXES_HEADER = ["image", "status", "lat", "lon", "x", "y", "crs", "yaw_deg", "inliers", "score",
                "tile", "ms_total"]


def write_fixes(path: Path, rows: Iterable[tuple], bom: bool = False, newline: str = "\n") -> Path:
    """A fixes.csv with the columns eval reads: (image, status, lat, lon) per row."""
    lines = [",".join(FIXES_HEADER)]
    for image, status, lat, lon in rows:
        lines.append(",".join([image, status, str(lat), str(lon), "", "", "", "", "0", "0",
                               "-1", "10"]))
    text = newline.join(lines) + newline
    path.write_bytes((b"\xef\xbb\xbf" if bom else b"") + text.encode("utf-8"))
    return path


@pytest.fixture(scope="session")
def world(tmp_path_factory) -> World:
    import logging

    lg = logging.getLogger("mapdb")
    handlers, level = lg.handlers[:], lg.level
    w = World(tmp_path_factory.mktemp("world"))
    lg.handlers[:], lg.level = handlers, level
    return w


@pytest.fixture
def snap(world, tmp_path):
    """A Snapshot of the world and of this test's tmp_path, taken now."""
    return lambda *more: Snapshot(world.root, tmp_path, *more)


@contextlib.contextmanager
def no_leftovers(folder: Path):
    """Asserts, on exit, that `folder` holds exactly what it held on entry."""
    s = Snapshot(folder)
    yield s
    s.assert_unchanged()


def frames_of(path: Path) -> list[str]:
    return [r["image"] for r in csv.DictReader(open(path, encoding="utf-8"))]


def rand(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)
