"""Fine matching for the query: keypoints of the frame's region A and of a tile's region B,
matched by the configured matcher (XFeat mutual NN, LighterGlue, or the SIFT baseline), a robust
homography, and the checks that make it a plausible view of the map.

Frame and tile are matched at a common finer scale f when the frame is sharper than the pack
(`fine_factor`): XFeat describes 8x8-pixel cells and a frame only ~100 px across at the pack's
resolution has too few of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence, Union

import cv2
import numpy as np

from mapdb import fine, localize, sift
from mapdb.query.conf import QueryConf

Box = tuple[float, float, float, float]  # (x0, y0, x1, y1) px, x1/y1 exclusive


@dataclass(frozen=True)
class Match:
    """A verified homography between a prepared frame (at scale f) and a tile (at scale f)."""

    h: np.ndarray  # (3, 3) prepared-frame px x f -> tile px x f
    inliers: int
    frame_kp: np.ndarray  # (n, 2) inlier keypoints, prepared-frame px x f (OpenCV centres)
    tile_kp: np.ndarray  # (n, 2) inlier keypoints, tile px x f
    center_px: tuple[float, float]  # the frame centre in tile px (scale 1)


def fine_factor(conf: QueryConf, image_short_px: float, image_gsd: float, prep_gsd: float,
                prefer: Union[None, float, Sequence[float]] = None) -> float:
    """Upsampling of frame and tile regions for fine matching: so the frame's own short side
    (not the rotated canvas: 45 degrees would halve it) reaches `fine_min_px`, never finer than
    the frame's own pixels, in quarter-octave steps so tile features serve many frames.

    `prefer` (the scale the previous frame used, and those the likely tiles' features are cached
    at) wins while the ideal is at most `fine_reuse_up` octaves below it or `fine_reuse_down`
    above it, the nearest to the ideal first: a flight's altitude drifts and oscillates, and each
    new scale recomputes every tile's features (270-410 ms a tile at 2x). Reusing a finer scale
    than ideal costs only a larger frame region; a coarser one gives up frame pixels, so it is
    held to a quarter octave."""
    short = image_short_px * image_gsd / prep_gsd
    cap = min(conf.fine_max_up, prep_gsd / image_gsd)
    f = min(cap, max(1.0, conf.fine_min_px / max(short, 1)))
    if prefer is not None:
        cands = [float(p) for p in ([prefer] if isinstance(prefer, (int, float)) else prefer)
                 if p is not None and 1.0 <= p <= cap
                 and -conf.fine_reuse_down <= math.log2(p / f) <= conf.fine_reuse_up]
        if cands:
            return min(cands, key=lambda p: abs(math.log2(p / f)))
    return float(2 ** (math.floor(4 * math.log2(max(f, 1.0)) + 1e-9) / 4))


def keep_inside(feats: dict, mask: np.ndarray) -> dict:
    """Keypoints on valid pixels of `mask` only."""
    kp = feats["keypoints"]
    if len(kp) == 0:
        return feats
    r = np.clip(kp[:, 1].astype(int), 0, mask.shape[0] - 1)
    col = np.clip(kp[:, 0].astype(int), 0, mask.shape[1] - 1)
    return subset(feats, mask[r, col])


def subset(feats: dict, keep: np.ndarray) -> dict:
    return {k: v[keep] for k, v in feats.items()}


def in_box(kp: np.ndarray, box: Box) -> np.ndarray:
    if len(kp) == 0:
        return np.zeros(0, bool)
    x0, y0, x1, y1 = box
    return (kp[:, 0] >= x0) & (kp[:, 0] < x1) & (kp[:, 1] >= y0) & (kp[:, 1] < y1)


class Matcher:
    """The configured fine matcher; its networks are loaded once."""

    def __init__(self, conf: QueryConf, device: str = "cpu") -> None:
        from mapdb.models import load_model

        self.conf = conf
        self.kind = conf.matcher
        self.model = None if self.kind == "sift" else load_model("xfeat", device=device)
        if self.model is not None and conf.fine_weights is not None:  # `mapdb train fine`
            from mapdb import weights as weights_mod
            from mapdb.models.xfeat import load_state

            load_state(self.model, weights_mod.find("xfeat_finetuned", conf.fine_weights))
        if self.model is not None and str(device) == "cpu":  # the matcher's own copy
            self.model = fine.for_cpu_inference(self.model)
        self.glue = load_model("lighterglue", device=device) if self.kind == "lighterglue" else None

    def detect(self, image: np.ndarray, region: Optional[Box] = None,
               top_k: Optional[int] = None) -> dict:
        if self.kind == "sift":
            conf = {} if top_k is None else {"max_keypoints": top_k}
            return sift.detect(image, conf, region=region)
        c = self.conf.fine if top_k is None else self.conf.fine.replace(top_k=top_k)
        return fine.detect(self.model, image, c, region=region)

    def detect_tile(self, image: np.ndarray, mask: np.ndarray, f: float) -> dict:
        """Keypoints of a whole tile upsampled by f (tile px x f), on valid pixels only. An
        upsampled tile keeps the keypoint density of an unscaled one, capped (the frame keeps
        top_k: denser frame keypoints cost f^4 in matching for little gain)."""
        if f != 1:
            image = cv2.resize(image, None, fx=f, fy=f, interpolation=cv2.INTER_CUBIC)
            mask = cv2.resize(mask.astype(np.uint8), (image.shape[1], image.shape[0]),
                              interpolation=cv2.INTER_NEAREST) > 0
        if self.kind == "sift":  # the classical baseline keeps its own density, uncapped
            top_k = int(sift.default_conf["max_keypoints"] * f * f)
        else:
            top_k = int(min(self.conf.fine_tile_max_kp, self.conf.fine.top_k * f * f))
        return keep_inside(self.detect(image, top_k=top_k), mask)

    def pairs(self, fa: dict, fb: dict, size_a, size_b) -> np.ndarray:
        """(K, 2) index pairs (in fa, in fb)."""
        if self.kind == "sift":
            return sift.match(fa["descriptors"], fb["descriptors"])
        if self.kind == "lighterglue":
            from mapdb.models import lighterglue

            pairs, _ = lighterglue.match(self.glue, fa["keypoints"], fa["descriptors"], size_a,
                                         fb["keypoints"], fb["descriptors"], size_b)
            return pairs
        return fine.mutual_nn(fa["descriptors"], fb["descriptors"], self.conf.fine.min_cossim)

    def verify(self, fr: dict, tf: dict, frame_size, tile_size, center: tuple[float, float],
               f: float, tile_px: int, scale_range: tuple[float, float]) -> Optional[Match]:
        """Match frame keypoints `fr` to tile keypoints `tf` (both at scale f) and check the
        homography: plausible for a nadir frame at about the pack's scale and the hypothesised
        heading, and the frame centre (`center`, prepared px x f) landing on the tile."""
        c = self.conf
        if len(tf["keypoints"]) < 4 or len(fr["keypoints"]) < 4:
            return None
        pairs = self.pairs(fr, tf, frame_size, tile_size)
        if len(pairs) < 4:
            return None
        k0 = fr["keypoints"][pairs[:, 0]]
        k1 = tf["keypoints"][pairs[:, 1]]
        h, inl = fine.estimate_homography(k0, k1, c.fine)
        max_rot = max(c.max_rot_deg, 180.0 / c.rotations + 7.5)
        if not localize.plausible(h, center, scale_range, c.max_aniso, max_rot):
            return None
        cx, cy = localize.project(h, center) / f
        if not (0 <= cx <= tile_px and 0 <= cy <= tile_px):
            return None  # the frame centre must land on the verified tile
        return Match(h, int(inl.sum()), k0[inl], k1[inl], (float(cx), float(cy)))


def _chw(hwc: np.ndarray):
    import torch

    return torch.from_numpy(np.ascontiguousarray(np.asarray(hwc, np.float32).transpose(2, 0, 1)))


class Verifier:
    """The candidates of one prepared hypothesis, verified: SASCM's region B in each tile, fine
    keypoints of the frame's region A against the tile's in region B, the homography checks."""

    def __init__(self, pack, tiles, matcher: Matcher, policy, conf: QueryConf, head,
                 stride: int) -> None:
        self.pack, self.tiles, self.matcher = pack, tiles, matcher
        self.policy, self.conf, self.head, self.stride = policy, conf, head, stride
        self.tile_px = int(pack.tile_px)
        self.last_scale: Optional[float] = None  # fine scale of the previous frame

    def world(self, tile: int, px) -> tuple[float, float]:
        return localize.tile_to_world(self.pack.spec(tile).transform, px)

    def verify(self, image: np.ndarray, image_gsd: float, prep, q, cands: list, plan, hyp,
               timer, first_good: bool = False, rectify=None) -> list:
        """The candidates that pass; with `first_good` (near a prediction) the first one with
        `accept_inliers` ends the search."""
        from mapdb import prepare

        c = self.conf
        # 'another place', metres: scaled by the frame's ground width when its scale is known
        radius = self.policy.distinct(image.shape[1] * image_gsd if plan.known else None)
        if c.retrieval_only:  # ablation: the retrieved tile's centre is the fix
            top = cands[0]
            top.center_px = (self.tile_px / 2.0, self.tile_px / 2.0)
            top.xy = self.world(top.tile, top.center_px)
            top.score, top.factor = top.retrieval, hyp.factor
            return [top]
        # the previous frame's scale, then those the top candidate's features are cached at
        cached = self.tiles.fine_scales(cands[0].tile) if cands else []
        f = fine_factor(c, min(image.shape[:2]), image_gsd, prep.gsd, [self.last_scale, *cached])
        self.last_scale = f
        with timer("fine"):
            prep_f = prep if f == 1 else prepare.prepare(image, image_gsd, prep.level, prep.gsd / f,
                                                         prep.yaw_deg, rectify)
            ox, oy, side = q.box  # region A: the frame's central region, at the fine scale
            fr = keep_inside(self.matcher.detect(prep_f.image, region=tuple(
                v * f for v in (ox, oy, ox + side, oy + side))), prep_f.mask)
        if len(fr["keypoints"]) < 4:
            return []
        out: list = []
        for cand in cands:
            with timer("coarse"):
                box = self.region_b(q, prep, cand, out, radius)
            if box is None:
                continue
            with timer("tile"):
                tall = self.tiles.fine(cand.tile, f, self.matcher.detect_tile)
            with timer("fine"):
                tf = subset(tall, in_box(tall["keypoints"], tuple(v * f for v in box)))
                m = self.matcher.verify(fr, tf, prep_f.image.shape[1::-1],
                                        (int(self.tile_px * f),) * 2, prep_f.center, f,
                                        self.tile_px, plan.scale_range)
            if m is not None:
                out.append(self.accept(cand, m, prep_f, hyp, plan))
                if first_good and m.inliers >= c.accept_inliers:
                    break  # near a prediction, the first well-verified tile is the answer
        return out

    def region_b(self, q, prep, cand, verified: list, radius: Optional[float] = None):
        """Where in the tile to look (x0, y0, x1, y1 tile px): around SASCM's estimate of where
        the frame centre lands, or the whole tile; None when that place is already verified."""
        from mapdb import coarse

        whole = (0.0, 0.0, float(self.tile_px), float(self.tile_px))
        if self.conf.coarse != "sascm":
            return whole
        s = self.stride
        tdense = self.tiles.dense(cand.tile).astype(np.float32)
        fa, fb = _chw(q.dense), _chw(tdense)
        k = self.conf.head_pool if self.head is not None else 1
        cm = coarse.coarse_match(coarse.pool_cells(fa, k), coarse.pool_cells(fb, k), head=self.head)
        if cm.get("center_b") is None or cm.get("support", 0) <= 0:
            return whole
        r, col = coarse.unpool_cell(cm["center_b"], k)
        ox, oy, side = q.box
        # centre of the frame crop's cell grid -> where the frame centre lands
        cy = (r + 0.5) * s + (prep.center[1] - oy - q.dense.shape[0] * s / 2)
        cx = (col + 0.5) * s + (prep.center[0] - ox - q.dense.shape[1] * s / 2)
        if self.policy.seen(self.world(cand.tile, (cx, cy)), verified, radius):
            return None
        half = side * self.conf.region_margin / 2 + 2 * s
        return (cx - half, cy - half, cx + half, cy + half)

    def accept(self, cand, m: Match, prep_f, hyp, plan):
        cand.inliers, cand.match, cand.center_px = m.inliers, m, m.center_px
        cand.xy = self.world(cand.tile, m.center_px)
        cand.yaw = localize.estimated_yaw(prep_f.yaw_deg, m.h, prep_f.center)
        cand.score = m.inliers + cand.retrieval  # inliers dominate; retrieval breaks ties
        cand.factor, cand.prep, cand.level = hyp.factor, prep_f, plan.level
        return cand
