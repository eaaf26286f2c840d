"""Small pure functions the backbones share: generalised-mean pooling, padding to a multiple."""

from __future__ import annotations

from typing import Sequence, Union

import torch
import torch.nn.functional as F


def gem(x: torch.Tensor, p: float = 3.0, dim: Union[int, Sequence[int]] = (-2, -1),
        eps: float = 1e-6, signed: bool = False) -> torch.Tensor:
    """Generalised-mean pooling over `dim` (default H, W of (B, C, H, W)); p=1 is the mean.

    Unsigned (CNN activations): values are clamped at eps first, as GeM is defined on
    non-negative inputs. Signed (ViT tokens after LayerNorm, about half negative): sign(m)
    |m|^(1/p) with m = mean(sign(x) |x|^p), which keeps both signs and equals the usual GeM for
    non-negative inputs.
    """
    dim = tuple(dim) if not isinstance(dim, int) else dim
    if not signed:
        return x.clamp(min=eps).pow(p).mean(dim=dim).pow(1.0 / p)
    x = x.float()  # |x|^3 of large ViT activations overflows float16
    m = (x.sign() * x.abs().pow(p)).mean(dim=dim)
    return m.sign() * m.abs().clamp(min=eps).pow(1.0 / p)


def pad_to_multiple(x: torch.Tensor, multiple: int = 32) -> torch.Tensor:
    """Pad bottom/right to multiples of `multiple`: reflect, or replicate for tiny images."""
    h, w = x.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph == 0 and pw == 0:
        return x
    mode = "reflect" if ph < h and pw < w else "replicate"
    return F.pad(x, (0, pw, 0, ph), mode=mode)
