"""SALAD probe: does a trained optimal-transport aggregator find the right map tile more often
than mapdb's default global descriptor (XFeat two-sided GeM)? Issue #11's optional item; an
experiment, not a pipeline stage (the answer, in benchmarks/salad_probe.md, is no).

SALAD (Izquierdo & Civera, "Optimal Transport Aggregation for Visual Place Recognition", CVPR
2024): each feature cell is softly assigned to learned clusters by an entropy-regularised optimal
transport (Sinkhorn) with a dustbin, the assigned reduced features are summed per cluster,
L2-normalised and concatenated with a global token. Here the cells are XFeat's L2-normalised
stride-8 features (what the default descriptor pools) and the token is a learned linear map of the
default descriptor itself, initialised to the identity, so training starts exactly at the default.

Data (`mapdb.train.pairs` places: train = LEVIR test_1-3, NAIP 2009/2010 west, the sample maps;
val = LEVIR test_4, NAIP 2012/2014 east): for every place, ordered date pair and gsd factor the
whole half-overlapping tile grid rendered from one date is the map, and frames rendered from the
other date at random places (yaw, tilt, scale, appearance drawn as for the SASCM pairs) are the
queries; a tile is a positive when it holds the frame's centre. Recall@k: one of the k nearest
tiles (cosine) of the frame's own map is a positive ("pooled": other places' tiles are distractors
too). Training: InfoNCE of each frame against the tiles of its batch plus random tiles of the same
maps (tiles that also hold its centre masked); the backbone is frozen and its cells cached. The
checkpoint is picked by R@1 on a held-out training place (levir-test_3), never on val.

Usage:
    python tools/probe_salad.py [--steps 600] [--seeds 0,1,2] [--cache out/salad]
                                [--out benchmarks/salad_probe.md]
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from mapdb.errors import InputError
from mapdb.models.pooling import gem
from mapdb.train import pairs as pairs_mod
from mapdb.train.loop import Batches, emit, optimise

logger = logging.getLogger("probe_salad")


# ----------------------------------------------------------------------------------- the model
default_conf = {
    "dim": 64,  # input feature channels (XFeat dense: 64)
    "clusters": 16,  # m
    "cluster_dim": 16,  # l: reduced feature size per cluster
    "token_dim": 128,  # global token size (2 x dim: starts as the two-sided GeM itself)
    "gem_p": 6.0,  # GeM exponent of the token (as the default XFeat descriptor)
    "cluster_weight": 0.1,  # initial weight of the clusters' part against the token
    "learn_token": True,  # False: the token stays the default descriptor, only clusters learn
    "aggregate": True,  # False: the token alone (a learned linear map of the default descriptor)
    "hidden": 128,  # hidden width of the score and reduction MLPs
    "iters": 3,  # Sinkhorn iterations (SALAD uses 3)
}


def sinkhorn_log(scores: torch.Tensor, log_a: torch.Tensor, log_b: torch.Tensor,
                 iters: int) -> torch.Tensor:
    """Log-domain Sinkhorn: scores (B, m, n), marginals log_a (B, m), log_b (B, n) -> log of the
    transport plan (B, m, n) whose rows sum to exp(log_a) and columns to exp(log_b)."""
    u = torch.zeros_like(log_a)
    v = torch.zeros_like(log_b)
    for _ in range(iters):
        u = log_a - torch.logsumexp(scores + v.unsqueeze(1), dim=2)
        v = log_b - torch.logsumexp(scores + u.unsqueeze(2), dim=1)
    return scores + u.unsqueeze(2) + v.unsqueeze(1)


def assignment(scores: torch.Tensor, dustbin: torch.Tensor, iters: int,
               valid: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Soft assignment (B, m, n) of n cells to m clusters from scores (B, m, n), with a dustbin
    row of score `dustbin`: each cell's mass is 1 and the dustbin absorbs n - m of the n cells'
    mass (as SALAD). `valid` (B, n) bool: cells outside it carry no mass at all."""
    b, m, n = scores.shape
    aug = torch.cat([scores, dustbin.expand(b, 1, n)], dim=1)
    if valid is None:
        valid = torch.ones(b, n, dtype=torch.bool, device=scores.device)
    count = valid.sum(dim=1).clamp(min=m + 1).to(scores)  # cells that carry mass
    norm = -torch.log(count + m)  # (B,)
    log_b = torch.where(valid, norm.unsqueeze(1), torch.full_like(norm.unsqueeze(1), -1e4))
    log_a = norm.unsqueeze(1).expand(b, m + 1).clone()
    log_a[:, -1] = log_a[:, -1] + torch.log(count - m)
    plan = sinkhorn_log(aug, log_a, log_b, iters) - norm.view(b, 1, 1)
    return plan[:, :m].exp() * valid.unsqueeze(1)


class Salad(nn.Module):
    default_conf = default_conf

    def __init__(self, conf: Optional[dict] = None) -> None:
        super().__init__()
        unknown = sorted(set(conf or {}) - set(default_conf))
        if unknown:
            raise InputError(f"unknown SALAD option(s) {unknown}; known: {sorted(default_conf)}")
        self.conf = c = {**default_conf, **(conf or {})}
        d, h = int(c["dim"]), int(c["hidden"])
        self.score = nn.Sequential(nn.Conv1d(d, h, 1), nn.ReLU(), nn.Conv1d(h, c["clusters"], 1))
        self.reduce = nn.Sequential(nn.Conv1d(d, h, 1), nn.ReLU(),
                                    nn.Conv1d(h, c["cluster_dim"], 1))
        self.token = nn.Linear(2 * d, c["token_dim"])
        if c["token_dim"] == 2 * d:  # start at the default descriptor: train moves from there
            with torch.no_grad():
                self.token.weight.copy_(torch.eye(2 * d))
                self.token.bias.zero_()
        self.token.requires_grad_(bool(c["learn_token"]))
        self.dustbin = nn.Parameter(torch.tensor(1.0))
        self.alpha = nn.Parameter(torch.tensor(float(c["cluster_weight"])))
        if not c["aggregate"]:
            for m in (self.score, self.reduce, self.dustbin, self.alpha):
                m.requires_grad_(False)

    @property
    def out_dim(self) -> int:
        agg = self.conf["clusters"] * self.conf["cluster_dim"] if self.conf["aggregate"] else 0
        return agg + self.conf["token_dim"]

    def forward(self, dense: torch.Tensor, valid: Optional[torch.Tensor] = None) -> torch.Tensor:
        """dense (B, C, h, w), valid (B, h, w) bool or None -> (B, out_dim) L2-normalised."""
        b, c, h, w = dense.shape
        weight = None if valid is None else valid.reshape(b, 1, h, w).to(dense)
        p_ = float(self.conf["gem_p"])
        two = torch.cat([gem(dense, p_, weight=weight), gem(-dense, p_, weight=weight)], dim=1)
        t = F.normalize(self.token(F.normalize(two, dim=1)), dim=1)
        if not self.conf["aggregate"]:
            return t
        x = dense.flatten(2)  # (B, C, n)
        v = None if valid is None else valid.reshape(b, h * w)
        p = assignment(self.score(x), self.dustbin, int(self.conf["iters"]), v)  # (B, m, n)
        f = self.reduce(x)  # (B, l, n)
        agg = F.normalize(torch.einsum("bln,bmn->blm", f, p), dim=1).flatten(1)
        return F.normalize(torch.cat([t, self.alpha * agg / self.conf["clusters"] ** 0.5],
                                     dim=1), dim=1)



# ------------------------------------------------------------------------- frames and maps
@dataclass
class RetrievalSet:
    """Frames and map tiles of one or more places, described by a frozen backbone.

    frames (F, h, w, C) / tiles (T, h, w, C) float16 dense features; frame_global (F, G) /
    tile_global (T, G) float32: the backbone's own global descriptor (the baseline);
    positive (F, T) bool; frame_map (F,) / tile_map (T,) int: which map (place, date pair, gsd
    factor) each belongs to, a frame is searched among its own map's tiles only."""

    frames: np.ndarray
    tiles: np.ndarray
    frame_global: np.ndarray
    tile_global: np.ndarray
    positive: np.ndarray
    frame_map: np.ndarray
    tile_map: np.ndarray
    maps: list = field(default_factory=list)  # name of each map id

    def save(self, path) -> None:
        np.savez_compressed(path, frames=self.frames, tiles=self.tiles,
                            frame_global=self.frame_global, tile_global=self.tile_global,
                            positive=self.positive, frame_map=self.frame_map,
                            tile_map=self.tile_map, maps=np.array(self.maps))

    @classmethod
    def load(cls, path) -> "RetrievalSet":
        z = np.load(path, allow_pickle=False)
        return cls(z["frames"], z["tiles"], z["frame_global"], z["tile_global"], z["positive"],
                   z["frame_map"], z["tile_map"], [str(m) for m in z["maps"]])

    def subset(self, keep: np.ndarray) -> "RetrievalSet":
        """The frames `keep` (bool or indices) against the same tiles."""
        return RetrievalSet(self.frames[keep], self.tiles, self.frame_global[keep],
                            self.tile_global, self.positive[keep], self.frame_map[keep],
                            self.tile_map, self.maps)


@dataclass(frozen=True)
class SetConf:
    pair: pairs_mod.PairConf = pairs_mod.PairConf(gsd_factors=(1.0, 2.0, 4.0))
    frames: int = 60  # frames per map
    max_tiles: int = 600  # a map with more grid tiles is skipped (rendering time)
    cells: str = "fine"  # the aggregated features: 'fine' (the stride-8 cells the default
    # descriptor pools) or 'dense' (the stride-16 cells a pack stores)


def _maps(place: pairs_mod.Place, conf: SetConf, rng: np.random.Generator):
    """Yield (name, tile images, frame images, positive (F, T)) per map of `place`."""
    from mapdb import simulate

    pc = conf.pair
    srcs = [simulate._open(d) for d in place.dates]
    try:
        work = simulate.working_crs(srcs[0])
        native = max(pairs_mod._native_gsd(s, work) for s in srcs)
        stretch = [simulate._stretch(s) for s in srcs]
        ranges = simulate._appearance_ranges(None if pc.appearance else {})
        for factor in pc.gsd_factors:
            g = native * factor
            area = pairs_mod._area(srcs, work, place.frac, pc.tile_px * g / 2.0 * 1.02)
            centres = pairs_mod.tile_grid(area, g, pc.tile_px) if area else []
            if not pc.min_tiles <= len(centres) <= conf.max_tiles:
                logger.info("%s x%g: %d grid tiles, skipped", place.name, factor, len(centres))
                continue
            specs = [pairs_mod.TileSpec(x, y, g, pc.tile_px) for x, y in centres]
            for fi, ti in [(a, b) for a in range(len(srcs)) for b in range(len(srcs)) if a != b]:
                tiles = []
                for spec in specs:
                    pose, cam = spec.pose_camera(pc.hfov_deg)
                    img, _ = simulate.render_frame(srcs[ti], work, pose, cam, stretch[ti])
                    tiles.append(np.zeros((pc.tile_px, pc.tile_px, 3), np.uint8) if img is None
                                 else np.clip(np.rint(img), 0, 255).astype(np.uint8))
                frames, pos = [], []
                for _ in range(20 * conf.frames):
                    if len(frames) == conf.frames:
                        break
                    shot = pairs_mod.render_random_frame(srcs[fi], stretch[fi], work, area, pc,
                                                         g, ranges, rng)
                    if shot is None:
                        continue
                    p = [pairs_mod.contains(work, t, *shot[1], pc.edge_px) for t in specs]
                    if any(p):
                        frames.append(shot[0])
                        pos.append(p)
                yield (f"{place.name}:{fi}->{ti}:x{factor:g}", tiles, frames,
                       np.array(pos, bool).reshape(len(frames), len(specs)))
    finally:
        for s in srcs:
            s.close()


def fine_cells(backbone, images: list) -> np.ndarray:
    """(N, h, w, C) L2-normalised stride-8 cells of an XFeat backbone: what its global
    descriptor pools."""
    from mapdb import extract
    from mapdb.models.pooling import pad_to_multiple

    if getattr(backbone, "name", "") != "xfeat":
        raise InputError("SALAD on fine cells needs the xfeat backbone; use cells='dense'")
    x = extract.to_tensor(images)
    h, w = x.shape[-2:]
    with torch.no_grad():
        feats, _, _ = backbone.net(pad_to_multiple(x, 32))
    feats = F.normalize(feats[..., : 2 * (h // 16), : 2 * (w // 16)], dim=1)
    return feats.permute(0, 2, 3, 1).numpy()


def build_set(places: Sequence[pairs_mod.Place], conf: SetConf, backbone, seed: int = 0,
              batch: int = 16) -> RetrievalSet:
    """Render every place's maps and frames and describe them with the frozen `backbone`."""
    from mapdb import extract

    rng = np.random.default_rng(seed)
    parts = {k: [] for k in ("fd", "fg", "td", "tg", "fm", "tm", "pos")}
    maps: list[str] = []
    for place in places:
        for name, tiles, frames, pos in _maps(place, conf, rng):
            if not frames:
                continue
            m = len(maps)
            maps.append(name)
            for imgs, d, g in ((frames, "fd", "fg"), (tiles, "td", "tg")):
                for i in range(0, len(imgs), batch):
                    out = extract.extract_batch(backbone, imgs[i:i + batch])
                    cells = out["dense"] if conf.cells == "dense" else \
                        fine_cells(backbone, imgs[i:i + batch])
                    parts[d].append(cells.astype(np.float16))
                    parts[g].append(out["global"].astype(np.float32))
            parts["fm"].append(np.full(len(frames), m))
            parts["tm"].append(np.full(len(tiles), m))
            parts["pos"].append(pos)
            logger.info("%s: %d frames, %d tiles", name, len(frames), len(tiles))
    if not maps:
        raise InputError("no retrieval maps could be rendered: the sources are too small for "
                         f"{conf.pair.tile_px} px tiles at these gsd factors")
    t_total = sum(len(p) for p in parts["tm"])
    positive = np.zeros((sum(len(p) for p in parts["fm"]), t_total), bool)
    r = c = 0
    for p in parts["pos"]:  # block-diagonal: a frame's positives are in its own map
        positive[r:r + p.shape[0], c:c + p.shape[1]] = p
        r, c = r + p.shape[0], c + p.shape[1]
    cat = np.concatenate
    return RetrievalSet(cat(parts["fd"]), cat(parts["td"]), cat(parts["fg"]), cat(parts["tg"]),
                        positive, cat(parts["fm"]), cat(parts["tm"]), maps)


def recall(q: np.ndarray, db: np.ndarray, rs: RetrievalSet, ks: Sequence[int] = (1, 5, 10),
           pooled: bool = False) -> dict:
    """Recall@k of query descriptors q (F, D) against tile descriptors db (T, D) (both
    L2-normalised): each frame among its own map's tiles, or (`pooled`) among those and every
    other place's tiles too (a bigger map with distractors; never its own place's other maps,
    whose tiles share the frame's date)."""
    sim = q @ db.T
    place = np.array([m.split(":")[0] for m in rs.maps])
    other = rs.frame_map[:, None] != rs.tile_map[None, :]
    if pooled:
        other &= place[rs.frame_map][:, None] == place[rs.tile_map][None, :]
    sim[other] = -np.inf
    order = np.argsort(-sim, axis=1)
    hit_rank = np.array([int(np.argmax(rs.positive[i, order[i]])) for i in range(len(q))])
    out = {f"R@{k}": float(np.mean(hit_rank < k)) for k in ks}
    out["frames"] = int(len(q))
    return out


def describe(model, dense: np.ndarray, batch: int = 64) -> np.ndarray:
    """SALAD descriptors (N, D) of dense features (N, h, w, C)."""
    out = []
    with torch.no_grad():
        for i in range(0, len(dense), batch):
            x = torch.from_numpy(dense[i:i + batch].astype(np.float32)).permute(0, 3, 1, 2)
            out.append(model(x).numpy())
    return np.concatenate(out)


def evaluate(model, rs: RetrievalSet) -> dict:
    """Recall of `model` (None: the backbone's own global descriptor) on `rs`, overall and per
    place (the map names' first field)."""
    q = rs.frame_global if model is None else describe(model, rs.frames)
    db = rs.tile_global if model is None else describe(model, rs.tiles)
    out = {"all": recall(q, db, rs), "pooled": recall(q, db, rs, pooled=True)}
    places = sorted({rs.maps[i].split(":")[0] for i in np.unique(rs.frame_map)})
    for p in places if len(places) > 1 else []:
        ids = [i for i, m in enumerate(rs.maps) if m.split(":")[0] == p]
        keep = np.isin(rs.frame_map, ids)
        out[p] = recall(q[keep], db, rs.subset(keep))
    return out


@dataclass(frozen=True)
class SaladTrainConf:
    steps: int = 600
    minutes: Optional[float] = None
    batch: int = 16  # frames per step (each with one positive tile)
    extra_tiles: int = 32  # random tiles of the batch's maps added as negatives
    temperature: float = 0.05
    lr: float = 1e-3
    weight_decay: float = 0.05
    epoch_steps: int = 200  # evaluate and log every this many steps
    holdout: float = 0.15  # training frames held out to pick the best checkpoint ...
    holdout_place: str = ""  # ... or, when set, every frame of this training place
    seed: int = 0


def info_nce(q: torch.Tensor, t: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
             temperature: float) -> torch.Tensor:
    """Cross-entropy of each query q (B, D) over tiles t (N, D): the right one `target` (B,)
    against the others; `mask` (B, N) True where a tile must not count as a negative (it also
    holds the frame's centre) — the target itself is never masked."""
    logits = q @ t.T / temperature
    keep = ~mask
    keep[torch.arange(len(q)), target] = True
    return F.cross_entropy(logits.masked_fill(~keep, -1e9), target)


def _step_batch(rs: RetrievalSet, idx: np.ndarray, extra: int, rng: np.random.Generator):
    pos_tiles = np.array([rng.choice(np.flatnonzero(rs.positive[i])) for i in idx])
    maps = np.unique(rs.frame_map[idx])
    pool = np.flatnonzero(np.isin(rs.tile_map, maps))
    more = rng.choice(pool, min(extra, len(pool)), replace=False)
    tiles = np.concatenate([pos_tiles, more])
    mask = rs.positive[idx][:, tiles]
    fd = torch.from_numpy(rs.frames[idx].astype(np.float32)).permute(0, 3, 1, 2)
    td = torch.from_numpy(rs.tiles[tiles].astype(np.float32)).permute(0, 3, 1, 2)
    return fd, td, torch.arange(len(idx)), torch.from_numpy(mask)


def _held_out(rs: RetrievalSet, conf: SaladTrainConf, rng: np.random.Generator) -> np.ndarray:
    if not conf.holdout_place:
        return rng.random(len(rs.frames)) < conf.holdout
    place = np.array([m.split(":")[0] for m in rs.maps])[rs.frame_map]
    if not (place == conf.holdout_place).any():
        raise InputError(f"holdout place {conf.holdout_place!r} is not among the training "
                         f"places {sorted(set(place))}")
    return place == conf.holdout_place


def train(model, rs: RetrievalSet, val: Optional[RetrievalSet], conf: SaladTrainConf,
          log: Optional[Callable[[dict], None]] = None) -> tuple[list[dict], dict]:
    """AdamW on InfoNCE over the training frames of `rs` but a held-out share (`conf.holdout`
    of the frames, or the place `conf.holdout_place`) that picks the best checkpoint by R@1;
    `val` (other places) is only reported. Returns the log entries and the best state_dict (loaded into `model`)."""
    torch.manual_seed(conf.seed)
    rng = np.random.default_rng(conf.seed)
    held = _held_out(rs, conf, rng)
    fit, pick = rs.subset(~held), rs.subset(held)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=conf.lr, weight_decay=conf.weight_decay)
    entries: list[dict] = []
    best = (-1.0, None, 0)
    t0 = time.perf_counter()

    def record(step: int, losses: list) -> None:
        nonlocal best
        model.eval()
        e = {"step": step, "seconds": round(time.perf_counter() - t0, 1),
             "train_loss": float(np.mean(losses)) if losses else None,
             "holdout": evaluate(model, pick)["all"]}
        if val is not None:
            e["val"] = evaluate(model, val)
        model.train()
        if e["holdout"]["R@1"] > best[0]:
            best = (e["holdout"]["R@1"], {k: v.clone() for k, v in model.state_dict().items()},
                    step)
        emit(entries, e, log)

    record(0, [])
    model.train()
    batches = Batches(len(fit.frames), conf.batch, rng)

    def one(step: int) -> float:
        fd, td, target, mask = _step_batch(fit, batches.next(), conf.extra_tiles, rng)
        loss = info_nce(model(fd), model(td), target, mask, conf.temperature)
        opt.zero_grad()
        loss.backward()
        opt.step()
        return float(loss.detach())

    optimise(one, record, conf.steps, conf.epoch_steps, conf.minutes, t0)
    model.load_state_dict(best[1])
    model.eval()
    return entries, {"best_step": best[2], "holdout_R@1": best[0], "conf": asdict(conf)}


# ---------------------------------------------------------------------------------- the report
VARIANTS = {  # name -> Salad conf
    "SALAD": {},
    "SALAD, token frozen (default + OT clusters)": {"learn_token": False},
    "token only (a learned linear map of the default)": {"aggregate": False,
                                                         "cluster_weight": 0.0},
}


def cached_set(name: str, conf: SetConf, backbone, seed: int, cache: Optional[Path],
               data_root: Optional[Path]) -> RetrievalSet:
    path = cache / f"{name}-{seed}-{conf.frames}.npz" if cache else None
    if path is not None and path.is_file():
        return RetrievalSet.load(path)
    rs = build_set(pairs_mod.named_places(name, data_root), conf, backbone, seed)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        rs.save(path)
    return rs


def _row(name: str, res: Sequence[dict], places: Sequence[str]) -> str:
    """One table row: mean over runs of val R@1/R@5/R@10 (all), pooled R@1/R@5, per place R@1."""
    def m(key, k):
        return float(np.mean([r[key][k] for r in res]))
    cells = [m("all", "R@1"), m("all", "R@5"), m("all", "R@10"), m("pooled", "R@1"),
             m("pooled", "R@5")] + [m(p, "R@1") for p in places]
    return f"| {name} | " + " | ".join(f"{v:.3f}" for v in cells) + " |"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-root", type=Path, default=None)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--train-frames", type=int, default=60, help="frames per training map")
    ap.add_argument("--val-frames", type=int, default=200, help="frames per validation map")
    ap.add_argument("--holdout-place", default="levir-test_3")
    ap.add_argument("--variants", default=",".join(str(i) for i in range(len(VARIANTS))),
                    help="indices into VARIANTS")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cache", type=Path, default=None, help="keep the rendered sets here")
    ap.add_argument("--out", type=Path, default=None, help="write the markdown report here")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    from mapdb import extract

    try:
        pairs_mod.named_places("train", args.data_root)
    except InputError as exc:
        print(f"skipped: {exc}")
        return 0
    extract.set_threads(args.threads)
    t0 = time.time()
    backbone, _ = extract.load_backbone("xfeat")
    base = SetConf()
    tr = cached_set("train", replace(base, frames=args.train_frames), backbone, 0, args.cache,
                    args.data_root)
    va = cached_set("val", replace(base, frames=args.val_frames), backbone, 7, args.cache,
                    args.data_root)
    places = sorted({m.split(":")[0] for m in va.maps})
    seeds = [int(s) for s in args.seeds.split(",")]
    names = list(VARIANTS)
    chosen = [names[int(i)] for i in args.variants.split(",")]
    gem_val = evaluate(None, va)
    picked: dict = {}
    curves: dict = {}
    for name in chosen:
        for seed in seeds:
            torch.manual_seed(seed)
            model = Salad(VARIANTS[name])
            t = time.time()
            entries, best = train(model, tr, va, SaladTrainConf(
                steps=args.steps, holdout_place=args.holdout_place, seed=seed))
            picked.setdefault(name, []).append(dict(evaluate(model, va), best=best,
                                                    seconds=round(time.time() - t, 1)))
            for e in entries:
                curves.setdefault(name, {}).setdefault(e["step"], []).append(e)
            logger.info("%s seed %d: best step %d", name, seed, best["best_step"])
    head = ("| descriptor | R@1 | R@5 | R@10 | pooled R@1 | pooled R@5 | "
            + " | ".join(f"{p} R@1" for p in places) + " |")
    sep = "|" + "---|" * (6 + len(places))
    lines = ["# SALAD probe (#11)", "", __doc__.split("\n\n")[1].replace("\n", " "), "",
             f"Command: `python tools/probe_salad.py {' '.join(argv or sys.argv[1:])}`", "",
             f"Training: {len(tr.frames)} frames, {len(tr.tiles)} tiles, {len(tr.maps)} maps; "
             f"validation: {len(va.frames)} frames, {len(va.tiles)} tiles, {len(va.maps)} maps; "
             f"{args.steps} steps per run, seeds {seeds}, checkpoint picked on "
             f"{args.holdout_place} (held out of training).", "",
             "## The protocol's answer: the picked checkpoint, on the validation places", "",
             head, sep, _row("default (XFeat two-sided GeM)", [gem_val], places)]
    for name in chosen:
        steps = [r["best"]["best_step"] for r in picked[name]]
        lines.append(_row(f"{name} (picked steps {steps})", picked[name], places))
    lines += ["", "## Diagnostic, not used for any choice: every logged step", "",
              "| descriptor | step | holdout R@1 | " + head.split("| ", 2)[2], sep + "---|---|"]
    for name in chosen:
        for step, es in sorted(curves[name].items()):
            hold = float(np.mean([e["holdout"]["R@1"] for e in es]))
            row = _row(name, [e["val"] for e in es], places)
            lines.append(row.replace(f"| {name} |", f"| {name} | {step} | {hold:.3f} |", 1))
    lines += ["", f"Total wall time {time.time() - t0:.0f} s, torch threads {args.threads}."]
    text = "\n".join(lines) + "\n"
    if args.out:
        args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
