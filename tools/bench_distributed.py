"""Benchmark of distributed builds (issue #10 §1): one mosaic built inline, with `--executor
local --workers N`, through a Dask LocalCluster's scheduler (`--executor dask --scheduler`), and
as N concurrent `--shard i/N` builds joined by `mapdb merge`; tiles/s, wall time, peak RSS of the
client and of the workers (psutil samples of each process tree every 0.2 s), content checked
with `mapdb verify` and row by row against the inline build. Writes JSON and a Markdown table.

    python tools/bench_distributed.py mosaic -o out/dist/big.tif --km 10 --gsd 2
    python tools/bench_distributed.py run out/dist/big.tif --workdir out/dist --workers 2 \\
        --json out/dist/bench.json --md out/dist/bench.md
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


# -- the mosaic ----------------------------------------------------------------------------------
def make_mosaic(out: Path, km: float, gsd: float, seed: int = 0) -> Path:
    """A km x km RGB GeoTIFF (UTM 33N) at gsd m/px of fields, blobs and roads, written by
    1024-px blocks (memory stays ~50 MB)."""
    import cv2
    import rasterio
    from rasterio.transform import from_origin
    from rasterio.windows import Window

    side = int(round(km * 1000 / gsd))
    rng = np.random.default_rng(seed)
    block = 1024
    profile = dict(driver="GTiff", height=side, width=side, count=3, dtype="uint8",
                   crs="EPSG:32633", transform=from_origin(500000.0, 5000000.0, gsd, gsd),
                   tiled=True, blockxsize=256, blockysize=256, compress="deflate")
    # fields: a coarse random colour grid upsampled, plus noise and straight roads
    coarse = rng.uniform(40, 220, (side // 64 + 2, side // 64 + 2, 3)).astype(np.float32)
    roads = [(rng.uniform(0, np.pi), rng.uniform(-0.5, 0.5) * side) for _ in range(40)]
    with rasterio.open(out, "w", **profile) as dst:
        for r0 in range(0, side, block):
            for c0 in range(0, side, block):
                h, w = min(block, side - r0), min(block, side - c0)
                sub = coarse[r0 // 64:(r0 + h) // 64 + 2, c0 // 64:(c0 + w) // 64 + 2]
                big = cv2.resize(sub, (sub.shape[1] * 64, sub.shape[0] * 64),
                                 interpolation=cv2.INTER_CUBIC)[:h, :w]
                img = big + rng.normal(0, 12, (h, w, 3)).astype(np.float32)
                img = cv2.GaussianBlur(img, (0, 0), 1.2)
                yy, xx = np.mgrid[r0:r0 + h, c0:c0 + w].astype(np.float32)
                for a, c in roads:
                    d = np.abs(np.cos(a) * (xx - side / 2) + np.sin(a) * (yy - side / 2) - c)
                    img[d < 3] = (200, 200, 195)
                arr = np.clip(img, 0, 255).astype(np.uint8).transpose(2, 0, 1)
                dst.write(arr, window=Window(c0, r0, w, h))
    return out


# -- running and sampling ------------------------------------------------------------------------
class Sampler:
    """Peak RSS of a root process and, separately, of the largest other process in its tree
    (plus `extra` pids' trees: the workers of a cluster started elsewhere)."""

    def __init__(self, root: int, extra: tuple = ()):
        import psutil

        self.psutil = psutil
        self.root, self.extra = root, extra
        self.client = self.worker = self.total = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _tree(self, pid):
        try:
            p = self.psutil.Process(pid)
            return [p] + p.children(recursive=True)
        except self.psutil.Error:
            return []

    def _run(self):
        while not self._stop.is_set():
            procs = self._tree(self.root) + [q for e in self.extra for q in self._tree(e)[1:]]
            rss = {}
            for q in procs:
                try:
                    rss[q.pid] = q.memory_info().rss
                except self.psutil.Error:
                    pass
            if rss:
                self.client = max(self.client, rss.get(self.root, 0))
                others = [v for k, v in rss.items() if k != self.root]
                self.worker = max([self.worker] + others)
                self.total = max(self.total, sum(rss.values()))
            time.sleep(0.2)

    def stop(self) -> dict:
        self._stop.set()
        self._t.join()
        return {"client_peak_mb": round(self.client / 1e6), "worker_peak_mb":
                round(self.worker / 1e6) if self.worker else None,
                "total_peak_mb": round(self.total / 1e6)}


def mapdb(*args, extra_pids: tuple = (), env=None) -> dict:
    cmd = [sys.executable, "-m", "mapdb", "-q", *map(str, args)]
    t = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    s = Sampler(p.pid, extra_pids)
    out, err = p.communicate()
    wall = time.perf_counter() - t
    mem = s.stop()
    if p.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}): {err.strip()[-2000:]}")
    return {"cmd": " ".join(["mapdb", *map(str, args)]), "wall_s": round(wall, 1), **mem}


def tiles(pack: Path) -> int:
    from mapdb.pack import Pack

    with Pack(pack) as p:
        return p.n


def compare(a: Path, b: Path) -> dict:
    """Row-by-row: every dataset equal, features within float16 rounding (max |diff|)."""
    import h5py

    out = {"equal_datasets": 0, "feature_max_abs_diff": 0.0, "differs": []}
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        names = []
        fa.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
        for n in names:
            if n not in fb or fa[n].shape != fb[n].shape:
                out["differs"].append(n)
                continue
            if n.startswith("features/"):
                step = 256
                d = 0.0
                for i in range(0, fa[n].shape[0], step):
                    d = max(d, float(np.abs(fa[n][i:i + step].astype(np.float32)
                                            - fb[n][i:i + step].astype(np.float32)).max()))
                out["feature_max_abs_diff"] = max(out["feature_max_abs_diff"], d)
                if d > 2e-3:
                    out["differs"].append(n)
            elif n == "index/faiss":
                continue  # rebuilt from the features: equal when they are
            elif np.array_equal(fa[n][()], fb[n][()]):
                out["equal_datasets"] += 1
            else:
                out["differs"].append(n)
    return out


def verify(pack: Path) -> str:
    r = subprocess.run([sys.executable, "-m", "mapdb", "verify", str(pack)], capture_output=True,
                       text=True)
    return "OK" if r.returncode == 0 else r.stderr.strip().splitlines()[-1]


def run(mosaic: Path, workdir: Path, workers: int, args: list[str]) -> dict:
    import logging

    from dask.distributed import Client, LocalCluster

    workdir.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    runs = {}
    inline = workdir / "inline.h5"
    runs["inline"] = mapdb("build", mosaic, "-o", inline, "--overwrite", *args, env=env)
    local = workdir / "local.h5"
    runs["local"] = mapdb("build", mosaic, "-o", local, "--overwrite", "--executor", "local",
                          "--workers", workers, *args, env=env)
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                           dashboard_address=":0", silence_logs=logging.WARNING)
    try:
        client = Client(cluster)
        client.run(lambda: __import__("mapdb.extract"))  # workers up and importing before timing
        viasched = workdir / "scheduler.h5"
        runs["scheduler"] = mapdb("build", mosaic, "-o", viasched, "--overwrite", "--executor",
                                  "dask", "--scheduler", cluster.scheduler_address, *args,
                                  extra_pids=(os.getpid(),), env=env)
        runs["scheduler"]["note"] = ("workers started before the run (their start-up is not in "
                                     "the wall time); worker peak is the cluster's")
        client.close()
    finally:
        cluster.close()
    # N shard builds at once, each inline, then one merge
    shards = [workdir / f"shard{i}.h5" for i in range(workers)]
    t = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, "-m", "mapdb", "-q", "build", str(mosaic), "-o",
                               str(s), "--overwrite", "--shard", f"{i}/{workers}", *args],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for i, s in enumerate(shards)]
    samplers = [Sampler(p.pid) for p in procs]
    for p in procs:
        _, err = p.communicate()
        if p.returncode:
            raise SystemExit(f"shard build failed: {err[-2000:]}")
    mems = [s.stop() for s in samplers]
    runs["shards"] = {"cmd": f"{workers} x mapdb build --shard i/{workers} (concurrent)",
                      "wall_s": round(time.perf_counter() - t, 1),
                      "client_peak_mb": max(m["client_peak_mb"] for m in mems),
                      "worker_peak_mb": None,
                      "total_peak_mb": sum(m["total_peak_mb"] for m in mems)}
    merged = workdir / "merged.h5"
    runs["merge"] = mapdb("merge", *shards, "-o", merged, "--overwrite", env=env)
    packs = {"inline": inline, "local": local, "scheduler": viasched, "merge": merged}
    n = tiles(inline)
    size = inline.stat().st_size
    for k, r in runs.items():
        r["tiles"] = n
        r["tiles_per_s"] = round(n / r["wall_s"], 2)
        if k in packs:
            r["verify"] = verify(packs[k])
            if k != "inline":
                r["vs_inline"] = compare(inline, packs[k])
    runs["merge"]["MB_per_s"] = round(size / 1e6 / runs["merge"]["wall_s"], 1)
    from mapdb.pack import info

    i = info(inline)
    return {"mosaic": str(mosaic), "area_km2": round(i["area_km2"], 1), "tiles": n,
            "candidates": i["counts"]["candidates"], "pack_mb": round(size / 1e6, 1),
            "workers": workers, "args": args, "cores": os.cpu_count(),
            "machine": platform.processor() or platform.machine(),
            "load_at_end": os.getloadavg(), "runs": runs,
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def table(res: dict) -> str:
    lines = [f"Mosaic {res['mosaic']}: {res['area_km2']} km², {res['candidates']} candidates, "
             f"{res['tiles']} tiles, pack {res['pack_mb']} MB; {res['workers']} workers; "
             f"{res['cores']} cores; build args {' '.join(res['args'])}", "",
             "| run | wall s | tiles/s | client peak MB | worker peak MB | all processes peak MB "
             "| verify | vs inline |", "|---|---|---|---|---|---|---|---|"]
    for k, r in res["runs"].items():
        vs = r.get("vs_inline")
        vs_text = ("-" if vs is None else
                   f"{vs['equal_datasets']} datasets equal, features max diff "
                   f"{vs['feature_max_abs_diff']:.1e}" + (f", DIFFER {vs['differs']}"
                                                         if vs["differs"] else ""))
        lines.append(f"| {k} | {r['wall_s']} | {r['tiles_per_s']} | {r['client_peak_mb']} | "
                     f"{r.get('worker_peak_mb') or '-'} | {r['total_peak_mb']} | "
                     f"{r.get('verify', '-')} | {vs_text} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("mosaic")
    m.add_argument("-o", "--output", type=Path, required=True)
    m.add_argument("--km", type=float, default=10.0)
    m.add_argument("--gsd", type=float, default=2.0)
    r = sub.add_parser("run")
    r.add_argument("mosaic", type=Path)
    r.add_argument("--workdir", type=Path, required=True)
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--threads", type=int, default=1, help="--threads of every build")
    r.add_argument("--json", type=Path)
    r.add_argument("--md", type=Path)
    a = ap.parse_args()
    if a.cmd == "mosaic":
        t = time.perf_counter()
        make_mosaic(a.output, a.km, a.gsd)
        print(f"wrote {a.output} in {time.perf_counter() - t:.0f} s")
        return
    res = run(a.mosaic, a.workdir, a.workers, ["--threads", str(a.threads)])
    text = table(res)
    print(text)
    if a.json:
        a.json.write_text(json.dumps(res, indent=2))
    if a.md:
        a.md.write_text(text + "\n")


if __name__ == "__main__":
    main()
