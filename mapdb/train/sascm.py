"""Weak-supervision training of the SASCM neighbourhood-consensus head (the paper's "Model Training").

As NCNet (Rocco et al. 2018): no correspondences are labelled, only whether a frame and a tile
show the same place. The filtered tensor M~ = SoftMNN(N(S) + N(S^T)^T) of a pair is softmaxed
along each image's cells (eqs. 8-9); the score of the pair is the mean over the frame's cells of
their hard-assigned (max) probability in the tile plus the same from the tile's side, and the loss
is -y * score (y = +1 positive, -1 negative): confident one-to-one matches on true pairs, flat
ones on false pairs. The backbone is frozen (features cached by `mapdb.train.pairs`), so a step
costs only the head's 4D convolutions.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import torch

from mapdb import coarse
from mapdb.train.pairs import Dataset
from mapdb.train.loop import Batches, emit, optimise

logger = logging.getLogger(__name__)


def filtered(head: torch.nn.Module, fa: torch.Tensor, fb: torch.Tensor) -> torch.Tensor:
    """M~ of a batch, the same chain as `coarse.coarse_match` with a head:
    fa (B, C, ha, wa), fb (B, C, hb, wb) -> (B, ha, wa, hb, wb)."""
    s = coarse.soft_mnn(coarse.correlation_4d(fa, fb))
    return coarse.soft_mnn(coarse.symmetric_filter(head, s))


def pair_score(m: torch.Tensor, temperature: float = 1.0) -> torch.Tensor:
    """(B, ha, wa, hb, wb) -> (B,): mean over B cells of max_A softmax_A (M~^U side) plus mean
    over A cells of max_B softmax_B (M~^S side); each term in (0, 1]."""
    b, ha, wa, hb, wb = m.shape
    flat = m.reshape(b, ha * wa, hb * wb) / temperature
    pa = torch.softmax(flat, dim=1).amax(dim=1).mean(dim=1)
    pb = torch.softmax(flat, dim=2).amax(dim=2).mean(dim=1)
    return pa + pb


def weak_loss(m: torch.Tensor, y: torch.Tensor, temperature: float = 1.0) -> torch.Tensor:
    """-y [mean(M~^U) + mean(M~^S)], averaged over the batch; y (B,) in {+1, -1}."""
    return -(y.to(m) * pair_score(m, temperature)).mean()


def identity_init(head: torch.nn.Module, gain: float = 5.0, noise: float = 0.1,
                  seed: int = 0) -> torch.nn.Module:
    """Start the head at the training-free path: channel 0 of every layer passes its input's
    channel 0 through the centre tap (the last layer times `gain`, so M~ at the head's T = 1 is
    about as peaked as SoftMNN at the training-free T = 0.1); every other weight keeps its random
    init times `noise`, biases 0. Training then moves away from SoftMNN only where the loss gains.
    A random head's M~ is nearly flat at T = 1, and the weak loss's gradients vanish there."""
    g = torch.Generator().manual_seed(seed)
    layers = list(head.layers)
    with torch.no_grad():
        for n, layer in enumerate(layers):
            w = layer.weight
            w.copy_(torch.empty_like(w).uniform_(-1, 1, generator=g)
                    * noise / (w[0].numel() ** 0.5))
            c = w.shape[2] // 2
            w[0, 0, c, c, c, c] = gain if n == len(layers) - 1 else 1.0
            layer.bias.zero_()
    return head


@dataclass(frozen=True)
class TrainConf:
    steps: int = 600  # optimiser steps at most
    minutes: Optional[float] = None  # stop after this much wall time (checked per step)
    batch: int = 4  # pairs per step
    lr: float = 5e-4  # Adam, as NCNet
    epoch_steps: int = 100  # validate and log every this many steps
    val_pairs: int = 64  # positives (and as many negatives) validated per epoch
    seed: int = 0


def _batch(ds: Dataset, idx: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    fa = torch.from_numpy(ds.frames[ds.pair_frame[idx]].astype(np.float32)).permute(0, 3, 1, 2)
    fb = torch.from_numpy(ds.tiles[ds.pair_tile[idx]].astype(np.float32)).permute(0, 3, 1, 2)
    return fa, fb, torch.from_numpy(ds.label[idx].astype(np.float32))


def centre_errors(ds: Dataset, idx: np.ndarray, head: Optional[torch.nn.Module]) -> dict:
    """Coarse matching of positive pairs as the query runs it (`coarse.coarse_match`): per pair
    the error (cells) of the frame centre's estimated cell in the tile (inf when none) and the
    match score (the query's supported-score fraction)."""
    err, score = [], []
    for i in idx:
        cm = coarse.coarse_match(torch.from_numpy(ds.frames[ds.pair_frame[i]].astype(np.float32))
                                 .permute(2, 0, 1),
                                 torch.from_numpy(ds.tiles[ds.pair_tile[i]].astype(np.float32))
                                 .permute(2, 0, 1), head=head)
        c = cm["center_b"]
        err.append(np.inf if c is None else float(np.hypot(c[0] - ds.truth[i, 0],
                                                            c[1] - ds.truth[i, 1])))
        score.append(float(cm["score"]))
    return {"err": np.array(err), "score": np.array(score)}


def evaluate(ds: Dataset, head: Optional[torch.nn.Module], n: Optional[int] = None,
             seed: int = 0) -> dict:
    """Validation metrics on up to n positives and n negatives of `ds`:
    tile_recall_1 (a frame's true tile scores above its negative tiles, among the frames whose
    negatives are in the sample), success@1 / @2 cells (frame centre found within 1 / 2 cells = 16 / 32 px of the truth),
    median centre error (cells), pair AUC (positives' coarse score above negatives'), and, with
    a head, the weak loss."""
    rng = np.random.default_rng(seed)
    pos = np.flatnonzero(ds.label > 0)
    neg = np.flatnonzero(ds.label < 0)
    if n is not None:
        pos = np.sort(rng.choice(pos, min(n, len(pos)), replace=False))
        neg = np.sort(rng.choice(neg, min(n, len(neg)), replace=False))
    p = centre_errors(ds, pos, head)
    q = centre_errors(ds, neg, head)
    auc = float((p["score"][:, None] > q["score"][None]).mean()
                + 0.5 * (p["score"][:, None] == q["score"][None]).mean()) if len(q["score"]) else \
        float("nan")
    # per frame: is its true tile scored above every negative tile of the same frame
    best_neg: dict = {}
    for i, sc in zip(neg, q["score"]):
        f = int(ds.pair_frame[i])
        best_neg[f] = max(best_neg.get(f, -np.inf), sc)
    wins = [sc > best_neg[int(ds.pair_frame[i])] for i, sc in zip(pos, p["score"])
            if int(ds.pair_frame[i]) in best_neg]
    out = {"pairs": int(len(pos) + len(neg)),
           "tile_recall_1": float(np.mean(wins)) if wins else float("nan"),
           "success_1cell": float((p["err"] <= 1.0).mean()),
           "success_2cell": float((p["err"] <= 2.0).mean()),
           "median_err_cells": float(np.median(p["err"])), "auc": auc}
    if head is not None:
        with torch.no_grad():
            losses = []
            both = np.concatenate([pos, neg])
            for k in range(0, len(both), 8):
                fa, fb, y = _batch(ds, both[k:k + 8])
                losses.append(float(weak_loss(filtered(head, fa, fb), y)) * len(y))
            out["loss"] = float(sum(losses) / max(len(both), 1))
    return out


def train(head: torch.nn.Module, train_ds: Dataset, val_ds: Optional[Dataset], conf: TrainConf,
          log: Optional[Callable[[dict], None]] = None) -> list[dict]:
    """Adam on the weak loss over shuffled training pairs; every `epoch_steps` steps (and at step
    0) a log entry with the mean training loss and, with `val_ds`, `evaluate` on a fixed subset.
    Returns the log entries (each also passed to `log`)."""
    torch.manual_seed(conf.seed)
    rng = np.random.default_rng(conf.seed)
    opt = torch.optim.Adam(head.parameters(), lr=conf.lr)
    entries: list[dict] = []
    t0 = time.perf_counter()

    def record(step: int, losses: list) -> None:
        e = {"step": step, "seconds": round(time.perf_counter() - t0, 1),
             "train_loss": float(np.mean(losses)) if losses else None}
        if val_ds is not None:
            head.eval()
            e["val"] = evaluate(val_ds, head, conf.val_pairs, conf.seed)
            head.train()
        emit(entries, e, log)

    record(0, [])
    head.train()
    batches = Batches(len(train_ds), conf.batch, rng)

    def one(step: int) -> float:
        fa, fb, y = _batch(train_ds, batches.next())
        loss = weak_loss(filtered(head, fa, fb), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        return float(loss.detach())

    optimise(one, record, conf.steps, conf.epoch_steps, conf.minutes, t0)
    head.eval()
    return entries
