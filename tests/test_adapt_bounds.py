"""``torch_argmin.adapt`` and the box constraints on Panda priors: ``bounds="active"`` holds the
variables at an active bound and steps on the free ones (against a dense direction restricted to
them), the paper's ``"ignore"`` lets them leave it; both modes agree where no bound is active; a
prior outside the bounds is clipped and reported (``clipped_prior``).
"""
from __future__ import annotations

import pytest
import torch

from _adapt_helpers import NAMES, T, assert_same, candidate_costs, check_result, dense_direction, perturb
from torch_argmin import PAPER_ETAS, adapt, solve
from torch_argmin.trajectory import FinalConfiguration


@pytest.fixture(scope="module")
def bounded(panda, adapt_priors):
    """A final-configuration prior whose most moving joint is capped below its peak, re-solved:
    some way-points of that joint sit at the cap with the gradient pushing outward."""
    pr = adapt_priors["final-configuration"]
    xi = pr.xi[:1]
    j = int((xi[0].amax(0) - xi[0].amin(0)).argmax())
    top, bottom = float(xi[0, :, j].max()), float(xi[0, :, j].min())
    cap = top - 0.3 * (top - bottom)
    lower = panda.lower.expand(T, 7).clone()
    upper = panda.upper.expand(T, 7).clone()
    upper[:, j] = cap
    prob = FinalConfiguration(panda, T=T, bounds=(lower, upper))
    res = solve(prob, pr.p[:1], prob.clip(xi), max_iters=40)
    assert res.converged.tolist() == [True]
    active = res.active
    assert 0 < int(active.sum()) < T and bool(active[..., j].any())
    return prob, res.xi, pr.p[:1], active, j


def test_active_mode_holds_active_variables(bounded):
    """With bounds="active" the first step leaves the active variables exactly where they are and
    follows -H_FF^{-1} C_F dp on the others; the paper's mode lets them leave the bound."""
    prob, xi, p, active, j = bounded
    pt = p.clone()
    pt[0, j] -= 0.2  # shift the capped joint's start and goal down, into the box
    pt[0, 7 + j] -= 0.2
    held = adapt(prob, xi, p, pt, bounds="active", max_iters=1)
    check_result(prob, held, xi, pt, 1)
    assert held.iterations.tolist() == [1]
    assert torch.equal(held.xi[active], xi[active])
    # the same step from dense derivatives restricted to the free variables
    delta = dense_direction(prob, xi, p, pt - p, free=~active.flatten(1))
    costs, cand = candidate_costs(prob, xi, delta, pt)
    best = int(costs[0].argmin())
    assert held.eta_history[0, 0].item() == PAPER_ETAS[best]
    torch.testing.assert_close(held.xi, cand[:, best], rtol=0, atol=1e-8)
    # the paper's mode moves some of them inside
    loose = adapt(prob, xi, p, pt, bounds="ignore", max_iters=1)
    check_result(prob, loose, xi, pt, 1)
    assert bool((loose.xi[active] < prob.upper.expand_as(xi)[active]).any())
    # both run to the end and lower the cost
    for bounds in ("active", "ignore"):
        res = adapt(prob, xi, p, pt, bounds=bounds)
        check_result(prob, res, xi, pt, 30)
        assert float(res.cost[0]) < float(res.cost_history[0, 0])


@pytest.mark.parametrize("name", NAMES)
def test_bound_modes_agree_without_active_bounds(adapt_priors, name):
    """Priors clear of the limits have no active variable: both modes take the same first step."""
    pr = adapt_priors[name]
    pt = perturb(name, pr.p, 0.1, seed=4)
    a = adapt(pr.problem, pr.xi, pr.p, pt, bounds="ignore", max_iters=1)
    b = adapt(pr.problem, pr.xi, pr.p, pt, bounds="active", max_iters=1)
    assert_same(a, b, atol=1e-10)


def test_prior_outside_bounds_is_clipped(adapt_priors):
    pr = adapt_priors["via-point"]
    prob = pr.problem
    bad = pr.xi.clone()
    bad[1, 3, 0] = prob.upper[3, 0] + 0.01
    bad[2, 7, 5] = prob.lower[7, 5] - 0.02
    clipped = prob.clip(bad)
    res = adapt(prob, bad, pr.p, pr.p.clone())
    assert res.clipped_prior.tolist() == [False, True, True, False]
    assert torch.equal(res.xi, clipped)
    pt = perturb("via-point", pr.p, 0.05, seed=5)
    for bounds in ("ignore", "active"):
        res = adapt(prob, bad, pr.p, pt, bounds=bounds)
        check_result(prob, res, bad, pt, 30)
        assert res.clipped_prior.tolist() == [False, True, True, False]
