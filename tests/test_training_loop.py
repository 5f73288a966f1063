"""The loss trace the training logs report (no torch needed: the module imports it only for types)."""

from __future__ import annotations

import math

import pytest

from lab.models.training.loop import LossTrace


def test_the_trace_starts_at_the_first_loss_and_averages_by_a_twentieth() -> None:
    trace = LossTrace()
    assert math.isnan(trace.summary(0.0)["loss"]) and math.isnan(trace.summary(0.0)["loss_ema"])
    assert trace.add(2.0) == 2.0
    assert trace.add(4.0) == pytest.approx(0.95 * 2.0 + 0.05 * 4.0)
    ema = trace.add(1.0)
    assert ema == pytest.approx(0.95 * (0.95 * 2.0 + 0.05 * 4.0) + 0.05 * 1.0)
    assert trace.summary(3.5) == {"loss": 1.0, "loss_ema": ema, "seconds": 3.5}
