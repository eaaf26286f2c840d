"""DINOv2 ViT-S/14 and ViT-B/14 (Oquab et al. 2023) in plain torch, and the mapdb backbone on top.

`DinoVisionTransformer` mirrors facebookresearch/dinov2 `vision_transformer.py` (no registers, MLP
FFN, LayerScale, LayerNorm eps 1e-6, img_size 518, patch 14) with the same parameter names, so the
official `dinov2_vit{s,b}14_pretrain.pth` loads strictly. Hugging Face `facebook/dinov2-small` /
`-base` files (hub layout `attention.attention.query`, or the transformers>=5 in-memory layout
`attention.q_proj`) are converted to the official layout by `convert_hf_state_dict`.

`DinoBackbone` implements the mapdb backbone convention (DESIGN.md): images in [0, 1] are resized so
the 14-px patch grid equals the 16-px stride grid, ImageNet-normalised, and turned into
`{"global": (B, 2D), "dense": (B, D, H/16, W/16)}`, both L2-normalised.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Dict, Optional, Union

import torch
import torch.nn.functional as F
from torch import nn

from mapdb import weights as weights_mod
from mapdb.errors import InputError, WeightsError
from mapdb.models.pooling import cell_weights, gem

logger = logging.getLogger(__name__)

ARCHS = {
    "vits14": dict(embed_dim=384, depth=12, num_heads=6),
    "vitb14": dict(embed_dim=768, depth=12, num_heads=12),
}
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
STRIDE = 16  # mapdb's dense-feature stride in input pixels

StateDict = Dict[str, torch.Tensor]


# --------------------------------------------------------------------------------------------
# The network (official parameter names)
# --------------------------------------------------------------------------------------------

class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, embed_dim: int, in_chans: int = 3) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)  # (B, h*w, D), row-major grid


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, d // self.num_heads)
        qkv = qkv.permute(2, 0, 3, 1, 4)  # (3, B, heads, N, head_dim)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])  # scale head_dim ** -0.5
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_values: float = 1.0) -> None:
        super().__init__()
        self.gamma = nn.Parameter(init_values * torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Block(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, eps: float = 1e-6) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = Attention(dim, num_heads)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


def interpolate_pos_embed(pos_embed: torch.Tensor, h: int, w: int,
                          offset: float = 0.1) -> torch.Tensor:
    """(1, 1+M*M, D) position embeddings -> (1, 1+h*w, D) for an h x w patch grid.

    Bicubic, no antialias, like the official code. offset=0.1 is the official "historical kludge"
    (scale factors (h+0.1)/M, (w+0.1)/M); offset=0 gives output-size interpolation, which is what
    Hugging Face transformers does.
    """
    n = pos_embed.shape[1] - 1
    m = int(math.sqrt(n))
    if m * m != n:
        raise ValueError(f"position embeddings of {n} patches are not a square grid")
    if h == m and w == m:
        return pos_embed
    dtype = pos_embed.dtype
    cls_pos, patch_pos = pos_embed[:, :1].float(), pos_embed[:, 1:].float()
    grid = patch_pos.reshape(1, m, m, -1).permute(0, 3, 1, 2)
    if offset:
        kw = dict(scale_factor=((h + offset) / m, (w + offset) / m))
    else:
        kw = dict(size=(h, w))
    grid = F.interpolate(grid, mode="bicubic", align_corners=False, antialias=False, **kw)
    if grid.shape[-2:] != (h, w):  # cannot happen for offset in [0, 1); guards a bad offset
        raise ValueError(f"position embeddings interpolated to {tuple(grid.shape[-2:])}, "
                         f"not {(h, w)}")
    patch_pos = grid.permute(0, 2, 3, 1).reshape(1, h * w, -1)
    return torch.cat([cls_pos, patch_pos], dim=1).to(dtype)


class DinoVisionTransformer(nn.Module):
    """DINOv2 ViT without registers; parameter names equal the official checkpoint's keys."""

    def __init__(self, embed_dim: int = 384, depth: int = 12, num_heads: int = 6,
                 patch_size: int = 14, img_size: int = 518, mlp_ratio: float = 4.0,
                 interpolate_offset: float = 0.1) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.patch_size = patch_size
        self.interpolate_offset = interpolate_offset
        grid = img_size // patch_size
        self.patch_embed = PatchEmbed(patch_size, embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid * grid, embed_dim))
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))  # training only; a checkpoint key
        self.blocks = nn.ModuleList([Block(embed_dim, num_heads, mlp_ratio) for _ in range(depth)])
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        self._init_weights()

    def _init_weights(self) -> None:
        # The official init (trunc-normal 0.02, pos_embed std 0.02, cls 1e-6); only random-init
        # tests depend on it.
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        for mod in self.modules():
            if isinstance(mod, nn.Linear):
                nn.init.trunc_normal_(mod.weight, std=0.02)
                nn.init.zeros_(mod.bias)

    def forward_features(self, x: torch.Tensor) -> Dict[str, torch.Tensor]:
        """x: (B, 3, H, W) ImageNet-normalised, H and W multiples of the patch size.

        Returns {"cls": (B, D), "patch": (B, H/14, W/14, D)}, both after the final LayerNorm.
        """
        b, _, hh, ww = x.shape
        p = self.patch_size
        if hh % p or ww % p or hh < p or ww < p:
            raise InputError(f"DINOv2 input {hh}x{ww} is not a positive multiple of the patch "
                             f"size {p}")
        h, w = hh // p, ww // p
        tokens = torch.cat([self.cls_token.expand(b, -1, -1), self.patch_embed(x)], dim=1)
        tokens = tokens + interpolate_pos_embed(self.pos_embed, h, w, self.interpolate_offset)
        for blk in self.blocks:
            tokens = blk(tokens)
        tokens = self.norm(tokens)
        return {"cls": tokens[:, 0], "patch": tokens[:, 1:].reshape(b, h, w, -1)}

    def forward(self, x: torch.Tensor) -> Dict[str, torch.Tensor]:
        return self.forward_features(x)


# --------------------------------------------------------------------------------------------
# Weight files: layouts and loading
# --------------------------------------------------------------------------------------------

_HF_RENAMES = (  # per-layer HF suffix -> official suffix (q/k/v are fused separately)
    ("norm1.", "norm1."),
    ("norm2.", "norm2."),
    ("attention.output.dense.", "attn.proj."),  # hub file layout
    ("attention.o_proj.", "attn.proj."),  # transformers>=5 in-memory layout
    ("layer_scale1.lambda1", "ls1.gamma"),
    ("layer_scale2.lambda1", "ls2.gamma"),
    ("mlp.fc1.", "mlp.fc1."),
    ("mlp.fc2.", "mlp.fc2."),
)
_HF_QKV = {  # q/k/v names of both HF layouts -> index in the fused official qkv
    "attention.attention.query.": 0, "attention.attention.key.": 1, "attention.attention.value.": 2,
    "attention.q_proj.": 0, "attention.k_proj.": 1, "attention.v_proj.": 2,
}
_HF_TOP = {
    "embeddings.cls_token": "cls_token",
    "embeddings.mask_token": "mask_token",
    "embeddings.position_embeddings": "pos_embed",
    "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
    "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
    "layernorm.weight": "norm.weight",
    "layernorm.bias": "norm.bias",
}


def is_hf_layout(sd: StateDict) -> bool:
    return any(k.startswith(("embeddings.", "encoder.layer.", "dinov2.embeddings.")) for k in sd)


def convert_hf_state_dict(sd: StateDict) -> StateDict:
    """Hugging Face Dinov2Model keys (optionally prefixed "dinov2.") -> official DINOv2 keys.

    q/k/v (N, D) weights and (D,) biases are concatenated in that order into `attn.qkv`. Heads of
    task models ("classifier.*") are dropped; any other unknown key is kept under its own name so
    the strict load reports it.
    """
    out: StateDict = {}
    qkv: Dict[str, list] = {}
    for key, val in sd.items():
        k = key[len("dinov2."):] if key.startswith("dinov2.") else key
        if k.startswith("classifier."):
            continue
        if k in _HF_TOP:
            out[_HF_TOP[k]] = val
            continue
        if not k.startswith("encoder.layer."):
            out[k] = val
            continue
        idx, rest = k[len("encoder.layer."):].split(".", 1)
        for src, slot in _HF_QKV.items():
            if rest.startswith(src):
                name = f"blocks.{idx}.attn.qkv.{rest[len(src):]}"
                qkv.setdefault(name, [None, None, None])[slot] = val
                break
        else:
            for src, dst in _HF_RENAMES:
                if rest.startswith(src):
                    out[f"blocks.{idx}.{dst}{rest[len(src):]}"] = val
                    break
            else:
                out[k] = val
    for name, parts in qkv.items():
        if any(p is None for p in parts):
            missing = [n for n, p in zip(("query", "key", "value"), parts) if p is None]
            raise WeightsError(f"HF DINOv2 weights lack the {'/'.join(missing)} part of {name}; "
                               "the file is incomplete, get it again")
        out[name] = torch.cat(parts, dim=0)
    return out


def _unwrap_official(sd: dict) -> dict:
    """Take the backbone out of training-checkpoint wrappers.

    Handles {"model"|"teacher"|"state_dict": ...} dicts and "module." / "teacher." / "backbone."
    key prefixes; heads such as dino_head are dropped.
    """
    for wrapper in ("teacher", "model", "state_dict"):
        if isinstance(sd.get(wrapper), dict):
            sd = sd[wrapper]
    for prefix in ("module.", "teacher.", "backbone."):
        if "cls_token" not in sd and any(k.startswith(prefix) for k in sd):
            sd = {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}
    return sd


def _unchunk_blocks(sd: StateDict) -> StateDict:
    """Checkpoints trained with block_chunks > 0 name blocks "blocks.<chunk>.<i>."; drop <chunk>
    (the in-chunk index <i> is already the global block index)."""
    def is_chunked(k: str) -> bool:
        parts = k.split(".")
        return parts[0] == "blocks" and len(parts) > 3 and parts[2].isdigit()

    if not any(is_chunked(k) for k in sd):
        return sd
    return {(".".join(["blocks"] + k.split(".")[2:]) if is_chunked(k) else k): v
            for k, v in sd.items()}


def _first_line(exc: BaseException) -> str:
    return (str(exc).splitlines() or [""])[0][:200]


def _read_safetensors(path: Path) -> StateDict:
    try:
        from safetensors.torch import load_file
    except ImportError:
        raise WeightsError(f"{path} is a .safetensors file but safetensors is not installed; "
                           "pip install safetensors") from None
    try:
        return load_file(str(path), device="cpu")
    except Exception as exc:  # safetensors raises its own error types for corrupt headers
        raise WeightsError(f"{path}: unreadable safetensors file ({_first_line(exc)}); "
                           "get the file again") from None


def _looks_like_safetensors(path: Path) -> bool:
    # an 8-byte little-endian JSON header length that fits the file, then the JSON header
    with open(path, "rb") as f:
        head = f.read(9)
    if len(head) < 9 or head[8:9] != b"{":
        return False
    return 8 + int.from_bytes(head[:8], "little") <= path.stat().st_size


def load_state_dict_file(path: Union[str, Path]) -> StateDict:
    """Read a DINOv2 weights file and return it in the official key layout.

    .safetensors (or a file with a safetensors header) via safetensors, anything else via
    torch.load(weights_only=True). Wrappers ({"model"|"teacher"|"state_dict": ...}) and the HF
    layout are detected and converted.
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"DINOv2 weights file {path} not found; pass an existing official "
                           "dinov2_*_pretrain.pth or a Hugging Face model.safetensors")
    if path.suffix == ".safetensors" or _looks_like_safetensors(path):
        sd: dict = _read_safetensors(path)
    else:
        try:
            sd = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # pickle/zip errors of many kinds: a corrupt or foreign file
            raise WeightsError(f"{path}: not a loadable torch weights file ({type(exc).__name__}: "
                               f"{_first_line(exc)}); get the file again") from None
    if not isinstance(sd, dict):
        raise WeightsError(f"{path}: holds a {type(sd).__name__}, "
                           "not a state dict of DINOv2 weights")
    sd = _unwrap_official(sd)
    if is_hf_layout(sd):
        logger.debug("%s: Hugging Face layout, converting", path)
        sd = convert_hf_state_dict(sd)
    sd = _unchunk_blocks(sd)
    bad = [k for k, v in sd.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise WeightsError(f"{path}: entry {bad[0]!r} is not a tensor; not a DINOv2 state dict")
    return sd


def _arch_of(sd: StateDict) -> Optional[str]:
    cls = sd.get("cls_token")
    if cls is None:
        return None
    return next((a for a, c in ARCHS.items() if c["embed_dim"] == cls.shape[-1]), None)


def load_into(model: DinoVisionTransformer, sd: StateDict, path: Union[str, Path]) -> None:
    """Strict load; a key or shape mismatch raises WeightsError naming the file and the keys."""
    own = model.state_dict()
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    shapes = [k for k in own if k in sd and tuple(sd[k].shape) != tuple(own[k].shape)]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)} keys (first {missing[:3]})")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)} keys (first {unexpected[:3]})")
        if shapes:
            k = shapes[0]
            parts.append(f"{len(shapes)} shape mismatches (first {k}: file {tuple(sd[k].shape)} "
                         f"vs model {tuple(own[k].shape)})")
        file_arch = _arch_of(sd)
        other = file_arch is not None and ARCHS[file_arch]["embed_dim"] != model.embed_dim
        hint = f"; the file holds {file_arch} weights, use that arch" if other else ""
        raise WeightsError(f"{path}: not DINOv2 weights for this model: {'; '.join(parts)}{hint}")
    model.load_state_dict(sd, strict=True)


# --------------------------------------------------------------------------------------------
# The mapdb backbone
# --------------------------------------------------------------------------------------------

class DinoBackbone(nn.Module):
    """DINOv2 as a mapdb backbone.

    extract(images (B, 3, H, W) float in [0, 1]) -> {
        "global": (B, 2D) L2-normalised concat(normalise(signed GeM p=3 over patch tokens),
                                                normalise(CLS)),
        "dense": (B, D, H//16, W//16) L2-normalised per cell (final-norm patch tokens)}
    The input is resized (bilinear, antialiased) to (H//16*14, W//16*14), so each 14-px patch covers
    one 16-px cell; H and W should be multiples of 16 (otherwise a cell covers H/(H//16) pixels).
    """

    dense_stride = STRIDE

    def __init__(self, arch: str = "vits14", gem_p: float = 3.0,
                 interpolate_offset: float = 0.1) -> None:
        super().__init__()
        if arch not in ARCHS:
            raise InputError(f"unknown DINOv2 arch {arch!r}; known: {', '.join(ARCHS)}")
        self.arch = arch
        self.name = f"dinov2_{arch}"
        self.gem_p = gem_p
        self.vit = DinoVisionTransformer(**ARCHS[arch], interpolate_offset=interpolate_offset)
        d = self.vit.embed_dim
        self.global_dim = 2 * d
        self.dense_dim = d
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """[0, 1] images -> resized so the patch grid is the stride-16 grid, ImageNet-normalised."""
        if images.ndim != 4 or images.shape[1] != 3:
            raise InputError(f"DINOv2 expects (B, 3, H, W) images, got {tuple(images.shape)}")
        hh, ww = images.shape[-2:]
        h, w = hh // STRIDE, ww // STRIDE
        if h < 1 or w < 1:
            raise InputError(f"image {hh}x{ww} is smaller than one {STRIDE}-px cell")
        x = images.to(device=self.mean.device, dtype=torch.float32)
        p = self.vit.patch_size
        if (hh, ww) != (h * p, w * p):
            x = F.interpolate(x, size=(h * p, w * p), mode="bilinear", align_corners=False,
                              antialias=True)
        return (x - self.mean) / self.std

    @torch.no_grad()
    def extract(self, images: torch.Tensor,
                mask: Optional[torch.Tensor] = None) -> Dict[str, torch.Tensor]:
        """`mask` (B, H, W): the pixels the GeM half of the global descriptor pools (None:
        all; the CLS token sees everything)."""
        feats = self.vit.forward_features(self.preprocess(images))
        patch = feats["patch"]  # (B, h, w, D)
        weight = None if mask is None else \
            cell_weights(mask.to(patch.device), STRIDE, patch.shape[1:3]).flatten(1, 3)[..., None]
        pooled = F.normalize(gem(patch.flatten(1, 2), self.gem_p, dim=1, signed=True,
                                 weight=weight), dim=-1)
        cls = F.normalize(feats["cls"], dim=-1)
        glob = F.normalize(torch.cat([pooled, cls], dim=-1), dim=-1)
        dense = F.normalize(patch.permute(0, 3, 1, 2), dim=1).contiguous()
        return {"global": glob, "dense": dense}

    def forward(self, images: torch.Tensor,
                mask: Optional[torch.Tensor] = None) -> Dict[str, torch.Tensor]:
        return self.extract(images, mask)


def load(arch: str = "vits14", weights: Optional[Union[str, Path]] = None, pretrained: bool = True,
         device: Union[str, torch.device] = "cpu", **kw) -> DinoBackbone:
    """A DinoBackbone in eval mode on `device`.

    pretrained=True reads `weights` (or $MAPDB_WEIGHTS/dinov2_<arch>_pretrain.pth): an official
    .pth or an HF model.safetensors; the file's sha256 is logged (no canonical hash exists for
    user-supplied files). pretrained=False keeps the random init (tests). `kw` goes to DinoBackbone
    (gem_p, interpolate_offset).
    """
    model = DinoBackbone(arch, **kw)
    if pretrained:
        path = weights_mod.find(f"dinov2_{arch}", Path(weights) if weights is not None else None,
                                check=False)
        logger.info("DINOv2 %s weights %s sha256 %s", arch, path, weights_mod.file_sha256(path))
        load_into(model.vit, load_state_dict_file(path), path)
    return model.to(device).eval()
