"""GeoEmbed V3 aerial tile encoder (ResNet-18, 256-d descriptor) in torch, read from its npz.

The geoembed package runs on NetCL (OpenCL, or a slow NumPy fallback); we only read its `v3.npz`
and rebuild the network in torch. Architecture (geoembed/arch.py `TileEncoderV3`): a CIFAR-style
ResNet-18 (3x3 stride-1 stem, no max-pool; base 64, so the trunk is 512 channels at stride 8),
4x4 average pooling of the trunk, flatten (C-major), Linear 8192 -> 256, L2 normalisation.
Input: a 128 px RGB tile in [-1, 1] (PIL bilinear resize, (x/255 - 0.5)/0.5).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Dict, Optional, Union

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from mapdb import weights as weights_mod
from mapdb.errors import InputError, WeightsError
from mapdb.models.pooling import cell_weights, gem

logger = logging.getLogger(__name__)

Device = Union[str, torch.device]
IN_SIZE = 128  # the descriptor's native input side in pixels
TRUNK_STRIDE = 8  # trunk cell size in pixels of the 128 px input
BN_EPS = 1e-5  # NetCL BatchNorm2d default


def _bn(c: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(c, eps=BN_EPS)


class BasicBlock(nn.Module):
    """ResNet basic block; `short` (1x1 conv + BN) when the shape changes."""

    def __init__(self, in_c: int, out_c: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_c, out_c, 3, stride=stride, padding=1, bias=False)
        self.bn1 = _bn(out_c)
        self.conv2 = nn.Conv2d(out_c, out_c, 3, stride=1, padding=1, bias=False)
        self.bn2 = _bn(out_c)
        self.short: Optional[nn.Sequential] = None
        if stride != 1 or in_c != out_c:
            self.short = nn.Sequential(nn.Conv2d(in_c, out_c, 1, stride=stride, bias=False),
                                       _bn(out_c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.bn1(self.conv1(x)))
        h = self.bn2(self.conv2(h))
        return F.relu(h + (self.short(x) if self.short is not None else x))


class ResNet18(nn.Module):
    """CIFAR/NAIP-style ResNet-18: 3x3 stride-1 stem, no max-pool, output stride 8."""

    def __init__(self, base: int = 64) -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, base, 3, stride=1, padding=1, bias=False), _bn(base),
                                  nn.ReLU(inplace=True))
        c = [base, base * 2, base * 4, base * 8]
        self.layer1 = nn.Sequential(BasicBlock(c[0], c[0], 1), BasicBlock(c[0], c[0], 1))
        self.layer2 = nn.Sequential(BasicBlock(c[0], c[1], 2), BasicBlock(c[1], c[1], 1))
        self.layer3 = nn.Sequential(BasicBlock(c[1], c[2], 2), BasicBlock(c[2], c[2], 1))
        self.layer4 = nn.Sequential(BasicBlock(c[2], c[3], 2), BasicBlock(c[3], c[3], 1))
        self.out_dim = c[3]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layer4(self.layer3(self.layer2(self.layer1(self.stem(x)))))


class TileEncoderV3(nn.Module):
    """ResNet-18 trunk + 4x4 pooled Linear head -> 256-d unit descriptor of a 128 px tile."""

    def __init__(self, embed_dim: int = 256, base: int = 64, pool_size: int = 4) -> None:
        super().__init__()
        self.bb = ResNet18(base)
        self.pool_size = pool_size
        self.fc = nn.Linear(self.bb.out_dim * pool_size * pool_size, embed_dim)
        self.embed_dim = embed_dim

    def head(self, trunk: torch.Tensor) -> torch.Tensor:
        """(B, 512, h, w) trunk -> (B, 256) L2-normalised descriptor (pool kernel as in arch.py)."""
        kh, kw = trunk.shape[2] // self.pool_size, trunk.shape[3] // self.pool_size
        pooled = F.avg_pool2d(trunk, kernel_size=(kh, kh), stride=(kw, kw))
        return F.normalize(self.fc(pooled.flatten(1)), dim=1, eps=1e-8)

    def forward(self, x: torch.Tensor) -> Dict[str, torch.Tensor]:
        """x: (B, 3, 128, 128) float in [-1, 1].

        Returns
            trunk:      (B, 512, 16, 16) layer4 features (stride 8)
            descriptor: (B, 256) L2-normalised
        """
        trunk = self.bb(x)
        return {"trunk": trunk, "descriptor": self.head(trunk)}


def _torch_state_from_npz(data: Dict[str, np.ndarray]) -> Dict[str, torch.Tensor]:
    """npz keys (bb.*, fc.*) -> TileEncoderV3 state dict; NetCL Linear weights are (in, out)."""
    state: Dict[str, torch.Tensor] = {}
    for key, arr in data.items():
        if key in ("embed_dim", "base_channels", "pool_size"):
            continue
        t = torch.from_numpy(np.ascontiguousarray(arr))
        if key == "fc.weight":
            t = t.t().contiguous()
        state[key] = t
    return state


def _read_npz(path: Path) -> Dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files}
    except Exception as exc:  # zip / format errors come in many types
        raise WeightsError(f"{path}: not a readable geoembed npz ({exc}); reinstall "
                           "geoembed==1.1.2 or pass the right --weights") from None


def encoder_from_npz(path: Path) -> TileEncoderV3:
    """A V3 encoder strictly loaded from a geoembed npz: every key and shape must match."""
    data = _read_npz(path)
    try:
        model = TileEncoderV3(int(data["embed_dim"][0]), int(data.get("base_channels", [64])[0]),
                              int(data.get("pool_size", [4])[0]))
    except KeyError:
        raise WeightsError(f"{path}: no embed_dim entry, not a geoembed V3 checkpoint") from None
    state = _torch_state_from_npz(data)
    own = {k: v for k, v in model.state_dict().items() if not k.endswith("num_batches_tracked")}
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    bad = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
    if missing or unexpected or bad:
        raise WeightsError(f"{path}: does not match the geoembed V3 encoder (missing "
                           f"{missing[:3]}, unexpected {unexpected[:3]}, shape mismatch "
                           f"{bad[:3]}); supply v3.npz from geoembed==1.1.2")
    model.load_state_dict(state, strict=False)  # only num_batches_tracked (not in the npz) is left
    return model


def load_encoder(pretrained: bool = True, weights: Optional[Path] = None,
                 device: Device = "cpu") -> TileEncoderV3:
    """The bare V3 encoder in eval mode: npz weights (sha256-checked) strictly loaded, or random."""
    if not pretrained:
        return TileEncoderV3().eval().to(device)
    path = weights_mod.find("geoembed_v3", weights)
    model = encoder_from_npz(path)
    logger.debug("geoembed v3 weights from %s", path)
    return model.eval().to(device)


def to_input(images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(B, 3, H, W) [0, 1] -> resized to `size` and mapped to [-1, 1] as geoembed expects.

    Antialiased bilinear approximates PIL's BILINEAR resize used by geoembed's preprocessing.
    """
    if tuple(images.shape[-2:]) != tuple(size):
        images = F.interpolate(images, size=size, mode="bilinear", align_corners=False,
                               antialias=True)
    return (images - 0.5) / 0.5


class GeoEmbedBackbone(nn.Module):
    """GeoEmbed V3 as a mapdb backbone.

    dense: the 512-d trunk of the image resized by the factor that puts trunk cells at 16 input
           pixels (x0.5: trunk stride 8 -> 16), L2-normalised per cell.
    global, by conf `global_pool`:
        "descriptor": the 256-d V3 descriptor of the image resized to 128 x 128 (what geoembed
                      was trained for; the same pass as the dense one for 256 px inputs)
        "gem":        GeM (exponent `p`) of the L2-normalised dense cells, 512-d; much better on
                      the retrieval probe (benchmarks/retrieval_probe.md) and one pass for any size
    """

    default_conf = {"global_pool": "descriptor", "p": 6.0}
    name = "geoembed"
    dense_dim = 512
    dense_stride = 16

    def __init__(self, encoder: TileEncoderV3, conf: Optional[dict] = None) -> None:
        super().__init__()
        self.conf = {**self.default_conf, **(conf or {})}
        if self.conf["global_pool"] not in ("descriptor", "gem"):
            raise InputError(f"geoembed global_pool must be 'descriptor' or 'gem', "
                             f"got {self.conf['global_pool']!r}")
        self.encoder = encoder
        self.global_dim = encoder.embed_dim if self.conf["global_pool"] == "descriptor" else 512

    def extract(self, images: torch.Tensor,
                mask: Optional[torch.Tensor] = None) -> Dict[str, torch.Tensor]:
        """images: (B, 3, H, W) float in [0, 1], H, W >= 16; mask (B, H, W): the pixels the
        "gem" global descriptor pools (None: all; the network's own descriptor sees everything).

        Returns
            global: (B, global_dim) L2-normalised (256 for "descriptor", 512 for "gem")
            dense:  (B, 512, H // 16, W // 16) trunk features, L2-normalised per cell
        """
        h, w = images.shape[-2:]
        if h < 16 or w < 16:
            raise InputError(f"geoembed backbone needs images of at least 16x16 px, got {h}x{w}")
        hd, wd = h // 16, w // 16
        # the dense pass sees the image cropped to whole 16 px cells and halved, so that a trunk
        # cell (8 px of its input) covers 16 input pixels
        scale = TRUNK_STRIDE / self.dense_stride
        dense_in = (int(hd * 16 * scale), int(wd * 16 * scale))
        cropped = images[..., : hd * 16, : wd * 16]
        desc: Optional[torch.Tensor] = None
        if dense_in == (IN_SIZE, IN_SIZE) and (h, w) == (hd * 16, wd * 16):
            out = self.encoder(to_input(images, (IN_SIZE, IN_SIZE)))
            trunk, desc = out["trunk"], out["descriptor"]
        else:
            trunk = self.encoder.bb(to_input(cropped, dense_in))
        dense = F.normalize(trunk, dim=1)
        if self.conf["global_pool"] == "gem":
            weight = None if mask is None else cell_weights(mask, 16, dense.shape[-2:])
            glob = F.normalize(gem(dense, float(self.conf["p"]), weight=weight), dim=1)
        else:
            if desc is None:
                desc = self.encoder(to_input(images, (IN_SIZE, IN_SIZE)))["descriptor"]
            glob = desc
        return {"global": glob, "dense": dense}

    def forward(self, images: torch.Tensor,
                mask: Optional[torch.Tensor] = None) -> Dict[str, torch.Tensor]:
        return self.extract(images, mask)


def load(pretrained: bool = True, weights: Optional[Path] = None, device: Device = "cpu",
         **conf: Any) -> GeoEmbedBackbone:
    """GeoEmbed V3 backbone in eval mode on `device` (random init with pretrained=False).

    `conf` overrides GeoEmbedBackbone.default_conf (global_pool, p).
    """
    unknown = sorted(set(conf) - set(GeoEmbedBackbone.default_conf))
    if unknown:
        raise InputError(f"unknown geoembed backbone option(s) {unknown}; "
                         f"known: {sorted(GeoEmbedBackbone.default_conf)}")
    return GeoEmbedBackbone(load_encoder(pretrained, weights, device), conf).eval()


load_backbone = load
