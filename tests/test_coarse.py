"""SASCM math on random tensors: correlation, SoftMNN, 4D conv, symmetric filter, assignment."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mapdb import coarse
from mapdb.errors import InputError, WeightsError
from mapdb.models import load_model, sascm


def test_correlation_equals_loop():
    g = torch.Generator().manual_seed(0)
    fa, fb = torch.randn(2, 5, 3, 4, generator=g), torch.randn(2, 5, 4, 2, generator=g)
    s = coarse.correlation_4d(fa, fb)
    assert s.shape == (2, 3, 4, 4, 2)
    for b, i, j, k, l in np.ndindex(*s.shape):
        u, v = fa[b, :, i, j], fb[b, :, k, l]
        assert s[b, i, j, k, l] == pytest.approx(float(u @ v / (u.norm() * v.norm())), abs=1e-6)
    with pytest.raises(InputError):
        coarse.correlation_4d(fa, torch.randn(2, 4, 3, 3))


def test_soft_mnn_permutation_is_fixed_point():
    perm = torch.randperm(12, generator=torch.Generator().manual_seed(1))
    p = torch.eye(12)[perm].view(3, 4, 2, 6)
    assert torch.equal(coarse.soft_mnn(p[None]), p[None])
    assert torch.allclose(coarse.soft_mnn(p), p)


def test_soft_mnn_values_and_negative_clamp():
    g = torch.Generator().manual_seed(2)
    s = torch.rand(1, 3, 3, 4, 4, generator=g) * 2 - 1
    out = coarse.soft_mnn(s)
    sp = s.clamp(min=0)
    i, j, k, l = 1, 2, 3, 0
    ref = sp[0, i, j, k, l] ** 3 / (sp[0, :, :, k, l].max() * sp[0, i, j].max())
    assert out[0, i, j, k, l] == pytest.approx(float(ref), rel=1e-5)
    assert (out >= 0).all() and (out <= sp + 1e-6).all()
    assert torch.isfinite(coarse.soft_mnn(torch.zeros(2, 2, 2, 2))).all()  # eps-safe
    assert (coarse.soft_mnn(-torch.ones(2, 2, 2, 2)) == 0).all()


CONV_CASES = [((4, 5, 3, 6), 1, 1, 3), ((3, 4, 5, 4), 2, 4, 3), ((5, 3, 4, 4), 3, 16, 3),
              ((3, 4, 3, 3), 5, 4, 3), ((6, 5, 6, 5), 2, 1, 5), ((1, 2, 2, 1), 1, 2, 3)]


@pytest.mark.parametrize("impl", ["conv4d", "_conv4d_stacked2d", "_conv4d_stacked3d",
                                  "_conv4d_conv3d_loop", "_conv4d_taps2d"])
@pytest.mark.parametrize("shape,cin,cout,k", CONV_CASES)
def test_conv4d_equals_naive(shape, cin, cout, k, impl):
    g = torch.Generator().manual_seed(3)
    x = torch.rand(2, cin, *shape, generator=g)
    w = torch.randn(cout, cin, k, k, k, k, generator=g) * 0.1
    b = torch.randn(cout, generator=g)
    ref = coarse.conv4d_reference(x.double(), w.double(), b.double()).float()
    fn = getattr(coarse, impl)
    out = fn(x, w, b)
    assert out.shape == ref.shape
    assert torch.allclose(out, ref, atol=1e-5, rtol=1e-5)
    assert torch.allclose(fn(x, w, None), ref - b.view(1, -1, 1, 1, 1, 1), atol=1e-5)


@pytest.mark.parametrize("rows", [1, 2, 4])
def test_conv4d_taps2d_row_chunks_and_gradient(rows):
    # the first-layer path runs A rows in chunks: every chunking gives the same output, and
    # gradients reach the input and the weights (training runs through it)
    g = torch.Generator().manual_seed(5)
    x = torch.rand(1, 1, 3, 2, 4, 3, generator=g, dtype=torch.float64, requires_grad=True)
    w = (torch.randn(2, 1, 3, 3, 3, 3, generator=g, dtype=torch.float64) * 0.1).requires_grad_()
    b = torch.randn(2, generator=g, dtype=torch.float64)
    out = coarse._conv4d_taps2d(x, w, b, rows=rows)
    assert torch.allclose(out, coarse.conv4d_reference(x, w, b), atol=1e-10)
    dy = torch.randn(out.shape, generator=g, dtype=torch.float64)
    gx, gw = torch.autograd.grad((out * dy).sum(), (x, w))
    rx, rw = torch.autograd.grad((coarse.conv4d_reference(x, w, b) * dy).sum(), (x, w))
    assert torch.allclose(gx, rx, atol=1e-10) and torch.allclose(gw, rw, atol=1e-10)


@pytest.mark.parametrize("dead", [(1,), (0, 2, 3), (0, 1, 2, 3)])
def test_conv4d_skips_dead_channels_exactly(dead):
    # inference drops input channels that are zero everywhere (the trained head's dead ReLUs):
    # same output as the reference, also when every channel is dead (bias only); under autograd
    # nothing is dropped and the dead channels still get their gradient
    g = torch.Generator().manual_seed(7)
    x = torch.rand(2, 4, 3, 4, 5, 3, generator=g)
    x[:, list(dead)] = 0
    w = torch.randn(16, 4, 3, 3, 3, 3, generator=g) * 0.1
    b = torch.randn(16, generator=g)
    ref = coarse.conv4d_reference(x.double(), w.double(), b.double()).float()
    with torch.no_grad():
        assert torch.allclose(coarse.conv4d(x, w, b), ref, atol=1e-5, rtol=1e-5)
    xg = x.clone().requires_grad_()
    coarse.conv4d(xg, w, b).sum().backward()
    assert (xg.grad[:, list(dead)] != 0).any()


def test_conv4d_rejects_even_kernel():
    with pytest.raises(InputError):
        coarse.conv4d(torch.rand(1, 1, 3, 3, 3, 3), torch.rand(1, 1, 2, 2, 2, 2))


def test_symmetric_filter_commutes_with_swap():
    torch.manual_seed(4)
    net = sascm.load(pretrained=False, channels=(4, 1))
    s = coarse.soft_mnn(torch.rand(1, 4, 5, 3, 6))
    m = coarse.symmetric_filter(net, s)
    mt = coarse.symmetric_filter(net, coarse.transpose_4d(s))
    assert m.shape == s.shape and mt.shape == (1, 3, 6, 4, 5)
    assert torch.allclose(mt, coarse.transpose_4d(m), atol=1e-6)
    assert coarse.symmetric_filter(net, s[:, None]).shape == (1, 1, 4, 5, 3, 6)


def planted(ha=4, wa=5, hb=6, wb=7, seed=5):
    """A random 4D tensor with a planted one-to-one map of A cells onto distinct B cells."""
    g = torch.Generator().manual_seed(seed)
    m = torch.rand(ha, wa, hb, wb, generator=g) * 0.5
    target = torch.randperm(hb * wb, generator=g)[: ha * wa]
    for a, t in enumerate(target.tolist()):
        m[a // wa, a % wa, t // wb, t % wb] = 1.0
    return m, target


def test_assign_recovers_planted_correspondence():
    m, target = planted()
    out = coarse.assign(m[None, None], temperature=0.1)
    assert out["matches"].shape == (20, 4) and out["scores"].shape == (20,)
    ia = out["matches"][:, 0] * 5 + out["matches"][:, 1]
    ib = out["matches"][:, 2] * 7 + out["matches"][:, 3]
    assert torch.equal(ia, torch.arange(20)) and torch.equal(ib, target)
    assert torch.equal(out["a_to_b"][..., 0] * 7 + out["a_to_b"][..., 1], target.view(4, 5))
    assert ((out["scores"] > 0) & (out["scores"] <= 1)).all()
    assert torch.allclose(out["values"], torch.ones(20))
    # scores follow eqs. 8-9: product of the two softmax probabilities at the match
    p = torch.softmax(m.view(20, 42) / 0.1, 0)[0, target[0]] * \
        torch.softmax(m.view(20, 42) / 0.1, 1)[0, target[0]]
    assert out["scores"][0] == pytest.approx(float(p), rel=1e-5)
    # a B cell claimed by no A cell as its best is not a mutual match
    assert coarse.assign(torch.zeros(2, 2, 2, 2))["matches"].shape[1] == 4


def translation_matches(ha, wa, shift, keep=None):
    rows = [(i, j, i + shift[0], j + shift[1]) for i in range(ha) for j in range(wa)
            if keep is None or keep(i, j)]
    return np.array(rows, np.int64).reshape(-1, 4)


def test_center_region_planted_translation():
    ha, wa, hb, wb, shift = 9, 11, 20, 24, (4, 7)
    mt = translation_matches(ha, wa, shift)
    rng = np.random.default_rng(6)
    out_ = rng.choice(len(mt), 20, replace=False)
    mt[out_, 2:] = rng.integers(0, [hb, wb], (20, 2))  # 20 % outliers
    r = coarse.center_region(mt, np.ones(len(mt)), (ha, wa), (hb, wb), radius=1)
    assert r["center_b"] == pytest.approx((4 + 4, 5 + 7), abs=0.26)
    assert r["support"] >= len(mt) - 20 and 0 < r["score"] <= 1
    r0, c0, r1, c1 = r["region_a"]
    assert (r0 + r1 - 1) / 2 == pytest.approx(4, abs=0.5) and (c0 + c1 - 1) / 2 == pytest.approx(5)
    b0, d0, b1, d1 = r["region_b"]
    assert (b1 - b0, d1 - d0) == (r1 - r0 + 2, c1 - c0 + 2)
    assert (b0 + b1 - 1) / 2 == pytest.approx(8, abs=0.5) and (d0 + d1 - 1) / 2 == pytest.approx(12)


def test_center_region_without_or_with_wrong_centre_matches():
    ha, wa, hb, wb, shift = 8, 8, 16, 16, (3, 2)
    far = translation_matches(ha, wa, shift, keep=lambda i, j: abs(i - 3.5) > 2 or abs(j - 3.5) > 2)
    r = coarse.center_region(far, np.ones(len(far)), (ha, wa), (hb, wb))
    assert r["method"] == "consensus" and r["center_b"] == pytest.approx((6.5, 5.5))
    wrong = np.array([[3, 3, 12, 12], [4, 4, 13, 13]])  # centre cells matched far away
    mt = np.concatenate([far, wrong])
    r = coarse.center_region(torch.from_numpy(mt), torch.ones(len(mt)), (ha, wa), (hb, wb))
    assert r["method"] == "consensus" and r["center_b"] == pytest.approx((6.5, 5.5))
    good = translation_matches(ha, wa, shift)
    r = coarse.center_region(good, np.ones(len(good)), (ha, wa), (hb, wb))
    assert r["method"] == "centre" and r["support"] == len(good)
    empty = coarse.center_region(np.zeros((0, 4)), np.zeros(0), (ha, wa), (hb, wb))
    assert empty["center_b"] is None and empty["support"] == 0 and empty["region_b"] is None


def shifted_maps(c=32, ha=12, wa=12, hb=24, wb=24, shift=(5, 9), noise=0.3, seed=7):
    g = torch.Generator().manual_seed(seed)
    fb = torch.randn(c, hb, wb, generator=g)
    fa = fb[:, shift[0]:shift[0] + ha, shift[1]:shift[1] + wa].clone()
    return fa + noise * torch.randn(fa.shape, generator=g), fb


def test_coarse_match_finds_shift():
    fa, fb = shifted_maps()
    r = coarse.coarse_match(fa, fb[None])
    assert r["center_b"] == pytest.approx((5 + 5.5, 9 + 5.5), abs=0.3)
    assert r["n_mutual"] == len(r["matches"]) >= 100 and r["matches"].dtype == np.int64
    assert r["support"] >= 100 and r["score"] > 0.5
    unrelated = torch.randn(32, 24, 24, generator=torch.Generator().manual_seed(9))
    other = coarse.coarse_match(fa, unrelated)
    assert other["score"] < 0.1 * r["score"]  # the score re-ranks: an unrelated tile scores low
    assert coarse.cells_to_px(r["region_b"], 16)[2] - coarse.cells_to_px(r["region_b"], 16)[0] == \
        16 * (r["region_b"][3] - r["region_b"][1])
    assert coarse.cell_to_px(r["center_b"], 16) == pytest.approx((16 * 15, 16 * 11), abs=6)


def test_pooled_cells_keep_the_frame_centre():
    """The trained head runs on 2x2-pooled cells (its training grid): the centre found there,
    mapped back, is the full grid's."""
    g = torch.Generator().manual_seed(21)
    fb = torch.randn(64, 32, 32, generator=g)
    fa = fb[:, 8:32, 4:28].clone()  # frame = a tile crop: its centre (11.5, 11.5) at (19.5, 15.5)
    pa, pb = coarse.pool_cells(fa, 2), coarse.pool_cells(fb, 2)
    assert pa.shape == (1, 64, 12, 12) and pb.shape == (1, 64, 16, 16)
    assert torch.allclose(pa[0, :, 0, 0], fa[:, :2, :2].mean(dim=(1, 2)), atol=1e-6)
    assert coarse.pool_cells(torch.ones(8, 5, 5), 2)[0, 0, 2, 2] == 1.0  # partial edge blocks
    r = coarse.coarse_match(pa, pb)
    assert coarse.unpool_cell(r["center_b"], 2) == pytest.approx((19.5, 15.5), abs=0.3)
    assert coarse.pool_cells(fa, 1) is fa and coarse.unpool_cell((3.0, 4.0), 1) == (3.0, 4.0)


def test_coarse_match_with_head_is_well_formed():
    torch.manual_seed(8)
    fa, fb = shifted_maps(ha=6, wa=6, hb=9, wb=9, shift=(2, 1))
    head = load_model("sascm", pretrained=False)
    r = coarse.coarse_match(fa, fb, head=head)
    assert r["matches"].shape == (r["n_mutual"], 4) and r["scores"].shape == (r["n_mutual"],)
    assert set(r) >= {"center_b", "support", "score", "region_a", "region_b", "method"}
    with pytest.raises(InputError):
        coarse.coarse_match(fa[None, None], fb)


def test_sascm_load_roundtrip(tmp_path):
    torch.manual_seed(10)
    net = sascm.load(pretrained=False, channels=(4, 1))
    x = torch.rand(1, 1, 3, 3, 4, 4)
    path = tmp_path / "head.pt"
    torch.save(net.state_dict(), path)
    again = sascm.load(weights=path, channels=(4, 1))
    assert torch.equal(again(x), net(x)) and not again.training
    torch.save({"conf": {"channels": (4, 1)}, "state_dict": net.state_dict()}, path)
    assert torch.equal(sascm.load(weights=path)(x), net(x))
    torch.save(net.state_dict(), path)
    with pytest.raises(WeightsError):
        sascm.load(weights=path)  # default channels (16, 16, 1) do not fit the file
    with pytest.raises(WeightsError):
        sascm.load(weights=tmp_path / "missing.pt")
    with pytest.raises(InputError):
        sascm.NeighbourhoodConsensus(channels=(4, 2))


def test_chamfer_similarity_prefers_the_tile_that_contains_the_frame():
    torch.manual_seed(0)
    tile = torch.nn.functional.normalize(torch.randn(32 * 32, 16), dim=1)
    other = torch.nn.functional.normalize(torch.randn(32 * 32, 16), dim=1)
    frame = tile[100:140]  # frame cells are a subset of the first tile's cells
    sim = coarse.chamfer_similarity(frame, torch.stack([other, tile]))
    assert sim.shape == (2,)
    assert sim[1] == pytest.approx(1.0, abs=1e-5) and sim[0] < 0.9
    assert coarse.chamfer_similarity(frame[:0], torch.stack([tile])).tolist() == [0.0]


def test_shipped_head_fast_path_equals_naive_4d_conv():
    # the trained head as the query runs it (no grad: dead channels skipped, per-layer conv4d
    # splits) gives the naive 4D convolution's filtered tensor
    from mapdb.models import sascm

    head = sascm.load()
    g = torch.Generator().manual_seed(11)
    s = coarse.soft_mnn(coarse.correlation_4d(torch.randn(1, 64, 5, 6, generator=g),
                                              torch.randn(1, 64, 7, 6, generator=g)))

    def naive(x):
        for layer in head.layers:
            x = torch.relu(coarse.conv4d_reference(x.double(), layer.weight.double(),
                                                   layer.bias.double()).float())
        return x

    with torch.no_grad():
        fast = coarse.symmetric_filter(head, s)
        ref = naive(s.unsqueeze(1)) + coarse.transpose_4d(naive(coarse.transpose_4d(
            s.unsqueeze(1))))
    assert torch.allclose(fast, ref.squeeze(1), atol=1e-5, rtol=1e-5)


def test_the_shipped_head_loads_by_its_registry_name():
    # `--conf '{"head": "sascm_head"}'` (the model card's spelling) is the shipped, checked file
    from mapdb.models import sascm
    from mapdb.query.conf import QueryConf

    c = QueryConf.from_dict({"head": "sascm_head"})
    by_name, default = sascm.load(c.head), sascm.load()
    for a, b in zip(by_name.state_dict().values(), default.state_dict().values()):
        assert torch.equal(a, b)
