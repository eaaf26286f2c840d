"""`mapdb train`: the weak loss, gradients through SoftMNN and the 4D conv, the pair sampler's
geometry, tiny training runs that lower the loss, the run record, loading the results."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from mapdb import coarse, simulate
from mapdb.cli import main
from mapdb.models import sascm as sascm_model
from mapdb.train import fine, pairs, sascm

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _maps(rng, c=16, ha=5, hb=7, shift=(1, 2), noise=0.05):
    """A frame map that is a noisy crop of a tile map (positive) and an unrelated tile."""
    tile = torch.nn.functional.normalize(torch.randn(1, c, hb, hb, generator=rng), dim=1)
    r, q = shift
    frame = tile[:, :, r:r + ha, q:q + ha] + noise * torch.randn(1, c, ha, ha, generator=rng)
    other = torch.nn.functional.normalize(torch.randn(1, c, hb, hb, generator=rng), dim=1)
    return frame, tile, other


def test_weak_loss_sign_positive_and_negative():
    g = torch.Generator().manual_seed(0)
    head = sascm.identity_init(sascm_model.load(pretrained=False))
    frame, tile, other = _maps(g)
    m_pos = sascm.filtered(head, frame, tile)
    m_neg = sascm.filtered(head, frame, other)
    s_pos, s_neg = sascm.pair_score(m_pos), sascm.pair_score(m_neg)
    assert s_pos.item() > s_neg.item() > 0  # the true pair has the more confident matches
    one, minus = torch.ones(1), -torch.ones(1)
    # a positive pair is rewarded (negative loss), a negative one penalised (positive loss)
    assert sascm.weak_loss(m_pos, one).item() < 0 < sascm.weak_loss(m_pos, minus).item()
    assert sascm.weak_loss(m_pos, one).item() < sascm.weak_loss(m_neg, one).item()
    assert sascm.weak_loss(m_neg, minus).item() < sascm.weak_loss(m_pos, minus).item()
    # a flat tensor scores the minimum 2/N-ish: 1/(ha*wa) + 1/(hb*wb)
    flat = torch.ones(1, 5, 5, 7, 7)
    assert sascm.pair_score(flat).item() == pytest.approx(1 / 25 + 1 / 49)


def test_gradients_flow_through_softmnn_and_conv4d():
    g = torch.Generator().manual_seed(1)
    torch.manual_seed(1)
    head = sascm_model.load(pretrained=False)
    frame, tile, _ = _maps(g)
    frame = frame.clone().requires_grad_(True)
    loss = sascm.weak_loss(sascm.filtered(head, frame, tile), torch.ones(1))
    loss.backward()
    for name, p in head.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, f"no gradient reaches {name}"
    # ... and through SoftMNN and the correlation back to the features
    assert frame.grad is not None and frame.grad.abs().sum() > 0


def _two_dates(make_geotiff, size=(640, 640)):
    from tests.conftest import texture

    a = texture(*size, seed=3)
    b = np.clip(a.astype(np.int16) * 0.8 + 20, 0, 255).astype(np.uint8)  # "another date"
    return (make_geotiff("early.tif", size=size, data=a),
            make_geotiff("late.tif", size=size, data=b))


SMALL = pairs.PairConf(tile_px=128, frame_px=96, gsd_factors=(1.0,), frames=4, negatives=2,
                       edge_px=16)


def _pixel_ground(work, spec: pairs.TileSpec, col: float, row: float):
    """Ground point seen by tile pixel (col, row) (continuous), through the simulator's camera."""
    pose, cam = spec.pose_camera(SMALL.hfov_deg)
    ray = cam.rays(np.array(col - 0.5), np.array(row - 0.5))
    return simulate.ground_point(work, pose, ray)


def test_pair_sampler_positives_contain_the_centre_negatives_do_not(make_geotiff):
    early, late = _two_dates(make_geotiff)
    place = pairs.Place("t", (early, late))
    got = list(pairs.sample_place(place, SMALL, np.random.default_rng(0)))
    assert len(got) == 2 * SMALL.frames * (1 + SMALL.negatives)  # both date orders
    src = simulate._open(early)
    work = simulate.working_crs(src)
    src.close()
    n_pos = 0
    for p in got:
        col, row = pairs.tile_px(work, p.tile_spec, *p.centre)
        inside = 0 <= col < p.tile_spec.px and 0 <= row < p.tile_spec.px
        if p.label > 0:
            n_pos += 1
            assert inside and SMALL.edge_px <= min(col, row, 128 - col, 128 - row)
            # the truth maps back (through the renderer's own camera) to the frame centre
            r, c = pairs.px_to_cell(*p.truth_px)
            gx, gy = _pixel_ground(work, p.tile_spec, (c + 0.5) * 16, (r + 0.5) * 16)
            assert np.hypot(gx - p.centre[0], gy - p.centre[1]) < 0.05
        else:
            assert not inside
            assert np.isnan(p.truth_px).all()
    assert n_pos == 2 * SMALL.frames


def test_tile_px_inverts_the_renderer(make_geotiff):
    early, _ = _two_dates(make_geotiff, (400, 400))
    src = simulate._open(early)
    work = simulate.working_crs(src)
    spec = pairs.TileSpec(500000.0 + 100.0, 5000000.0 - 100.0, 0.5, 128)
    pose, cam = spec.pose_camera(60.0)
    img, _ = simulate.render_frame(src, work, pose, cam)
    rows = src.read([1, 2, 3])
    src.close()
    for col, row in [(10.5, 20.5), (64.0, 64.0), (120.5, 3.5)]:
        gx, gy = _pixel_ground(work, spec, col, row)
        assert pairs.tile_px(work, spec, gx, gy) == pytest.approx((col, row), abs=1e-6)
        # the rendered tile pixel is the raster's pixel under that ground point
        rc = int((5000000.0 - gy) / 0.5), int((gx - 500000.0) / 0.5)
        assert np.abs(img[int(row), int(col)] - rows[:, rc[0], rc[1]]).max() < 40


def _synthetic_dataset(n: int, seed: int) -> pairs.Dataset:
    g = torch.Generator().manual_seed(seed)
    frames, tiles, truth = [], [], []
    for k in range(n):
        f, t, o = _maps(g, c=16, ha=5, hb=7, shift=(k % 3, (k // 3) % 3), noise=0.6)
        frames.append(f[0].permute(1, 2, 0).numpy())
        tiles += [t[0].permute(1, 2, 0).numpy(), o[0].permute(1, 2, 0).numpy()]
        truth += [((k % 3) + 2, ((k // 3) % 3) + 2), (np.nan, np.nan)]
    return pairs.Dataset(np.stack(frames).astype(np.float16), np.stack(tiles).astype(np.float16),
                         np.repeat(np.arange(n), 2), np.arange(2 * n), np.tile([1, -1], n).astype(
                             np.int8), np.array(truth, np.float32), np.array(["s"] * (2 * n)))


def test_tiny_training_run_lowers_the_loss():
    ds = _synthetic_dataset(8, 0)
    torch.manual_seed(0)
    head = sascm.identity_init(sascm_model.load(pretrained=False, channels=(4, 4, 1)))

    def loss_now():
        with torch.no_grad():
            fa, fb, y = sascm._batch(ds, np.arange(len(ds)))
            return sascm.weak_loss(sascm.filtered(head, fa, fb), y).item()

    before = loss_now()
    log = sascm.train(head, ds, ds, sascm.TrainConf(steps=30, batch=4, lr=5e-3, epoch_steps=15,
                                                    val_pairs=4))
    after = loss_now()
    assert after < before - 0.05, (before, after)
    assert [e["step"] for e in log] == [0, 15, 30]
    assert log[-1]["val"]["loss"] < log[0]["val"]["loss"]


def test_cli_train_sascm_records_the_run_and_the_head_loads(make_geotiff, tmp_path):
    early, late = _two_dates(make_geotiff, (768, 768))
    out = tmp_path / "head.pt"
    res = CliRunner().invoke(main, ["-q", "train", "sascm", str(early), str(late), "-o", str(out),
                                    "--val", str(early), "--val", str(late), "--steps", "2",
                                    "--frames", "2", "--epoch-steps", "2", "--threads", "1",
                                    "--cache", str(tmp_path / "cache")])
    assert res.exit_code == 0, res.output
    rec = json.loads((tmp_path / "head.pt.run.json").read_text())
    assert rec["command"] and all(isinstance(a, str) for a in rec["command"])
    assert rec["seed"] == 0 and rec["steps"] == 2 and rec["git_commit"]
    assert [e["step"] for e in rec["epochs"]] == [0, 2]
    assert all(len(d["sha256"]) == 64 for p in rec["data"]["train"] for d in p["dates"])
    assert set(rec["validation"]["trained"]) >= {"success_1cell", "auc", "loss"}
    head = sascm_model.load(out)  # the shared loader, conf from the file
    fa = torch.randn(64, 6, 6)
    assert coarse.coarse_match(fa, torch.randn(64, 8, 8), head=head)["n_mutual"] >= 0
    # refuses to clobber; a second run reuses the cached pairs
    res = CliRunner().invoke(main, ["train", "sascm", str(early), str(late), "-o", str(out)])
    assert res.exit_code == 1 and "--overwrite" in res.output
    assert len(list((tmp_path / "cache").glob("pairs-*.npz"))) == 2


def test_cli_train_fine_keeps_a_validated_step_and_the_weights_load(make_geotiff, tmp_path):
    from mapdb.models import xfeat

    early, late = _two_dates(make_geotiff, (512, 512))
    out = tmp_path / "fine.pt"
    res = CliRunner().invoke(main, ["train", "fine", str(early), str(late), "-o", str(out),
                                    "--val", str(early), "--val", str(late), "--steps", "2",
                                    "--pairs", "2", "--epoch-steps", "1", "--threads", "1"])
    assert res.exit_code == 0, res.output
    rec = json.loads((tmp_path / "fine.pt.run.json").read_text())
    assert [e["step"] for e in rec["epochs"]] == [0, 1, 2]
    kept = [e for e in rec["epochs"] if e["kept"]]
    accs = [e["val"]["nn_accuracy"] for e in rec["epochs"]]
    assert len(kept) == 1 and kept[0]["val"]["nn_accuracy"] == max(accs)
    assert rec["kept_step"] == kept[0]["step"] and f"kept step {rec['kept_step']}" in res.output
    model = xfeat.load(pretrained=False)
    model.load_state_dict(torch.load(out, weights_only=True))  # strict: an XFeat state dict


def test_cli_train_sascm_refuses_one_date(make_geotiff, tmp_path):
    early, _ = _two_dates(make_geotiff, (256, 256))
    res = CliRunner().invoke(main, ["train", "sascm", str(early), "-o", str(tmp_path / "h.pt")])
    assert res.exit_code == 1 and "2 dates" in res.output and "Traceback" not in res.output


def test_fine_warp_correspondences_are_exact():
    from tests.conftest import texture

    rng = np.random.default_rng(0)
    img = texture(256, 256, seed=5)
    conf = fine.WarpConf(jitter=0.0)
    im0, im1, h = fine.warp_pair(img, img, rng, conf)
    idx, xy1 = fine.correspondences(h, conf.out_px)
    assert len(idx) > 100
    n = conf.out_px // 8
    x0 = (idx % n + 0.5) * 8
    y0 = (idx // n + 0.5) * 8
    a = im0[y0.astype(int), x0.astype(int)].astype(float)
    b = im1[np.rint(xy1[:, 1] - 0.5).astype(int), np.rint(xy1[:, 0] - 0.5).astype(int)]
    # same ground under the warp: colours agree far better than with a shuffled pairing
    err = np.abs(a - b).mean()
    assert err < 0.5 * np.abs(a - b[rng.permutation(len(b))]).mean()


def test_fine_tiny_training_lowers_the_loss():
    from mapdb.models import xfeat
    from tests.conftest import texture

    torch.manual_seed(0)
    model = xfeat.load(pretrained=False)
    rng = np.random.default_rng(0)
    conf = fine.WarpConf(out_px=128, crop_px=192)
    img = texture(192, 192, seed=7)
    pair = [fine.warp_pair(img, img, rng, conf)]
    before = fine.evaluate(model, pair)["desc_loss"]
    fine.train(model, pair * 6, pair,
               fine.FineTrainConf(steps=6, lr=1e-3, epoch_steps=6, keep="last"))
    after = fine.evaluate(model, pair)["desc_loss"]
    assert after < before, (before, after)
    # only the descriptor trunk and reliability head moved; the keypoint head is frozen
    assert not any(p.requires_grad for p in model.parameters())


def test_fine_training_keeps_the_best_validated_weights():
    from mapdb.models import xfeat
    from tests.conftest import texture

    torch.manual_seed(0)
    model = xfeat.load(pretrained=False)
    rng = np.random.default_rng(1)
    conf = fine.WarpConf(out_px=128, crop_px=192)
    train = [fine.warp_pair(texture(192, 192, seed=s), texture(192, 192, seed=s), rng, conf)
             for s in (1, 2)]
    val = [fine.warp_pair(texture(192, 192, seed=9), texture(192, 192, seed=9), rng, conf)]
    entries = fine.train(model, train * 3, val,
                         fine.FineTrainConf(steps=8, lr=3e-3, epoch_steps=2))
    kept = [e for e in entries if e["kept"]]
    assert len(kept) == 1
    accs = [e["val"]["nn_accuracy"] for e in entries]
    assert kept[0]["val"]["nn_accuracy"] == max(accs)
    assert kept[0]["step"] == entries[accs.index(max(accs))]["step"]  # the first at the best
    # the model holds those weights: its validation is the kept entry's, to the digit
    assert fine.evaluate(model, val) == pytest.approx(kept[0]["val"])


def test_fine_training_of_the_heads_leaves_the_backbone_as_it_was():
    from mapdb.models import xfeat
    from tests.conftest import texture

    torch.manual_seed(0)
    model = xfeat.load(pretrained=False)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    rng = np.random.default_rng(2)
    conf = fine.WarpConf(out_px=128, crop_px=192)
    pair = [fine.warp_pair(texture(192, 192, seed=4), texture(192, 192, seed=4), rng, conf)]
    fine.train(model, pair * 3, [], fine.FineTrainConf(steps=3, lr=1e-3, train="heads"))
    moved = {n.split(".")[0] for n, p in model.named_parameters()
             if not torch.equal(p, before[n])}
    assert moved == {"block_fusion", "heatmap_head"}, moved
    with pytest.raises(ValueError, match="'all', 'heads'"):
        fine.FineTrainConf(train="backbone")


def test_best_keeps_the_parameters_of_the_best_score():
    from mapdb.train.loop import Best

    m = torch.nn.Linear(2, 1)
    best = Best()
    for step, score in enumerate([0.5, float("nan"), 0.7, None, 0.6]):
        with torch.no_grad():
            m.weight.fill_(step)
        best.offer(step, score, m)
    best.restore(m)
    assert best.step == 2 and best.score == 0.7 and m.weight[0, 0].item() == 2.0
    low = Best(higher_is_better=False)
    for step, score in enumerate([3.0, 1.0, 2.0]):
        low.offer(step, score, m)
    assert low.step == 1


def test_query_loads_fine_weights_through_the_registry(tmp_path):
    from mapdb.models import xfeat
    from mapdb.query.conf import QueryConf
    from mapdb.query.match import Matcher

    torch.manual_seed(3)
    m = xfeat.load(pretrained=False)
    torch.save(m.state_dict(), tmp_path / "fine.pt")
    matcher = Matcher(QueryConf.coerce({"fine_weights": tmp_path / "fine.pt"}))
    k = "block1.0.layer.0.weight"
    import copy

    from mapdb import fine

    # the matcher runs them with BatchNorm folded in (fine.for_cpu_inference)
    want = fine.for_cpu_inference(copy.deepcopy(m)).state_dict()[k]
    assert torch.equal(matcher.model.state_dict()[k], want)
    torch.save({"nope": torch.zeros(1)}, tmp_path / "bad.pt")
    from mapdb.errors import WeightsError

    with pytest.raises(WeightsError, match="bad.pt"):
        Matcher(QueryConf.coerce({"fine_weights": tmp_path / "bad.pt"}))


def test_shipped_head_loads_checked_and_is_not_the_default(tmp_path, monkeypatch):
    from mapdb import weights as weights_mod
    from mapdb.errors import WeightsError
    from mapdb.query.conf import QueryConf

    path = weights_mod.find("sascm_head")  # package data, sha256-checked
    assert path.name == "sascm_head.pt" and path.with_suffix(".md").is_file()
    head = sascm_model.load()
    assert head.conf == {"channels": (16, 16, 1), "kernel": 3}
    assert QueryConf().head is None  # the query stays training-free unless told
    # a damaged copy where the registry looks is refused, naming the file
    bad = tmp_path / "sascm_head.pt"
    bad.write_bytes(path.read_bytes()[:-1] + b"x")
    monkeypatch.setenv("MAPDB_WEIGHTS", str(tmp_path))
    with pytest.raises(WeightsError, match="sha256"):
        sascm_model.load()


def test_the_shared_loop_records_epochs_skips_empty_steps_and_keeps_its_budget():
    from mapdb.train.loop import Batches, optimise

    seen = []
    last = optimise(lambda i: None if i == 2 else float(i), lambda i, ls: seen.append((i, ls)),
                    steps=5, epoch_steps=2)
    assert last == 5 and seen == [(2, [1.0]), (4, [3.0, 4.0]), (5, [5.0])]
    seen.clear()
    assert optimise(lambda i: 0.0, lambda i, ls: seen.append(i), steps=100, epoch_steps=50,
                    minutes=1e-9) == 1 and seen == [1]  # out of time: recorded, then stopped
    b = Batches(10, 3, np.random.default_rng(0))
    first = np.concatenate([b.next() for _ in range(3)])
    assert len(set(first.tolist())) == 9 and len(b.next()) == 3  # no repeats within a pass
