"""The EMA of the weights against the recurrence written out by hand."""
from __future__ import annotations

import pytest
import torch

from model.ema import EMA


def test_ema_follows_the_warmed_up_recurrence():
    net = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        net.weight.fill_(5.0)
    ema = EMA(net, decay=0.9)
    expected = 5.0
    for step, value in enumerate([1.0, 2.0, 3.0, 4.0, 10.0] + [0.0] * 200):
        with torch.no_grad():
            net.weight.fill_(value)
        ema.update(net, step)
        decay = min(0.9, (1 + step) / (10 + step))   # 0.1, 2/11, 3/12, ... then 0.9 from step 80 on
        expected = decay * expected + (1 - decay) * value
        assert float(ema.model.weight) == pytest.approx(expected, rel=1e-5, abs=1e-6)
    # The first update keeps only 10 % of the initial weights (a constant 0.9 would keep 90 %).
    assert ema.decay_at(0) == 0.1 and ema.decay_at(80) == 0.9


def test_initial_weights_fade_from_a_short_run():
    """After 1500 updates with decay 0.999, what is left of the initial weights: the warm-up
    product prod_k min(0.999, (1 + k) / (10 + k)), versus 0.999^1500 = 22 % without it."""
    net = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        net.weight.fill_(1.0)
    ema = EMA(net, decay=0.999)
    with torch.no_grad():
        net.weight.fill_(0.0)
    for step in range(1500):
        ema.update(net, step)
    left = 1.0
    for k in range(1500):
        left *= min(0.999, (1 + k) / (10 + k))
    assert float(ema.model.weight) == pytest.approx(left, rel=1e-4)
    assert left < 1e-6 < 0.999 ** 1500
