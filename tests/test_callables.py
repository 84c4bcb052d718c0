"""A user problem's callables checked once, before the work, naming the callable: ``cost`` must be
differentiable in ``xi`` (every method differentiates it) and floating; ``achieved`` (for
``adapt``) must return a tensor of ``p``'s shape, dtype and device."""
from __future__ import annotations

import pytest
import torch

import torch_argmin as ta

from _helpers import UnitBoxQuadratic

F64 = torch.float64


Quadratic = UnitBoxQuadratic  # f = 0.5 |xi - p|^2 in [0, 1]^2, achieved(xi) = xi


class Detached(Quadratic):
    def cost(self, xi, p):  # a cost computed on a detached copy: no gradient reaches xi
        return super().cost(xi.detach(), p)


class ThroughNumpy(Quadratic):
    def cost(self, xi, p):
        return torch.from_numpy(0.5 * ((xi.detach() - p).numpy() ** 2).sum(-1))


class IntegerCost(Quadratic):
    def cost(self, xi, p):
        return (xi > p).sum(-1)


def _inputs(b=3):
    g = torch.Generator().manual_seed(0)
    return torch.rand(b, 2, generator=g, dtype=F64), torch.rand(b, 2, generator=g, dtype=F64)


ENTRIES = {
    "solve": lambda pr, xi, p: ta.solve(pr, p, xi),
    "solve-slsqp": lambda pr, xi, p: ta.solve(pr, p, xi, method="slsqp"),
    "adapt": lambda pr, xi, p: ta.adapt(pr, xi, p, p + 0.05),
    "layer": lambda pr, xi, p: ta.ArgminLayer(pr)(p, xi),
    "sensitivity": lambda pr, xi, p: ta.sensitivity(pr, xi, p),
}


@pytest.mark.parametrize("entry", list(ENTRIES))
@pytest.mark.parametrize("problem", [Detached, ThroughNumpy])
def test_cost_without_a_gradient_is_named_before_the_work(entry, problem):
    xi, p = _inputs()
    with pytest.raises(ValueError, match=r"problem.cost: expected a cost differentiable in xi"):
        ENTRIES[entry](problem(), xi, p)


@pytest.mark.parametrize("entry", ["solve", "adapt"])
def test_integer_cost_is_refused(entry):
    xi, p = _inputs()
    with pytest.raises(ValueError, match=r"problem.cost: expected a floating-point tensor, got torch.int64"):
        ENTRIES[entry](IntegerCost(), xi, p)


@pytest.mark.parametrize("achieved,match", [
    (lambda xi: xi[:, :1], r"problem.achieved: expected a tensor of shape \(3, 2\) \(that of p_prior"),
    (lambda xi: xi.sum(-1), r"problem.achieved: expected a tensor of shape \(3, 2\)"),
    (lambda xi: xi.tolist(), r"problem.achieved: expected a tensor of shape \(3, 2\) .*got list"),
    (lambda xi: xi.float(), r"problem.achieved: expected torch.float64 on cpu \(that of p_prior\), got torch.float32"),
])
def test_achieved_of_a_wrong_shape_or_dtype_is_named_before_the_work(achieved, match):
    problem = Quadratic()
    calls = []
    problem.achieved = lambda xi: calls.append(1) or achieved(xi)
    xi, p = _inputs()
    with pytest.raises(ValueError, match=match):
        ta.adapt(problem, xi, p, p + 0.05)
    assert len(calls) == 1  # checked once, on the prior, before any step


def test_good_callables_pass_and_are_called_as_before():
    xi, p = _inputs()
    r = ta.adapt(Quadratic(), xi, p, p + 0.05)
    assert r.xi.shape == xi.shape and bool(torch.isfinite(r.cost).all())
