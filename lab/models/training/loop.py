# mypy: disable-error-code="import-not-found,import-untyped,misc,no-any-return"
"""What the training loops share: one optimiser step and the loss trace their logs and summaries report."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

LogFn = Callable[[dict[str, object]], None]


def optimiser_step(opt: torch.optim.Optimizer, loss: torch.Tensor) -> float:
    """One step on ``loss`` (gradients cleared first); the loss as a float, for the trace."""
    opt.zero_grad()
    loss.backward()
    opt.step()
    return float(loss.detach())


@dataclass
class LossTrace:
    """The last loss and its exponential moving average (weight 0.05 a step, the first loss as its start):
    single-batch losses jump, the average shows the trend in the logs."""

    last: float = math.nan
    ema: float | None = None

    def add(self, loss: float) -> float:
        """Record a step's loss; the average so far."""
        self.last = loss
        self.ema = loss if self.ema is None else 0.95 * self.ema + 0.05 * loss
        return self.ema

    def summary(self, seconds: float) -> dict[str, float]:
        """What a training stage returns: the last loss, its average and the stage's seconds."""
        return {"loss": self.last, "loss_ema": self.last if self.ema is None else self.ema, "seconds": seconds}
