"""``torch_argmin.adapt`` on small generic problems whose answers are worked out by hand: a box
quadratic (the bound modes ``"active"`` and ``"ignore"`` in closed form), a problem whose solution
is linear in ``p`` (one exact step), a singular Hessian (the undamped solve stops that problem, the
damped one steps) and a cost that is infinite beyond a barrier (non-finite candidates and priors).
"""
from __future__ import annotations

import math

import pytest
import torch

from _adapt_helpers import F64, LinearSolution
from torch_argmin import PAPER_ETAS, adapt


class BoxQuadratic:
    """``f = 0.5 |xi - p|^2`` over ``xi (B, 1, 2)`` in ``[0, 1]^2``; ``achieved(xi) = xi``: the
    optimum is ``clip(p)`` and the sensitivity is the identity on the free variables."""

    lower = torch.zeros(1, 2, dtype=F64)
    upper = torch.ones(1, 2, dtype=F64)

    def cost(self, xi, p):
        return 0.5 * (xi.reshape(xi.shape[0], -1) - p).square().sum(-1)

    def achieved(self, xi):
        return xi.reshape(xi.shape[0], -1).clone()


def test_box_quadratic_bound_modes_closed_form():
    """The prior (1, 0.5) is optimal for p = (1.5, 0.5), variable 0 active at its upper bound; the
    target (0.8, 0.5) pulls it inside. Held fixed ("active") no step lowers the cost; the paper's
    mode ("ignore") steps to 1 - 0.7 eta with the best eta = 0.3, then reaches the target."""
    prob = BoxQuadratic()
    xi0 = torch.tensor([[[1.0, 0.5]]], dtype=F64)
    p0 = torch.tensor([[1.5, 0.5]], dtype=F64)
    pt = torch.tensor([[0.8, 0.5]], dtype=F64)
    held = adapt(prob, xi0, p0, pt, bounds="active", max_iters=5)
    assert held.stop_reason == ["no_decrease"] and held.iterations.tolist() == [0]
    assert torch.equal(held.xi, xi0)
    free = adapt(prob, xi0, p0, pt, bounds="ignore", max_iters=5)
    assert free.stop_reason == ["reached"] and free.iterations.tolist() == [2]
    assert free.eta_history[0, :2].tolist() == [0.3, 1.0]
    torch.testing.assert_close(free.xi, pt.reshape(1, 1, 2), rtol=0, atol=1e-15)
    # pushed further out, both modes move only the free variable and stop at the bound
    pt = torch.tensor([[1.7, 0.2]], dtype=F64)
    for bounds in ("active", "ignore"):
        res = adapt(prob, xi0, p0, pt, bounds=bounds, max_iters=5)
        torch.testing.assert_close(res.xi, torch.tensor([[[1.0, 0.2]]], dtype=F64), rtol=0, atol=1e-15)
        assert res.iterations.tolist() == [1] and res.stop_reason == ["no_decrease"]


@pytest.mark.parametrize("select", ["min-cost", "max-eta"])
def test_generic_problem_one_exact_step(select):
    prob = LinearSolution()
    p0 = torch.tensor([[0.3, -0.2], [1.0, 0.5]], dtype=F64)
    pt = p0 + torch.tensor([[0.1, 0.2], [-0.3, 0.05]], dtype=F64)
    xi0 = (p0 @ prob.A.T).reshape(2, 1, 4)
    res = adapt(prob, xi0, p0, pt, select=select)
    assert res.stop_reason == ["reached", "reached"] and res.iterations.tolist() == [1, 1]
    assert res.eta_history[:, 0].tolist() == [1.0, 1.0]
    torch.testing.assert_close(res.xi, (pt @ prob.A.T).reshape(2, 1, 4), rtol=0, atol=1e-14)
    torch.testing.assert_close(res.p_reached, pt, rtol=0, atol=1e-14)


class FlatDirection:
    """``f = 3 (xi_0 - p)^2 + v xi_1^2`` over ``xi (B, 1, 2)``, ``achieved(xi) = xi_0``, with per
    problem weights ``v (B,)``: where ``v = 0`` the Hessian ``diag(6, 0)`` is singular."""

    lower = -math.inf
    upper = math.inf

    def __init__(self, v):
        self.v = v

    def cost(self, xi, p):
        x = xi.reshape(xi.shape[0], -1)
        return 3.0 * (x[:, 0] - p[:, 0]).square() + self.v * x[:, 1].square()

    def achieved(self, xi):
        return xi.reshape(xi.shape[0], -1)[:, :1].clone()

    def take(self, index):
        return FlatDirection(self.v[index])


def test_singular_system_stops_the_problem():
    """The authors' undamped solve cannot step where H is singular: that problem stops at once
    with ``singular`` (keeping its prior), the others of the batch go on; the damped solve (ours)
    steps there too."""
    prob = FlatDirection(torch.tensor([1.0, 0.0, 2.0], dtype=F64))
    xi0 = torch.tensor([[[0.2, 0.0]], [[0.4, 0.0]], [[-0.1, 0.0]]], dtype=F64)
    p0 = xi0[:, 0, :1].clone()
    pt = p0 + 0.3
    res = adapt(prob, xi0, p0, pt)
    assert res.stop_reason == ["reached", "singular", "reached"], res.stop_reason
    assert res.iterations.tolist() == [1, 0, 1]
    assert res.info["candidates"] == 2 * len(PAPER_ETAS)  # the singular problem is not searched
    assert torch.equal(res.xi[1], xi0[1])
    torch.testing.assert_close(res.p_reached[[0, 2]], pt[[0, 2]], rtol=0, atol=1e-14)
    assert not bool(res.damped.any())
    damped = adapt(prob, xi0, p0, pt, linear_solver="damped")
    assert damped.stop_reason == ["reached"] * 3 and damped.damped.tolist() == [False, True, False]
    torch.testing.assert_close(damped.p_reached, pt, rtol=0, atol=1e-6)


class Barrier:
    """``f = 0.5 |xi - p|^2``, infinite where ``xi_0 > 0.9``; no bounds; ``achieved(xi) = xi``."""

    lower = -math.inf
    upper = math.inf

    def cost(self, xi, p):
        x = xi.reshape(xi.shape[0], -1)
        f = 0.5 * (x - p).square().sum(-1)
        return torch.where(x[:, 0] > 0.9, torch.full_like(f, math.inf), f)

    def achieved(self, xi):
        return xi.reshape(xi.shape[0], -1).clone()


@pytest.mark.parametrize("select", ["min-cost", "max-eta"])
def test_nonfinite_costs(select):
    """Candidates of infinite cost are never taken; a prior of infinite cost stops at once."""
    prob = Barrier()
    xi0 = torch.tensor([[[0.2, 0.0]], [[0.95, 0.0]]], dtype=F64)
    p0 = xi0.reshape(2, 2).clone()
    pt = torch.tensor([[1.5, 0.0], [1.5, 0.0]], dtype=F64)
    res = adapt(prob, xi0, p0, pt, select=select, max_iters=1)
    # problem 0: 0.2 + 1.3 eta passes 0.9 after eta = 0.538; the best finite candidate is eta = 0.5
    assert res.eta_history[0, 0].item() == 0.5
    torch.testing.assert_close(res.xi[0], torch.tensor([[0.85, 0.0]], dtype=F64), rtol=0, atol=1e-15)
    assert res.stop_reason == ["max_iters", "nonfinite"] and res.iterations.tolist() == [1, 0]
    assert torch.equal(res.xi[1], xi0[1]) and math.isinf(res.cost[1].item())
    # then 0.85 + 0.65 eta <= 0.9 leaves eta = 0.05, and from 0.8825 no eta of the grid is finite
    res = adapt(prob, xi0[:1], p0[:1], pt[:1], select=select)
    assert res.eta_history[0, :2].tolist() == [0.5, 0.05] and res.stop_reason == ["no_decrease"]
    torch.testing.assert_close(res.xi, torch.tensor([[[0.8825, 0.0]]], dtype=F64), rtol=0, atol=1e-15)
