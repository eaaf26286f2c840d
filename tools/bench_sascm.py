"""Time the SASCM coarse stage on CPU and compare 4D-convolution implementations.

    python tools/bench_sascm.py                      # grids 16, 24, 32; 1 and 2 threads
    python tools/bench_sascm.py --grids 16 --threads 1 --repeat 5 --impls stacked,conv3d_loop

Per grid (frame and tile maps both g x g cells, C channels) it prints the best-of-N ms of
  corr+softmnn   correlation_4d + soft_mnn (the training-free path up to `assign`)
  assign         softmaxes + mutual hard assignment
  head           symmetric_filter with a random NeighbourhoodConsensus (channels 16,16,1): two
                 passes of three 4D conv layers (what mapdb.coarse.conv4d actually runs)
  coarse_match   the whole training-free coarse_match (incl. center_region)
and, per 4D conv layer shape (1->16, 16->16, 16->1), every implementation below. Every
implementation is first checked against `naive` on a small input.

    python tools/bench_sascm.py --pairs CACHE/pairs-KEY.npz --threads 1

times instead the whole coarse_match with the shipped trained head on the real frame/tile
features of a `mapdb train sascm` pair cache (per pair: median and best, seconds). Random maps
understate the shipped head's speed: on real maps most of its ReLU channels are dead, and conv4d
skips them (benchmarks/training.md).
"""

from __future__ import annotations

import argparse
import time
from typing import Callable, Dict, List

import torch
import torch.nn.functional as F

from mapdb import coarse
from mapdb.models import sascm


def conv4d_conv2d_loop(x, w, b):
    """k*k conv2d calls over (hb, wb), one per (ha, wa) kernel offset, summed."""
    bs, ci, ha, wa, hb, wb = x.shape
    co, k = w.shape[0], w.shape[2]
    p = k // 2
    xp = F.pad(x, (0, 0, 0, 0, p, p, p, p))
    out = None
    for a in range(k):
        for c in range(k):
            sl = xp[:, :, a:a + ha, c:c + wa].permute(0, 2, 3, 1, 4, 5).reshape(-1, ci, hb, wb)
            y = F.conv2d(sl, w[:, :, a, c], b if a == c == 0 else None, padding=p)
            out = y if out is None else out.add_(y)
    return out.view(bs, ha, wa, co, hb, wb).permute(0, 3, 1, 2, 4, 5).contiguous()


def conv4d_unfold_matmul(x, w, b, rows_per_chunk: int = 2):
    """im2col over all four dims (chunked along ha to bound memory) + one matmul per chunk."""
    bs, ci, ha, wa, hb, wb = x.shape
    co, k = w.shape[0], w.shape[2]
    p = k // 2
    xp = F.pad(x, (p,) * 8)
    wm = w.reshape(co, -1)  # (Cout, Cin*k^4), order (ci, a, c, d, e)
    out = torch.empty(bs, co, ha, wa, hb, wb, dtype=x.dtype)
    for r0 in range(0, ha, rows_per_chunk):
        r1 = min(ha, r0 + rows_per_chunk)
        patch = xp[:, :, r0:r1 + 2 * p]
        for dim in (2, 3, 4, 5):
            patch = patch.unfold(dim, k, 1)  # (B, Cin, r, wa, hb, wb, k, k, k, k)
        cols = patch.permute(0, 2, 3, 4, 5, 1, 6, 7, 8, 9).reshape(-1, ci * k ** 4)
        y = (cols @ wm.t()).view(bs, r1 - r0, wa, hb, wb, co).permute(0, 5, 1, 2, 3, 4)
        out[:, :, r0:r1] = y
    return out if b is None else out + b.view(1, -1, 1, 1, 1, 1)


IMPLS: Dict[str, Callable] = {
    "mapdb": coarse.conv4d,  # what the library runs (picks one of the next three per layer)
    "stacked3d": coarse._conv4d_stacked3d,
    "stacked2d": coarse._conv4d_stacked2d,
    "taps2d": coarse._conv4d_taps2d,
    "conv3d_loop": coarse._conv4d_conv3d_loop,
    "conv2d_loop": conv4d_conv2d_loop,
    "unfold_matmul": conv4d_unfold_matmul,
    "naive": coarse.conv4d_reference,
}


def timeit(fn: Callable, repeat: int) -> float:
    fn()  # warm-up (oneDNN primitive creation)
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000 * min(times)  # best of N: the least disturbed by other processes


def check_impls(names: List[str]) -> None:
    g = torch.Generator().manual_seed(0)
    for ci, co in ((1, 4), (3, 16), (4, 1)):
        x = torch.rand(1, ci, 4, 5, 3, 6, generator=g)
        w = torch.randn(co, ci, 3, 3, 3, 3, generator=g) * 0.1
        b = torch.randn(co, generator=g)
        ref = coarse.conv4d_reference(x.double(), w.double(), b.double()).float()
        for n in names:
            err = (IMPLS[n](x, w, b) - ref).abs().max().item()
            if err > 1e-5:
                raise SystemExit(f"{n} differs from the naive 4D conv by {err:.2e}")


def time_pairs(path: str, threads: int, limit: int) -> None:
    import numpy as np

    torch.set_num_threads(threads)
    z = np.load(path)
    head = sascm.load()  # the shipped, sha256-checked head
    times = []
    for p in range(min(limit, len(z["label"]))):
        fa = torch.from_numpy(z["frames"][z["pair_frame"][p]].astype(np.float32)).permute(2, 0, 1)
        fb = torch.from_numpy(z["tiles"][z["pair_tile"][p]].astype(np.float32)).permute(2, 0, 1)
        t = time.perf_counter()
        coarse.coarse_match(fa, fb, head=head)
        times.append(time.perf_counter() - t)
    print(f"torch {torch.__version__}, threads={threads}, {len(times)} pairs of "
          f"{tuple(z['frames'].shape[1:3])} vs {tuple(z['tiles'].shape[1:3])} cells: coarse_match "
          f"with the shipped head median {np.median(times):.3f} s, best {min(times):.3f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--grids", default="16,24,32")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--channels", type=int, default=384, help="feature channels C of the maps")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--impls", default=",".join(IMPLS))
    ap.add_argument("--max-naive-grid", type=int, default=16,
                    help="skip naive and unfold_matmul above this grid (they take minutes)")
    ap.add_argument("--pairs", default=None, help="a `mapdb train sascm` pair cache (.npz): "
                    "time the shipped head on its real features instead")
    ap.add_argument("--limit", type=int, default=48, help="--pairs: at most this many pairs")
    args = ap.parse_args()
    if args.pairs:
        return time_pairs(args.pairs, int(args.threads.split(",")[0]), args.limit)
    names = [n for n in args.impls.split(",") if n]
    unknown = sorted(set(names) - set(IMPLS))
    if unknown:
        raise SystemExit(f"unknown --impls {unknown}; known: {', '.join(IMPLS)}")
    check_impls(names)
    print(f"torch {torch.__version__}, C={args.channels}, best of {args.repeat} (ms)")
    for threads in [int(t) for t in args.threads.split(",")]:
        torch.set_num_threads(threads)
        for grid in [int(g) for g in args.grids.split(",")]:
            gen = torch.Generator().manual_seed(grid)
            fa = torch.randn(1, args.channels, grid, grid, generator=gen)
            fb = torch.randn(1, args.channels, grid, grid, generator=gen)
            torch.manual_seed(0)
            head = sascm.load(pretrained=False)
            with torch.no_grad():
                s = coarse.soft_mnn(coarse.correlation_4d(fa, fb))
                row = {
                    "corr+softmnn": timeit(
                        lambda: coarse.soft_mnn(coarse.correlation_4d(fa, fb)), args.repeat),
                    "assign": timeit(lambda: coarse.assign(s, 0.1), args.repeat),
                    "head": timeit(lambda: coarse.symmetric_filter(head, s), args.repeat),
                    "coarse_match": timeit(lambda: coarse.coarse_match(fa, fb), args.repeat),
                }
                print(f"threads={threads} grid={grid}x{grid}: " +
                      "  ".join(f"{k} {v:.1f}" for k, v in row.items()), flush=True)
                for ci, co in ((1, 16), (16, 16), (16, 1)):
                    x = torch.rand(1, ci, grid, grid, grid, grid, generator=gen)
                    w = torch.randn(co, ci, 3, 3, 3, 3, generator=gen) * 0.1
                    b = torch.randn(co, generator=gen)
                    cells = []
                    for n in names:
                        if n in ("naive", "unfold_matmul") and grid > args.max_naive_grid:
                            continue
                        cells.append(f"{n} {timeit(lambda: IMPLS[n](x, w, b), args.repeat):.1f}")
                    print(f"    conv4d {ci:2d}->{co:2d}: " + "  ".join(cells), flush=True)


if __name__ == "__main__":
    main()
