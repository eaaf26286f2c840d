"""Synthetic-warp fine-tuning of the XFeat network, starting from the official XFeat weights.

The paper's fine-network training: an image and a random homographic warp of it (rotation, scale,
perspective) with colour jitter, so every correspondence is known from the warp. Sources are the
same places as the head's (`mapdb.train.pairs`): a north-up map crop of one date is the first
image; the second is a crop of the same ground on the same or, for co-registered places with
several dates, another date, warped by the random homography — a cross-date pair whose geometry
is still exact (up to the dates' co-registration, ~2 px on LEVIR, 0.5 px on NAIP).

Loss, as XFeat's: the dual-softmax negative log-likelihood of the true correspondences among the
sampled ones, on L2-normalised stride-8 descriptors (temperature 0.2), plus a binary cross-entropy
teaching the reliability heatmap whether a cell's nearest descriptor is its true match. The
keypoint head has no teacher here (XFeat distils ALIKE's) and is left frozen; BatchNorm statistics
stay the official ones (eval mode; CPU batches are too small to re-estimate them).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from mapdb.train import pairs as pairs_mod
from mapdb.train.loop import Best, emit, optimise

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class WarpConf:
    crop_px: int = 256  # side of the map crops rendered from the sources
    out_px: int = 192  # side of both training images (multiple of 32)
    rot_deg: float = 30.0  # rotation, uniform +-
    scale: tuple[float, float] = (0.75, 1.33)  # log-uniform zoom of the second image
    perspective: float = 0.1  # corner displacement, fraction of the side, uniform +-
    jitter: float = 0.25  # brightness/contrast/per-channel gain, uniform +-
    cross_date: float = 0.5  # probability that the second image is another date


def random_homography(rng: np.random.Generator, conf: WarpConf, side: int) -> np.ndarray:
    """3x3 H mapping px of image 0 (side x side) to px of image 1 (out_px square): rotation and
    zoom about the centre, then a perspective jiggle of the corners."""
    c0 = side / 2.0
    c1 = conf.out_px / 2.0
    a = math.radians(rng.uniform(-conf.rot_deg, conf.rot_deg))
    s = math.exp(rng.uniform(math.log(conf.scale[0]), math.log(conf.scale[1]))) * conf.out_px / side
    r = np.array([[s * math.cos(a), -s * math.sin(a), 0], [s * math.sin(a), s * math.cos(a), 0],
                  [0, 0, 1]])
    t0 = np.array([[1, 0, -c0], [0, 1, -c0], [0, 0, 1]], float)
    t1 = np.array([[1, 0, c1], [0, 1, c1], [0, 0, 1]], float)
    h = t1 @ r @ t0
    src = np.float32([[0, 0], [conf.out_px, 0], [conf.out_px, conf.out_px], [0, conf.out_px]])
    dst = src + rng.uniform(-conf.perspective, conf.perspective, (4, 2)).astype(np.float32) \
        * conf.out_px
    return cv2.getPerspectiveTransform(src, dst) @ h


def colour_jitter(img: np.ndarray, rng: np.random.Generator, j: float) -> np.ndarray:
    x = img.astype(np.float32)
    x = (x - x.mean()) * (1 + rng.uniform(-j, j)) + x.mean() * (1 + rng.uniform(-j, j))
    x = x * (1 + rng.uniform(-j / 2, j / 2, 3)).astype(np.float32)
    return np.clip(x, 0, 255).astype(np.uint8)


def warp_pair(img0_src: np.ndarray, img1_src: np.ndarray, rng: np.random.Generator,
              conf: WarpConf) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(image0, image1, H): image0 the central out_px crop of img0_src, image1 img1_src (the same
    ground, maybe another date) warped by a random homography; H maps image0 px to image1 px."""
    side = img0_src.shape[0]
    o = (side - conf.out_px) / 2.0
    crop = np.array([[1, 0, -o], [0, 1, -o], [0, 0, 1]], float)  # source px -> image0 px
    h_src = random_homography(rng, conf, side)  # source px -> image1 px
    im0 = cv2.warpPerspective(img0_src, crop, (conf.out_px, conf.out_px), flags=cv2.INTER_LINEAR)
    im1 = cv2.warpPerspective(img1_src, h_src, (conf.out_px, conf.out_px), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT)
    return (colour_jitter(im0, rng, conf.jitter), colour_jitter(im1, rng, conf.jitter),
            h_src @ np.linalg.inv(crop))


def map_crops(places: Sequence[pairs_mod.Place], n: int, conf: WarpConf, rng) -> list:
    """n lists of co-registered crops (one per date) of random places, at native gsd."""
    from mapdb import simulate

    out = []
    per = max(1, math.ceil(n / len(places)))
    for place in places:
        srcs = [simulate._open(d) for d in place.dates]
        try:
            work = simulate.working_crs(srcs[0])
            g = max(pairs_mod._native_gsd(s, work) for s in srcs)
            area = pairs_mod._area(srcs, work, place.frac, conf.crop_px * g * 0.75)
            if area is None:
                continue
            stretch = [simulate._stretch(s) for s in srcs]
            made = 0
            for _ in range(5 * per):
                if made >= per:
                    break
                spec = pairs_mod.TileSpec(rng.uniform(area[0], area[2]),
                                          rng.uniform(area[1], area[3]), g, conf.crop_px)
                pose, cam = spec.pose_camera(60.0)
                imgs = [simulate.render_frame(s, work, pose, cam, st)[0]
                        for s, st in zip(srcs, stretch)]
                if any(i is None for i in imgs):
                    continue
                out.append([np.clip(np.rint(i), 0, 255).astype(np.uint8) for i in imgs])
                made += 1
        finally:
            for s in srcs:
                s.close()
    return out[:n] if len(out) > n else out


def correspondences(h: np.ndarray, size: int, stride: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Cell centres of image 0 (stride-8 grid) that land inside image 1 under H, and where:
    (idx (N,) flat cell index in image 0, xy1 (N, 2) px in image 1)."""
    n = size // stride
    ys, xs = np.mgrid[0:n, 0:n]
    p0 = np.stack([(xs.ravel() + 0.5) * stride, (ys.ravel() + 0.5) * stride, np.ones(n * n)])
    q = h @ p0
    xy1 = (q[:2] / q[2]).T
    m = 4  # stay a few px inside (bilinear sampling at the border reads padding)
    keep = (xy1[:, 0] >= m) & (xy1[:, 0] < size - m) & (xy1[:, 1] >= m) & (xy1[:, 1] < size - m)
    return np.flatnonzero(keep), xy1[keep]


def _to_tensor(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(img).permute(2, 0, 1).float().div(255.0)[None]


def pair_loss(model, im0: np.ndarray, im1: np.ndarray, h: np.ndarray, max_points: int = 256,
              temp: float = 0.2, rng: Optional[np.random.Generator] = None) -> dict:
    """XFeat's dual-softmax descriptor loss and reliability BCE on one warped pair.

    Returns {"loss", "desc", "rel" (tensors), "acc" (float: fraction of sampled cells whose
    nearest descriptor is the true one), "n" (int)}; n = 0 (and zero losses) when too few cells
    survive the warp."""
    size = im0.shape[0]
    idx, xy1 = correspondences(h, size)
    zero = torch.zeros((), requires_grad=False)
    if len(idx) < 8:
        return {"loss": zero, "desc": zero, "rel": zero, "acc": float("nan"), "n": 0}
    if len(idx) > max_points:
        sel = (rng or np.random.default_rng(0)).choice(len(idx), max_points, replace=False)
        idx, xy1 = idx[sel], xy1[sel]
    f0, _, r0 = model(_to_tensor(im0))
    f1, _, _ = model(_to_tensor(im1))
    d0 = F.normalize(f0.flatten(2)[0, :, torch.from_numpy(idx)].t(), dim=1)  # (N, 64)
    grid = torch.from_numpy(xy1 / size * 2 - 1).float().view(1, 1, -1, 2)
    d1 = F.normalize(F.grid_sample(f1, grid, mode="bilinear", align_corners=False)[0, :, 0].t(),
                     dim=1)
    sim = d0 @ d1.t() / temp
    target = torch.arange(len(idx))
    desc = 0.5 * (F.cross_entropy(sim, target) + F.cross_entropy(sim.t(), target))
    with torch.no_grad():
        correct = (sim.argmax(dim=1) == target).float()
    rel_pred = r0.flatten(2)[0, 0, torch.from_numpy(idx)].clamp(1e-6, 1 - 1e-6)
    rel = F.binary_cross_entropy(rel_pred, correct)
    return {"loss": desc + rel, "desc": desc, "rel": rel, "acc": float(correct.mean()),
            "n": int(len(idx))}


@dataclass(frozen=True)
class FineTrainConf:
    steps: int = 200
    minutes: Optional[float] = None
    lr: float = 1e-5  # small: the official weights are already good
    epoch_steps: int = 50
    seed: int = 0
    keep: str = "best"  # "best": the weights at the best validation NN accuracy; "last"
    train: str = "all"  # "all" (but the keypoint head and fine MLP) or "heads" (`learns`)

    def __post_init__(self) -> None:
        if self.keep not in ("best", "last"):
            raise ValueError(f"keep={self.keep!r}: valid values are 'best', 'last'")
        if self.train not in ("all", "heads"):
            raise ValueError(f"train={self.train!r}: valid values are 'all', 'heads'")


def make_pairs(crops: list, n: int, conf: WarpConf, rng) -> list:
    """n (image0, image1, H) warped pairs, cross-date with probability conf.cross_date."""
    out = []
    for k in range(n):
        c = crops[k % len(crops)]
        a = int(rng.integers(len(c)))
        b = a if len(c) < 2 or rng.random() >= conf.cross_date else \
            int(rng.choice([i for i in range(len(c)) if i != a]))
        out.append(warp_pair(c[a], c[b], rng, conf))
    return out


def evaluate(model, val: list) -> dict:
    """Mean nearest-descriptor accuracy and dual-softmax loss over warped pairs (no grad)."""
    accs, losses = [], []
    with torch.no_grad():
        for im0, im1, h in val:
            r = pair_loss(model, im0, im1, h)
            if r["n"]:
                accs.append(r["acc"])
                losses.append(float(r["desc"]))
    return {"pairs": len(accs), "nn_accuracy": float(np.mean(accs)) if accs else float("nan"),
            "desc_loss": float(np.mean(losses)) if losses else float("nan")}


FROZEN = ("keypoint_head", "fine_matcher")  # no teacher here for either
HEADS = ("block_fusion", "heatmap_head")  # what `train="heads"` trains: descriptors, reliability


def learns(name: str, train: str = "all") -> bool:
    """Whether parameter `name` is trained: every one but the keypoint head's and the fine
    MLP's (`train="all"`), or only the descriptor fusion and reliability heads over a frozen
    backbone (`"heads"`)."""
    if name.startswith(FROZEN):
        return False
    return train == "all" or name.startswith(HEADS)


def trainable(model, train: str = "all") -> list:
    return [p for n, p in model.named_parameters() if learns(n, train)]


def train(model, train_pairs: list, val_pairs: list, conf: FineTrainConf,
          log: Optional[Callable[[dict], None]] = None) -> list[dict]:
    """Adam on the pair loss, one pair per step (cycled in a seeded order); BatchNorm stays in
    eval mode. Logs (and passes to `log`) the mean loss and `evaluate` every epoch_steps. With
    validation pairs and `conf.keep == "best"` the model ends with the weights of the best
    validation NN accuracy (step 0, the official weights, included); the log entry of that step
    says `"kept": true`."""
    torch.manual_seed(conf.seed)
    rng = np.random.default_rng(conf.seed)
    model.eval()
    for n, p in model.named_parameters():
        p.requires_grad_(learns(n, conf.train))
    opt = torch.optim.Adam(trainable(model, conf.train), lr=conf.lr)
    t0 = time.perf_counter()
    entries: list[dict] = []
    best = Best()

    def record(step: int, losses: list) -> None:
        e = {"step": step, "seconds": round(time.perf_counter() - t0, 1),
             "train_loss": float(np.mean(losses)) if losses else None,
             "val": evaluate(model, val_pairs) if val_pairs else None}
        if e["val"] is not None and conf.keep == "best":
            e["best"] = best.offer(step, e["val"]["nn_accuracy"], model)
        emit(entries, e, log)

    record(0, [])
    order = rng.permutation(len(train_pairs))

    def one(step: int) -> Optional[float]:
        im0, im1, h = train_pairs[order[(step - 1) % len(order)]]
        r = pair_loss(model, im0, im1, h, rng=rng)
        if not r["n"]:
            return None
        opt.zero_grad()
        r["loss"].backward()
        opt.step()
        return float(r["loss"].detach())

    optimise(one, record, conf.steps, conf.epoch_steps, conf.minutes, t0)
    if conf.keep == "best" and best.state is None:
        logger.warning("no validation accuracy to pick a step by (give --val): kept the last step")
    if best.state is not None:
        best.restore(model)
        for e in entries:
            e["kept"] = e["step"] == best.step
        logger.info("kept the weights of step %d (validation NN accuracy %.3f)", best.step,
                    best.score)
    for p in model.parameters():
        p.requires_grad_(False)
    return entries
