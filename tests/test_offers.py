"""What a problem offers is asked once, at the public boundary, into one record passed down."""
from __future__ import annotations

import pytest
import torch

import torch_argmin as ta
from torch_argmin import protocols

from _helpers import UnitBoxQuadratic

F64 = torch.float64


Quadratic = UnitBoxQuadratic  # f = 0.5 |xi - p|^2 in [0, 1]^2, achieved(xi) = xi


def test_the_record_of_a_trajectory_problem_and_of_a_user_problem(panda):
    fc = ta.FinalConfiguration(panda, T=6)
    o = protocols.offers(fc)
    assert o.check and o.check_names and o.take and o.structured and o.closed_form and o.kernel_form and o.casadi
    assert o.engine is None and o.with_engine("compiled").engine == "compiled"
    u = protocols.offers(Quadratic())
    assert u.achieved and not (u.check or u.take or u.structured or u.closed_form or u.kernel_form or u.casadi)
    assert not protocols.offers(object()).achieved  # an object that is no problem offers nothing


@pytest.mark.parametrize("entry", ["solve", "adapt", "sensitivity"])
def test_each_entry_asks_the_problem_once(monkeypatch, entry):
    calls = []
    real = protocols.offers
    monkeypatch.setattr(protocols, "offers", lambda problem: calls.append(1) or real(problem))
    xi, p = torch.full((3, 2), 0.5, dtype=F64), torch.rand(3, 2, dtype=F64, generator=torch.Generator().manual_seed(0))
    if entry == "solve":
        ta.solve(Quadratic(), p, xi)
    elif entry == "adapt":
        ta.adapt(Quadratic(), xi, p, p + 0.05, variant="active")
    else:
        ta.sensitivity(Quadratic(), ta.solve(Quadratic(), p, xi).xi, p)
        calls.pop(0)  # (the solve's)
    assert len(calls) == 1
