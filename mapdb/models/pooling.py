"""Small pure functions the backbones share: generalised-mean pooling, padding to a multiple."""

from __future__ import annotations

from typing import Optional, Sequence, Union

import torch
import torch.nn.functional as F


def gem(x: torch.Tensor, p: float = 3.0, dim: Union[int, Sequence[int]] = (-2, -1),
        eps: float = 1e-6, signed: bool = False,
        weight: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Generalised-mean pooling over `dim` (default H, W of (B, C, H, W)); p=1 is the mean.

    Unsigned (CNN activations): values are clamped at eps first, as GeM is defined on
    non-negative inputs. Signed (ViT tokens after LayerNorm, about half negative): sign(m)
    |m|^(1/p) with m = mean(sign(x) |x|^p), which keeps both signs and equals the usual GeM for
    non-negative inputs.
    `weight` (broadcastable to x, >= 0): a weighted mean instead, e.g. the fraction of each
    cell inside a frame's valid area, so that a frame's padding does not pool into its
    descriptor; a zero total weight pools to eps.
    """
    dim = tuple(dim) if not isinstance(dim, int) else dim

    def mean(v: torch.Tensor) -> torch.Tensor:
        if weight is None:
            return v.mean(dim=dim)
        w = weight.to(v.dtype)
        return (v * w).sum(dim=dim) / torch.broadcast_to(w, v.shape).sum(dim=dim).clamp(min=1e-12)

    if not signed:
        m = mean(x.clamp(min=eps).pow(p))
        return (m if weight is None else m.clamp(min=eps ** p)).pow(1.0 / p)
    x = x.float()  # |x|^3 of large ViT activations overflows float16
    m = mean(x.sign() * x.abs().pow(p))
    return m.sign() * m.abs().clamp(min=eps).pow(1.0 / p)


def cell_weights(mask: torch.Tensor, stride: int, shape: Sequence[int]) -> torch.Tensor:
    """(B, H, W) validity mask of the input pixels -> (B, 1, h, w) fraction of each stride-px
    feature cell that is valid, for the `shape` (h, w) feature grid (cells past the mask, e.g.
    over padding, count as invalid)."""
    m = mask.float()[:, None]
    h, w = int(shape[0]), int(shape[1])
    m = F.pad(m, (0, max(0, w * stride - m.shape[-1]), 0, max(0, h * stride - m.shape[-2])))
    return F.avg_pool2d(m[..., : h * stride, : w * stride], stride)


def pad_to_multiple(x: torch.Tensor, multiple: int = 32) -> torch.Tensor:
    """Pad bottom/right to multiples of `multiple`: reflect, or replicate for tiny images."""
    h, w = x.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph == 0 and pw == 0:
        return x
    mode = "reflect" if ph < h and pw < w else "replicate"
    return F.pad(x, (0, pw, 0, ph), mode=mode)
