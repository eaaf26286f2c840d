"""Helpers of the damaged-pack, manifest and bounds cases (tests/hostile/test_pack_damage.py,
test_manifest.py, test_bounds.py): one tiny real scene per session, byte-level damage at a
tile's stored rows, and the CLI's clean-failure contract."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path
from typing import Optional

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "mapdb" / "data" / "sample_maps" / "sample_summer.tif"
MAP_PX = 512  # 256 m x 256 m at 0.5 m/px: 16 tiles of 256 px
N_FRAMES = 3
QUERY_ARGS = ("--independent", "--sweep", "never", "--threads", 1)  # baseline and damaged runs

_SCENE: dict = {}


def scene(tmp_path_factory) -> dict:
    """Built once per session: {map, later, pack, flight, fixes (baseline rows)}. The pack from a
    crop of the bundled sample map, the flight rendered over a colour-shifted copy, localized
    once with QUERY_ARGS (each frame alone, so damage elsewhere cannot move its fix)."""
    if _SCENE:
        return _SCENE
    import rasterio
    from rasterio.transform import from_origin

    from mapdb.build import build
    from mapdb.query import query
    from mapdb.simulate import simulate

    d = tmp_path_factory.mktemp("hostpack")
    with rasterio.open(SAMPLE) as src:
        rgb = src.read([1, 2, 3], window=((200, 200 + MAP_PX), (200, 200 + MAP_PX)))
    later = np.clip(rgb.astype(np.float32) * np.array([1.08, 1.0, 0.9])[:, None, None] + 6, 0,
                    255).astype(np.uint8)
    for name, arr in (("map.tif", rgb), ("later.tif", later)):
        with rasterio.open(d / name, "w", driver="GTiff", height=MAP_PX, width=MAP_PX, count=3,
                           dtype="uint8", crs="EPSG:32633",
                           transform=from_origin(500000.0, 5000000.0, 0.5, 0.5)) as dst:
            dst.write(arr)
    pack = build([d / "map.tif"], d / "area.h5", tile_px=256, threads=1, progress=False)
    flight = simulate(d / "later.tif", d / "flight", pattern="random", n_frames=N_FRAMES,
                      alt_m=100.0, hfov_deg=60.0, size=(320, 240), tilt_deg=0.5, seed=1)
    query(pack, flight, d / "fixes.csv", threads=1, progress=False,
          conf={"independent": True, "sweep": "never"})
    _SCENE.update(dir=d, map=d / "map.tif", later=d / "later.tif", pack=pack, flight=flight,
                  fixes=read_rows(d / "fixes.csv"))
    return _SCENE


def read_rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def copy_pack(src: Path, dst_dir: Path, name: str = "copy.h5") -> Path:
    dst = dst_dir / name
    shutil.copy(src, dst)
    return dst


def flip(path: Path, offset: int, mask: int = 0xFF) -> None:
    """XOR one byte of the file (a bit rot or a bad copy)."""
    with open(path, "r+b") as fh:
        fh.seek(offset)
        b = fh.read(1)
        fh.seek(offset)
        fh.write(bytes([b[0] ^ mask]))


def chunk_offset(path: Path, name: str, row: int = 0) -> tuple[int, int]:
    """(file offset, stored size) of the chunk of dataset `name` holding row `row`
    (contiguous datasets: the whole storage)."""
    with h5py.File(path, "r") as f:
        ds = f[name]
        if ds.chunks is None:
            return ds.id.get_offset(), ds.id.get_storage_size()
        coord = (row - row % ds.chunks[0],) + (0,) * (ds.ndim - 1)
        info = ds.id.get_chunk_info_by_coord(coord)
        return info.byte_offset, info.size


def damage_jpeg(path: Path, tile: int) -> None:
    """Flip a byte in the middle of tile `tile`'s JPEG file (an uncompressed chunk: nothing but
    the tile's CRC can notice)."""
    with h5py.File(path, "r") as f:
        off = int(f["imagery/jpeg_offset"][tile])
        n = int(f["imagery/jpeg_length"][tile])
        chunk = f["imagery/jpeg"].chunks[0]
    at = off + n // 2
    base, _ = chunk_offset(path, "imagery/jpeg", at)
    flip(path, base + at % chunk)


def damage_chunk(path: Path, name: str, row: int = 0, where: float = 0.5) -> None:
    """Flip a byte inside the stored (compressed) chunk of `name` holding `row`."""
    base, size = chunk_offset(path, name, row)
    flip(path, base + int(size * where))


def edit_manifest(path: Path, edit) -> None:
    """Rewrite the stored manifest through `edit(dict) -> dict | None`."""
    with h5py.File(path, "r+") as f:
        m = json.loads(f.attrs["manifest"])
        out = edit(m)
        f.attrs["manifest"] = json.dumps(m if out is None else out)


def as_schema2(path: Path) -> None:
    """Turn a pack into what mapdb wrote before per-tile checksums (schema 2): no CRC, and
    float16 dense features (quantized ones are schema 4)."""
    from mapdb import pack as pk

    with h5py.File(path, "r+") as f:
        del f["tiles/crc"]
        f.attrs["schema_version"] = 2
        m = json.loads(f.attrs["manifest"])
        m["schema_version"] = 2
        m["checksums"].pop("tiles/crc", None)
        if pk.DENSE_SCALE in f:
            name = pk.COLUMNS["dense"][0]
            old = f[name]
            dense = pk.dequantize_dense(old[()], f[pk.DENSE_SCALE][()]).astype("<f2")
            chunks = (1, *dense.shape[1:])
            del f[name], f[pk.DENSE_SCALE]
            f.create_dataset(name, data=dense, maxshape=(None, *dense.shape[1:]), chunks=chunks,
                             compression="gzip", compression_opts=1, shuffle=True)
            m["checksums"].pop(pk.DENSE_SCALE, None)
            m["checksums"][name] = pk.dataset_sha256(f[name])
            m.pop("encoding", None)
        f.attrs["manifest"] = json.dumps(m)


def cli(*args):
    from click.testing import CliRunner

    from mapdb.cli import main

    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def clean_failure(result, code: int) -> list[str]:
    """Exit `code`, no traceback; the stderr lines."""
    assert result.exit_code == code, (result.exit_code, result.output)
    assert "Traceback" not in result.output
    return result.stderr.strip().splitlines()


def one_line(result, code: int = 1) -> str:
    lines = clean_failure(result, code)
    errors = [ln for ln in lines if ln.startswith("Error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], result.stderr
    return errors[0]


def snapshot(folder: Path) -> dict:
    """Every file under `folder` with its size and mtime: 'nothing written, nothing changed'."""
    return {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(folder.rglob("*"))
            if p.is_file()}


def ok_by_image(rows: list[dict]) -> dict:
    return {r["image"]: r for r in rows if r["status"] == "ok"}


def same_fix(a: dict, b: dict, keys=("tile", "inliers"), tol_m: float = 0.5) -> bool:
    """The same verified match (tile, inliers) at the same place: within `tol_m`, since a
    flight's earlier fixes tune how its pose weighs a logged attitude (a damaged tile that
    removed one of them moves the next poses by centimetres)."""
    if not all(a[k] == b[k] for k in keys):
        return False
    from pyproj import Geod

    d = Geod(ellps="WGS84").inv(float(a["lon"]), float(a["lat"]), float(b["lon"]), float(b["lat"]))
    return d[2] < tol_m


def tiles_used(rows: list[dict]) -> list[int]:
    return sorted({int(r["tile"]) for r in rows if r["status"] == "ok"})


def find(rows: list[dict], image: str) -> Optional[dict]:
    return next((r for r in rows if r["image"] == image), None)
