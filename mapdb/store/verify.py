"""`mapdb verify`: a finished pack rechecked whole: every dataset's sha256 against the manifest,
the index against the descriptors, every tile against its CRC."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapdb.store.layout import COLUMNS, INDEX, dataset_sha256, walk_datasets
from mapdb.store.reader import Pack

VERIFY_SAMPLE = 256  # descriptors self-queried against the index
IVFPQ_SELF_RECALL = 0.8  # fraction of samples that must find themselves in an approximate top-10


def verify(path: Path) -> list[str]:
    """Recheck a pack: every dataset's sha256 against the manifest, then the index against the
    descriptors. Returns one problem string per failure, each naming the dataset; [] = OK."""
    problems: list[str] = []
    with Pack(path) as p:
        stored = dict(p.manifest.get("checksums") or {})
        present = set(walk_datasets(p._f))
        bad = set()
        for name in sorted(set(stored) | present):
            if name not in present:
                problems.append(f"/{name}: listed in the manifest checksums but missing")
                continue
            if name not in stored:
                problems.append(f"/{name}: not covered by the manifest checksums")
                continue
            try:
                digest = dataset_sha256(p._f[name])
            except (OSError, ValueError) as exc:
                problems.append(f"/{name}: unreadable ({exc})")
                bad.add(name)
                continue
            if digest != stored[name]:
                problems.append(f"/{name}: sha256 mismatch (manifest {stored[name][:12]}..., "
                                f"data {digest[:12]}...)")
                bad.add(name)
        if INDEX not in bad:
            gname = COLUMNS["global"][0]
            problems += _verify_index(p, check_recall=gname not in bad)
        problems += _verify_tiles(p)
    return problems


def _verify_tiles(p: Pack, shown: int = 20) -> list[str]:
    """Every tile through the query's own check (`Pack.tile_damage`): one line naming the
    damaged tiles, as the query would skip them."""
    for i in range(p.n):
        p.tile_damage(i)
    if not p.damaged:
        return []
    ids = sorted(p.damaged)
    listed = ", ".join(f"{i} ({p.damaged[i]})" for i in ids[:shown])
    more = f", and {len(ids) - shown} more" if len(ids) > shown else ""
    return [f"tiles: {len(ids)} damaged, a query skips them: {listed}{more}"]


def _verify_index(p: Pack, check_recall: bool) -> list[str]:
    from mapdb import index as faiss_index

    name = "/" + INDEX
    try:
        idx = p.index(check=False)  # the checksums were compared above
    except Exception as exc:  # faiss raises RuntimeError on a damaged stream
        return [f"{name}: cannot be deserialized ({exc})"]
    kind = faiss_index.index_kind(idx)
    out = []
    if idx.ntotal != p.n:
        out.append(f"{name}: holds {idx.ntotal} vectors but the pack has {p.n} tiles")
    if kind != p.manifest.get("index", {}).get("kind"):
        out.append(f"{name}: is a {kind} index, the manifest says "
                   f"{p.manifest.get('index', {}).get('kind')}")
    if out or not check_recall or p.n == 0:
        return out
    desc = p.global_desc()
    if idx.d != desc.shape[1]:
        return [f"{name}: dimension {idx.d} != descriptor dimension {desc.shape[1]}"]
    rows = np.unique(np.linspace(0, p.n - 1, min(VERIFY_SAMPLE, p.n)).round().astype(np.int64))
    k = min(10, p.n)
    scores, ids = faiss_index.search(idx, desc[rows], k)
    if kind == "flat":
        # Exact search: the row must be first, or tied with the first (duplicate descriptors).
        tied = scores >= scores[:, :1] - 1e-5
        ok = np.array([(ids[j][tied[j]] == r).any() for j, r in enumerate(rows)])
        if not ok.all():
            out.append(f"{name}: {int((~ok).sum())} of {len(rows)} sampled descriptors do not "
                       f"retrieve themselves first")
    else:
        ok = (ids == rows[:, None]).any(axis=1)
        if ok.mean() < IVFPQ_SELF_RECALL:
            out.append(f"{name}: only {ok.mean():.0%} of {len(rows)} sampled descriptors find "
                       f"themselves in their top-{k} (expected >= {IVFPQ_SELF_RECALL:.0%})")
    return out
