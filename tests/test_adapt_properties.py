"""Properties of ``torch_argmin.adapt`` (the paper's Algorithm 1, docs/design.md, section 3) on
real Panda priors of the three benchmarks (``_adapt_helpers.py``; the ``adapt_priors`` fixture of
``conftest.py``): the cost never increases and the inputs are left unchanged; a tiny perturbation
gives the warm Newton re-solve and a zero one the prior; a batch equals its problems one at a time
and stopped problems never change; batched and broadcast contexts (via point); float32.
"""
from __future__ import annotations

import pytest
import torch

from _adapt_helpers import B, F32, MID, MIXED, NAMES, T, assert_same, check_result, make_problem, perturb
from torch_argmin import adapt, solve
from torch_argmin.trajectory import ViaPoint


# -- descent -----------------------------------------------------------------------------------

@pytest.mark.parametrize("select", ["min-cost", "max-eta"])
@pytest.mark.parametrize("name", NAMES)
def test_cost_never_increases(adapt_priors, name, select):
    pr = adapt_priors[name]
    pt = perturb(name, pr.p, MIXED)
    inputs = (pr.xi.clone(), pr.p.clone(), pt.clone())
    xi_grad = pr.xi.clone().requires_grad_(True)
    res = adapt(pr.problem, xi_grad, pr.p, pt, select=select)
    for before, after in zip(inputs, (xi_grad, pr.p, pt)):
        assert torch.equal(before, after)  # inputs are not modified
    assert not res.xi.requires_grad and not res.cost.requires_grad
    check_result(pr.problem, res, pr.xi, pt, 30)
    assert bool((res.iterations >= 1).all()), res.iterations
    assert bool((res.cost < res.cost_history[:, 0]).all())
    assert not bool(res.clipped_prior.any())
    assert res.polish is None


# -- small perturbations -----------------------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
def test_tiny_perturbation_matches_newton_resolve(adapt_priors, name):
    """For a 1e-4 (m or rad) perturbation the first-order step is exact to second order: the
    adapted trajectory is the warm-started Newton re-solve of the perturbed problem."""
    pr = adapt_priors[name]
    pt = perturb(name, pr.p, 1e-4, seed=1)
    res = adapt(pr.problem, pr.xi, pr.p, pt)
    check_result(pr.problem, res, pr.xi, pt, 30)
    ref = solve(pr.problem, pt, pr.xi, tol=1e-10, max_iters=30)
    assert bool((ref.projected_gradient < 1e-8).all()), ref.projected_gradient
    rel_cost = (res.cost - ref.cost).abs() / ref.cost
    assert bool((rel_cost < 1e-4).all()), rel_cost
    moved = (ref.xi - pr.xi).flatten(1).abs().amax(1)
    err = (res.xi - ref.xi).flatten(1).abs().amax(1)
    assert bool((moved > 0).all())
    assert bool((err < 0.02 * moved).all()), (err, moved)
    assert res.eta_history[:, 0].tolist() == [1.0] * B  # the full step is the best candidate


@pytest.mark.parametrize("name", NAMES)
def test_zero_perturbation_returns_prior(adapt_priors, name):
    pr = adapt_priors[name]
    for select in ("min-cost", "max-eta"):
        for bounds in ("ignore", "active"):
            res = adapt(pr.problem, pr.xi, pr.p, pr.p.clone(), select=select, bounds=bounds)
            check_result(pr.problem, res, pr.xi, pr.p, 30)
            assert torch.equal(res.xi, pr.xi)
            assert res.iterations.tolist() == [0] * B
            assert all(r in ("reached", "no_decrease") for r in res.stop_reason), res.stop_reason
            assert bool(torch.isnan(res.eta_history).all())
            # the prior's cost (the compiled engine's kernels add its terms in another order)
            torch.testing.assert_close(res.cost, pr.problem.cost(pr.xi, pr.p), rtol=1e-14, atol=0)
    # a perturbation below tol counts as reached
    res = adapt(pr.problem, pr.xi, pr.p, pr.p + 1e-7, tol=1e-6)
    assert torch.equal(res.xi, pr.xi) and res.stop_reason == ["reached"] * B


def test_max_iters_zero_returns_prior(adapt_priors):
    pr = adapt_priors["via-point"]
    pt = perturb("via-point", pr.p, 0.05)
    res = adapt(pr.problem, pr.xi, pr.p, pt, max_iters=0)
    check_result(pr.problem, res, pr.xi, pt, 0)
    assert torch.equal(res.xi, pr.xi)
    assert res.stop_reason == ["max_iters"] * B and res.iterations.tolist() == [0] * B


# -- batching ----------------------------------------------------------------------------------


@pytest.mark.parametrize("select", ["min-cost", "max-eta"])
@pytest.mark.parametrize("name", NAMES)
def test_batched_equals_one_at_a_time(adapt_priors, name, select):
    pr = adapt_priors[name]
    pt = perturb(name, pr.p, MIXED, seed=2)
    full = adapt(pr.problem, pr.xi, pr.p, pt, select=select)
    for i in range(B):
        idx = torch.tensor([i])
        one = adapt(pr.problem.take(idx), pr.xi[idx], pr.p[idx], pt[idx], select=select)
        assert_same(full, one, rows=[i])


@pytest.mark.parametrize("name", NAMES)
def test_stopped_problems_never_change(adapt_priors, name):
    """Running longer only extends the problems still running; a zero perturbation in a batch of
    large ones stays exactly at its prior."""
    pr = adapt_priors[name]
    pt = perturb(name, pr.p, [0.0, 0.03, 0.2, 0.3], seed=5)
    k = 1
    short = adapt(pr.problem, pr.xi, pr.p, pt, max_iters=k)
    long = adapt(pr.problem, pr.xi, pr.p, pt, max_iters=k + 5)
    check_result(pr.problem, short, pr.xi, pt, k)
    check_result(pr.problem, long, pr.xi, pt, k + 5)
    torch.testing.assert_close(long.eta_history[:, :k], short.eta_history, rtol=0, atol=0, equal_nan=True)
    torch.testing.assert_close(long.cost_history[:, :k + 1], short.cost_history, rtol=0, atol=0, equal_nan=True)
    stopped = [i for i in range(B) if short.stop_reason[i] != "max_iters"]
    assert 0 in stopped
    for i in stopped:
        assert torch.equal(long.xi[i], short.xi[i]), i
        assert long.stop_reason[i] == short.stop_reason[i]
        assert int(long.iterations[i]) == int(short.iterations[i])
        assert float(long.cost[i]) == float(short.cost[i])
    for i in range(B):
        if i not in stopped:
            assert int(long.iterations[i]) >= k
    assert bool((long.iterations > k).any()), long.iterations  # some went on
    # the zero perturbation: the prior exactly, whatever the others do
    assert torch.equal(long.xi[0], pr.xi[0]) and int(long.iterations[0]) == 0
    assert long.stop_reason[0] in ("reached", "no_decrease")


# -- context batches ---------------------------------------------------------------------------

def test_via_point_batched_context_matches_separate_problems(adapt_priors, panda):
    """q_start and x_goal of batch B (one per prior) against B problems built separately."""
    pr = adapt_priors["via-point"]
    assert pr.problem.batch_size == B
    pt = perturb("via-point", pr.p, MIXED, seed=7)
    full = adapt(pr.problem, pr.xi, pr.p, pt)
    check_result(pr.problem, full, pr.xi, pt, 30)
    for i in range(B):
        alone = ViaPoint(panda, q_start=pr.q0[i], x_goal=panda.fk(pr.q1[i:i + 1]).position, mid=MID, T=T)
        one = adapt(alone, pr.xi[i:i + 1], pr.p[i:i + 1], pt[i:i + 1])
        assert_same(full, one, rows=[i])


def test_via_point_broadcast_context(adapt_priors, panda):
    """One prior (context of batch 1) adapted to several targets at once equals the same with the
    context repeated and each target alone."""
    pr = adapt_priors["via-point"]
    n = 3
    q0, xg = pr.q0[:1], panda.fk(pr.q1[:1]).position
    shared = ViaPoint(panda, q_start=q0, x_goal=xg, mid=MID, T=T)
    assert shared.batch_size == 1
    xi = pr.xi[:1].expand(n, T, 7).clone()
    p = pr.p[:1].expand(n, 3).clone()
    pt = perturb("via-point", p, [0.0, 0.05, 0.2], seed=8)
    res = adapt(shared, xi, p, pt)
    check_result(shared, res, xi, pt, 30)
    assert torch.equal(res.xi[0], xi[0])
    repeated = ViaPoint(panda, q_start=q0.expand(n, 7).clone(), x_goal=xg.expand(n, 3).clone(), mid=MID, T=T)
    assert_same(res, adapt(repeated, xi, p, pt), atol=1e-10)
    for i in range(n):
        assert_same(res, adapt(shared, xi[i:i + 1], p[i:i + 1], pt[i:i + 1]), rows=[i])


# -- float32 -----------------------------------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
def test_float32(adapt_priors, panda, name):
    pr = adapt_priors[name]
    robot32 = panda.to(dtype=F32)
    prob, _, _ = make_problem(name, robot32, pr.q0.to(F32), pr.q1.to(F32))
    xi, p = pr.xi.to(F32), pr.p.to(F32)
    pt = perturb(name, p, 0.05, seed=9)
    res = adapt(prob, xi, p, pt)
    for t in (res.xi, res.cost, res.p_reached, res.eta_history, res.cost_history):
        assert t.dtype == F32
    check_result(prob, res, xi, pt, 30)
    assert bool(torch.isfinite(res.xi).all())
    assert bool((res.cost < res.cost_history[:, 0]).all())
    # not worse than the float64 adaptation (final position's Hessian has a condition number near
    # 1e9 at some priors: float32 directions differ there, and may even do better)
    ref = adapt(pr.problem, pr.xi, pr.p, pt.double())
    rel = (res.cost.double() - ref.cost) / ref.cost
    # final position: cond(H) ~ 1e9 exceeds 1/eps32, so float32 directions are only roughly those
    # of float64 there (measured up to 0.8 % higher cost, depending on the factorisation's order)
    assert bool((rel < (2e-2 if name == "final-position" else 1e-3)).all()), rel
    if name != "final-position":
        assert bool((rel.abs() < 1e-4).all()), rel
        assert res.iterations.tolist() == ref.iterations.tolist()
