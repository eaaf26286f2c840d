"""Benchmark retrieval and pack opening at scale.

    python tools/bench_index.py descriptors --real A.h5 B.h5 ... --pair A.h5 B.h5 [--n 1000000]
    python tools/bench_index.py packs SMALL.h5 BIG.h5 FLIGHT [--rounds 2]

`descriptors`: ms per query and recall@10 against exact search of every `mapdb.index` kind over N
synthetic descriptors of the real dimension, each kind built by `mapdb.index.build_index` and
searched through `mapdb.index.search` one query at a time (as `mapdb query` does), sweeping its
search setting (the default marked). The descriptors are drawn from a Gaussian mixture fitted to
the real global descriptors of the `--real` packs, the queries are database rows plus cross-date
noise, i.e. the per-tile difference between two packs of the same tile grid at two dates
(`--pair`), so that a query is as far from its place as a later-date frame is. Uniform random unit
vectors are a poor proxy: real descriptors are concentrated (pairwise cosine 0.98-0.996) and of
low effective dimension, which is what makes their neighbours hard to tell apart. The tool prints
the statistics of both sets to show how close the synthetic set is.

`packs`: each pack served by its own fresh process (its file pages dropped from the page cache
first): open time, index load, resident memory after opening and at the end, and per-frame wall
and CPU time of `mapdb.query.Localizer` over FLIGHT (the first frame reported apart, as
tools/bench_query.py), `--rounds` times over. The two processes localize the same frame one after
the other, in alternating order, so that load from other processes falls on both alike.

Markdown tables go to stdout, everything to `--json`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

K = 10  # recall@K
K_QUERY = 64  # what mapdb query asks for: 2 x rerank_m (32) per pack level
MIXTURE = 32  # Gaussian components fitted to the real descriptors
SHRINK = 128  # pseudo-count pulling each component's covariance towards the pooled one
SWEEP = {  # kind -> (setting, values); the build default is added when missing
    "ivfflat": ("nprobe", (16, 32, 64, 256)),
    "ivfpq": ("nprobe", ()),
    "ivfpq-rerank": ("k_factor", (16, 64, 256)),
    "hnsw": ("efSearch", (64, 128, 512)),
}


# ------------------------------------------------------------------------------ descriptors
def read_real(paths: list[Path]) -> np.ndarray:
    from mapdb.pack import Pack

    out = []
    for p in paths:
        with Pack(p) as pk:
            out.append(np.asarray(pk.global_desc(), np.float32))
    return np.concatenate(out)


def read_differences(pairs: list[tuple[Path, Path]]) -> np.ndarray:
    """Per-tile descriptor differences between two dates (packs of one tile grid)."""
    from mapdb.pack import Pack

    out = []
    for a, b in pairs:
        with Pack(a) as pa, Pack(b) as pb:
            ca, cb = pa.candidates(), pb.candidates()
            common, ia, ib = np.intersect1d(ca, cb, return_indices=True)
            if not len(common):
                raise SystemExit(f"{a} and {b} share no tile: not the same grid")
            out.append(pb.global_desc()[ib] - pa.global_desc()[ia])
    return np.concatenate(out).astype(np.float64)


def fit_mixture(real: np.ndarray, k: int, shrink: float, seed: int = 0) -> list:
    """(weight, mean, covariance) per component: spherical k-means, then each cluster's scatter
    shrunk towards the pooled within-cluster covariance (clusters are small in 128-d)."""
    import faiss

    km = faiss.Kmeans(real.shape[1], k, niter=25, seed=seed, spherical=True, verbose=False)
    km.train(real)
    _, lab = km.index.search(real, 1)
    lab = lab[:, 0]
    groups = [real[lab == c].astype(np.float64) for c in range(k) if (lab == c).sum() >= 2]
    pooled = np.cov(np.concatenate([g - g.mean(0) for g in groups]).T)
    return [(len(g) / len(real), g.mean(0), (len(g) * np.cov(g.T) + shrink * pooled)
             / (len(g) + shrink)) for g in groups]


def sample_mixture(mix: list, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    w = np.array([m[0] for m in mix])
    comp = rng.choice(len(mix), n, p=w / w.sum())
    d = len(mix[0][1])
    x = np.empty((n, d), np.float32)
    for c, (_, mu, cov) in enumerate(mix):
        rows = np.flatnonzero(comp == c)
        chol = np.linalg.cholesky(cov + 1e-10 * np.eye(d))
        x[rows] = mu + rng.standard_normal((len(rows), d)) @ chol.T
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def noisy_queries(db: np.ndarray, diffs: np.ndarray, q: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    src = rng.choice(len(db), q, replace=False)
    chol = np.linalg.cholesky(np.cov(diffs.T) + 1e-12 * np.eye(db.shape[1]))
    x = db[src] + (rng.standard_normal((q, db.shape[1])) @ chol.T).astype(np.float32)
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def set_stats(x: np.ndarray, n_nn: int, seed: int = 0) -> dict:
    """Pairwise cosine percentiles, |mean|, participation ratio of the covariance spectrum (an
    effective dimension), median nearest-neighbour cosine within the first `n_nn` rows."""
    rng = np.random.default_rng(seed)
    i, j = rng.integers(0, len(x), (2, 20000))
    c = np.einsum("ij,ij->i", x[i], x[j])[i != j]
    ev = np.linalg.eigvalsh(np.cov(x[:50000].T.astype(np.float64)))
    s = x[:n_nn] @ x[:n_nn].T
    np.fill_diagonal(s, -2)
    return {"pair_cos_p5_p50_p95": [round(float(v), 4) for v in np.percentile(c, [5, 50, 95])],
            "mean_norm": round(float(np.linalg.norm(x.mean(0))), 4),
            "participation_ratio": round(float(ev.sum() ** 2 / (ev ** 2).sum()), 1),
            "nn_cos_median": round(float(np.median(s.max(1))), 5)}


def time_queries(index, queries: np.ndarray, k: int, passes: int, raw: bool = False) -> tuple:
    """(best-of-passes mean ms per query, ids of the last pass), one query per search call:
    through `mapdb.index.search` (as `mapdb query`), or `raw` faiss on its default threads."""
    from mapdb import index as fi

    best, ids = float("inf"), None
    for _ in range(passes):
        out = []
        t = time.perf_counter()
        for row in queries:
            out.append((index.search(row[None], k) if raw else fi.search(index, row[None], k))
                       [1][0])
        best = min(best, 1000 * (time.perf_counter() - t) / len(queries))
        ids = np.array(out)
    return best, ids


def recall(ids: np.ndarray, truth: np.ndarray) -> float:
    return float(np.mean([len(set(a[:K]) & set(b[:K])) / K for a, b in zip(ids, truth)]))


def _settable(index, kind: str):
    """The faiss object that holds `kind`'s search setting (build_index returns the concrete
    class: nprobe on the IVF index, k_factor on the refine index, efSearch on its HNSW graph)."""
    return index.hnsw if kind == "hnsw" else None if kind == "flat" else index


def bench_kind(kind: str, db: np.ndarray, queries: np.ndarray, truth: np.ndarray,
               passes: int, log) -> list[dict]:
    """Build `kind` over `db`, then one row per search setting (default first)."""
    from mapdb import index as fi

    t = time.perf_counter()
    index = fi.build_index(db, kind)
    build_s = time.perf_counter() - t
    size_mb = fi.serialize(index).nbytes / 1e6
    name, values = SWEEP.get(kind, (None, ()))
    holder = _settable(index, kind)
    default = getattr(holder, name) if name else None
    rows = []
    for value in [default] + sorted(v for v in values if v != default):
        if name:
            setattr(holder, name, value)
        q = queries if kind != "flat" or len(db) <= 100_000 else queries[:50]
        ms, ids = time_queries(index, q, K, passes)
        ms_raw, _ = time_queries(index, q, K, passes, raw=True)
        ms_query, _ = time_queries(index, q, K_QUERY, passes)
        rows.append({"kind": kind, "n": len(db), "setting": f"{name}={value:g}" if name else "exact",
                     "default": value == default, "build_s": round(build_s, 1),
                     "index_mb": round(size_mb, 1), "ms": round(ms, 3),
                     "ms_raw_faiss": round(ms_raw, 3),
                     f"ms_k{K_QUERY}": round(ms_query, 3), f"recall@{K}": round(recall(ids, truth), 3),
                     "queries": len(q)})
        log(json.dumps(rows[-1]))
    if name:
        setattr(holder, name, default)
    return rows


def descriptors(args) -> dict:
    import faiss

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    real = read_real(args.real)
    diffs = read_differences(args.pair)
    t = time.perf_counter()
    db = sample_mixture(fit_mixture(real, MIXTURE, SHRINK, args.seed), args.n, args.seed + 1)
    queries = noisy_queries(db, diffs, args.queries, args.seed + 2)
    log(f"{args.n} descriptors and {args.queries} queries drawn in {time.perf_counter() - t:.0f} s")
    exact = faiss.IndexFlatIP(db.shape[1])
    exact.add(db)
    truth_s, truth = exact.search(queries, K)
    del exact
    stats = {"real": {"n": len(real), **set_stats(real, len(real))},
             "synthetic": {"n": len(db), **set_stats(db, len(real))},
             "cross_date_cos_median": round(float(np.median(1 - 0.5 * (diffs ** 2).sum(1))), 4),
             "query_to_top1_cos_median": round(float(np.median(truth_s[:, 0])), 5),
             "top1_minus_top10_cos_median": round(float(np.median(truth_s[:, 0] - truth_s[:, -1])),
                                                  5)}
    log(json.dumps(stats))
    rows = []
    for n in sorted({min(args.n, v) for v in (100_000, args.n)}):
        sub_truth = truth if n == args.n else faiss_truth(db[:n], queries)
        for kind in args.kinds if n == args.n else ["flat", "ivfflat"]:
            rows += bench_kind(kind, db[:n], queries, sub_truth, args.passes, log)
    return {"stats": stats, "rows": rows}


def faiss_truth(db: np.ndarray, queries: np.ndarray) -> np.ndarray:
    import faiss

    exact = faiss.IndexFlatIP(db.shape[1])
    exact.add(db)
    return exact.search(queries, K)[1]


def descriptor_table(res: dict) -> str:
    import faiss

    lines = [f"| N | kind | search setting | build s | index MB | ms/query | ms/query, raw faiss "
             f"({faiss.omp_get_max_threads()} threads) | ms/query, k={K_QUERY} | recall@{K} |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        mark = " (default)" if r["default"] and r["setting"] != "exact" else ""
        lines.append(f"| {r['n']:,} | {r['kind']} | {r['setting']}{mark} | {r['build_s']} | "
                     f"{r['index_mb']} | {r['ms']} | {r['ms_raw_faiss']} | {r[f'ms_k{K_QUERY}']} | "
                     f"{r[f'recall@{K}']:.3f} |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------ packs
def _rss_mb(field: str = "VmRSS") -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _drop_cache(path: Path) -> None:
    """Evict the file's pages from the page cache: the next reads come from the disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def _open_times(pack: Path) -> tuple[int, float, float]:
    """Tiles, ms to open the pack, ms to load its index (all freed on return)."""
    from mapdb.pack import Pack

    t = time.perf_counter()
    with Pack(pack) as p:
        open_ms = 1000 * (time.perf_counter() - t)
        t = time.perf_counter()
        p.index()
        return p.n, open_ms, 1000 * (time.perf_counter() - t)


def pack_child(pack: Path, flight: Path, threads: int) -> None:
    """A fresh process serving one pack: opens it, prints a JSON line (open / index / init times,
    RSS), then per stdin line `i` localizes frame i and prints its wall and CPU ms; `new` starts
    the flight over, `end` prints the final and peak RSS and exits."""
    from mapdb import extract, flightlog
    from mapdb.query import Localizer

    extract.set_threads(threads)
    frames = flightlog.read_flight(flight)
    rss0 = _rss_mb()
    n, open_ms, index_ms = _open_times(pack)
    _drop_cache(pack)
    t = time.perf_counter()
    loc = Localizer(pack, conf={})
    init_s = time.perf_counter() - t
    _reply({"pack": str(pack), "tiles": n, "open_ms": round(open_ms, 1),
            "index_load_ms": round(index_ms, 1), "localizer_init_s": round(init_s, 2),
            "rss_before_mb": round(rss0), "rss_after_init_mb": round(_rss_mb())})
    for line in sys.stdin:
        cmd = line.strip()
        if cmd == "end":
            break
        if cmd == "new":
            loc.new_flight()
            _reply({})
            continue
        c = time.process_time()
        fix = loc.localize(frames[int(cmd)])
        _reply({"ms": fix.ms_total, "cpu_ms": round(1000 * (time.process_time() - c), 1),
                "stage_ms": fix.ms, "fix": [fix.status, fix.tile, fix.x, fix.y]})
    _reply({"rss_end_mb": round(_rss_mb()), "rss_peak_mb": round(_rss_mb("VmHWM"))})


def _reply(obj: dict) -> None:
    print(json.dumps(obj), flush=True)


class _Server:
    def __init__(self, pack: Path, flight: Path, threads: int):
        _drop_cache(pack)
        self.p = subprocess.Popen([sys.executable, __file__, "_child", str(pack), str(flight),
                                   "--threads", str(threads)], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True)
        self.info = self._read()

    def _read(self) -> dict:
        line = self.p.stdout.readline()
        if not line:
            raise SystemExit(f"pack child exited with {self.p.wait()}")
        return json.loads(line)

    def ask(self, cmd: str) -> dict:
        self.p.stdin.write(cmd + "\n")
        self.p.stdin.flush()
        return self._read()

    def close(self) -> dict:
        out = self.ask("end")
        self.p.wait()
        return out


def distractor_probe(pack: Path, probe: Path, k: int = K_QUERY) -> dict:
    """How hard `pack`'s distractors compete: `probe` holds the same tiles as the pack's source on
    another date (the same grid, so the same candidate ordinals); its descriptors search the pack's
    index. Distractors are the rows past the source's candidates (tools/make_big_pack.py)."""
    from mapdb import index as fi
    from mapdb.pack import Pack

    with Pack(probe) as pr, Pack(pack) as pk:
        q, qc = pr.global_desc(), pr.candidates()
        cand = pk.candidates()
        _, ids = fi.search(pk.index(), q, k)
    row_of = {int(c): i for i, c in enumerate(cand)}
    true = np.array([row_of.get(int(c), -1) for c in qc])
    found = ids == true[:, None]
    distractor = cand[np.maximum(ids, 0)] > qc.max()
    return {"pack": str(pack), f"distractor_share_top{k}": round(float(distractor.mean()), 3),
            "distractor_share_top5": round(float(distractor[:, :5].mean()), 3),
            "same_tile_rank_median": float(np.median(np.where(found.any(1), found.argmax(1), k))),
            f"same_tile_missing_from_top{k}": int((~found.any(1)).sum()), "queries": len(q)}


def packs(args) -> dict:
    """Both packs served at once, frames interleaved (the order alternating), so that load from
    other processes on a shared machine falls on both alike."""
    from mapdb import flightlog

    n_frames = len(flightlog.read_flight(args.flight))
    servers = [_Server(p, args.flight, args.threads) for p in (args.small, args.big)]
    frames = [[] for _ in servers]
    # warm-up: lazy model state, first tiles (kept out of the means, as tools/bench_query.py)
    first = [s.ask("0")["ms"] for s in servers]
    for r in range(args.rounds):
        for i in range(1, n_frames):
            order = (0, 1) if (i + r) % 2 == 0 else (1, 0)
            for j in order:
                frames[j].append({"round": r, "frame": i, **servers[j].ask(str(i))})
        for s in servers:
            s.ask("new")
    runs = [{**s.info, **s.close(), "first_frame_ms": ms, "frames": f}
            for s, ms, f in zip(servers, first, frames)]
    for run in runs:
        print(json.dumps({k: v for k, v in run.items() if k != "frames"}), file=sys.stderr)
    probes = [distractor_probe(p, args.probe) for p in (args.small, args.big)] if args.probe \
        else []
    return {"runs": runs, "probes": probes}


def pack_table(res: dict) -> str:
    lines = ["| pack | tiles | open ms | index load ms | Localizer init s | RSS after init MB | "
             "RSS end MB | RSS peak MB | first frame ms | frame ms wall (median / mean) | "
             "frame CPU ms (median / mean) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for run in res["runs"]:
        ms = np.array([f["ms"] for f in run["frames"]])
        cpu = np.array([f["cpu_ms"] for f in run["frames"]])
        lines.append(f"| {Path(run['pack']).name} | {run['tiles']:,} | {run['open_ms']} | "
                     f"{run['index_load_ms']} | {run['localizer_init_s']} | "
                     f"{run['rss_after_init_mb']} | {run['rss_end_mb']} | {run['rss_peak_mb']} | "
                     f"{run['first_frame_ms']:.0f} | "
                     f"{np.median(ms):.0f} / {ms.mean():.0f} | "
                     f"{np.median(cpu):.0f} / {cpu.mean():.0f} |")
    a, b = res["runs"]
    same = sum(x["fix"][:2] == y["fix"][:2] for x, y in zip(a["frames"], b["frames"]))
    ratio = {k: float(np.mean([y[k] for y in b["frames"]]) / np.mean([x[k] for x in a["frames"]]))
             for k in ("ms", "cpu_ms")}
    lines.append(f"\nbig / small, mean per frame: wall {ratio['ms']:.2f}, CPU {ratio['cpu_ms']:.2f};"
                 f" same status and tile on {same} of {len(a['frames'])} frames")
    stages = sorted({s for run in res["runs"] for f in run["frames"] for s in f["stage_ms"]})
    lines += ["", "| pack | " + " | ".join(f"{s} ms" for s in stages) + " |",
              "|---|" + "---|" * len(stages)]
    for run in res["runs"]:
        mean = [np.mean([f["stage_ms"].get(s, 0.0) for f in run["frames"]]) for s in stages]
        lines.append(f"| {Path(run['pack']).name} | " + " | ".join(f"{v:.1f}" for v in mean) + " |")
    for pr in res.get("probes", []):
        lines.append(f"\n{Path(pr['pack']).name}: " + ", ".join(f"{k} {v}" for k, v in pr.items()
                                                               if k != "pack"))
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("descriptors", help="the index table")
    d.add_argument("--real", type=Path, nargs="+", required=True, help="packs of real descriptors")
    d.add_argument("--pair", type=Path, nargs=2, action="append", required=True,
                   metavar=("EARLY", "LATE"), help="two dates of one tile grid (repeatable)")
    d.add_argument("--n", type=int, default=1_000_000)
    d.add_argument("--queries", type=int, default=300)
    d.add_argument("--passes", type=int, default=3, help="timing passes (the best counts)")
    d.add_argument("--kinds", default="flat,ivfflat,ivfpq,ivfpq-rerank,hnsw")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--json", type=Path, default=None)
    p = sub.add_parser("packs", help="open / memory / per-frame time of two packs")
    p.add_argument("small", type=Path)
    p.add_argument("big", type=Path)
    p.add_argument("flight", type=Path)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--probe", type=Path, default=None,
                   help="pack of SMALL's source tiles on another date: how hard distractors compete")
    p.add_argument("--json", type=Path, default=None)
    c = sub.add_parser("_child")
    c.add_argument("pack", type=Path)
    c.add_argument("flight", type=Path)
    c.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if args.cmd == "_child":
        pack_child(args.pack, args.flight, args.threads)
        return
    if args.cmd == "descriptors":
        args.kinds = args.kinds.split(",")
        res, table = descriptors(args), descriptor_table
    else:
        res, table = packs(args), pack_table
    res["command"] = " ".join([Path(sys.argv[0]).as_posix()] + sys.argv[1:])
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    print(table(res))


if __name__ == "__main__":
    main()
