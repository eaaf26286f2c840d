"""Shared fixtures: tiny georeferenced rasters built in tmp_path, the shared real data when present."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data beside the checkout; tests using it skip cleanly when it is absent."""
    if not SHARED.is_dir():
        pytest.skip("../shared/data not present")
    return SHARED


def texture(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A deterministic aerial-like RGB texture: smooth fields, blobs and straight roads, uint8."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    img = np.zeros((height, width, 3), np.float32)
    for _ in range(24):  # fields / blobs
        cy, cx = rng.uniform(0, height), rng.uniform(0, width)
        r = rng.uniform(0.03, 0.2) * max(height, width)
        colour = rng.uniform(40, 220, 3)
        w = np.exp(-(((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * r * r)))
        img += w[..., None] * colour
    img = img / max(img.max(), 1) * 200 + 20
    for _ in range(6):  # roads
        a = rng.uniform(0, np.pi)
        c = rng.uniform(-0.5, 0.5) * (height + width) / 2
        d = np.abs(np.cos(a) * (xx - width / 2) + np.sin(a) * (yy - height / 2) - c)
        img[d < rng.uniform(2, 5)] = (200, 200, 195)
    img += rng.normal(0, 6, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.fixture
def make_geotiff(tmp_path):
    """Factory: write a textured GeoTIFF and return its path.

    make_geotiff(name="m.tif", crs="EPSG:32633", size=(H, W), res=0.5, origin=(x, y), bands=3,
                 dtype="uint8", nodata=None, alpha=False, seed=0, transform=None)
    """
    import rasterio
    from rasterio.transform import from_origin

    def make(name="m.tif", crs="EPSG:32633", size=(512, 512), res=0.5, origin=(500000.0, 5000000.0),
             bands=3, dtype="uint8", nodata=None, alpha=False, seed=0, transform=None, data=None):
        h, w = size
        rgb = texture(h, w, seed) if data is None else data
        arr = np.concatenate([rgb.transpose(2, 0, 1)] + [rgb[..., :1].transpose(2, 0, 1)] * max(0, bands - 3))
        arr = arr[:bands]
        if dtype == "uint16":
            arr = arr.astype(np.uint16) * 40
        count = bands + (1 if alpha else 0)
        path = tmp_path / name
        tr = transform if transform is not None else from_origin(origin[0], origin[1], res, res)
        profile = dict(driver="GTiff", height=h, width=w, count=count, dtype=dtype, transform=tr)
        if crs is not None:
            profile["crs"] = crs
        if nodata is not None:
            profile["nodata"] = nodata
        with rasterio.open(path, "w", **profile) as dst:
            dst.write(arr.astype(dtype), indexes=list(range(1, bands + 1)))
            if alpha:
                a = np.full((h, w), 255 if dtype == "uint8" else 65535, dtype)
                a[:, : w // 4] = 0
                dst.write(a, count)
                from rasterio.enums import ColorInterp
                dst.colorinterp = [ColorInterp.red, ColorInterp.green, ColorInterp.blue][:bands] + \
                    [ColorInterp.undefined] * (bands - 3) + [ColorInterp.alpha]
        return path

    return make


@pytest.fixture(autouse=True)
def restore_mapdb_logger():
    """The CLI group configures the `mapdb` logger with the runner's stderr; undo it afterwards."""
    import logging

    lg = logging.getLogger("mapdb")
    handlers, level = lg.handlers[:], lg.level
    yield
    lg.handlers[:], lg.level = handlers, level


@pytest.fixture
def one_torch_thread():
    """Tiny tensors: one torch thread (OpenMP's spinning on a busy 2-core machine costs 10x)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def load_tool(name: str):
    """tools/NAME.py imported as a module (tools are scripts, not a package); returns it and
    registers it in sys.modules (its dataclasses look their module up while it executes)."""
    import importlib.util
    import sys

    path = Path(__file__).resolve().parents[1] / "tools" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"mapdb_tool_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def cli_run(*args):
    """Invoke the `mapdb` CLI in-process; exceptions propagate so a crash is a test failure."""
    from click.testing import CliRunner

    from mapdb.cli import main

    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def one_error_line(result) -> str:
    """Exit 1, no traceback, and stderr is exactly one `Error: ...` line (run with -q)."""
    assert result.exit_code == 1, (result.exit_code, result.output)
    assert "Traceback" not in result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.stderr
    return lines[0]


def fill_disk_at(monkeypatch, n: int):
    """PackWriter.append raises ENOSPC on its n-th call (1-based), as a full disk would; the calls
    before it write for real. Returns the real append (to set back once space is "freed")."""
    import errno

    from mapdb.pack import PackWriter

    orig = PackWriter.append
    calls = [0]

    def append(self, batch):
        calls[0] += 1
        if calls[0] == n:
            raise OSError(errno.ENOSPC, "No space left on device")
        orig(self, batch)

    monkeypatch.setattr(PackWriter, "append", append)
    return orig
