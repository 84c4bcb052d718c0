"""The line search of ``torch_argmin.adapt``: the two selection rules (``select="min-cost"``: the
least cost over the eta grid; ``"max-eta"``: the largest eta that lowers the cost) against
candidates scored here from a dense direction, their independence of the grid's order, and how
few candidates ``max-eta`` scores (counted where the torch engine scores its candidates), on
the Panda priors of ``_adapt_helpers.py``.
"""
from __future__ import annotations


import importlib

import pytest
import torch

from _adapt_helpers import B, ETAS, NAMES, candidate_costs, dense_direction, perturb
from torch_argmin import PAPER_ETAS, adapt

adapt_module = importlib.import_module("torch_argmin.adapt")  # the module (the package's adapt is the function)


@pytest.mark.parametrize("name", NAMES)
def test_selection_rules_by_hand(adapt_priors, name):
    """One step of each rule against candidates scored here from a dense direction: min-cost takes
    the least cost, max-eta the largest eta that lowers the cost."""
    pr = adapt_priors[name]
    pt = perturb(name, pr.p, 0.2)
    delta = dense_direction(pr.problem, pr.xi, pr.p, pt - pr.p)
    costs, cand = candidate_costs(pr.problem, pr.xi, delta, pt)
    f0 = pr.problem.cost(pr.xi, pt)
    lower = costs < f0[:, None]
    assert bool(lower.any(1).all())
    want_min = costs.argmin(1)
    want_max = torch.where(lower, torch.arange(len(ETAS)), -1).amax(1)
    # the decisions are not near ties
    scale = f0[:, None]
    gap = costs.sort(1).values
    assert bool(((gap[:, 1] - gap[:, 0]) / f0 > 1e-8).all())
    assert bool(((costs - scale).abs() / scale > 1e-8).all())
    for select, want in (("min-cost", want_min), ("max-eta", want_max)):
        res = adapt(pr.problem, pr.xi, pr.p, pt, select=select, max_iters=1)
        assert res.eta_history[:, 0].tolist() == ETAS[want].tolist(), select
        rows = torch.arange(B)
        torch.testing.assert_close(res.xi, cand[rows, want], rtol=0, atol=1e-7)
        torch.testing.assert_close(res.cost, costs[rows, want], rtol=1e-7, atol=0)
    if name != "final-configuration":  # the two rules differ on these problems
        assert bool((want_min != want_max).any())


def test_min_cost_ignores_eta_order(adapt_priors):
    pr = adapt_priors["final-position"]
    pt = perturb("final-position", pr.p, 0.2)
    a = adapt(pr.problem, pr.xi, pr.p, pt, max_iters=1)
    b = adapt(pr.problem, pr.xi, pr.p, pt, max_iters=1, etas=PAPER_ETAS[::-1])
    assert a.eta_history.tolist() == b.eta_history.tolist()
    torch.testing.assert_close(a.xi, b.xi, rtol=0, atol=0)


def test_max_eta_ignores_eta_order(adapt_priors):
    pr = adapt_priors["via-point"]
    pt = perturb("via-point", pr.p, 0.2)
    a = adapt(pr.problem, pr.xi, pr.p, pt, max_iters=1, select="max-eta")
    b = adapt(pr.problem, pr.xi, pr.p, pt, max_iters=1, select="max-eta", etas=PAPER_ETAS[::-1])
    assert a.eta_history.tolist() == b.eta_history.tolist()


def _counting(monkeypatch, rows):
    """From here on, the torch engine's line search appends the size of every batch of candidates
    it scores to ``rows`` (through the one function that scores them, :func:`_problem.candidates`).
    Counted there, not by a subclass that wraps ``cost``: such a subclass is another problem, solved
    without the library's shortcuts (its derivatives would call ``cost`` too)."""
    real = adapt_module.candidates

    def counted(problem, x, d, steps, lo, hi, p, which=None):
        cand, cost = real(problem, x, d, steps, lo, hi, p, which)
        rows.append(cost.numel())
        return cand, cost

    monkeypatch.setattr(adapt_module, "candidates", counted)


def test_max_eta_scores_few_candidates(adapt_priors, monkeypatch):
    # max-eta tries the etas from the largest down, only where no larger one lowered the cost:
    # the same steps as scoring the whole grid, for a fraction of the candidates.
    pr = adapt_priors["via-point"]
    pt = perturb("via-point", pr.p, 0.05)
    rows = []
    _counting(monkeypatch, rows)
    counting = dict(engine="torch")  # the engine whose line search is counted
    res = adapt(pr.problem, pr.xi, pr.p, pt, select="max-eta", max_iters=3, **counting)
    lazy = sum(rows)
    # line searches: the accepted steps and the one that found no decrease
    searches = int(res.iterations.sum()) + sum(r == "no_decrease" for r in res.stop_reason)
    rows.clear()
    grid = adapt(pr.problem, pr.xi, pr.p, pt, select="min-cost", max_iters=3, **counting)
    grid_searches = int(grid.iterations.sum()) + sum(r == "no_decrease" for r in grid.stop_reason)
    assert sum(rows) == len(ETAS) * grid_searches
    assert lazy < len(ETAS) * searches
    # the result reports the candidates its line searches scored
    assert res.info["candidates"] == lazy and grid.info["candidates"] == sum(rows)
    # where the largest eta lowers every cost, one candidate per problem is scored
    rows.clear()
    one = adapt(pr.problem, pr.xi, pr.p, pt, select="max-eta", max_iters=1, **counting)
    assert bool((one.eta_history[:, 0] == 1.0).all())
    assert rows == [B]
    # the same choice as the largest lowering eta of the full grid, step by step
    x, p_k = pr.xi.clone(), pr.p.clone()
    for it in range(int(res.iterations.max())):
        live = res.iterations > it
        delta = dense_direction(pr.problem, x, p_k, pt - p_k)
        costs, cand = candidate_costs(pr.problem, x, delta, pt)
        lower = costs < pr.problem.cost(x, pt)[:, None]
        want = torch.where(lower, torch.arange(len(ETAS)), -1).amax(1)
        assert res.eta_history[live, it].tolist() == ETAS[want[live]].tolist()
        x = torch.where(live[:, None, None], cand[torch.arange(B), want], x)
        p_k = pr.problem.achieved(x)


def test_max_eta_one_problem_scores_in_at_most_two_calls(adapt_priors, monkeypatch):
    """For a single problem a cost call's overhead outweighs its candidates: after the largest
    eta, the rest are scored at once (at most two calls a step), with the same choice as the
    whole grid's largest lowering eta."""
    pr = adapt_priors["via-point"]
    pt = perturb("via-point", pr.p, 0.2)
    calls = []
    # a batch of 64 (each problem 16 times) searches in other stages: 1, then 2 or more etas
    many = torch.arange(B).repeat(16)
    batch = adapt(pr.problem.take(many), pr.xi[many], pr.p[many], pt[many], select="max-eta", max_iters=5,
                  engine="torch")  # (the torch engine's staged search, as the counting problem's)
    seen = set()
    _counting(monkeypatch, calls)
    for i in range(B):
        idx = torch.tensor([i])
        calls.clear()
        res = adapt(pr.problem.take(idx), pr.xi[idx], pr.p[idx], pt[idx], select="max-eta", max_iters=5,
                    engine="torch")
        searches = int(res.iterations[0]) + (res.stop_reason[0] == "no_decrease")
        assert len(calls) <= 2 * searches and set(calls) <= {1, len(ETAS) - 1}, calls
        seen.update(calls)
        torch.testing.assert_close(res.eta_history, batch.eta_history[idx], rtol=0, atol=0, equal_nan=True)
        torch.testing.assert_close(res.xi, batch.xi[idx], rtol=0, atol=1e-12)
    assert len(ETAS) - 1 in seen  # some search went past the largest eta
