"""`mapdb query`: localize every frame of a flight against a pack.

Per frame: prepare (scale to the nearest pack level, rotate north-up under a yaw hypothesis),
retrieve the top-k tiles (global descriptor, FAISS), SASCM coarse matching on the dense features
(frame centre region -> tile region), XFeat fine matching inside those regions, USAC/MAGSAC
homography, frame centre -> tile px -> working CRS -> WGS84. Every candidate and hypothesis is
verified and the fix with the most plausible inliers wins. A frame that fails gets a status and
never stops the run.
"""

from __future__ import annotations

import csv
import logging
import math
import time
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from pprint import pformat
from typing import Optional

import numpy as np

from mapdb.errors import InputError, MapdbError, PackError
from mapdb.types import Fix, Frame

logger = logging.getLogger(__name__)

default_conf = {
    "top_k": 5,  # candidates verified per yaw hypothesis (1 = the paper's top-1)
    "rerank": "dense",  # 'dense': re-rank the global top-`rerank_m` by region-level dense
    "rerank_m": 32,  # similarity (coarse.chamfer_similarity); 'none': global descriptor only
    "coarse": "sascm",  # 'sascm' or 'none' (fine matching over the whole retrieved tile)
    "head": None,  # trained SASCM 4D-conv head weights; None = training-free SoftMNN
    "min_inliers": 15,  # inliers for an 'ok' fix
    "distinct_ratio": 0.7,  # ... and no other place may have more than this fraction of its inliers
    "distinct_m": 15.0,  # "other place": a verified position farther than this from the best
    "accept_inliers": 40,  # stop trying yaw hypotheses once a fix is this well verified
    "rotations": 8,  # yaw sweep size (the prior, its opposite, then 360/rotations steps)
    "sweep": "auto",  # with a logged yaw: 'auto' sweeps until a fix verified the log's offset,
    # then tries only the likely hypotheses; 'always'; 'never' (prior and opposite only)
    "yaw_tol_deg": 10.0,  # hypotheses closer than this to an earlier one are not tried again
    "sweep_factor": 2.0,  # with a logged yaw, swept (non-prior) hypotheses need this x min_inliers
    "sweep_top_k": 2,  # ... and verify only this many candidates (long shots: spend less on them)
    "gsd": None,  # frame ground resolution override, m/px
    "region_margin": 1.5,  # region B side = region A side x margin (+ 2 coarse cells)
    "scale_tol": 1.6,  # accepted homography scale range when the frame's gsd is known
    "max_aniso": 2.0,  # accepted homography anisotropy (shear) at the frame centre
    "max_rot_deg": 30.0,  # accepted residual rotation (at least half the sweep step + 7.5)
    "fine": {},  # mapdb.fine conf overrides
    "tile_cache": 64,  # decoded tiles (and their fine features) kept in memory
    "dense_cache": 1024,  # tiles' dense features kept in memory (float16, ~128 KB each)
    "matcher": "xfeat",  # fine matcher: 'xfeat' (mutual NN), 'lighterglue', or 'sift' (baseline)
    "retrieval_only": False,  # ablation: report the retrieved tile's centre, no matching
    "fine_min_px": 320,  # upsample regions A/B until the frame's short side has this many px
    "fine_max_up": 4.0,  # ... by at most this factor
    "fine_tile_max_kp": 8192,  # keypoints of an upsampled tile (top_k x f^2, capped)
    "weights": None,  # backbone weights file for presets the user supplies
    "decode_max_side": None,  # decode photos at most this big (None: what the pack level needs)
}


@dataclass
class Candidate:
    tile: int
    retrieval: float
    inliers: int = 0
    score: float = 0.0
    h: Optional[np.ndarray] = None
    center_px: Optional[tuple[float, float]] = None  # frame centre in tile px
    yaw: Optional[float] = None
    factor: float = 1.0  # its inlier bar is min_inliers x this (a swept yaw: one try among many)

    @property
    def evidence(self) -> float:
        """Inliers in units of its own bar: a fix from a try among many counts for less."""
        return self.inliers / self.factor


@dataclass
class Timer:
    ms: dict = field(default_factory=dict)

    @contextmanager
    def __call__(self, stage: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.ms[stage] = self.ms.get(stage, 0.0) + 1000 * (time.perf_counter() - t0)


class Localizer:
    """Holds the pack, the models and the caches; `localize(frame)` -> Fix. Frames are expected
    in flight order (a verified yaw offset carries to the next frame); call `new_flight()` between
    flights."""

    def __init__(self, pack_path: Path, conf: Optional[dict] = None, device: str = "cpu"):
        from mapdb import extract
        from mapdb.models import load_model
        from mapdb.pack import Pack

        self.conf = {**default_conf, **(conf or {})}
        self.device = device
        self.pack = Pack(Path(pack_path))
        m = self.pack.manifest
        self.levels = list(m["levels"])
        self.tile_px = int(m["tile_px"])
        self.crs = self.pack.crs
        self.crs_name = m.get("crs", "")
        self.backbone, info = extract.load_backbone(m["preset"], self.conf["weights"], device=device)
        self._check_models(info)
        self.fine_model = load_model("xfeat", device=device)
        self.glue = load_model("lighterglue", device=device) if self.conf["matcher"] == "lighterglue" \
            else None
        if self.conf["retrieval_only"]:
            self.conf["min_inliers"] = 0
        self.head = None
        if self.conf["head"] is not None:
            self.head = load_model("sascm", weights=self.conf["head"], device=device)
        self.index = self.pack.index()
        self.tile_levels = self.pack.levels_col()
        self._tiles: OrderedDict = OrderedDict()
        self._fine: OrderedDict = OrderedDict()
        self._dense: OrderedDict = OrderedDict()
        self._yaw_offset: Optional[float] = None  # verified (true - logged) yaw of the last fix
        self._sweep_needed()  # a bad 'sweep' setting fails here, not on every frame
        logger.debug("query conf\n%s", pformat(self.conf))

    def new_flight(self) -> None:
        """Forget what the previous frames taught (the yaw offset): the next frame starts a flight.
        The pack's caches stay."""
        self._yaw_offset = None

    def _check_models(self, info: dict) -> None:
        want = self.pack.manifest["models"]["backbone"]
        for key in ("backbone", "weights_sha256", "global_dim", "dense_dim", "dense_stride"):
            if want.get(key) != info.get(key):
                raise PackError(
                    f"{self.pack.path}: built with {want.get('backbone')} weights "
                    f"{str(want.get('weights_sha256'))[:12]} but this mapdb loads {info.get('backbone')} "
                    f"weights {str(info.get('weights_sha256'))[:12]} ({key} differs); rebuild the pack "
                    f"or supply the weights it was built with")

    def tile_image(self, tile_id: int):
        """Decoded tile imagery, cached (consecutive frames revisit the same tiles)."""
        hit = self._tiles.get(tile_id)
        if hit is not None:
            self._tiles.move_to_end(tile_id)
            return hit
        tile = self.pack.tile(tile_id)
        self._tiles[tile_id] = tile
        if len(self._tiles) > self.conf["tile_cache"]:
            self._tiles.popitem(last=False)
        return tile

    def tile_dense(self, tile_id: int) -> np.ndarray:
        """A tile's dense coarse features (h, w, C) float16, cached."""
        hit = self._dense.get(tile_id)
        if hit is not None:
            self._dense.move_to_end(tile_id)
            return hit
        d = self.pack.dense([tile_id])[0].astype(np.float16)
        self._dense[tile_id] = d
        if len(self._dense) > self.conf["dense_cache"]:
            self._dense.popitem(last=False)
        return d

    def tile_fine(self, tile_id: int, f: float) -> dict:
        """Fine features of a whole tile at scale f (keypoints in tile px x f), cached per
        (tile, f): every yaw hypothesis and the next frames reuse them."""
        import cv2

        key = (tile_id, f)
        hit = self._fine.get(key)
        if hit is not None:
            self._fine.move_to_end(key)
            return hit
        tile = self.tile_image(tile_id)
        img, mask = tile.array, tile.mask
        if f != 1:
            img = cv2.resize(img, None, fx=f, fy=f, interpolation=cv2.INTER_CUBIC)
            mask = cv2.resize(mask.astype(np.uint8), (img.shape[1], img.shape[0]),
                              interpolation=cv2.INTER_NEAREST) > 0
        if self.conf["matcher"] == "sift":
            from mapdb import sift

            feats = sift.detect(img, {"max_keypoints": int(4096 * f * f)})
        else:
            from mapdb import fine

            feats = fine.detect(self.fine_model, img, {**self.conf["fine"], "top_k": self._top_k(f)})
        feats = _keep_inside(feats, mask)
        self._fine[key] = feats
        if len(self._fine) > self.conf["tile_cache"]:
            self._fine.popitem(last=False)
        return feats

    def localize(self, frame: Frame) -> Fix:
        timer = Timer()
        t0 = time.perf_counter()
        try:
            fix = self._localize(frame, timer)
        except MapdbError as exc:
            status, _, msg = str(exc).partition(":")
            fix = Fix(frame.name, status if status in ("unreadable", "no_exif", "missing") else "error",
                      message=str(exc))
        except (KeyboardInterrupt, MemoryError):
            raise
        except Exception as exc:  # one bad frame never stops a flight
            logger.warning("%s: internal error %s: %s", frame.name, type(exc).__name__, exc,
                           exc_info=logger.isEnabledFor(logging.DEBUG))
            fix = Fix(frame.name, "error", message=f"{type(exc).__name__}: {exc}")
        fix.ms = {k: round(v, 1) for k, v in timer.ms.items()}
        fix.ms_total = round(1000 * (time.perf_counter() - t0), 1)
        return fix

    def _localize(self, frame: Frame, timer: Timer) -> Fix:
        from mapdb import flightlog, prepare

        if frame.error:
            status, _, msg = frame.error.partition(":")
            return Fix(frame.name, status.strip() or "error", message=msg.strip())
        c = self.conf
        frame_gsd = c["gsd"] or frame.gsd()
        if frame_gsd is not None:
            level = prepare.nearest_level(frame_gsd, self.levels)
            ratio = frame_gsd / self.levels[level]
            if not 1 / 64 <= ratio <= 64:
                return Fix(frame.name, "no_scale", message=f"frame gsd {frame_gsd:.3f} m/px is far "
                           f"from every pack level {self.levels}")
            plans = [(level, frame_gsd, (1 / c["scale_tol"], c["scale_tol"]))]
        else:
            plans = None  # scale unknown: search over levels below, once the size is known
        with timer("load"):
            max_side = c["decode_max_side"]
            if max_side is None and frame_gsd is not None and frame.width:
                # decode just big enough for the finest fine-matching scale (fine_max_up x the
                # pack level): a 4000 px photo then decodes at a reduced DCT scale, 2-4x faster
                max_side = int(c["fine_max_up"] * max(frame.width, frame.height or 0) * frame_gsd
                               / self.levels[level])
            image = flightlog.load_image(frame, max_side=max_side)
        full_w = frame.width or image.shape[1]
        decoded_scale = image.shape[1] / full_w  # decode may have shrunk the image
        if plans is None:
            # Unknown altitude: assume the frame spans about the tile and try every level.
            plans = []
            for lv, g in enumerate(self.levels):
                plans.append((lv, g * 0.75 * self.tile_px / full_w, (0.33, 3.0)))
        best: Optional[Candidate] = None
        best_level = 0
        verified: list[Candidate] = []
        for level, fgsd, scale_range in plans:
            img_gsd = fgsd / decoded_scale
            first = None
            tol = c["yaw_tol_deg"]
            off = self._yaw_offset
            # a small offset is the noise of the last estimate: the log itself is the better prior
            if frame.yaw_deg is not None and off is not None and min(off, 360.0 - off) > tol:
                first = frame.yaw_deg + off
            n_likely = len(prepare.yaw_hypotheses(frame.yaw_deg, 1, first, tol))
            hyps = prepare.yaw_hypotheses(frame.yaw_deg, c["rotations"], first, tol)
            if frame.yaw_deg is not None and not self._sweep_needed():
                hyps = hyps[:n_likely]
            for k, yaw in enumerate(hyps):
                with timer("prepare"):
                    prep = prepare.prepare(image, img_gsd, level, self.levels[level], yaw)
                # With a logged yaw, the prior (corrected by the flight's verified offset) and its
                # opposite are likely; every further swept hypothesis is another chance for a
                # false match, so it must be better verified.
                sweep = frame.yaw_deg is not None and k >= n_likely
                top_k = min(c["top_k"], c["sweep_top_k"]) if sweep else c["top_k"]
                for cand in self._try(prep, image, img_gsd, timer, scale_range, top_k):
                    cand.factor = c["sweep_factor"] if sweep else 1.0
                    verified.append(cand)
                    if cand.inliers < c["min_inliers"] * cand.factor:
                        continue
                    if best is None or cand.score > best.score:
                        best, best_level = cand, level
                if best is not None and (best.inliers >= c["accept_inliers"] or c["retrieval_only"]):
                    break
            if best is not None and (best.inliers >= c["accept_inliers"] or c["retrieval_only"]):
                break
        if best is None or best.inliers < c["min_inliers"]:
            top = max(verified, key=lambda v: v.inliers, default=None)
            n = 0 if top is None else top.inliers
            return Fix(frame.name, "no_match", inliers=n, tile=-1 if top is None else top.tile,
                       message=f"best candidate has {n} plausible inliers, not enough")
        rival = self._rival(best, verified)
        if rival is not None and rival.evidence > c["distinct_ratio"] * best.evidence:
            # Two places explain the frame about equally well: a guess, not a fix.
            return Fix(frame.name, "ambiguous", inliers=best.inliers, score=best.score, tile=best.tile,
                       message=f"{best.inliers} inliers at tile {best.tile} but {rival.inliers} at "
                       f"tile {rival.tile}, elsewhere")
        fix = self._fix(frame, best, best_level)
        if frame.yaw_deg is not None and fix.yaw_deg is not None:
            # a compass or gimbal offset persists along a pass: try it first on the next frame
            self._yaw_offset = (fix.yaw_deg - frame.yaw_deg) % 360.0
        return fix

    def _sweep_needed(self) -> bool:
        """Sweep rotations beyond the likely ones? 'auto': until a fix has verified how the
        flight's logged yaw relates to the truth (then the likely hypotheses cover it)."""
        mode = self.conf["sweep"]
        if mode not in ("auto", "always", "never"):
            raise InputError(f"query conf: sweep must be 'auto', 'always' or 'never', got {mode!r}")
        return mode == "always" or (mode == "auto" and self._yaw_offset is None)

    def _world(self, cand: Candidate) -> np.ndarray:
        from mapdb import localize

        return np.array(localize.tile_to_world(self.pack.spec(cand.tile).transform, cand.center_px))

    def _rival(self, best: Candidate, verified: list[Candidate]) -> Optional[Candidate]:
        """The best-verified candidate that puts the frame somewhere else."""
        if self.conf["retrieval_only"]:
            return None
        here = self._world(best)
        far = self.conf["distinct_m"]
        others = [v for v in verified if v is not best and v.center_px is not None
                  and np.hypot(*(self._world(v) - here)) > far]
        return max(others, key=lambda v: v.evidence, default=None)

    def _fix(self, frame: Frame, cand: Candidate, level: int) -> Fix:
        from mapdb import geo, localize

        spec = self.pack.spec(cand.tile)
        x, y = localize.tile_to_world(spec.transform, cand.center_px)
        lon, lat = geo.to_lonlat([x], [y], self.crs)
        return Fix(frame.name, "ok", lat=float(lat[0]), lon=float(lon[0]), x=x, y=y, crs=self.crs_name,
                   yaw_deg=None if cand.yaw is None else round(cand.yaw, 1), inliers=cand.inliers,
                   score=round(cand.score, 3), tile=cand.tile)

    def _top_k(self, f: float) -> int:
        """Keypoints of a tile upsampled by f: the density of an unscaled one, capped. (The
        frame keeps top_k: denser frame keypoints cost f^4 in matching for little gain.)"""
        from mapdb import fine

        top_k = self.conf["fine"].get("top_k", fine.default_conf["top_k"])
        return int(min(self.conf["fine_tile_max_kp"], top_k * f * f))

    def _features(self, image: np.ndarray, region=None) -> dict:
        from mapdb import fine, sift

        if self.conf["matcher"] == "sift":
            return sift.detect(image, region=region)
        return fine.detect(self.fine_model, image, self.conf["fine"], region=region)

    def _match(self, fa: dict, fb: dict, size_a, size_b) -> np.ndarray:
        from mapdb import fine, sift

        if self.conf["matcher"] == "sift":
            return sift.match(fa["descriptors"], fb["descriptors"])
        if self.conf["matcher"] == "lighterglue":
            from mapdb.models import lighterglue

            pairs, _ = lighterglue.match(self.glue, fa["keypoints"], fa["descriptors"], size_a,
                                         fb["keypoints"], fb["descriptors"], size_b)
            return pairs
        return fine.mutual_nn(fa["descriptors"], fb["descriptors"],
                              self.conf["fine"].get("min_cossim", fine.default_conf["min_cossim"]))

    def fine_factor(self, prep, image: np.ndarray, image_gsd: float) -> float:
        """Upsampling of frame and tile regions for fine matching.

        XFeat describes 8x8 cells: a frame only ~100 px across at the pack's resolution has too few
        of them. When the frame itself is sharper than the pack, match both at a finer scale so the
        frame's short side reaches `fine_min_px`, never finer than the frame's own pixels. The
        frame's own short side counts, not the rotated canvas (45 degrees would halve f).
        """
        c = self.conf
        short = min(image.shape[:2]) * image_gsd / prep.gsd
        f = min(c["fine_max_up"], max(1.0, c["fine_min_px"] / max(short, 1)), prep.gsd / image_gsd)
        # quarter-octave steps, so tile features computed at one scale serve many frames
        return float(2 ** (math.floor(4 * math.log2(max(f, 1.0)) + 1e-9) / 4))

    def _try(self, prep, image: np.ndarray, image_gsd: float, timer: Timer,
             scale_range, top_k: Optional[int] = None) -> list[Candidate]:
        """Retrieve and verify the top-k tiles for one prepared (scaled, rotated) hypothesis;
        returns the candidates that passed verification."""
        import torch

        from mapdb import coarse, extract, localize, prepare
        from mapdb import index as faiss_index

        c = self.conf
        top_k = c["top_k"] if top_k is None else top_k
        stride = self.pack.manifest["models"]["backbone"]["dense_stride"]
        with timer("retrieve"):
            side = min(self.tile_px, max(prep.image.shape[:2]))
            side = max(32, int(math.ceil(side / 32) * 32))
            crop, (ox, oy) = prepare.center_crop(prep, side)
            valid = _crop_mask(prep.mask, (ox, oy), side)
            if valid.any():  # the mean colour outside the frame biases GeM least
                crop[~valid] = crop[valid].mean(0).astype(np.uint8)
            feats = extract.extract_batch(self.backbone, crop[None], device=self.device)
            gdesc = feats["global"][0]
            dense = feats["dense"][0].astype(np.float32)  # (h, w, C)
            cell_valid = valid[stride // 2::stride, stride // 2::stride][:dense.shape[0], :dense.shape[1]]
            dense[~cell_valid] = 0.0
            m = max(top_k, c["rerank_m"] if c["rerank"] == "dense" else 0)
            k_search = min(self.index.ntotal, m * len(self.levels) * 2)
            scores, ids = faiss_index.search(self.index, gdesc[None].astype(np.float32), k_search)
            cands = [Candidate(int(i), float(s)) for s, i in zip(scores[0], ids[0])
                     if i >= 0 and self.tile_levels[i] == prep.level][:m]
        if not cands:
            return []
        if c["rerank"] == "dense" and len(cands) > 1:
            with timer("rerank"):
                cells = torch.from_numpy(dense[cell_valid])
                tiles = torch.from_numpy(np.stack([self.tile_dense(t.tile) for t in cands]))
                sim = coarse.chamfer_similarity(cells, tiles.flatten(1, 2).float()).numpy()
                order = np.argsort(-sim, kind="stable")
                cands = [cands[i] for i in order]
        cands = cands[:top_k]
        if c["retrieval_only"]:  # ablation: the retrieved tile's centre is the fix
            top = cands[0]
            top.center_px = (self.tile_px / 2.0, self.tile_px / 2.0)
            top.score = top.retrieval
            return [top]
        f = self.fine_factor(prep, image, image_gsd)
        with timer("fine"):
            prep_f = prep if f == 1 else prepare.prepare(image, image_gsd, prep.level, prep.gsd / f,
                                                         prep.yaw_deg)
            # Region A: the frame's central region (the retrieval crop), at the fine scale.
            a_box = tuple(v * f for v in (ox, oy, ox + side, oy + side))
            fr = self._features(prep_f.image, region=a_box)
            fr = _keep_inside(fr, prep_f.mask)
        if len(fr["keypoints"]) < 4:
            return []
        verified = []
        for cand in cands:
            b_box = (0.0, 0.0, float(self.tile_px), float(self.tile_px))
            if c["coarse"] == "sascm":
                with timer("coarse"):
                    tdense = self.tile_dense(cand.tile).astype(np.float32)
                    cm = coarse.coarse_match(_chw(dense), _chw(tdense), head=self.head)
                    if cm.get("center_b") is not None and cm.get("support", 0) > 0:
                        r, col = cm["center_b"]
                        # centre of the frame crop's cell grid -> where the frame centre lands
                        cy = (r + 0.5) * stride + (prep.center[1] - oy - dense.shape[0] * stride / 2)
                        cx = (col + 0.5) * stride + (prep.center[0] - ox - dense.shape[1] * stride / 2)
                        half = side * c["region_margin"] / 2 + 2 * stride
                        b_box = (cx - half, cy - half, cx + half, cy + half)
                        if self._seen(cand.tile, (cx, cy), verified):
                            continue
            with timer("tile"):
                tall = self.tile_fine(cand.tile, f)
            with timer("fine"):
                size_b = (int(self.tile_px * f), int(self.tile_px * f))
                tf = _subset(tall, _in_box(tall["keypoints"], tuple(v * f for v in b_box)))
                hit = self._verify(fr, tf, prep_f, f, size_b, scale_range)
            if hit is None:
                continue
            n_in, h, center = hit
            cand.inliers, cand.h = n_in, h
            cand.center_px = (float(center[0]), float(center[1]))
            cand.yaw = localize.estimated_yaw(prep.yaw_deg, h, prep_f.center)
            cand.score = n_in + cand.retrieval  # inliers dominate; retrieval breaks ties
            verified.append(cand)
        return verified

    def _seen(self, tile: int, center_px, verified: list[Candidate]) -> bool:
        """Overlapping tiles show the same ground: a candidate whose coarse match puts the frame
        where an earlier candidate already verified it well adds nothing (not even a rival)."""
        from mapdb import localize

        here = np.array(localize.tile_to_world(self.pack.spec(tile).transform, center_px))
        return any(v.inliers >= self.conf["accept_inliers"]
                   and np.hypot(*(self._world(v) - here)) <= self.conf["distinct_m"] for v in verified)

    def _verify(self, fr: dict, tf: dict, prep_f, f: float, size_b, scale_range):
        """Match frame keypoints `fr` to tile keypoints `tf` (both at the fine scale f) and check
        the homography: (inliers, H, frame centre in tile px), or None."""
        from mapdb import fine, localize

        c = self.conf
        if len(tf["keypoints"]) < 4:
            return None
        pairs = self._match(fr, tf, prep_f.image.shape[1::-1], size_b)
        if len(pairs) < 4:
            return None
        k0 = fr["keypoints"][pairs[:, 0]]
        k1 = tf["keypoints"][pairs[:, 1]]  # tile px at the fine scale f
        h, inl = fine.estimate_homography(k0, k1, {**fine.default_conf, **c["fine"]})
        max_rot = max(c["max_rot_deg"], 180.0 / max(c["rotations"], 1) + 7.5)
        if not localize.plausible(h, prep_f.center, scale_range, c["max_aniso"], max_rot):
            return None
        center = localize.project(h, prep_f.center) / f
        if not (0 <= center[0] <= self.tile_px and 0 <= center[1] <= self.tile_px):
            return None  # the frame centre must land on the verified tile
        return int(inl.sum()), h, center


def _crop_mask(mask: np.ndarray, offset: tuple[int, int], size: int) -> np.ndarray:
    ox, oy = offset
    out = np.zeros((size, size), bool)
    h, w = mask.shape
    sx0, sy0, sx1, sy1 = max(ox, 0), max(oy, 0), min(ox + size, w), min(oy + size, h)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - oy:sy1 - oy, sx0 - ox:sx1 - ox] = mask[sy0:sy1, sx0:sx1]
    return out


def _subset(feats: dict, keep: np.ndarray) -> dict:
    return {k: v[keep] for k, v in feats.items()}


def _keep_inside(feats: dict, mask: np.ndarray) -> dict:
    kp = feats["keypoints"]
    if len(kp) == 0:
        return feats
    r = np.clip(kp[:, 1].astype(int), 0, mask.shape[0] - 1)
    col = np.clip(kp[:, 0].astype(int), 0, mask.shape[1] - 1)
    keep = mask[r, col]
    return {k: v[keep] for k, v in feats.items()}


def _chw(hwc: np.ndarray):
    import torch

    return torch.from_numpy(np.ascontiguousarray(np.asarray(hwc, np.float32).transpose(2, 0, 1)))


def _in_box(kp: np.ndarray, box) -> np.ndarray:
    if len(kp) == 0:
        return np.zeros(0, bool)
    x0, y0, x1, y1 = box
    return (kp[:, 0] >= x0) & (kp[:, 0] < x1) & (kp[:, 1] >= y0) & (kp[:, 1] < y1)


FIX_COLUMNS = ["image", "status", "lat", "lon", "x", "y", "crs", "yaw_deg", "inliers", "score", "tile",
               "ms_total"]
STAGES = ["load", "prepare", "retrieve", "rerank", "coarse", "tile", "fine"]


def write_fixes(fixes: list[Fix], path: Path, profile: bool = False) -> None:
    """fixes.csv, atomically (written beside, then renamed)."""
    cols = FIX_COLUMNS + ([f"ms_{s}" for s in STAGES] if profile else [])
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for fx in fixes:
            ok = fx.status == "ok"
            row = [fx.image, fx.status,
                   f"{fx.lat:.8f}" if ok else "", f"{fx.lon:.8f}" if ok else "",
                   f"{fx.x:.3f}" if ok else "", f"{fx.y:.3f}" if ok else "", fx.crs if ok else "",
                   "" if fx.yaw_deg is None else fx.yaw_deg, fx.inliers, fx.score,
                   fx.tile, fx.ms_total]
            if profile:
                row += [fx.ms.get(s, 0.0) for s in STAGES]
            w.writerow(row)
    tmp.replace(path)


@dataclass
class QueryResult:
    fixes: list[Fix]
    fixes_path: Path
    seconds: float


def query(pack: Path, flight: Path, fixes_path: Path, *, geojson: Optional[Path] = None,
          kml: Optional[Path] = None, conf: Optional[dict] = None, profile: bool = False,
          threads: Optional[int] = None, device: str = "cpu", overwrite: bool = False,
          progress: bool = True) -> QueryResult:
    """Localize every frame of `flight` against `pack` and write fixes.csv (+ GeoJSON/KML)."""
    from mapdb import export, extract, flightlog

    fixes_path = Path(fixes_path)
    for out in [fixes_path, geojson, kml]:
        if out is not None and Path(out).exists() and not overwrite:
            raise InputError(f"{out} exists; pass --overwrite to replace it")
        if out is not None and not Path(out).parent.is_dir():
            raise InputError(f"{out}: directory {Path(out).parent} does not exist")
    extract.set_threads(threads)
    frames = flightlog.read_flight(Path(flight))
    loc = Localizer(pack, conf, device=device)
    t0 = time.perf_counter()
    fixes: list[Fix] = []
    bar = None
    if progress and logging.getLogger("mapdb").isEnabledFor(logging.INFO):
        from tqdm import tqdm

        bar = tqdm(total=len(frames), unit="frame", desc="query", leave=False)
    for frame in frames:
        fix = loc.localize(frame)
        if fix.status != "ok":
            logger.info("%s: %s %s", frame.name, fix.status, fix.message)
        fixes.append(fix)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    write_fixes(fixes, fixes_path, profile=profile)
    if geojson is not None:
        export.write_geojson(fixes, Path(geojson))
    if kml is not None:
        export.write_kml(fixes, Path(kml))
    return QueryResult(fixes, fixes_path, time.perf_counter() - t0)


def format_summary(result: QueryResult, profile: bool = False) -> str:
    fixes = result.fixes
    n_ok = sum(f.status == "ok" for f in fixes)
    lines = [f"{result.fixes_path}: {n_ok}/{len(fixes)} frames localized in {result.seconds:.1f} s "
             f"({len(fixes) / max(result.seconds, 1e-9):.2f} frames/s)"]
    bad: dict = {}
    for f in fixes:
        if f.status != "ok":
            bad[f.status] = bad.get(f.status, 0) + 1
    if bad:
        lines.append("not localized: " + ", ".join(f"{k} {v}" for k, v in sorted(bad.items())))
    if profile and fixes:
        per = {s: np.mean([f.ms.get(s, 0.0) for f in fixes]) for s in STAGES}
        total = np.mean([f.ms_total for f in fixes])
        lines.append("mean ms/frame: " + ", ".join(f"{s} {v:.0f}" for s, v in per.items())
                     + f", total {total:.0f}")
    return "\n".join(lines)
