"""XFeat (Potje et al., CVPR 2024) re-implemented with the official state-dict keys.

`XFeatModel` is the official network layer for layer (same module names and indices, so the
official `xfeat.pt` loads strictly, its `fine_matcher` MLP included). `XFeatBackbone` wraps it in
the mapdb backbone convention (global GeM descriptor + stride-16 dense grid). Keypoint detection and
matching live in `mapdb/fine.py`; this file is only the network and its loaders.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Dict, Optional, Tuple, Union

import torch
import torch.nn as nn
import torch.nn.functional as F

from mapdb import weights as weights_mod
from mapdb.errors import InputError
from mapdb.models.pooling import cell_weights, gem, pad_to_multiple

logger = logging.getLogger(__name__)

Device = Union[str, torch.device]


class BasicLayer(nn.Module):
    """Conv2d -> BatchNorm (no affine) -> ReLU, as in the official model."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int = 3, stride: int = 1,
                 padding: int = 1, dilation: int = 1, bias: bool = False) -> None:
        super().__init__()
        self.layer = nn.Sequential(
            nn.Conv2d(in_ch, out_ch, kernel_size, padding=padding, stride=stride,
                      dilation=dilation, bias=bias),
            nn.BatchNorm2d(out_ch, affine=False),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layer(x)


def _fine_matcher() -> nn.Sequential:
    """The official 128 -> 64 offset-classifier MLP (indices must match the weights file)."""
    layers: list[nn.Module] = []
    dims = [128, 512, 512, 512, 512]
    for a, b in zip(dims[:-1], dims[1:]):
        layers += [nn.Linear(a, b), nn.BatchNorm1d(b, affine=False), nn.ReLU(inplace=True)]
    layers.append(nn.Linear(512, 64))
    return nn.Sequential(*layers)


def unfold2d(x: torch.Tensor, ws: int = 2) -> torch.Tensor:
    """(B, C, H, W) -> (B, C*ws*ws, H/ws, W/ws): each ws x ws window stacked into channels."""
    b, c, h, w = x.shape
    x = x.unfold(2, ws, ws).unfold(3, ws, ws).reshape(b, c, h // ws, w // ws, ws ** 2)
    return x.permute(0, 1, 4, 2, 3).reshape(b, -1, h // ws, w // ws)


class XFeatModel(nn.Module):
    """The XFeat network: backbone, pyramid fusion, reliability and keypoint heads, fine MLP."""

    def __init__(self) -> None:
        super().__init__()
        self.norm = nn.InstanceNorm2d(1)
        self.skip1 = nn.Sequential(nn.AvgPool2d(4, stride=4),
                                   nn.Conv2d(1, 24, 1, stride=1, padding=0))
        self.block1 = nn.Sequential(
            BasicLayer(1, 4, stride=1),
            BasicLayer(4, 8, stride=2),
            BasicLayer(8, 8, stride=1),
            BasicLayer(8, 24, stride=2),
        )
        self.block2 = nn.Sequential(BasicLayer(24, 24, stride=1), BasicLayer(24, 24, stride=1))
        self.block3 = nn.Sequential(
            BasicLayer(24, 64, stride=2),
            BasicLayer(64, 64, stride=1),
            BasicLayer(64, 64, 1, padding=0),
        )
        self.block4 = nn.Sequential(
            BasicLayer(64, 64, stride=2),
            BasicLayer(64, 64, stride=1),
            BasicLayer(64, 64, stride=1),
        )
        self.block5 = nn.Sequential(
            BasicLayer(64, 128, stride=2),
            BasicLayer(128, 128, stride=1),
            BasicLayer(128, 128, stride=1),
            BasicLayer(128, 64, 1, padding=0),
        )
        self.block_fusion = nn.Sequential(
            BasicLayer(64, 64, stride=1),
            BasicLayer(64, 64, stride=1),
            nn.Conv2d(64, 64, 1, padding=0),
        )
        self.heatmap_head = nn.Sequential(
            BasicLayer(64, 64, 1, padding=0),
            BasicLayer(64, 64, 1, padding=0),
            nn.Conv2d(64, 1, 1),
            nn.Sigmoid(),
        )
        self.keypoint_head = nn.Sequential(
            BasicLayer(64, 64, 1, padding=0),
            BasicLayer(64, 64, 1, padding=0),
            BasicLayer(64, 64, 1, padding=0),
            nn.Conv2d(64, 65, 1),
        )
        self.fine_matcher = _fine_matcher()

    def forward(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """x: (B, C, H, W) float in [0, 1] (RGB or gray), H and W multiples of 32.

        Returns
            feats:      (B, 64, H/8, W/8) dense local features (not normalised)
            keypoints:  (B, 65, H/8, W/8) keypoint logits (64 cell positions + dustbin)
            heatmap:    (B, 1, H/8, W/8) reliability in [0, 1]
        """
        # grayscale + instance norm: the network is invariant to the input's scale and offset
        with torch.no_grad():
            x = self.norm(x.mean(dim=1, keepdim=True))
        # backbone
        x1 = self.block1(x)
        x2 = self.block2(x1 + self.skip1(x))
        x3 = self.block3(x2)
        x4 = self.block4(x3)
        x5 = self.block5(x4)
        # pyramid fusion at stride 8
        size = (x3.shape[-2], x3.shape[-1])
        x4 = F.interpolate(x4, size, mode="bilinear")
        x5 = F.interpolate(x5, size, mode="bilinear")
        feats = self.block_fusion(x3 + x4 + x5)
        # heads
        heatmap = self.heatmap_head(feats)
        keypoints = self.keypoint_head(unfold2d(x, ws=8))
        return feats, keypoints, heatmap


def load_state(model: nn.Module, path: Path) -> None:
    """Strictly load a torch state dict from `path`; WeightsError naming the file if it differs."""
    from mapdb.models import read_state

    state = read_state(path)
    weights_mod.load_strict(model, state, path, "supply the matching weights file")


def load(pretrained: bool = True, weights: Optional[Path] = None,
         device: Device = "cpu") -> XFeatModel:
    """The XFeat network in eval mode; official weights (found via mapdb.weights) or random init."""
    model = XFeatModel()
    if pretrained:
        path = weights_mod.find("xfeat", weights)
        load_state(model, path)
        logger.debug("xfeat weights from %s", path)
    return model.eval().to(device)


class XFeatBackbone(nn.Module):
    """XFeat as a mapdb backbone: GeM global descriptor and stride-16 dense features.

    default_conf keys (defaults chosen by tools/probe_retrieval.py, benchmarks/retrieval_probe.md):
        p:           GeM exponent (a constant, not learned); 6 beat 1-4 (8 ties) across dates
        local_norm:  L2-normalise each stride-8 feature before pooling (XFeat descriptors are
                     compared after L2 normalisation)
        two_sided:   pool relu(x) and relu(-x) separately and concatenate (128-d): XFeat features
                     are signed, and clamping them at 0 for GeM throws half of the signal away
    """

    default_conf = {"p": 6.0, "local_norm": True, "two_sided": True}
    name = "xfeat"
    dense_dim = 64
    dense_stride = 16

    def __init__(self, net: XFeatModel, conf: Optional[dict] = None) -> None:
        super().__init__()
        self.conf = {**self.default_conf, **(conf or {})}
        self.net = net
        self.global_dim = 128 if self.conf["two_sided"] else 64

    def pool(self, feats: torch.Tensor, weight: Optional[torch.Tensor] = None) -> torch.Tensor:
        """(B, 64, h, w) stride-8 features -> (B, global_dim) L2-normalised global descriptor;
        `weight` (B, 1, h, w): how much each cell counts (`pooling.cell_weights`)."""
        x = F.normalize(feats, dim=1) if self.conf["local_norm"] else feats
        p = float(self.conf["p"])
        desc = torch.cat([gem(x, p, weight=weight), gem(-x, p, weight=weight)], dim=1) \
            if self.conf["two_sided"] else gem(x, p, weight=weight)
        return F.normalize(desc, dim=1)

    def extract(self, images: torch.Tensor,
                mask: Optional[torch.Tensor] = None) -> Dict[str, torch.Tensor]:
        """images: (B, 3, H, W) float in [0, 1], H, W >= 16; mask (B, H, W): the pixels the
        global descriptor pools (a frame's valid area; None: all).

        Returns
            global: (B, global_dim) L2-normalised GeM of the stride-8 features of the image
            dense:  (B, 64, H // 16, W // 16) 2x2-average-pooled stride-8 features, L2 per cell
        """
        h, w = images.shape[-2:]
        if h < 16 or w < 16:
            raise InputError(f"xfeat backbone needs images of at least 16x16 px, got {h}x{w}")
        feats, _, _ = self.net(pad_to_multiple(images, 32))
        # keep only the stride-16 cells inside the unpadded image
        hd, wd = h // 16, w // 16
        feats = feats[..., : 2 * hd, : 2 * wd]
        dense = F.normalize(F.avg_pool2d(feats, 2, stride=2), dim=1)
        weight = None if mask is None else cell_weights(mask, 8, feats.shape[-2:])
        return {"global": self.pool(feats, weight), "dense": dense}

    def forward(self, images: torch.Tensor,
                mask: Optional[torch.Tensor] = None) -> Dict[str, torch.Tensor]:
        return self.extract(images, mask)


def load_backbone(pretrained: bool = True, weights: Optional[Path] = None, device: Device = "cpu",
                  **conf: Any) -> XFeatBackbone:
    """XFeatBackbone around `load(...)`, in eval mode on `device`; `conf` overrides default_conf."""
    unknown = sorted(set(conf) - set(XFeatBackbone.default_conf))
    if unknown:
        raise InputError(f"unknown xfeat backbone option(s) {unknown}; "
                         f"known: {sorted(XFeatBackbone.default_conf)}")
    return XFeatBackbone(load(pretrained=pretrained, weights=weights, device=device), conf).eval()
