"""Tests of ``experiments.learn``: the learning example trains a network through ArgminLayer (at a
small size) and lowers its loss tenfold."""
from __future__ import annotations

import torch

from experiments.learn import train


def test_training_through_the_layer_lowers_the_loss_tenfold():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        r = train(T=12, mid=5, probe=9, batch=8, steps=40, log=None)
    finally:
        torch.set_num_threads(n)
    assert all(torch.isfinite(torch.tensor(r.losses)))
    assert r.drop >= 10.0, (r.first, r.last)
