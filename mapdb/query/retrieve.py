"""Retrieval: the tiles most likely to show a prepared frame.

The frame's central crop (the size of a tile at most) goes through the pack's backbone; its
global descriptor searches the FAISS index, and the best `rerank_m` tiles of the frame's level are
re-ranked by region-level dense similarity (each frame cell's best match among the tile's cached
dense cells, `coarse.chamfer_similarity`): a 512 px tile's global descriptor describes ~4x the
frame's footprint, and on LEVIR cross-date flights the true tile ranked 14-16 of 20 by the global
descriptor alone and 0-2 after re-ranking.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from mapdb import fine, prepare
from mapdb.query.cache import TileCache
from mapdb.query.conf import QueryConf
from mapdb.query.verify import Candidate


@dataclass(frozen=True)
class FrameQuery:
    """A prepared frame as retrieval and coarse matching see it."""

    box: tuple[int, int, int]  # (x0, y0, side): the square crop of the prepared image
    gdesc: np.ndarray  # (D,) float32 global descriptor
    dense: np.ndarray  # (h, w, C) float32 dense features, zero outside the frame
    cell_valid: np.ndarray  # (h, w) bool: cells inside the frame


class Retriever:
    def __init__(self, pack, backbone, tiles: TileCache, conf: QueryConf,
                 device: str = "cpu") -> None:
        self.pack = pack
        # the query's own copy, for inference only: folded BatchNorm, channels-last weights
        self.backbone = fine.for_cpu_inference(backbone) if str(device) == "cpu" else backbone
        self.tiles = tiles
        self.conf = conf
        self.device = device
        self.index = pack.index()
        self.tile_levels = pack.levels_col()
        self.tile_px = int(pack.manifest["tile_px"])
        self.stride = int(pack.manifest["models"]["backbone"]["dense_stride"])
        b = pack.bounds()
        self.centres = np.column_stack([(b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2])
        self.half_diag = self.tile_px * pack.gsd_col() / np.sqrt(2)

    def near(self, xy, radius: float, alt_m: Optional[float] = None) -> np.ndarray:
        """Tiles whose centre lies within `radius` of `xy` (a prediction of the camera's
        position) plus what separates the camera from the frame centre (height x
        tan(search_tilt_deg)) and a tile's half diagonal."""
        reach = (radius + (alt_m or 0.0) * np.tan(np.radians(self.conf.search_tilt_deg))
                 + self.half_diag)
        d = np.hypot(self.centres[:, 0] - xy[0], self.centres[:, 1] - xy[1])
        ids = np.flatnonzero(d <= reach)
        return ids[np.argsort(d[ids], kind="stable")]  # nearest first

    def describe(self, prep: prepare.Prepared) -> FrameQuery:
        from mapdb import extract

        side = min(self.tile_px, max(prep.image.shape[:2]))
        side = max(32, int(math.ceil(side / 32) * 32))
        crop, (ox, oy) = prepare.center_crop(prep, side)
        valid = prepare.crop_mask(prep.mask, (ox, oy), side)
        if valid.any():  # the mean colour outside the frame disturbs the features least
            crop[~valid] = crop[valid].mean(0).astype(np.uint8)
        # the global descriptor pools the frame's cells only: a rotated or rectified frame
        # fills half its square crop, and pooling the fill pulls every frame's descriptor
        # towards the same flat patch (the right tile ranked ~20th instead of ~1st)
        feats = extract.extract_batch(self.backbone, crop[None], device=self.device,
                                      masks=valid[None] if valid.any() else None)
        dense = feats["dense"][0].astype(np.float32)  # (h, w, C)
        s = self.stride
        cell_valid = valid[s // 2::s, s // 2::s][:dense.shape[0], :dense.shape[1]]
        dense[~cell_valid] = 0.0
        return FrameQuery((ox, oy, side), feats["global"][0].astype(np.float32), dense, cell_valid)

    def candidates(self, q: FrameQuery, level: int, top_k: int,
                   near: Optional[Sequence[int]] = None) -> list[Candidate]:
        """The top_k tiles of `level` for the frame, best first."""
        return self.rerank(q, self.search(q, level, top_k, near))[:top_k]

    def search(self, q: FrameQuery, level: int, top_k: int,
               near: Optional[Sequence[int]] = None) -> list[Candidate]:
        """Candidates of `level` by global descriptor, as many as re-ranking wants. With `near`
        (tile ids around a predicted position, nearest first) those of the level in that order:
        the tile most centred on the prediction holds the frame best, and consecutive frames
        keep it (its fine features are cached)."""
        c = self.conf
        m = max(top_k, c.rerank_m if c.rerank == "dense" else 0)
        if near is None:
            return self._search(q, level, m)
        ids = np.asarray([t for t in near if self.tile_levels[t] == level], np.int64)
        return [Candidate(int(t), float(s)) for t, s in zip(ids, self.index_similarity(q, ids))]

    def rerank(self, q: FrameQuery, cands: list[Candidate]) -> list[Candidate]:
        """Candidates ordered by region-level dense similarity ('dense'), else as they are."""
        if self.conf.rerank != "dense" or len(cands) < 2:
            return cands
        sim = self.dense_similarity(q, [t.tile for t in cands])
        return [cands[i] for i in np.argsort(-sim, kind="stable")]

    def _search(self, q: FrameQuery, level: int, m: int) -> list[Candidate]:
        from mapdb import index as faiss_index

        # the index holds every level: search deep enough that m of this level come back
        k = min(self.index.ntotal, m * len(self.pack.levels) * 2)
        scores, ids = faiss_index.search(self.index, q.gdesc[None], k)
        return [Candidate(int(i), float(s)) for s, i in zip(scores[0], ids[0])
                if i >= 0 and self.tile_levels[i] == level][:m]

    def index_similarity(self, q: FrameQuery, ids: np.ndarray) -> np.ndarray:
        """Global-descriptor inner products with the given tiles."""
        if len(ids) == 0:
            return np.zeros(0, np.float32)
        return self.pack.global_desc()[ids] @ q.gdesc

    def dense_similarity(self, q: FrameQuery, ids: Sequence[int]) -> np.ndarray:
        import torch

        from mapdb import coarse

        cells = torch.from_numpy(q.dense[q.cell_valid])
        tiles = torch.from_numpy(np.stack([self.tiles.dense(t) for t in ids]))
        return coarse.chamfer_similarity(cells, tiles.flatten(1, 2).float()).numpy()
