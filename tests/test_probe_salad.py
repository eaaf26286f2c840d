"""tools/probe_salad.py: Sinkhorn marginals, the dustbin, masked cells, the aggregator's start at
the default descriptor, the retrieval set's positives, recall, and a tiny training run that lowers
the loss and keeps the best checkpoint."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from conftest import load_tool

from mapdb.models.xfeat import XFeatBackbone
from mapdb.train import pairs

S = load_tool("probe_salad")
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_sinkhorn_meets_both_marginals():
    g = torch.Generator().manual_seed(0)
    scores = torch.randn(2, 5, 9, generator=g) * 3
    log_a = torch.log_softmax(torch.randn(2, 5, generator=g), dim=1)
    log_b = torch.log_softmax(torch.randn(2, 9, generator=g), dim=1)
    plan = S.sinkhorn_log(scores, log_a, log_b, iters=200).exp()
    assert torch.allclose(plan.sum(2), log_a.exp(), atol=1e-5)
    assert torch.allclose(plan.sum(1), log_b.exp(), atol=1e-5)


def test_assignment_gives_each_cell_at_most_its_mass_and_none_to_masked_cells():
    g = torch.Generator().manual_seed(1)
    scores = torch.randn(1, 4, 30, generator=g)
    valid = torch.ones(1, 30, dtype=torch.bool)
    valid[0, :10] = False
    p = S.assignment(scores, torch.tensor(1.0), iters=100, valid=valid)
    assert p.shape == (1, 4, 30)
    assert float(p[0, :, :10].abs().max()) == 0.0
    cell_mass = p.sum(1)[0, 10:]
    assert (cell_mass <= 1 + 1e-4).all() and (cell_mass > 0).all()  # the dustbin takes the rest
    assert torch.allclose(p.sum(2), torch.ones(1, 4), atol=1e-3)  # each cluster gets one cell


def test_a_fresh_aggregator_is_the_default_descriptor():
    """Token = identity on the two-sided GeM: with no weight on the clusters a fresh SALAD is
    exactly XFeat's global descriptor, so training starts from the default."""
    g = torch.Generator().manual_seed(2)
    cells = F.normalize(torch.randn(3, 64, 6, 7, generator=g), dim=1)
    model = S.Salad({"cluster_weight": 0.0}).eval()
    pool = XFeatBackbone.pool(SimpleNamespace(conf=XFeatBackbone.default_conf), cells)
    out = model(cells)
    assert out.shape == (3, model.out_dim)
    assert torch.allclose(out[:, :128], pool, atol=1e-5)
    assert float(out[:, 128:].abs().max()) == 0.0
    assert torch.allclose(out.norm(dim=1), torch.ones(3), atol=1e-5)


def _default_pool(cells: torch.Tensor) -> torch.Tensor:
    from mapdb.models.pooling import gem

    return F.normalize(torch.cat([gem(cells, 6.0), gem(-cells, 6.0)], dim=1), dim=1)


def test_masked_cells_do_not_change_the_descriptor():
    g = torch.Generator().manual_seed(3)
    cells = F.normalize(torch.randn(1, 64, 6, 6, generator=g), dim=1)
    valid = torch.ones(1, 6, 6, dtype=torch.bool)
    valid[0, :, :2] = False
    other = cells.clone()
    other[..., :2] = F.normalize(torch.randn(1, 64, 6, 2, generator=g), dim=1)
    model = S.Salad().eval()
    with torch.no_grad():
        assert torch.allclose(model(cells, valid), model(other, valid), atol=1e-5)
        assert not torch.allclose(model(cells), model(other), atol=1e-3)


def test_unknown_options_are_refused():
    with pytest.raises(Exception, match="unknown SALAD option"):
        S.Salad({"cluster": 4})


def test_the_token_alone_is_a_linear_map_of_the_default_descriptor():
    cells = F.normalize(torch.randn(2, 64, 5, 5), dim=1)
    model = S.Salad({"aggregate": False}).eval()
    assert model.out_dim == 128
    with torch.no_grad():
        assert torch.allclose(model(cells), _default_pool(cells), atol=1e-5)
    assert {n for n, p in model.named_parameters() if p.requires_grad} == {"token.weight",
                                                                           "token.bias"}


def test_info_nce_never_masks_the_target_and_prefers_the_aligned_tile():
    q = F.normalize(torch.tensor([[1.0, 0.0], [0.0, 1.0]]), dim=1)
    t = F.normalize(torch.tensor([[1.0, 0.1], [0.1, 1.0], [1.0, 0.0]]), dim=1)
    target = torch.tensor([0, 1])
    none = torch.zeros(2, 3, dtype=torch.bool)
    masked = none.clone()
    masked[0, 2] = True  # tile 2 also holds frame 0's centre: not a negative
    masked[0, 0] = True  # ... and the target is never masked even when flagged
    base = S.info_nce(q, t, target, none, 0.1)
    assert S.info_nce(q, t, target, masked, 0.1) < base
    assert S.info_nce(q, t, torch.tensor([1, 0]), none, 0.1) > base


def _synthetic_set(n_maps=3, tiles=6, frames=8, seed=0, noise=0.7) -> S.RetrievalSet:
    """Maps of random cell grids; each frame a noisy crop of one tile (its positive)."""
    rng = np.random.default_rng(seed)
    fd, td, pos, fm, tm = [], [], [], [], []
    for m in range(n_maps):
        t = rng.normal(size=(tiles, 8, 8, 16))
        for k in range(frames):
            j = rng.integers(tiles)
            f = t[j, 1:7, 1:7] + noise * rng.normal(size=(6, 6, 16))
            fd.append(f)
            row = np.zeros(n_maps * tiles, bool)
            row[m * tiles + j] = True
            pos.append(row)
            fm.append(m)
        td += list(t)
        tm += [m] * tiles
    norm = lambda a: (a / np.linalg.norm(a, axis=-1, keepdims=True)).astype(np.float16)  # noqa
    fd, td = norm(np.array(fd)), norm(np.array(td))

    def glob(d):  # the "backbone's" descriptor: the default pool of the cells
        return _default_pool(torch.from_numpy(d.astype(np.float32)).permute(0, 3, 1, 2)).numpy()

    return S.RetrievalSet(fd, td, glob(fd), glob(td), np.array(pos), np.array(fm), np.array(tm),
                          [f"p{m}:0->1:x1" for m in range(n_maps)])


def test_recall_counts_a_hit_among_the_frames_own_map():
    rs = _synthetic_set()
    r = S.recall(rs.frame_global, rs.tile_global, rs, ks=(1, 6))
    assert r["frames"] == 24 and r["R@6"] == 1.0  # 6 tiles per map: the positive is among them
    perfect = S.recall(rs.positive.astype(np.float32), np.eye(rs.positive.shape[1],
                                                            dtype=np.float32), rs, ks=(1,))
    assert perfect["R@1"] == 1.0


def test_tiny_training_run_lowers_the_loss_and_keeps_the_best_checkpoint():
    rs = _synthetic_set(n_maps=4, seed=1)
    torch.manual_seed(0)
    model = S.Salad({"dim": 16, "token_dim": 32, "clusters": 4, "cluster_dim": 4,
                               "hidden": 16})

    def loss_now():
        with torch.no_grad():
            fd, td, target, mask = S._step_batch(rs, np.arange(len(rs.frames)), 0,
                                                 np.random.default_rng(0))
            return float(S.info_nce(model(fd), model(td), target, mask, 0.1))

    before = loss_now()
    entries, best = S.train(model, rs, rs, S.SaladTrainConf(
        steps=40, batch=8, extra_tiles=4, temperature=0.1, lr=5e-3, epoch_steps=20,
        holdout_place="p3"))
    assert [e["step"] for e in entries] == [0, 20, 40]
    assert best["best_step"] in (0, 20, 40)
    assert best["holdout_R@1"] == max(e["holdout"]["R@1"] for e in entries)
    assert loss_now() < before
    with pytest.raises(Exception, match="holdout place"):
        S.train(model, rs, None, S.SaladTrainConf(steps=1, holdout_place="nowhere"))


def test_retrieval_set_positives_hold_the_frame_centre(make_geotiff):
    from tests.conftest import texture

    a = texture(640, 640, seed=3)
    b = np.clip(a.astype(np.int16) * 0.8 + 20, 0, 255).astype(np.uint8)
    place = pairs.Place("t", (make_geotiff("early.tif", size=(640, 640), data=a),
                              make_geotiff("late.tif", size=(640, 640), data=b)))
    conf = S.SetConf(pair=pairs.PairConf(tile_px=128, frame_px=96, gsd_factors=(1.0,),
                                         edge_px=16), frames=5)
    maps = list(S._maps(place, conf, np.random.default_rng(0)))
    assert [m[0] for m in maps] == ["t:0->1:x1", "t:1->0:x1"]
    for _, tiles, frames, pos in maps:
        assert len(frames) == 5 and pos.shape == (5, len(tiles)) and pos.any(axis=1).all()
        assert all(t.shape == (128, 128, 3) for t in tiles)
        assert pos.sum(axis=1).max() <= 4  # a half-overlap grid: at most 4 tiles hold a point



def test_probe_skips_cleanly_without_the_shared_data(tmp_path, capsys):
    assert S.main(["--data-root", str(tmp_path / "none")]) == 0
    assert "skipped" in capsys.readouterr().out
