"""SASCM coarse matching math (paper eqs. 3-9) as small pure torch functions.

A frame feature map A (h_a, w_a) and a tile feature map B (h_b, w_b), both from the same dense
backbone at the same cell size, give a 4D similarity tensor S (eq. 3). SoftMNN (eq. 4) keeps what
is close to a mutual nearest neighbour; an optional neighbourhood-consensus head of 4D convolutions
(eqs. 5-7, `mapdb.models.sascm`) rewards matches whose 4D neighbours agree. Softmaxes along each
image's dims (eqs. 8-9) and a hard mutual assignment give cell correspondences, from which
`center_region` finds where the frame centre lands in the tile and the regions A/B handed to the
fine matcher.

Index conventions: cell (r, c) of a map covers pixels [r*stride, (r+1)*stride) and its centre is
at cell coordinate (r, c); a 4D tensor is indexed [..., i, j, k, l] with (i, j) in A, (k, l) in B.
"""

from __future__ import annotations

import logging
from typing import Optional, Sequence, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F

from mapdb.errors import InputError

logger = logging.getLogger(__name__)

Cells = Tuple[int, int, int, int]  # (r0, c0, r1, c1) cell box, r1/c1 exclusive

_EPS = 1e-8


def correlation_4d(fa: torch.Tensor, fb: torch.Tensor) -> torch.Tensor:
    """Cosine similarity of every A cell with every B cell (eq. 3).

    fa (B, C, ha, wa), fb (B, C, hb, wb) -> (B, ha, wa, hb, wb); zero vectors give 0.
    """
    if fa.dim() != 4 or fb.dim() != 4 or fa.shape[:2] != fb.shape[:2]:
        raise InputError(f"correlation_4d needs (B,C,h,w) maps with equal B and C, got "
                         f"{tuple(fa.shape)} and {tuple(fb.shape)}")
    fa = F.normalize(fa, dim=1, eps=_EPS)
    fb = F.normalize(fb.to(fa), dim=1, eps=_EPS)
    return torch.einsum("bcij,bckl->bijkl", fa, fb)


def soft_mnn(s: torch.Tensor) -> torch.Tensor:
    """Soft mutual nearest neighbour filtering (eqs. 4 and 7) over the last four dims.

    s_hat = s * (s / max_ab s_abkl) * (s / max_cd s_ijcd). Cosine similarities can be negative:
    for s < 0 the ratios flip sign and explode when a max is a small negative number (a cell with
    no positive similarity would get a huge score), so s is clamped to >= 0 first. Then both
    ratios lie in [0, 1] and s_hat in [0, s]; an exact mutual nearest neighbour keeps its value.
    Accepts (..., ha, wa, hb, wb), e.g. (B, ha, wa, hb, wb) or (B, 1, ha, wa, hb, wb).
    """
    if s.dim() < 4:
        raise InputError(f"soft_mnn needs a (..., ha, wa, hb, wb) tensor, got {tuple(s.shape)}")
    s = s.clamp(min=0)
    max_a = s.amax(dim=(-4, -3), keepdim=True)  # best A cell for each B cell (k, l)
    max_b = s.amax(dim=(-2, -1), keepdim=True)  # best B cell for each A cell (i, j)
    return s * (s / (max_a + _EPS)) * (s / (max_b + _EPS))


def conv4d(x: torch.Tensor, weight: torch.Tensor,
           bias: Optional[torch.Tensor] = None) -> torch.Tensor:
    """4D convolution with 'same' zero padding (odd kernels).

    x (B, Cin, ha, wa, hb, wb), weight (Cout, Cin, k, k, k, k), bias (Cout,) or None
    -> (B, Cout, ha, wa, hb, wb). The 4D kernel is split into lower-dimensional convolutions
    whose results are summed with shifts; which split is fastest on CPU depends on the layer
    (tools/bench_sascm.py measures them): a 2D conv over B's dims taking A's k*k shifted maps
    as k*k*Cin input channels when that is small (the first layer, Cin=1); a 2D conv over B's
    dims producing k*k*Cout channels when that is small (the last layer, Cout=1); k 3D convs
    over (wa, hb, wb) when Cin < Cout; else one 3D conv producing k*Cout channels.
    """
    if x.dim() != 6 or weight.dim() != 6 or x.shape[1] != weight.shape[1]:
        raise InputError(f"conv4d needs x (B,Cin,ha,wa,hb,wb) and weight (Cout,Cin,k,k,k,k), got "
                         f"{tuple(x.shape)} and {tuple(weight.shape)}")
    k = weight.shape[2]
    if tuple(weight.shape[2:]) != (k,) * 4 or k % 2 == 0:
        raise InputError(f"conv4d needs an odd cubic kernel (k,k,k,k), got {tuple(weight.shape)}")
    if not (torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad)):
        # Inference: an input channel that is zero everywhere adds exactly nothing, so drop it.
        # The trained head's ReLUs leave many channels dead on real maps (6-7 of 16 after the
        # first layer, 13 of 16 after the second: benchmarks/training.md), which nearly halves
        # the middle layer's work. Not under autograd: a zero input still has a gradient.
        live = x.ne(0).transpose(0, 1).reshape(x.shape[1], -1).any(dim=1)
        if not bool(live.all()):
            if not bool(live.any()):
                out = x.new_zeros((x.shape[0], weight.shape[0]) + tuple(x.shape[2:]))
                return out if bias is None else out + bias.view(1, -1, 1, 1, 1, 1)
            x, weight = x[:, live], weight[:, live]
    if weight.shape[1] * k * k <= 16:
        return _conv4d_taps2d(x, weight, bias)
    if weight.shape[0] * k * k <= 32:
        return _conv4d_stacked2d(x, weight, bias)
    if weight.shape[1] < weight.shape[0]:
        return _conv4d_conv3d_loop(x, weight, bias)
    return _conv4d_stacked3d(x, weight, bias)


def _shift_add(out: torch.Tensor, y: torch.Tensor, dims: Sequence[int],
               shifts: Sequence[int]) -> None:
    """out[..., i, ...] += y[..., i + d, ...] along each dim in `dims` where in range (in place)."""
    dst, src = [slice(None)] * out.dim(), [slice(None)] * y.dim()
    for dim, d in zip(dims, shifts):
        n = out.shape[dim]
        if abs(d) >= n:
            return
        dst[dim] = slice(max(0, -d), n - max(0, d))
        src[dim] = slice(max(0, d), n + min(0, d))
    out[tuple(dst)] += y[tuple(src)]


def _conv4d_conv3d_loop(x: torch.Tensor, weight: torch.Tensor,
                        bias: Optional[torch.Tensor]) -> torch.Tensor:
    # NCNet's scheme: out[i] = sum_a conv3d(x[i + a - p], w[:, :, a]) as k conv3d calls, each on
    # all ha rows at once (rows as batch).
    b, ci, ha, wa, hb, wb = x.shape
    co, k = weight.shape[0], weight.shape[2]
    p = k // 2
    xs = F.pad(x.transpose(1, 2), (0,) * 8 + (p, p))  # (B, ha + 2p, Cin, wa, hb, wb)
    out = None
    for a in range(k):
        y = F.conv3d(xs[:, a:a + ha].reshape(b * ha, ci, wa, hb, wb), weight[:, :, a],
                     bias if a == 0 else None, padding=p)
        out = y if out is None else out.add_(y)
    return out.view(b, ha, co, wa, hb, wb).transpose(1, 2).contiguous()


def _conv4d_stacked3d(x: torch.Tensor, weight: torch.Tensor,
                      bias: Optional[torch.Tensor]) -> torch.Tensor:
    # out[i] = sum_a conv3d(x[i + a - p], w[:, :, a]): one conv3d with the k slices of the kernel
    # stacked as output channels, then k shifted adds along ha.
    b, ci, ha, wa, hb, wb = x.shape
    co, k = weight.shape[0], weight.shape[2]
    p = k // 2
    xs = x.transpose(1, 2).reshape(b * ha, ci, wa, hb, wb)
    ws = weight.permute(2, 0, 1, 3, 4, 5).reshape(k * co, ci, k, k, k)
    y = F.conv3d(xs, ws, padding=p).view(b, ha, k, co, wa, hb, wb)
    out = y[:, :, p].clone()
    if bias is not None:
        out += bias.view(1, 1, co, 1, 1, 1)
    for a in range(k):
        if a != p:
            _shift_add(out, y[:, :, a], (1,), (a - p,))
    return out.transpose(1, 2).contiguous()


def _conv4d_taps2d(x: torch.Tensor, weight: torch.Tensor,
                   bias: Optional[torch.Tensor], rows: int = 4) -> torch.Tensor:
    # out[i, j] = conv2d over B's dims of the k*k shifted A maps x[i + a - p, j + c - p] stacked
    # as input channels: one GEMM-shaped conv2d (K = k^4 Cin) instead of convs with Cin=1 (~3x
    # faster for the first layer). Done `rows` A rows at a time: the stack is k*k x the input.
    b, ci, ha, wa, hb, wb = x.shape
    co, k = weight.shape[0], weight.shape[2]
    p = k // 2
    xp = F.pad(x, (0, 0, 0, 0, p, p, p, p))  # zero rows/cols around A's dims
    ws = weight.permute(0, 2, 3, 1, 4, 5).reshape(co, k * k * ci, k, k)  # channels (a, c, ci)
    parts = []
    for r0 in range(0, ha, rows):
        r1 = min(ha, r0 + rows)
        u = xp[:, :, r0:r1 + 2 * p].unfold(2, k, 1).unfold(3, k, 1)  # (B,Cin,r,wa,hb,wb,k,k)
        u = u.permute(0, 2, 3, 6, 7, 1, 4, 5).reshape(b * (r1 - r0) * wa, k * k * ci, hb, wb)
        parts.append(F.conv2d(u, ws, bias, padding=p).view(b, r1 - r0, wa, co, hb, wb))
    return torch.cat(parts, dim=1).permute(0, 3, 1, 2, 4, 5).contiguous()


def _conv4d_stacked2d(x: torch.Tensor, weight: torch.Tensor,
                      bias: Optional[torch.Tensor]) -> torch.Tensor:
    # out[i, j] = sum_ac conv2d(x[i + a - p, j + c - p], w[:, :, a, c]): one conv2d over B's dims
    # with the k*k (a, c) kernel slices stacked as output channels, then k*k shifted adds.
    b, ci, ha, wa, hb, wb = x.shape
    co, k = weight.shape[0], weight.shape[2]
    p = k // 2
    xs = x.permute(0, 2, 3, 1, 4, 5).reshape(b * ha * wa, ci, hb, wb)
    ws = weight.permute(2, 3, 0, 1, 4, 5).reshape(k * k * co, ci, k, k)
    y = F.conv2d(xs, ws, padding=p).view(b, ha, wa, k, k, co, hb, wb)
    out = y[:, :, :, p, p].clone()
    if bias is not None:
        out += bias.view(1, 1, 1, co, 1, 1)
    for a in range(k):
        for c in range(k):
            if (a, c) != (p, p):
                _shift_add(out, y[:, :, :, a, c], (1, 2), (a - p, c - p))
    return out.permute(0, 3, 1, 2, 4, 5).contiguous()


def transpose_4d(s: torch.Tensor) -> torch.Tensor:
    """Swap the two images' dims: (..., ha, wa, hb, wb) -> (..., hb, wb, ha, wa)."""
    n = s.dim()
    return s.permute(*range(n - 4), n - 2, n - 1, n - 4, n - 3)


def symmetric_filter(net: torch.nn.Module, s: torch.Tensor) -> torch.Tensor:
    """M = N(S) + N(S^T)^T (eq. 6), so swapping the images swaps M's dims (filter(S^T) = M^T).

    s (B, ha, wa, hb, wb) or (B, 1, ha, wa, hb, wb); `net` maps (B, 1, ...) -> (B, 1, ...).
    Returns the same layout as `s`.
    """
    squeeze = s.dim() == 5
    x = s.unsqueeze(1) if squeeze else s
    if x.dim() != 6 or x.shape[1] != 1:
        raise InputError(f"symmetric_filter needs (B,ha,wa,hb,wb) or (B,1,ha,wa,hb,wb), got "
                         f"{tuple(s.shape)}")
    m = net(x) + transpose_4d(net(transpose_4d(x)))
    return m.squeeze(1) if squeeze else m


def _single(m: torch.Tensor) -> torch.Tensor:
    while m.dim() > 4 and m.shape[0] == 1:
        m = m[0]
    if m.dim() != 4:
        raise InputError(f"expected one (ha,wa,hb,wb) tensor (leading dims of size 1 allowed), "
                         f"got {tuple(m.shape)}")
    return m


def assign(m_hat: torch.Tensor, temperature: float = 1.0) -> dict:
    """Softmaxes along each image's dims (eqs. 8-9) and mutual hard assignment.

    m_hat (ha, wa, hb, wb) (leading dims of size 1 allowed). prob_a = softmax over A's cells for
    each B cell (eq. 8), prob_b = softmax over B's cells for each A cell (eq. 9), both of
    m_hat / temperature (the paper's T = 1; values in [0, 1] need a lower T for peaked
    probabilities; the paper's denominators read m, a typo for m_hat: a softmax must normalise
    its own numerators). The hard assignment is the argmax, which does not depend on T. Returns
      a_to_b (ha, wa, 2) int64: best (k, l) of every A cell,
      b_to_a (hb, wb, 2) int64: best (i, j) of every B cell,
      matches (M, 4) int64: mutual pairs (i, j, k, l), in A's raster order,
      scores (M,) float: prob_a * prob_b at each mutual pair, in [0, 1],
      values (M,) float: m_hat at each mutual pair.
    """
    m = _single(m_hat)
    ha, wa, hb, wb = m.shape
    flat = m.reshape(ha * wa, hb * wb) / float(temperature)
    best_b = flat.argmax(dim=1)  # (ha*wa,) B index of each A cell
    best_a = flat.argmax(dim=0)  # (hb*wb,) A index of each B cell
    ia = torch.arange(ha * wa, device=m.device)
    mutual = best_a[best_b] == ia
    ia, ib = ia[mutual], best_b[mutual]
    prob_a = torch.softmax(flat, dim=0)[ia, ib]
    prob_b = torch.softmax(flat, dim=1)[ia, ib]
    matches = torch.stack([ia // wa, ia % wa, ib // wb, ib % wb], dim=1)
    return {
        "a_to_b": torch.stack([best_b // wb, best_b % wb], dim=1).view(ha, wa, 2),
        "b_to_a": torch.stack([best_a // wa, best_a % wa], dim=1).view(hb, wb, 2),
        "matches": matches,
        "scores": prob_a * prob_b,
        "values": m.reshape(ha * wa, hb * wb)[ia, ib],
    }


def _weighted_median(v: np.ndarray, w: np.ndarray) -> float:
    order = np.argsort(v, kind="stable")
    cw = np.cumsum(w[order])
    return float(v[order][np.searchsorted(cw, 0.5 * cw[-1])])


def _box(center: Tuple[float, float], size: Tuple[int, int], shape: Tuple[int, int]) -> Cells:
    """A (size) cell box centred on `center`, shifted (not shrunk) to fit inside `shape`."""
    out = []
    for c, n, lim in zip(center, size, shape):
        n = int(min(max(n, 1), lim))
        r0 = int(np.floor(c + 0.5 - n / 2.0))
        r0 = min(max(r0, 0), lim - n)
        out.append((r0, r0 + n))
    return (out[0][0], out[1][0], out[0][1], out[1][1])


def center_region(matches: Union[np.ndarray, torch.Tensor], scores: Union[np.ndarray, torch.Tensor],
                  shape_a: Tuple[int, int], shape_b: Tuple[int, int], radius: int = 1,
                  region_cells: Optional[Tuple[int, int]] = None, margin: int = 1,
                  scale: float = 1.0, tol: float = 2.0) -> dict:
    """Where the frame centre lands in the tile, and the regions A (frame) and B (tile).

    matches (M, 4) (i, j, k, l) and scores (M,) from `assign`. Every match predicts the frame
    centre c = ((ha-1)/2, (wa-1)/2) at (k, l) + scale * (c - (i, j)) in B (a translation model:
    frame and tile at the same cell size, `scale` = B cells per A cell otherwise). Two hypotheses:
    the score-weighted median prediction of the centre neighbourhood's matches (rows
    floor(c)-radius..ceil(c)+radius, likewise columns: the paper's centre correspondences, least
    affected by residual rotation/scale) and that of all matches (the fallback when the centre has
    no or wrong matches). The one with more score-weighted support (matches predicting within `tol`
    cells of it) wins, ties to the centre; centre_b is then the weighted mean of its supporting
    centre-neighbourhood predictions (all supporting ones when none is near the centre).

    Returns center_b (row, col) float in B cells or None when there is no match, support (int,
    matches within tol), score (sum of supporting scores / (ha*wa), in [0, 1]), method ('centre',
    'consensus' or 'none'), region_a / region_b (r0, c0, r1, c1) cell boxes (exclusive ends) or
    None: region_a is `region_cells` (default about half of A, at least 2*radius+1) centred on
    A's centre, region_b the same extent times `scale` plus `margin` cells each side around
    center_b, both shifted to lie inside their map.
    """
    ha, wa = shape_a
    hb, wb = shape_b
    mt = np.asarray(matches.cpu() if torch.is_tensor(matches) else matches, dtype=np.float64)
    sc = np.asarray(scores.detach().cpu() if torch.is_tensor(scores) else scores, np.float64)
    mt = mt.reshape(-1, 4)
    sc = np.maximum(sc.reshape(-1), 0.0)
    c = np.array([(ha - 1) / 2.0, (wa - 1) / 2.0])
    if region_cells is None:  # half of A, same parity as A so that the box is centred
        region_cells = tuple(n + (h - n) % 2 for h in (ha, wa)
                             for n in [max(2 * radius + 1, (h + 1) // 2)])
    region_a = _box(tuple(c), region_cells, (ha, wa))
    out = {"center_b": None, "support": 0, "score": 0.0, "method": "none",
           "region_a": None, "region_b": None}
    if len(mt) == 0 or sc.sum() <= 0:
        return out

    pred = mt[:, 2:4] + scale * (c[None] - mt[:, 0:2])  # (M, 2) centre predictions in B
    lo, hi = np.floor(c) - radius, np.ceil(c) + radius
    near = np.all((mt[:, 0:2] >= lo) & (mt[:, 0:2] <= hi), axis=1) & (sc > 0)

    def hypothesis(sel: np.ndarray) -> np.ndarray:
        return np.array([_weighted_median(pred[sel, d], sc[sel]) for d in range(2)])

    def support(h: np.ndarray) -> np.ndarray:
        return np.linalg.norm(pred - h[None], axis=1) <= tol

    hyps = [("centre", hypothesis(near))] if near.any() else []
    hyps.append(("consensus", hypothesis(sc > 0)))
    method, h = max(hyps, key=lambda mh: sc[support(mh[1])].sum())  # max keeps the first on ties
    inl = support(h) & (sc > 0)
    sel = inl & near if (inl & near).any() else inl
    if sc[sel].sum() <= 0:
        return out
    center = (pred[sel] * sc[sel, None]).sum(0) / sc[sel].sum()
    size_b = tuple(int(np.ceil((region_a[2 + d] - region_a[d]) * scale)) + 2 * margin
                   for d in range(2))
    out.update(center_b=(float(center[0]), float(center[1])), support=int(inl.sum()),
               score=float(min(sc[inl].sum() / (ha * wa), 1.0)), method=method,
               region_a=region_a, region_b=_box(tuple(center), size_b, (hb, wb)))
    return out


def cells_to_px(box: Cells, stride: int) -> Tuple[int, int, int, int]:
    """Cell box (r0, c0, r1, c1) -> pixel box (x0, y0, x1, y1), exclusive ends."""
    r0, c0, r1, c1 = box
    return (c0 * stride, r0 * stride, c1 * stride, r1 * stride)


def cell_to_px(rc: Tuple[float, float], stride: int) -> Tuple[float, float]:
    """Cell coordinate (row, col) (cell centres at integers) -> pixel (x, y)."""
    return ((rc[1] + 0.5) * stride, (rc[0] + 0.5) * stride)


def _as_map(f: torch.Tensor, name: str) -> torch.Tensor:
    if f.dim() == 3:
        f = f.unsqueeze(0)
    if f.dim() != 4 or f.shape[0] != 1:
        raise InputError(f"coarse_match: {name} must be (C,h,w) or (1,C,h,w), got {tuple(f.shape)}")
    return f


def pool_cells(f: torch.Tensor, k: int) -> torch.Tensor:
    """(C, h, w) or (1, C, h, w) features averaged over k x k cells (a partial block at the
    bottom / right edge averages what it has): the grid a head trained on coarser cells expects."""
    if k <= 1:
        return f
    x = _as_map(f, "f").float()
    return F.avg_pool2d(x, k, ceil_mode=True, count_include_pad=False)


def unpool_cell(rc: Tuple[float, float], k: int) -> Tuple[float, float]:
    """A (row, col) of the k-pooled grid in the original cells (cell centres align)."""
    return tuple((v + 0.5) * k - 0.5 for v in rc)


@torch.no_grad()
def coarse_match(fa: torch.Tensor, fb: torch.Tensor, head: Optional[torch.nn.Module] = None,
                 radius: int = 1, region_cells: Optional[Tuple[int, int]] = None,
                 temperature: Optional[float] = None, margin: int = 1, scale: float = 1.0,
                 tol: float = 2.0) -> dict:
    """SASCM coarse matching of a frame map `fa` against a tile map `fb`.

    fa (C, ha, wa) or (1, C, ha, wa), fb (C, hb, wb) or (1, C, hb, wb), any dtype/device (computed
    in float32 on fa's device). Training-free (head None): S -> SoftMNN -> assign; with a head:
    S -> SoftMNN -> symmetric_filter(head) -> SoftMNN -> assign. `temperature` defaults to 0.1
    without a head (SoftMNN values lie in [0, 1], so T=1 softmaxes would be nearly flat) and to
    the paper's 1.0 with one. Returns `center_region`'s dict plus
      matches (M, 4) int64 ndarray (i, j, k, l), scores (M,) float32 ndarray (prob product),
      n_mutual (int, M), and score: the supported-score fraction used to re-rank candidates.
    """
    fa = _as_map(fa, "fa").float()
    fb = _as_map(fb, "fb").to(device=fa.device, dtype=torch.float32)
    s = soft_mnn(correlation_4d(fa, fb))
    if head is not None:
        s = soft_mnn(symmetric_filter(head, s))
    t = temperature if temperature is not None else (1.0 if head is not None else 0.1)
    a = assign(s, temperature=t)
    matches = a["matches"].cpu().numpy().astype(np.int64)
    scores = a["scores"].float().cpu().numpy()
    out = center_region(matches, scores, tuple(fa.shape[-2:]), tuple(fb.shape[-2:]),
                        radius=radius, region_cells=region_cells, margin=margin, scale=scale,
                        tol=tol)
    out.update(matches=matches, scores=scores, n_mutual=int(len(matches)))
    logger.debug("coarse: %d mutual, support %d, score %.3f, method %s", out["n_mutual"],
                 out["support"], out["score"], out["method"])
    return out


def chamfer_similarity(fa: torch.Tensor, fb: torch.Tensor) -> torch.Tensor:
    """Region-level semantic similarity of a frame to each of M tiles.

    fa: (Na, C) L2-normalised frame cells; fb: (M, Nb, C) L2-normalised tile cells. Returns (M,):
    the mean over frame cells of their best cosine in the tile. Unlike a global descriptor of the
    whole tile, it does not care what else the tile shows around the frame's footprint.
    """
    if fa.numel() == 0 or fb.numel() == 0:
        return torch.zeros(fb.shape[0])
    sim = torch.einsum("ac,mbc->mab", fa, fb)
    return sim.max(dim=2).values.mean(dim=1)


def conv4d_reference(x: torch.Tensor, weight: torch.Tensor,
                     bias: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Slow, obviously-correct 4D convolution ('same' padding): the sum over every kernel offset
    of a shifted slice times that tap's (Cout, Cin) matrix. The reference `conv4d` is checked and
    benchmarked against."""
    bs, ci, *sz = x.shape
    co, _, k = weight.shape[:3]
    p = k // 2
    xp = F.pad(x, (p,) * 8)
    out = torch.zeros(bs, co, *sz, dtype=x.dtype)
    for o in np.ndindex(k, k, k, k):
        sl = xp[:, :, o[0]:o[0] + sz[0], o[1]:o[1] + sz[1], o[2]:o[2] + sz[2], o[3]:o[3] + sz[3]]
        out += torch.einsum("oi,bi...->bo...", weight[(slice(None), slice(None)) + o], sl)
    return out if bias is None else out + bias.view(1, -1, 1, 1, 1, 1)
