"""Tests of ``experiments.learn_weights``: inverse optimal control through the layer's gradient
with respect to the cost weights recovers hidden weights from demonstrations, and draws its figure."""
from __future__ import annotations

import math

import torch

from experiments import learn_weights


def test_learning_the_weights_recovers_the_hidden_ones(tmp_path):
    # inverse optimal control through the layer's gradient with respect to the cost weights:
    # from the paper's weights, the hidden ones are recovered (log-ratios to a fixed weight)
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        r = learn_weights.learn(T=10, demos=6, steps=80, log=None)
    finally:
        torch.set_num_threads(n)
    assert r.losses[-1] < 1e-3 * r.losses[0], (r.losses[0], r.losses[-1])
    start = {k: abs(math.log(learn_weights.PAPER[k] / r.hidden[k])) for k in r.hidden}
    for k, e in r.errors().items():
        assert e < 0.1 * start[k], (k, r.weights[-1][k], r.hidden[k])  # within 10 % of the way back
    path = learn_weights.figure(r, tmp_path / "w.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
