"""Benchmark `mapdb build` on a generated large mosaic.

Prints: build tiles/s, the raw backbone forward tiles/s on the same tiles (the ratio is the figure of
merit: target >= 0.9), peak RSS of the build, and pack MB per km² at the mosaic's resolution.

    python tools/bench_build.py --size 20000 --gsd 0.5 --workdir /tmp/bench_build

The mosaic is written block by block (never held in memory) as a tiled, deflate-compressed GeoTIFF
so that the build, not the generator, is what gets measured. The build runs in a subprocess whose
peak RSS is read from the kernel (ru_maxrss of the child).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def make_mosaic(path: Path, size: int, gsd: float, seed: int = 0, block: int = 1024) -> None:
    import rasterio
    from rasterio.transform import from_origin
    from rasterio.windows import Window

    rng = np.random.default_rng(seed)
    profile = dict(driver="GTiff", width=size, height=size, count=3, dtype="uint8", crs="EPSG:32633",
                   transform=from_origin(400000.0, 5600000.0, gsd, gsd), tiled=True, blockxsize=512,
                   blockysize=512, compress="deflate", BIGTIFF="YES")
    base = rng.integers(40, 200, (64, 64, 3)).astype(np.float32)
    with rasterio.open(path, "w", **profile) as dst:
        for r0 in range(0, size, block):
            for c0 in range(0, size, block):
                h, w = min(block, size - r0), min(block, size - c0)
                yy, xx = np.mgrid[r0:r0 + h, c0:c0 + w]
                # fields from a coarse random colour grid + per-pixel texture + a road lattice
                img = base[(yy // 700) % 64, (xx // 700) % 64]
                img = img + rng.normal(0, 12, (h, w, 3))
                road = ((yy % 900) < 6) | ((xx % 1300) < 5)
                img[road] = 190
                dst.write(np.clip(img, 0, 255).astype(np.uint8).transpose(2, 0, 1),
                          window=Window(c0, r0, w, h))


def run_build(mosaic: Path, pack: Path, gsd: float, threads: int, batch: int) -> tuple[float, int, float]:
    code = (
        "import sys, time, json, resource; from mapdb.build import build; t=time.perf_counter(); "
        f"build([{str(mosaic)!r}], {str(pack)!r}, gsd=[{gsd}], overwrite=True, threads={threads}, "
        f"batch_size={batch}, progress=False); "
        "print(json.dumps({'s': time.perf_counter()-t, 'rss_kb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    return res["s"], res["rss_kb"], resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss


def raw_forward_rate(pack: Path, n: int, threads: int, batch: int) -> float:
    import torch

    from mapdb import extract
    from mapdb.pack import Pack

    extract.set_threads(threads)
    with Pack(pack) as p:
        ids = np.linspace(0, p.n - 1, min(n, p.n)).astype(int)
        tiles = np.stack([p.tile(int(i)).array for i in ids])
        model, _ = extract.load_backbone(p.manifest["preset"])
    extract.extract_batch(model, tiles[:batch])  # warm-up
    t = time.perf_counter()
    for i in range(0, len(tiles), batch):
        extract.extract_batch(model, tiles[i:i + batch])
    del torch
    return len(tiles) / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=20000, help="mosaic side in pixels")
    ap.add_argument("--gsd", type=float, default=0.5)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/mapdb_bench_build"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--raw-tiles", type=int, default=96, help="tiles timed for the raw forward rate")
    args = ap.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    mosaic = args.workdir / f"mosaic_{args.size}.tif"
    if not mosaic.exists():
        t = time.perf_counter()
        make_mosaic(mosaic, args.size, args.gsd)
        print(f"generated {mosaic} ({mosaic.stat().st_size / 1e6:.0f} MB) in {time.perf_counter() - t:.0f} s")
    pack = args.workdir / "bench.h5"
    secs, rss_kb, _ = run_build(mosaic, pack, args.gsd, args.threads, args.batch)
    from mapdb.pack import info

    inf = info(pack)
    n = inf["tiles"]
    build_rate = n / secs
    raw = raw_forward_rate(pack, args.raw_tiles, args.threads, args.batch)
    area = inf["area_km2"]
    report = {
        "mosaic_px": args.size, "gsd_m": args.gsd, "tiles": n, "build_s": round(secs, 1),
        "build_tiles_per_s": round(build_rate, 2), "raw_forward_tiles_per_s": round(raw, 2),
        "ratio": round(build_rate / raw, 3), "peak_rss_mb": round(rss_kb / 1024, 0),
        "pack_mb": round(pack.stat().st_size / 1e6, 1), "area_km2": round(area, 2),
        "mb_per_km2": round(pack.stat().st_size / 1e6 / area, 2), "threads": args.threads,
    }
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
