"""Backbone presets and batched extraction of global + dense features (pack tiles, query frames).

PRESETS maps a preset name to how its backbone is built. Keys of a preset:
    backbone:  model file name, `mapdb/models/<backbone>.py`
    loader:    function of that module returning the backbone nn.Module (`extract` convention of
               DESIGN.md); called as loader(pretrained=, weights=, device=, **conf)
    conf:      keyword arguments of the loader (architecture variant, pooling)
    weights:   `mapdb.weights` registry name of its weights file (recorded in the pack manifest)

DEFAULT_PRESET is "xfeat", from benchmarks/retrieval_probe.md (LEVIR Austin: 196 tiles of date A
at half overlap; 320 seeded 256 px crops of date B as cross-date queries; a hit is a tile centre
within 128 px of the query centre):
  - The issue's numbers (geoembed R@1 0.14 / R@5 0.48, XFeat GeM 0.48 / 0.87 across dates) were
    not reproduced under this protocol: plain XFeat GeM (p=3) gets 0.32 / 0.61 and the geoembed
    V3 256-d descriptor 0.36 / 0.59 (0.62 / 0.81 same-date: its descriptor is weak even without
    a date gap).
  - Pooling matters more than the network: two-sided GeM (p=6, L2-normalised cells) lifts XFeat
    to 0.46 / 0.73 (R@10 0.83; same-date 0.98 / 1.00); GeM of geoembed's L2-normalised trunk
    reaches 0.55 / 0.80 (same-date 1.00 / 1.00).
  - geoembed is the more accurate preset at R@1/R@5, but the gap closes by R@10 (0.83 vs 0.84),
    which is what matters since retrieval hands top-k candidates to geometric verification. Per
    256 px tile geoembed costs 9-13x the CPU time of XFeat (~250 vs 19-28 ms, one thread) and
    stores 8x larger dense features (512-d vs 64-d: 256 vs 32 KiB per tile in float16), which
    also multiplies the coarse matcher's 4D correlation cost; XFeat is already loaded for fine
    matching. So the cheap preset is the default and "geoembed" is the accuracy option.
DINOv2 presets need user-supplied weights (none ship with an installable package).
"""

from __future__ import annotations

import importlib
import logging
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Tuple, Union

import numpy as np
import torch
import torch.nn as nn

from mapdb import weights as weights_mod
from mapdb.errors import InputError

logger = logging.getLogger(__name__)

PRESETS: Dict[str, Dict[str, Any]] = {
    "xfeat": {
        "backbone": "xfeat",
        "loader": "load_backbone",
        # two-sided GeM (p=6) of L2-normalised stride-8 features: global 128-d, dense 64-d
        "conf": {"p": 6.0, "local_norm": True, "two_sided": True},
        "weights": "xfeat",
    },
    "geoembed": {
        "backbone": "geoembed",
        "loader": "load",
        # global: GeM p=6 of the L2-normalised 512-d trunk (beats the 256-d V3 descriptor on
        # the probe); dense: the same trunk at stride 16
        "conf": {"global_pool": "gem", "p": 6.0},
        "weights": "geoembed_v3",
    },
    "dinov2_s14": {
        "backbone": "dinov2",
        "loader": "load",
        "conf": {"arch": "vits14"},  # ViT-S/14, 384-d
        "weights": "dinov2_vits14",
    },
    "dinov2_b14": {
        "backbone": "dinov2",
        "loader": "load",
        "conf": {"arch": "vitb14"},  # ViT-B/14, 768-d
        "weights": "dinov2_vitb14",
    },
}
DEFAULT_PRESET = "xfeat"

Images = Union[Sequence[np.ndarray], np.ndarray]


def get_preset(preset: str) -> Dict[str, Any]:
    if preset not in PRESETS:
        raise InputError(f"unknown preset {preset!r}; choose one of: {', '.join(PRESETS)}")
    return PRESETS[preset]


def check_device(device: str) -> None:
    """One InputError line when torch cannot use `device` (e.g. cuda on a CPU-only build),
    instead of torch's assertion deep inside the first `.to(device)`."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise InputError(f"--device {device}: not a torch device ({exc}); use cpu or cuda") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"--device {device}: CUDA is not available here (torch "
                             f"{torch.__version__}, built with CUDA {torch.version.cuda}); use "
                             f"--device cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise InputError(f"--device {device}: this machine has {torch.cuda.device_count()} "
                             f"CUDA device(s)")
    elif dev.type not in ("cpu",):
        raise InputError(f"--device {device}: mapdb runs on cpu or cuda")


def load_backbone(preset: str, weights: Optional[Path] = None, device: str = "cpu",
                  pretrained: bool = True) -> Tuple[nn.Module, Dict[str, Any]]:
    """Build the preset's backbone in eval mode on `device` and describe it for the manifest.

    Returns (model, info) with info keys: preset, backbone, weights_name, weights_sha256 (None with
    pretrained=False), global_dim, dense_dim, dense_stride.
    """
    check_device(device)
    spec = get_preset(preset)
    module = importlib.import_module(f"mapdb.models.{spec['backbone']}")
    loader = getattr(module, spec["loader"])
    model = loader(pretrained=pretrained, weights=weights, device=device, **spec["conf"])
    sha = None
    if pretrained:
        sha = weights_mod.file_sha256(weights_mod.find(spec["weights"], weights))
    info = {
        "preset": preset,
        "backbone": spec["backbone"],
        "weights_name": spec["weights"],
        "weights_sha256": sha,
        "global_dim": int(model.global_dim),
        "dense_dim": int(model.dense_dim),
        "dense_stride": int(model.dense_stride),
    }
    logger.info("backbone %s (%s) on %s, weights %s", preset, spec["backbone"], device,
                (sha or "random init")[:12])
    return model, info


def to_tensor(images: Images, device: Union[str, torch.device] = "cpu") -> torch.Tensor:
    """(B, H, W, 3) uint8 RGB (array or list of equal-size arrays) -> (B, 3, H, W) in [0, 1]."""
    arr = images if isinstance(images, np.ndarray) else np.stack(list(images))
    if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
        raise InputError(f"images must be (B, H, W, 3) uint8 RGB, got {arr.shape} {arr.dtype}")
    t = torch.from_numpy(np.ascontiguousarray(arr)).to(device)
    return t.permute(0, 3, 1, 2).float().div_(255.0)


def extract_batch(model: nn.Module, images: Images,
                  device: Union[str, torch.device] = "cpu",
                  masks: Optional[np.ndarray] = None) -> Dict[str, np.ndarray]:
    """Run the backbone on a batch of equal-size RGB images; `masks` (B, H, W) bool: the pixels
    each global descriptor pools (a frame's valid area inside its padded crop; None: all).

    Returns
        global: (B, D) float32, L2-normalised
        dense:  (B, H // 16, W // 16, C) float16, L2-normalised per cell (channels last, as packed)
    """
    if not isinstance(images, np.ndarray) and len(images) == 0:
        return {"global": np.zeros((0, model.global_dim), np.float32),
                "dense": np.zeros((0, 0, 0, model.dense_dim), np.float16)}
    with torch.inference_mode():
        if masks is None:
            out = model.extract(to_tensor(images, device))
        else:
            out = model.extract(to_tensor(images, device),
                                torch.from_numpy(np.ascontiguousarray(masks, bool)).to(device))
        glob = out["global"].float().cpu().numpy()
        dense = out["dense"].permute(0, 2, 3, 1).float().cpu().numpy()
    return {"global": glob.astype(np.float32), "dense": dense.astype(np.float16)}


def set_threads(n: Optional[int]) -> int:
    """Size every compute pool (torch, OpenCV, faiss, OpenBLAS) to `n` threads; None: mapdb's
    default (the cores it may use minus one, see mapdb.threads). Returns the count."""
    from mapdb import threads

    if n is not None and int(n) < 1:
        raise InputError(f"--threads must be >= 1, got {n}")
    return threads.apply(n)


def threads_in_use() -> Optional[int]:
    from mapdb import threads

    return threads.in_use()
