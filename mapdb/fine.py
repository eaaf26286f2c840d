"""Lightweight fine matching (paper Sec. III-C): XFeat keypoints in regions A/B, mutual nearest
neighbours, USAC/MAGSAC homography.

Detection follows the paper: the 65-way keypoint logits become a full-resolution heatmap K (softmax,
dustbin dropped, 8x8 pixel shuffle), the reliability map R is bilinearly upsampled, and a pixel is a
keypoint where K*R > sigma and it is the maximum of its nms_px window; the top_k best are kept and
described by interpolating the L2-normalised stride-8 features as the official XFeat does.
Coordinates are (x, y) pixels of the input image (pixel centres at integers).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, Mapping, Optional, Sequence, Tuple, Union

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from mapdb.config import Conf, option
from mapdb.errors import InputError
from mapdb.localize import project
from mapdb.models.pooling import pad_to_multiple

logger = logging.getLogger(__name__)

PxBox = Tuple[float, float, float, float]  # (x0, y0, x1, y1) pixels, x1/y1 exclusive
Image = Union[np.ndarray, torch.Tensor]

_RANSAC = {
    "usac_magsac": "USAC_MAGSAC",
    "usac_accurate": "USAC_ACCURATE",
    "usac_default": "USAC_DEFAULT",
    "ransac": "RANSAC",
    "lmeds": "LMEDS",
}


@dataclass(frozen=True)
class FineConf(Conf):
    """Fine matching options (frozen, validated once: `FineConf.from_dict`)."""

    _name = "fine conf"
    threshold: float = option(0.01, "sigma on K*R (heatmap x reliability); 0.05 left too few on "
                              "real data", min=0)
    top_k: int = option(2048, "keypoints kept per image, best K*R first", min=1,
                       max=65536)
    nms_px: int = option(5, "max-pool window of the non-maximum suppression, pixels (odd)", min=1,
                        max=99)
    detect_on: str = option("kr", "'kr': NMS + sigma on K*R (paper); 'k': on K, ranked by K*R "
                            "(official XFeat)", choices=("kr", "k"))
    border_px: int = option(4, "drop keypoints this close to a padded or cropped edge", min=0,
                           max=256)
    min_cossim: float = option(0.0, "mutual-NN pairs need a descriptor cosine above this (-1: no "
                               "check)", min=-1, max=1)
    ransac: str = option("usac_magsac", "robust homography estimator", choices=tuple(_RANSAC))
    ransac_px: float = option(4.0, "inlier reprojection threshold, pixels of image 1", min=0,
                              min_open=True)
    refine_px: float = option(3.0, "least-squares refits on matches within this many px (0: off)",
                              min=0)
    confidence: float = option(0.999, "RANSAC confidence", min=0, max=1, min_open=True,
                               max_open=True)
    max_iters: int = option(10000, "RANSAC iterations", min=1, max=1_000_000)
    max_scale: float = option(8.0, "reject homographies scaling areas by more than this (or "
                              "1/this)", min=1)
    max_cond: float = option(1e7, "reject numerically degenerate homographies (condition "
                             "number)", min=1)


DEFAULT = FineConf()
ConfLike = Union[FineConf, Mapping[str, Any], None]


def _conf(conf: ConfLike) -> FineConf:
    return FineConf.coerce(conf)


def _empty() -> dict:
    return {"keypoints": np.zeros((0, 2), np.float32), "scores": np.zeros((0,), np.float32),
            "descriptors": np.zeros((0, 64), np.float32)}


def keypoint_heatmap(kpt_logits: torch.Tensor) -> torch.Tensor:
    """(B, 65, h, w) logits -> (B, 1, 8h, 8w) per-pixel keypoint probability (dustbin dropped)."""
    return F.pixel_shuffle(torch.softmax(kpt_logits, dim=1)[:, :64], 8)


def _interpolate(feats: torch.Tensor, xy: torch.Tensor, hw: Tuple[int, int],
                 mode: str) -> torch.Tensor:
    """Sample (1, C, h, w) at (N, 2) pixel positions of an (H, W) image -> (N, C).

    Uses the official XFeat InterpolateSparse2d normalisation (x / (W-1), align_corners=False)
    because its descriptors were trained and matched that way.
    """
    h, w = hw
    grid = 2.0 * xy / torch.tensor([w - 1, h - 1], dtype=xy.dtype, device=xy.device) - 1.0
    out = F.grid_sample(feats, grid.view(1, 1, -1, 2).to(feats.dtype), mode=mode,
                        align_corners=False)
    return out[0, :, 0].t()


def _clip_box(box: Optional[Sequence[float]], w: int, h: int) -> Tuple[int, int, int, int]:
    if box is None:
        return (0, 0, w, h)
    if len(box) != 4:
        raise InputError(f"a region is (x0, y0, x1, y1) pixels, got {box!r}")
    x0, y0 = max(0, int(math.floor(box[0]))), max(0, int(math.floor(box[1])))
    x1, y1 = min(w, int(math.ceil(box[2]))), min(h, int(math.ceil(box[3])))
    return (x0, y0, max(x0, x1), max(y0, y1))


@torch.no_grad()
def detect_from_outputs(feats: torch.Tensor, kpt_logits: torch.Tensor, reliability: torch.Tensor,
                        image_hw: Tuple[int, int], conf: ConfLike = None,
                        region: Optional[PxBox] = None) -> dict:
    """Keypoints from one XFeat forward pass of a (padded) image.

    feats (1, 64, Hp/8, Wp/8), kpt_logits (1, 65, Hp/8, Wp/8), reliability (1, 1, Hp/8, Wp/8) of
    an image padded to (Hp, Wp); image_hw (H, W) is its valid part (top-left). Only keypoints in
    `region` (x0, y0, x1, y1) px (default the valid image) and `border_px` inside the valid image
    are kept. Returns numpy keypoints (N, 2) float32 x, y px, scores (N,) float32 K*R descending,
    descriptors (N, 64) float32 L2-normalised; N may be 0.
    """
    conf = _conf(conf)
    if feats.dim() != 4 or feats.shape[0] != 1:
        raise InputError(f"detect_from_outputs takes one image's outputs, got {tuple(feats.shape)}")
    hp, wp = kpt_logits.shape[-2] * 8, kpt_logits.shape[-1] * 8
    h, w = int(image_hw[0]), int(image_hw[1])
    if h > hp or w > wp:
        raise InputError(f"image_hw {image_hw} is larger than the network input {(hp, wp)}")
    k = keypoint_heatmap(kpt_logits.float())
    r = F.interpolate(reliability.float(), size=(hp, wp), mode="bilinear", align_corners=False)
    score = (k * r)[0, 0]
    det = score if conf.detect_on == "kr" else k[0, 0]
    nms = int(conf.nms_px)
    peak = _max_filter(det, nms)
    keep = (det == peak) & (det > float(conf.threshold))
    # valid window: region, inside the image, away from its edges (padding or crop artefacts)
    x0, y0, x1, y1 = _clip_box(region, w, h)
    b = int(conf.border_px)
    mask = torch.zeros_like(keep)
    mask[max(y0, b):max(0, min(y1, h - b)), max(x0, b):max(0, min(x1, w - b))] = True
    ys, xs = torch.nonzero(keep & mask, as_tuple=True)
    if len(xs) == 0:
        return _empty()
    s = score[ys, xs]
    order = torch.argsort(s, descending=True)[: int(conf.top_k)]
    xy = torch.stack([xs[order], ys[order]], dim=1).to(torch.float32)
    desc = _interpolate(F.normalize(feats.float(), dim=1), xy, (hp, wp), "bicubic")
    desc = F.normalize(desc, dim=1)
    return {"keypoints": xy.cpu().numpy(), "scores": s[order].cpu().numpy().astype(np.float32),
            "descriptors": desc.cpu().numpy().astype(np.float32)}


def _max_filter(x: torch.Tensor, size: int) -> torch.Tensor:
    """size x size running maximum of a 2-D map (NMS). On CPU, OpenCV's dilation gives the same
    result about 100x faster than torch's stride-1 max_pool2d."""
    if x.device.type == "cpu" and x.dtype == torch.float32:
        kernel = np.ones((size, size), np.uint8)
        return torch.from_numpy(cv2.dilate(np.ascontiguousarray(x.numpy()), kernel))
    return F.max_pool2d(x[None, None], size, stride=1, padding=size // 2)[0, 0]


def _to_tensor(image: Image) -> torch.Tensor:
    """(H, W, 3) / (H, W) uint8 array or (1, C, H, W) / (C, H, W) tensor -> (1, C, H, W), [0, 1]."""
    if isinstance(image, np.ndarray):
        if image.ndim == 2:
            image = image[..., None]
        if image.ndim != 3 or image.shape[2] not in (1, 3):
            raise InputError(f"images are (H, W, 3) or (H, W) arrays, got {image.shape}")
        x = torch.from_numpy(np.array(image, copy=True)).permute(2, 0, 1)[None]
        return x.float() / 255.0 if image.dtype == np.uint8 else x.float()
    if torch.is_tensor(image):
        x = image[None] if image.dim() == 3 else image
        if x.dim() != 4 or x.shape[0] != 1:
            raise InputError(f"image tensors are (1, C, H, W), got {tuple(image.shape)}")
        return x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
    raise InputError(f"unsupported image type {type(image).__name__}")


def _grow32(lo: int, hi: int, size: int) -> Tuple[int, int]:
    """Grow [lo, hi) to a multiple of 32 using real image pixels where there are some."""
    n = min(size, hi - lo + (-(hi - lo)) % 32)
    hi2 = min(size, lo + n)
    return max(0, hi2 - n), hi2


def _model_device(model: torch.nn.Module) -> torch.device:
    p = next(model.parameters(), None)
    return p.device if p is not None else torch.device("cpu")


@torch.no_grad()
def detect(model: torch.nn.Module, image: Image, conf: ConfLike = None,
           region: Optional[PxBox] = None) -> dict:
    """XFeat keypoints of `image`, restricted to `region` (x0, y0, x1, y1) px when given.

    image: (H, W, 3) uint8 RGB ndarray (or gray (H, W)), or a (1, 3, H, W) float tensor in [0, 1].
    With a region only that crop (grown to a multiple of 32 with real neighbouring pixels where
    possible) goes through the network. Returns `detect_from_outputs`'s dict with keypoints in
    the input image's pixel coordinates.
    """
    conf = _conf(conf)
    x = _to_tensor(image)
    h, w = x.shape[-2:]
    rx0, ry0, rx1, ry1 = _clip_box(region, w, h)
    if rx1 - rx0 < 1 or ry1 - ry0 < 1:
        return _empty()
    cx0, cx1 = _grow32(rx0, rx1, w)
    cy0, cy1 = _grow32(ry0, ry1, h)
    crop = x[..., cy0:cy1, cx0:cx1]
    dev = _model_device(model)
    feats, logits, rel = model(pad_to_multiple(crop, 32).to(dev))
    out = detect_from_outputs(feats, logits, rel, (cy1 - cy0, cx1 - cx0), conf,
                              region=(rx0 - cx0, ry0 - cy0, rx1 - cx0, ry1 - cy0))
    out["keypoints"] += np.array([cx0, cy0], np.float32)
    return out


def for_cpu_inference(model: torch.nn.Module) -> torch.nn.Module:
    """`model` (in place, eval mode) made faster to run on CPU: each Conv2d -> BatchNorm2d pair
    of a Sequential folded into one convolution, and the weights in channels-last memory format
    (oneDNN's fast path). Together ~40-50 % off an XFeat forward pass on one core, with the same
    keypoints and descriptors within float rounding. Not for training (the statistics are
    frozen into the weights)."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    model.eval()
    for mod in model.modules():
        if isinstance(mod, torch.nn.Sequential):
            for k in range(len(mod) - 1):
                if isinstance(mod[k], torch.nn.Conv2d) and isinstance(mod[k + 1],
                                                                      torch.nn.BatchNorm2d):
                    mod[k] = fuse_conv_bn_eval(mod[k], mod[k + 1])
                    mod[k + 1] = torch.nn.Identity()
    return model.to(memory_format=torch.channels_last)


def mutual_nn(d0: Union[np.ndarray, torch.Tensor], d1: Union[np.ndarray, torch.Tensor],
              min_cossim: float = DEFAULT.min_cossim) -> np.ndarray:
    """Mutual nearest neighbours of L2-normalised descriptors (N, D), (M, D) -> (K, 2) int64
    index pairs (i in d0, j in d1) with cosine > min_cossim (min_cossim <= -1: no check).

    One (N, M) product: i -> j is mutual when S[i, j] is also its column's maximum. A column
    maximum is a fast streaming reduction in numpy (an argmax down the columns, or a second
    product, is not), and numpy's BLAS product beat torch's single-threaded: about 3x faster at
    2000 x 5000 than the two-product version. A column tied between rows keeps its first row,
    as an argmax would.
    """
    a = _np32(d0)
    b = _np32(d1)
    if len(a) == 0 or len(b) == 0:
        return np.zeros((0, 2), np.int64)
    s = a @ b.T
    i = np.arange(len(a))
    j = s.argmax(axis=1)
    best = s[i, j]
    keep = best >= s.max(axis=0)[j]
    if min_cossim > -1:
        keep &= best > min_cossim
    i, j = i[keep], j[keep]
    first = np.sort(np.unique(j, return_index=True)[1])  # i ascending: the first row of a tie
    return np.stack([i[first], j[first]], axis=1).astype(np.int64)


def _np32(d: Union[np.ndarray, torch.Tensor]) -> np.ndarray:
    if torch.is_tensor(d):
        d = d.detach().cpu().numpy()
    return np.ascontiguousarray(d, dtype=np.float32)


def _ransac_flag(name: str) -> int:
    if name not in _RANSAC:
        raise InputError(f"unknown ransac {name!r}; known: {', '.join(_RANSAC)}")
    flag = getattr(cv2, _RANSAC[name], None)
    if flag is None:  # OpenCV < 4.5 has no USAC
        logger.warning("OpenCV %s lacks %s; using RANSAC", cv2.__version__, _RANSAC[name])
        flag = cv2.RANSAC
    return flag


def homography_ok(H: Optional[np.ndarray], max_scale: float = DEFAULT.max_scale,
                  max_cond: float = DEFAULT.max_cond) -> bool:
    """A usable homography: finite, orientation-preserving, area scale within [1/s, s], well
    conditioned (normalised so H[2,2] = 1)."""
    if H is None or H.shape != (3, 3) or not np.isfinite(H).all() or abs(H[2, 2]) < 1e-12:
        return False
    H = H / H[2, 2]
    det = float(np.linalg.det(H[:2, :2]))
    if not (1.0 / max_scale <= det <= max_scale):
        return False
    return bool(np.linalg.cond(H) < max_cond)


def estimate_homography(kp0: np.ndarray, kp1: np.ndarray,
                        conf: ConfLike = None) -> Tuple[Optional[np.ndarray], np.ndarray]:
    """Robust homography kp0 -> kp1 ((K, 2) px each); (None, all-False mask) when fewer than 4
    matches, estimation fails or the result is degenerate (see `homography_ok`)."""
    conf = _conf(conf)
    kp0 = np.asarray(kp0, np.float64).reshape(-1, 2)
    kp1 = np.asarray(kp1, np.float64).reshape(-1, 2)
    none = np.zeros(len(kp0), bool)
    if len(kp0) < 4 or len(kp0) != len(kp1):
        return None, none
    H, mask = cv2.findHomography(kp0, kp1, _ransac_flag(conf.ransac),
                                 ransacReprojThreshold=float(conf.ransac_px),
                                 maxIters=int(conf.max_iters),
                                 confidence=float(conf.confidence))
    if H is None or mask is None or not homography_ok(H, conf.max_scale, conf.max_cond):
        return None, none
    H = H / H[2, 2]
    if conf.refine_px > 0:
        H = _refine(H, kp0, kp1, float(conf.refine_px), conf)
        mask = np.linalg.norm(project(H, kp0) - kp1, axis=1) <= float(conf.ransac_px)
    mask = mask.reshape(-1).astype(bool)
    if mask.sum() < 4:
        return None, none
    return H, mask


def _refine(H: np.ndarray, kp0: np.ndarray, kp1: np.ndarray, px: float, conf: FineConf,
            iters: int = 3) -> np.ndarray:
    """Least-squares refits on the matches within `px` of the current H. MAGSAC's own inlier set
    runs wide (matches several px off at ransac_px=4); this measurably sharpened the centre
    projection on synthetic warps (median 1.0 -> 0.6 px)."""
    for _ in range(iters):
        inl = np.linalg.norm(project(H, kp0) - kp1, axis=1) <= px
        if inl.sum() < 8:
            break
        new, _ = cv2.findHomography(kp0[inl], kp1[inl], 0)
        if new is None or not homography_ok(new, conf.max_scale, conf.max_cond):
            break
        H = new / new[2, 2]
    return H


def match_pair(model: torch.nn.Module, img0: Image, img1: Image, conf: ConfLike = None,
               region0: Optional[PxBox] = None, region1: Optional[PxBox] = None) -> dict:
    """Detect in region0 of img0 and region1 of img1, mutual-NN match, robust homography.

    Returns H (3, 3) ndarray mapping img0 px -> img1 px or None, inliers (int), matches (int,
    mutual pairs), mkpts0 / mkpts1 (K, 2) float32 matched keypoints, inlier_mask (K,) bool,
    n0 / n1 keypoints detected in each image.
    """
    conf = _conf(conf)
    f0 = detect(model, img0, conf, region0)
    f1 = detect(model, img1, conf, region1)
    idx = mutual_nn(f0["descriptors"], f1["descriptors"], conf.min_cossim)
    mk0, mk1 = f0["keypoints"][idx[:, 0]], f1["keypoints"][idx[:, 1]]
    H, mask = estimate_homography(mk0, mk1, conf)
    logger.debug("fine: %d/%d keypoints, %d mutual, %d inliers", len(f0["keypoints"]),
                 len(f1["keypoints"]), len(idx), int(mask.sum()))
    return {"H": H, "inliers": int(mask.sum()), "matches": int(len(idx)), "mkpts0": mk0,
            "mkpts1": mk1, "inlier_mask": mask, "n0": int(len(f0["keypoints"])),
            "n1": int(len(f1["keypoints"]))}
