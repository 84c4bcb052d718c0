"""Polishing in ``torch_argmin.adapt`` (``polish=k`` Newton steps or ``polish="converge"`` after
Algorithm 1): it lowers the cost and keeps the line-search record; to convergence it is an optimum
that a warm re-solve (our Newton or IPOPT) also finds; its tolerance (``polish_tol``) and cap
(``polish_cap``) are the caller's. On the Panda priors of ``_adapt_helpers.py``.
"""
from __future__ import annotations

import pytest
import torch

from _adapt_helpers import B, NAMES, perturb
from torch_argmin import SolveResult, adapt, solve


@pytest.mark.parametrize("name", NAMES)
def test_polish(adapt_priors, name):
    pr = adapt_priors[name]
    pt = perturb(name, pr.p, 0.1, seed=6)
    plain = adapt(pr.problem, pr.xi, pr.p, pt)
    polished = adapt(pr.problem, pr.xi, pr.p, pt, polish=1)
    assert plain.polish is None
    assert isinstance(polished.polish, SolveResult)
    assert polished.polish.xi.shape == pr.xi.shape
    assert bool((polished.cost <= plain.cost).all()), (polished.cost, plain.cost)
    assert bool((polished.cost < plain.cost).any())
    torch.testing.assert_close(polished.cost, pr.problem.cost(polished.xi, pt), rtol=1e-12, atol=0)
    torch.testing.assert_close(polished.p_reached, pr.problem.achieved(polished.xi), rtol=0, atol=0)
    assert bool((polished.xi >= pr.problem.lower).all()) and bool((polished.xi <= pr.problem.upper).all())
    # polishing comes after Algorithm 1: the line-search record is the same
    assert polished.iterations.tolist() == plain.iterations.tolist()
    torch.testing.assert_close(polished.eta_history, plain.eta_history, rtol=0, atol=0, equal_nan=True)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("steps", [30, 1])
def test_polish_converge_is_the_exact_re_solve(adapt_priors, name, steps):
    """Predictor (bound-aware Algorithm 1, up to 30 steps or the single step of the experiments'
    exact adaptation) then corrector (Newton to convergence): the result is an optimum of the
    perturbed problem that a warm re-solve from the prior also finds, by our Newton or by IPOPT
    (the problems are not convex: on one final-position case the two re-solves end in different
    local optima, 0.935 and 1.134, and the adaptation in IPOPT's)."""
    pytest.importorskip("casadi")
    pr = adapt_priors[name]
    pt = perturb(name, pr.p, 0.1, seed=6)
    res = adapt(pr.problem, pr.xi, pr.p, pt, bounds="active", linear_solver="damped", polish="converge",
                max_iters=steps)
    assert int(res.iterations.max()) <= steps
    assert res.polish.status == ["converged"] * B, res.polish.status
    assert float(res.polish.projected_gradient.max()) <= 1e-8
    newton, ipopt = solve(pr.problem, pt, pr.xi), solve(pr.problem, pt, pr.xi, method="ipopt")
    same = lambda ref: (res.cost - ref.cost).abs() <= 1e-8 * ref.cost.abs()
    assert bool((same(newton) | same(ipopt)).all()), (res.cost, newton.cost, ipopt.cost)


def test_polish_tolerance_and_cap(adapt_priors):
    """The corrector's tolerance and cap are the caller's: a loose tolerance stops earlier (every
    problem within it), a cap of one step stops the problems that need more with ``max_iters``,
    and the default tolerance is the solver's (1e-8 in float64)."""
    pr = adapt_priors["via-point"]
    pt = perturb("via-point", pr.p, 0.1, seed=6)
    kw = dict(bounds="active", linear_solver="damped", polish="converge", max_iters=1)
    tight = adapt(pr.problem, pr.xi, pr.p, pt, **kw)
    explicit = adapt(pr.problem, pr.xi, pr.p, pt, polish_tol=1e-8, **kw)
    assert torch.equal(tight.polish.iterations, explicit.polish.iterations) and torch.equal(tight.xi, explicit.xi)
    loose = adapt(pr.problem, pr.xi, pr.p, pt, polish_tol=1e-3, **kw)
    assert tight.polish.status == loose.polish.status == ["converged"] * B
    assert float(tight.polish.projected_gradient.max()) <= 1e-8
    assert float(loose.polish.projected_gradient.max()) <= 1e-3
    assert bool((loose.polish.iterations <= tight.polish.iterations).all())
    assert bool((loose.polish.iterations < tight.polish.iterations).any()), (loose.polish.iterations, tight.polish.iterations)
    capped = adapt(pr.problem, pr.xi, pr.p, pt, polish_cap=1, **kw)
    assert capped.polish.iterations.tolist() == [min(1, k) for k in tight.polish.iterations.tolist()]
    for s, k in zip(capped.polish.status, tight.polish.iterations.tolist()):
        assert s == ("converged" if k <= 1 else "max_iters"), (capped.polish.status, tight.polish.iterations)
