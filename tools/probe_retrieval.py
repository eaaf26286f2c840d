"""Retrieval probe: which global descriptor finds the right map tile, across dates and within one.

Data: LEVIR-CD Austin pairs (`levir-austin/test_{i}_{A,B}_EPSG4326.tif`, 1024 x 1024 RGB, A and B
co-registered). Index: 256 px tiles of every A image at half overlap (stride 128). Queries: seeded
random 256 px crops of B (cross-date) and of A (same-date). A query is a hit at k when one of its k
nearest tiles (cosine) comes from the same image pair with its centre within 128 px of the
query's centre. Every candidate descriptor is computed from the same forward passes.

Usage:
    python tools/probe_retrieval.py [--data ../shared/data/levir-austin] [--queries 40] [--seed 0]
                                    [--out benchmarks/retrieval_probe.md]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from mapdb import extract
from mapdb.models import geoembed, xfeat

TILE = 256
STRIDE = 128
HIT_RADIUS = 128.0
DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "levir-austin"

Crop = Tuple[int, int, int]  # (image index, row, col) of the crop's upper-left corner


def read_rgb(path: Path) -> np.ndarray:
    import rasterio

    with rasterio.open(path) as src:
        return np.ascontiguousarray(src.read([1, 2, 3]).transpose(1, 2, 0))


def tile_grid(n_images: int, size: int) -> List[Crop]:
    starts = range(0, size - TILE + 1, STRIDE)
    return [(i, r, c) for i in range(n_images) for r in starts for c in starts]


def random_crops(n_images: int, size: int, per_image: int, rng: np.random.Generator) -> List[Crop]:
    return [(i, int(r), int(c)) for i in range(n_images)
            for r, c in rng.integers(0, size - TILE + 1, (per_image, 2))]


def cut(images: List[np.ndarray], crops: List[Crop]) -> np.ndarray:
    return np.stack([images[i][r:r + TILE, c:c + TILE] for i, r, c in crops])


def signed_gem(x: torch.Tensor, p: float) -> torch.Tensor:
    m = (x.sign() * x.abs().pow(p)).mean(dim=(-2, -1))
    return m.sign() * m.abs().pow(1.0 / p)


def two_sided(x: torch.Tensor, p: float) -> torch.Tensor:
    return torch.cat([xfeat.gem(x, p), xfeat.gem(-x, p)], dim=1)


def xfeat_variants(feats: torch.Tensor) -> Dict[str, torch.Tensor]:
    """Pooling variants over (B, 64, 32, 32) stride-8 XFeat features, each (B, 64) unit vectors."""
    unit = F.normalize(feats, dim=1)
    out = {
        "xfeat GeM p=3 (clamped) raw": xfeat.gem(feats, 3.0),
        "xfeat GeM p=3 (clamped) L2-cells": xfeat.gem(unit, 3.0),
        "xfeat mean raw": feats.mean(dim=(-2, -1)),
        "xfeat mean L2-cells": unit.mean(dim=(-2, -1)),
        "xfeat signed-power GeM p=3 raw": signed_gem(feats, 3.0),
        "xfeat two-sided GeM p=3 raw (128-d)": two_sided(feats, 3.0),
        "xfeat two-sided GeM p=4 L2-cells (128-d)": two_sided(unit, 4.0),
        "xfeat two-sided GeM p=6 raw (128-d)": two_sided(feats, 6.0),
        "xfeat two-sided GeM p=6 L2-cells (128-d)": two_sided(unit, 6.0),
        "xfeat two-sided GeM p=8 L2-cells (128-d)": two_sided(unit, 8.0),
    }
    return {k: F.normalize(v, dim=1) for k, v in out.items()}


def geoembed_variants(enc_out: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    trunk = enc_out["trunk"]
    unit = F.normalize(trunk, dim=1)
    out = {
        "geoembed descriptor (256-d)": enc_out["descriptor"],
        "geoembed trunk GeM p=3": xfeat.gem(trunk, 3.0),
        "geoembed trunk mean": trunk.mean(dim=(-2, -1)),
        "geoembed trunk GeM p=3 L2-cells": xfeat.gem(unit, 3.0),
        "geoembed trunk GeM p=6 L2-cells": xfeat.gem(unit, 6.0),
    }
    return {k: F.normalize(v, dim=1) for k, v in out.items()}


def run_batches(fn: Callable[[torch.Tensor], Dict[str, torch.Tensor]], arr: np.ndarray,
                batch: int = 16) -> Dict[str, np.ndarray]:
    parts: Dict[str, List[np.ndarray]] = {}
    with torch.inference_mode():
        for s in range(0, len(arr), batch):
            for k, v in fn(extract.to_tensor(arr[s:s + batch])).items():
                parts.setdefault(k, []).append(v.float().numpy())
    return {k: np.concatenate(v) for k, v in parts.items()}


def preset_globals(model: torch.nn.Module, arr: np.ndarray, batch: int = 16) -> np.ndarray:
    return np.concatenate([extract.extract_batch(model, arr[s:s + batch])["global"]
                           for s in range(0, len(arr), batch)])


def recall(index: np.ndarray, queries: np.ndarray, tiles: List[Crop], crops: List[Crop],
           ks=(1, 5, 10)) -> Dict[int, float]:
    sims = queries @ index.T
    order = np.argsort(-sims, axis=1)[:, : max(ks)]
    t = np.array([(i, r + TILE / 2, c + TILE / 2) for i, r, c in tiles])
    q = np.array([(i, r + TILE / 2, c + TILE / 2) for i, r, c in crops])
    cand = t[order]  # (Q, K, 3)
    dist = np.hypot(cand[..., 1] - q[:, None, 1], cand[..., 2] - q[:, None, 2])
    hit = (cand[..., 0] == q[:, None, 0]) & (dist <= HIT_RADIUS)
    return {k: float(hit[:, :k].any(axis=1).mean()) for k in ks}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--queries", type=int, default=40, help="queries per image and date")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--skip-geoembed", action="store_true", help="XFeat only (fast)")
    ap.add_argument("--out", type=Path, default=None, help="write the markdown table here")
    args = ap.parse_args(argv)

    a_paths = sorted(args.data.glob("test_*_A_EPSG4326.tif")) if args.data.is_dir() else []
    if not a_paths:
        print(f"skipped: no LEVIR Austin pairs under {args.data}")
        return 0
    extract.set_threads(args.threads)
    a_imgs = [read_rgb(p) for p in a_paths]
    b_imgs = [read_rgb(Path(str(p).replace("_A_", "_B_"))) for p in a_paths]
    size = a_imgs[0].shape[0]
    rng = np.random.default_rng(args.seed)
    tiles = tile_grid(len(a_imgs), size)
    q_cross = random_crops(len(a_imgs), size, args.queries, rng)
    q_same = random_crops(len(a_imgs), size, args.queries, rng)
    sets = {"index": cut(a_imgs, tiles), "cross": cut(b_imgs, q_cross), "same": cut(a_imgs, q_same)}

    t0 = time.time()
    xnet = xfeat.load()
    xb, _ = extract.load_backbone("xfeat")
    descs: Dict[str, Dict[str, np.ndarray]] = {}
    timing: Dict[str, float] = {}
    for name, arr in sets.items():
        t = time.time()
        descs.setdefault(name, {}).update(run_batches(lambda x: xfeat_variants(xnet(x)[0]), arr))
        timing["xfeat"] = timing.get("xfeat", 0) + time.time() - t
        descs[name]["**preset 'xfeat' (default) via extract_batch**"] = preset_globals(xb, arr)
    if not args.skip_geoembed:
        gb, _ = extract.load_backbone("geoembed")
        enc = gb.encoder
        for name, arr in sets.items():
            t = time.time()
            descs[name].update(run_batches(
                lambda x: geoembed_variants(enc(geoembed.to_input(x, (128, 128)))), arr))
            timing["geoembed"] = timing.get("geoembed", 0) + time.time() - t
        # the preset's global is the "trunk GeM p=6 L2-cells" row: check it on one batch, not
        # all of them (a geoembed pass costs ~13 xfeat passes)
        first = preset_globals(gb, sets["index"][:8])
        same_row = descs["index"]["geoembed trunk GeM p=6 L2-cells"][:8]
        if not np.allclose(first, same_row, atol=1e-4):
            raise SystemExit("preset 'geoembed' differs from its probe row; update the probe")
        for name in sets:
            descs[name]["**preset 'geoembed'** (= trunk GeM p=6 L2-cells)"] = \
                descs[name]["geoembed trunk GeM p=6 L2-cells"]

    rows = []
    for cand in descs["index"]:
        rc = recall(descs["index"][cand], descs["cross"][cand], tiles, q_cross)
        rs = recall(descs["index"][cand], descs["same"][cand], tiles, q_same)
        rows.append((cand, rc[1], rc[5], rc[10], rs[1], rs[5], rs[10]))
    n_img = len(sets["index"]) + len(sets["cross"]) + len(sets["same"])
    lines = [
        f"index: {len(tiles)} tiles of {TILE} px (stride {STRIDE}) from {len(a_paths)} A images; "
        f"queries: {len(q_cross)} cross-date (B) + {len(q_same)} same-date (A), seed {args.seed}; "
        f"hit: tile centre within {HIT_RADIUS:.0f} px",
        "",
        "| descriptor | cross R@1 | cross R@5 | cross R@10 | same R@1 | same R@5 | same R@10 |",
        "|---|---|---|---|---|---|---|",
    ] + ["| " + " | ".join([r[0]] + [f"{v:.3f}" for v in r[1:]]) + " |" for r in rows] + [
        "",
        "CPU time per 256 px image, 1 thread: " + ", ".join(
            f"{k} {1000 * v / n_img:.0f} ms" for k, v in timing.items()),
        f"total wall time {time.time() - t0:.0f} s",
    ]
    text = "\n".join(lines)
    print(text)
    if args.out is not None:
        given = argv if argv is not None else sys.argv[1:]
        cmd = "python tools/probe_retrieval.py " + " ".join(given)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(f"# Retrieval probe\n\n{__doc__.split('Usage:')[0].strip()}\n\n"
                            f"Command: `{cmd.strip()}`\n\n{text}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
