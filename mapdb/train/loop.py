"""The optimisation loop every `mapdb train` run shares: steps, epochs, a wall-time budget."""

from __future__ import annotations

import logging
import time
from typing import Callable, Optional

logger = logging.getLogger(__name__)


def optimise(step: Callable[[int], Optional[float]], record: Callable[[int, list], None],
             steps: int, epoch_steps: int, minutes: Optional[float] = None,
             t0: Optional[float] = None) -> int:
    """Run `step(i)` for i = 1..steps (it returns the step's loss, or None when the step had
    nothing to learn from); `record(i, losses)` with the losses since the last record every
    `epoch_steps` steps, at the last step and when `minutes` of wall time since `t0` (default:
    now) are spent, which ends the loop. Returns the last step run."""
    t0 = time.perf_counter() if t0 is None else t0
    losses: list = []
    i = 0
    for i in range(1, steps + 1):
        loss = step(i)
        if loss is not None:
            losses.append(loss)
        out_of_time = minutes is not None and time.perf_counter() - t0 > 60 * minutes
        if i % epoch_steps == 0 or i == steps or out_of_time:
            record(i, losses)
            losses = []
        if out_of_time:
            logger.info("time budget of %.1f min reached at step %d", minutes, i)
            break
    return i


class Batches:
    """Index batches over n items in a seeded shuffled order, reshuffled when a batch would run
    past the end (every item once per pass, no short batch)."""

    def __init__(self, n: int, batch: int, rng) -> None:
        self.n, self.batch, self.rng = n, batch, rng
        self.order, self.at = rng.permutation(n), 0

    def next(self):
        if self.at + self.batch > len(self.order):
            self.order, self.at = self.rng.permutation(self.n), 0
        idx = self.order[self.at:self.at + self.batch]
        self.at += self.batch
        return idx


class Best:
    """The model's parameters at its best validation score so far: a run keeps these, not the
    last step's (a fine-tune's validation accuracy peaks early and falls while its loss goes
    on falling). Scores that are None or NaN never count."""

    def __init__(self, higher_is_better: bool = True) -> None:
        self.sign = 1.0 if higher_is_better else -1.0
        self.step: Optional[int] = None
        self.score: Optional[float] = None
        self.state: Optional[dict] = None

    def offer(self, step: int, score: Optional[float], model) -> bool:
        if score is None or score != score:
            return False
        if self.score is not None and self.sign * score <= self.sign * self.score:
            return False
        self.step, self.score = step, float(score)
        self.state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        return True

    def restore(self, model) -> None:
        if self.state is not None:
            model.load_state_dict(self.state)


def emit(entries: list, e: dict, log: Optional[Callable[[dict], None]]) -> None:
    """Keep a log entry, write it to the logger and pass it on."""
    entries.append(e)
    logger.info("step %d: %s", e["step"], e)
    if log:
        log(e)
