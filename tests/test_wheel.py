"""The built wheel is a whole product: installed outside the source tree, `mapdb demo` finds its
sample maps (package data), not the checkout's, and the pack manifest's schema ships with it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_installed_wheel_ships_the_demo_maps(tmp_path):
    pip = [sys.executable, "-m", "pip", "-q", "--disable-pip-version-check"]
    wheels = tmp_path / "wheels"
    try:
        subprocess.run(pip + ["wheel", "--no-deps", "--no-build-isolation", "-w", str(wheels),
                              str(ROOT)], check=True, capture_output=True, timeout=300)
    except subprocess.CalledProcessError as exc:  # no setuptools in this environment
        pytest.skip(f"cannot build a wheel here: {exc.stderr.decode()[-300:]}")
    (whl,) = wheels.glob("mapdb-*.whl")
    site = tmp_path / "site"
    subprocess.run(pip + ["install", "--no-deps", "--no-index", "--target", str(site), str(whl)],
                   check=True, capture_output=True, timeout=300)
    work = tmp_path / "elsewhere"  # not the checkout: nothing resolves against the source tree
    work.mkdir()
    code = ("import mapdb, mapdb.demo as d\n"
            "from mapdb.tiling import open_mosaic\n"
            "a, b = d.sample_paths()\n"
            "print(mapdb.__file__)\n"
            "print(a)\n"
            "print(sum(open_mosaic(p).width for p in (a, b)))\n"
            "from mapdb import schemacheck\n"  # Pack validates manifests against it on open
            "print(len(schemacheck.load('manifest.schema.json')['required']))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=work, capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(site)}, timeout=120, check=True)
    mod, sample, width, required = out.stdout.split()
    assert Path(mod).is_relative_to(site) and Path(sample).is_relative_to(site), out.stdout
    assert int(width) == 2 * 1536
    assert int(required) == 18
    helptext = subprocess.run([sys.executable, "-m", "mapdb", "demo", "--help"], cwd=work,
                              capture_output=True, text=True, timeout=120,
                              env={**os.environ, "PYTHONPATH": str(site)})
    assert helptext.returncode == 0 and "sample maps" in helptext.stdout
