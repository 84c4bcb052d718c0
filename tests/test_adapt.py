"""Tests of ``torch_argmin.adapt`` (the paper's Algorithm 1, docs/design.md, section 3).

Priors are real optima: random Panda configurations moved onto the paper's target roll/pitch by a
small IK solve (``torch_argmin.tasks.orient``), paired 10-30 cm apart, and the prior problem solved with
``torch_argmin.solve`` from the straight line between them; only converged priors that stay clear of
the joint limits and of the roll wrap at +-pi are kept. Perturbations follow the paper: the target
point moves by a few centimetres (via point, final position) or the goal configuration ``q_m`` moves
slightly (final configuration, ``p = (q_0, q_m)``).
"""
from __future__ import annotations

import copy

import math
from dataclasses import dataclass

import pytest
import torch

from _helpers import random_configurations
from torch_argmin.tasks import orient
from torch_argmin import PAPER_ETAS, AdaptResult, SolveResult, adapt, derivatives, roll_pitch_yaw, solve
from torch_argmin.adapt import STOP_REASONS
from torch_argmin.trajectory import FinalConfiguration, FinalPosition, ViaPoint

F64 = torch.float64
F32 = torch.float32
T = 10
MID = T // 2
B = 4
NAMES = ("final-configuration", "via-point", "final-position")
ETAS = torch.tensor(PAPER_ETAS, dtype=F64)


# -- priors ------------------------------------------------------------------------------------



@dataclass
class Prior:
    """A batch of prior optima: ``problem`` (context of batch B or 1), ``xi (B, T, d)`` optimal for
    ``p (B, m)``, and the oriented configurations they were built from."""

    problem: object
    xi: torch.Tensor
    p: torch.Tensor
    q0: torch.Tensor
    q1: torch.Tensor


def oriented_pairs(robot, n_pairs, seed):
    """Pairs of configurations on the target roll/pitch whose end effectors are 10-30 cm apart."""
    g = torch.Generator().manual_seed(seed)
    q = random_configurations(robot, 4 * n_pairs, g)
    q, res = orient(robot, q, tol=1e-8, max_iters=40)
    q = q[res.converged]
    x = robot.fk(q).position
    left, pairs = list(range(q.shape[0])), []
    while left and len(pairs) < n_pairs:
        i = left.pop(0)
        for j in left:
            if 0.1 <= float((x[i] - x[j]).norm()) <= 0.3:
                pairs.append((i, j))
                left.remove(j)
                break
    assert len(pairs) >= B, "not enough oriented pairs"
    i0 = torch.tensor([a for a, _ in pairs])
    i1 = torch.tensor([b for _, b in pairs])
    return q[i0], q[i1]


def make_problem(name, robot, q0, q1, **kwargs):
    """``(problem, p, line)``: benchmark ``name`` between ``q0`` and ``q1`` (each ``(B, d)``)."""
    s = torch.linspace(0.0, 1.0, T, dtype=q0.dtype)[None, :, None]
    line = q0[:, None] + s * (q1 - q0)[:, None]
    fk = robot.fk
    if name == "final-configuration":
        return FinalConfiguration(robot, T=T, **kwargs), torch.cat((q0, q1), -1), line
    if name == "via-point":
        prob = ViaPoint(robot, q_start=q0, x_goal=fk(q1).position, mid=MID, T=T, **kwargs)
        return prob, fk(line[:, MID]).position, line
    return FinalPosition(robot, x_start=fk(q0).position, T=T, **kwargs), fk(q1).position, line


def far_from_wrap(robot, xi, margin=0.5):
    roll = roll_pitch_yaw(robot.fk(xi).rotation)[..., 0]
    return roll.abs().amax(1) < math.pi - margin


@pytest.fixture(scope="module")
def priors(panda, one_thread):
    q0, q1 = oriented_pairs(panda, 2 * B, seed=0)
    out = {}
    for name in NAMES:
        prob, p, line = make_problem(name, panda, q0, q1)
        res = solve(prob, p, line, max_iters=300)  # one final-position prior needs ~190 (IPOPT: 176)
        keep = res.converged & ~res.active.flatten(1).any(1) & far_from_wrap(panda, res.xi)
        idx = torch.nonzero(keep).flatten()[:B]
        assert idx.numel() == B, f"{name}: only {idx.numel()} usable priors"
        out[name] = Prior(prob.take(idx), res.xi[idx].clone(), p[idx].clone(), q0[idx], q1[idx])
    return out


def perturb(name, p, sizes, seed=0):
    """Move the target point (via point, final position) or ``q_m`` (final configuration) of each
    problem by ``sizes[i]`` (m or rad, Euclidean) in a random direction."""
    g = torch.Generator().manual_seed(seed)
    sizes = torch.as_tensor(sizes, dtype=p.dtype).expand(p.shape[0])[:, None]
    if name == "final-configuration":
        d = p.shape[1] // 2
        u = torch.randn(p.shape[0], d, generator=g, dtype=F64).to(p.dtype)
        return torch.cat((p[:, :d], p[:, d:] + sizes * u / u.norm(dim=-1, keepdim=True)), -1)
    u = torch.randn(p.shape, generator=g, dtype=F64).to(p.dtype)
    return p + sizes * u / u.norm(dim=-1, keepdim=True)


MIXED = [0.03, 0.1, 0.2, 0.3]  # a few cm (rad) up to large, one per problem of the batch


def check_result(problem, res, xi_prior, p_target, max_iters, etas=PAPER_ETAS):
    """Invariants of every AdaptResult: shapes, padding, cost and forward roll, bounds, and a cost
    history that strictly decreases along accepted steps."""
    b = xi_prior.shape[0]
    assert isinstance(res, AdaptResult)
    assert res.xi.shape == xi_prior.shape and res.xi.dtype == xi_prior.dtype
    assert res.eta_history.shape == (b, max_iters) and res.cost_history.shape == (b, max_iters + 1)
    assert res.iterations.shape == (b,) and len(res.stop_reason) == b
    assert res.clipped_prior.shape == (b,) and res.damped.shape == (b,)
    assert all(r in STOP_REASONS for r in res.stop_reason)
    assert bool((res.xi >= problem.lower).all()) and bool((res.xi <= problem.upper).all())
    rtol = 1e-12 if xi_prior.dtype == F64 else 1e-5
    torch.testing.assert_close(res.cost_history[:, 0], problem.cost(problem.clip(xi_prior), p_target),
                               rtol=rtol, atol=0)
    torch.testing.assert_close(res.cost, problem.cost(res.xi, p_target), rtol=rtol, atol=0)
    torch.testing.assert_close(res.p_reached, problem.achieved(res.xi), rtol=0, atol=0)
    allowed = torch.tensor([float(e) for e in etas], dtype=res.eta_history.dtype)
    for i in range(b):
        k = int(res.iterations[i])
        hist = res.cost_history[i]
        assert bool(torch.isfinite(hist[:k + 1]).all()) and bool(torch.isnan(hist[k + 1:]).all()), i
        assert bool(torch.isnan(res.eta_history[i, k:]).all()), i
        used = res.eta_history[i, :k]
        assert bool((used[:, None] == allowed[None]).any(1).all()), (i, used)
        steps = hist[1:k + 1] - hist[:k]
        assert bool((steps < 0).all()), (i, hist[:k + 1])  # each accepted step lowers the cost
        assert float(res.cost[i]) == float(hist[k]), i
        assert float(res.cost[i]) <= float(hist[0]), i
        if res.stop_reason[i] == "max_iters":
            assert k == max_iters, i
        else:
            assert k < max_iters, i


# -- descent -----------------------------------------------------------------------------------

@pytest.mark.parametrize("select", ["min-cost", "max-eta"])
@pytest.mark.parametrize("name", NAMES)
def test_cost_never_increases(priors, name, select):
    pr = priors[name]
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
def test_tiny_perturbation_matches_newton_resolve(priors, name):
    """For a 1e-4 (m or rad) perturbation the first-order step is exact to second order: the
    adapted trajectory is the warm-started Newton re-solve of the perturbed problem."""
    pr = priors[name]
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
def test_zero_perturbation_returns_prior(priors, name):
    pr = priors[name]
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


def test_max_iters_zero_returns_prior(priors):
    pr = priors["via-point"]
    pt = perturb("via-point", pr.p, 0.05)
    res = adapt(pr.problem, pr.xi, pr.p, pt, max_iters=0)
    check_result(pr.problem, res, pr.xi, pt, 0)
    assert torch.equal(res.xi, pr.xi)
    assert res.stop_reason == ["max_iters"] * B and res.iterations.tolist() == [0] * B


# -- batching ----------------------------------------------------------------------------------

def assert_same(a: AdaptResult, b: AdaptResult, rows=None, atol=1e-9):
    """``a`` (possibly restricted to ``rows``) and ``b`` agree: same decisions, same histories."""
    rows = list(range(a.xi.shape[0])) if rows is None else rows
    torch.testing.assert_close(a.xi[rows], b.xi, rtol=0, atol=atol)
    assert a.iterations[rows].tolist() == b.iterations.tolist()
    assert [a.stop_reason[i] for i in rows] == b.stop_reason
    torch.testing.assert_close(a.eta_history[rows], b.eta_history, rtol=0, atol=0, equal_nan=True)
    torch.testing.assert_close(a.cost_history[rows], b.cost_history, rtol=1e-10, atol=0, equal_nan=True)
    torch.testing.assert_close(a.cost[rows], b.cost, rtol=1e-10, atol=0)
    assert a.clipped_prior[rows].tolist() == b.clipped_prior.tolist()


@pytest.mark.parametrize("select", ["min-cost", "max-eta"])
@pytest.mark.parametrize("name", NAMES)
def test_batched_equals_one_at_a_time(priors, name, select):
    pr = priors[name]
    pt = perturb(name, pr.p, MIXED, seed=2)
    full = adapt(pr.problem, pr.xi, pr.p, pt, select=select)
    for i in range(B):
        idx = torch.tensor([i])
        one = adapt(pr.problem.take(idx), pr.xi[idx], pr.p[idx], pt[idx], select=select)
        assert_same(full, one, rows=[i])


@pytest.mark.parametrize("name", NAMES)
def test_stopped_problems_never_change(priors, name):
    """Running longer only extends the problems still running; a zero perturbation in a batch of
    large ones stays exactly at its prior."""
    pr = priors[name]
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


# -- selection rules ---------------------------------------------------------------------------

def dense_direction(problem, xi, p, dp, free=None):
    """``-H_FF^{-1} C_F dp`` (zero on the fixed variables) from dense autograd derivatives."""
    b = xi.shape[0]
    h = derivatives.hessian(problem, xi, p, method="dense").to_dense()
    c = derivatives.cross_hessian(problem, xi, p, method="dense").to_dense()
    rhs = (c @ dp[..., None])[..., 0]
    out = torch.zeros(b, h.shape[-1], dtype=xi.dtype)
    for i in range(b):
        f = torch.ones(h.shape[-1], dtype=torch.bool) if free is None else free[i]
        out[i, f] = -torch.linalg.solve(h[i][f][:, f], rhs[i, f])
    return out.reshape(xi.shape)


def candidate_costs(problem, xi, delta, p_target):
    """``f(clip(xi + eta delta), p_target)`` for every paper eta: ``(B, K)``, and the candidates."""
    cand = problem.clip(xi[:, None] + ETAS[None, :, None, None] * delta[:, None])
    costs = torch.stack([problem.cost(cand[:, k], p_target) for k in range(len(ETAS))], 1)
    return costs, cand


@pytest.mark.parametrize("name", NAMES)
def test_selection_rules_by_hand(priors, name):
    """One step of each rule against candidates scored here from a dense direction: min-cost takes
    the least cost, max-eta the largest eta that lowers the cost."""
    pr = priors[name]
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


def test_min_cost_ignores_eta_order(priors):
    pr = priors["final-position"]
    pt = perturb("final-position", pr.p, 0.2)
    a = adapt(pr.problem, pr.xi, pr.p, pt, max_iters=1)
    b = adapt(pr.problem, pr.xi, pr.p, pt, max_iters=1, etas=PAPER_ETAS[::-1])
    assert a.eta_history.tolist() == b.eta_history.tolist()
    torch.testing.assert_close(a.xi, b.xi, rtol=0, atol=0)


def test_max_eta_ignores_eta_order(priors):
    pr = priors["via-point"]
    pt = perturb("via-point", pr.p, 0.2)
    a = adapt(pr.problem, pr.xi, pr.p, pt, max_iters=1, select="max-eta")
    b = adapt(pr.problem, pr.xi, pr.p, pt, max_iters=1, select="max-eta", etas=PAPER_ETAS[::-1])
    assert a.eta_history.tolist() == b.eta_history.tolist()


def _counting(problem, rows):
    """A copy of ``problem`` whose cost calls append their batch size to ``rows``."""
    cost = type(problem).cost

    class Counting(type(problem)):
        def cost(self, xi, p):
            rows.append(xi.shape[0])
            return cost(self, xi, p)

    counting = copy.copy(problem)
    counting.__class__ = Counting
    return counting


def test_max_eta_scores_few_candidates(priors):
    # max-eta tries the etas from the largest down, only where no larger one lowered the cost:
    # the same steps as scoring the whole grid, for a fraction of the candidates.
    pr = priors["via-point"]
    pt = perturb("via-point", pr.p, 0.05)
    rows = []
    counting = _counting(pr.problem, rows)
    res = adapt(counting, pr.xi, pr.p, pt, select="max-eta", max_iters=3)
    lazy = sum(rows[1:])  # rows[0]: the priors' costs
    # line searches: the accepted steps and the one that found no decrease
    searches = int(res.iterations.sum()) + sum(r == "no_decrease" for r in res.stop_reason)
    rows.clear()
    grid = adapt(counting, pr.xi, pr.p, pt, select="min-cost", max_iters=3)
    grid_searches = int(grid.iterations.sum()) + sum(r == "no_decrease" for r in grid.stop_reason)
    assert sum(rows[1:]) == len(ETAS) * grid_searches
    assert lazy < len(ETAS) * searches
    # the result reports the candidates its line searches scored
    assert res.info["candidates"] == lazy and grid.info["candidates"] == sum(rows[1:])
    # where the largest eta lowers every cost, one candidate per problem is scored
    rows.clear()
    one = adapt(counting, pr.xi, pr.p, pt, select="max-eta", max_iters=1)
    assert bool((one.eta_history[:, 0] == 1.0).all())
    assert rows[1:] == [B]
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


def test_max_eta_one_problem_scores_in_at_most_two_calls(priors):
    """For a single problem a cost call's overhead outweighs its candidates: after the largest
    eta, the rest are scored at once (at most two calls a step), with the same choice as the
    whole grid's largest lowering eta."""
    pr = priors["via-point"]
    pt = perturb("via-point", pr.p, 0.2)
    calls = []
    # a batch of 64 (each problem 16 times) searches in other stages: 1, then 2 or more etas
    many = torch.arange(B).repeat(16)
    batch = adapt(pr.problem.take(many), pr.xi[many], pr.p[many], pt[many], select="max-eta", max_iters=5,
                  engine="torch")  # (the torch engine's staged search, as the counting problem's)
    seen = set()
    for i in range(B):
        idx = torch.tensor([i])
        counting = _counting(pr.problem.take(idx), calls)
        calls.clear()
        res = adapt(counting, pr.xi[idx], pr.p[idx], pt[idx], select="max-eta", max_iters=5)
        searches = int(res.iterations[0]) + (res.stop_reason[0] == "no_decrease")
        assert len(calls[1:]) <= 2 * searches and set(calls[1:]) <= {1, len(ETAS) - 1}, calls
        seen.update(calls[1:])
        torch.testing.assert_close(res.eta_history, batch.eta_history[idx], rtol=0, atol=0, equal_nan=True)
        torch.testing.assert_close(res.xi, batch.xi[idx], rtol=0, atol=1e-12)
    assert len(ETAS) - 1 in seen  # some search went past the largest eta


# -- bounds ------------------------------------------------------------------------------------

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


class LinearSolution:
    """``f = |xi - A p|^2`` (no bounds, no structure): ``xi*(p) = A p`` and ``achieved`` inverts it,
    so one full step reaches any target exactly."""

    lower = -math.inf
    upper = math.inf

    def __init__(self):
        self.A = torch.tensor([[1.0, 0.0], [0.5, 1.0], [0.0, 2.0], [1.0, -1.0]], dtype=F64)

    def cost(self, xi, p):
        return (xi.reshape(xi.shape[0], -1) - p @ self.A.T).square().sum(-1)

    def achieved(self, xi):
        return torch.linalg.lstsq(self.A, xi.reshape(xi.shape[0], -1).T).solution.T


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


@pytest.fixture(scope="module")
def bounded(panda, priors):
    """A final-configuration prior whose most moving joint is capped below its peak, re-solved:
    some way-points of that joint sit at the cap with the gradient pushing outward."""
    pr = priors["final-configuration"]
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
def test_bound_modes_agree_without_active_bounds(priors, name):
    """Priors clear of the limits have no active variable: both modes take the same first step."""
    pr = priors[name]
    pt = perturb(name, pr.p, 0.1, seed=4)
    a = adapt(pr.problem, pr.xi, pr.p, pt, bounds="ignore", max_iters=1)
    b = adapt(pr.problem, pr.xi, pr.p, pt, bounds="active", max_iters=1)
    assert_same(a, b, atol=1e-10)


def test_prior_outside_bounds_is_clipped(priors):
    pr = priors["via-point"]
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


# -- polishing ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
def test_polish(priors, name):
    pr = priors[name]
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
def test_polish_converge_is_the_exact_re_solve(priors, name, steps):
    """Predictor (bound-aware Algorithm 1, up to 30 steps or the single step of the experiments'
    exact adaptation) then corrector (Newton to convergence): the result is an optimum of the
    perturbed problem that a warm re-solve from the prior also finds, by our Newton or by IPOPT
    (the problems are not convex: on one final-position case the two re-solves end in different
    local optima, 0.935 and 1.134, and the adaptation in IPOPT's)."""
    pytest.importorskip("casadi")
    pr = priors[name]
    pt = perturb(name, pr.p, 0.1, seed=6)
    res = adapt(pr.problem, pr.xi, pr.p, pt, bounds="active", linear_solver="damped", polish="converge",
                max_iters=steps)
    assert int(res.iterations.max()) <= steps
    assert res.polish.status == ["converged"] * B, res.polish.status
    assert float(res.polish.projected_gradient.max()) <= 1e-8
    newton, ipopt = solve(pr.problem, pt, pr.xi), solve(pr.problem, pt, pr.xi, method="ipopt")
    same = lambda ref: (res.cost - ref.cost).abs() <= 1e-8 * ref.cost.abs()
    assert bool((same(newton) | same(ipopt)).all()), (res.cost, newton.cost, ipopt.cost)


def test_polish_tolerance_and_cap(priors):
    """The corrector's tolerance and cap are the caller's: a loose tolerance stops earlier (every
    problem within it), a cap of one step stops the problems that need more with ``max_iters``,
    and the default tolerance is the solver's (1e-8 in float64)."""
    pr = priors["via-point"]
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


# -- argument checks ---------------------------------------------------------------------------

def _bad_cases():
    def nan_target(xi, p, pt):
        pt = pt.clone()
        pt[1, 0] = float("nan")
        return dict(p_target=pt)

    return {
        "p_target batch": (lambda xi, p, pt: dict(p_target=pt[:-1]), "p_target"),
        "p_target width": (lambda xi, p, pt: dict(p_target=pt[:, :2]), "p_target"),
        "p_target nan": (nan_target, "p_target"),
        "p_target 1-d": (lambda xi, p, pt: dict(p_target=pt[0]), "p_target"),
        "p_target dtype": (lambda xi, p, pt: dict(p_target=pt.float()), "p_target"),
        "p_target list": (lambda xi, p, pt: dict(p_target=pt.tolist()), "p_target"),
        "xi_prior 2-d": (lambda xi, p, pt: dict(xi_prior=xi[0]), None),
        "xi_prior T": (lambda xi, p, pt: dict(xi_prior=xi[:, :-1]), None),
        "xi_prior batch": (lambda xi, p, pt: dict(xi_prior=xi[:-1]), None),
        "select": (lambda xi, p, pt: dict(select="least-cost"), "select"),
        "bounds": (lambda xi, p, pt: dict(bounds="box"), "bounds"),
        "max_iters negative": (lambda xi, p, pt: dict(max_iters=-1), "max_iters"),
        "max_iters float": (lambda xi, p, pt: dict(max_iters=2.5), "max_iters"),
        "etas empty": (lambda xi, p, pt: dict(etas=()), "etas"),
        "etas zero": (lambda xi, p, pt: dict(etas=(0.0, 0.5)), "etas"),
        "etas negative": (lambda xi, p, pt: dict(etas=(0.5, -0.1)), "etas"),
        "etas nan": (lambda xi, p, pt: dict(etas=(0.5, float("nan"))), "etas"),
        "polish negative": (lambda xi, p, pt: dict(polish=-1), "polish"),
        "polish unknown word": (lambda xi, p, pt: dict(polish="forever"), "polish"),
        "polish_cap zero": (lambda xi, p, pt: dict(polish="converge", polish_cap=0), "polish_cap"),
        "polish_cap with polish=k": (lambda xi, p, pt: dict(polish=3, polish_cap=1), "polish_cap"),
        "polish_tol nan": (lambda xi, p, pt: dict(polish="converge", polish_tol=float("nan")), "polish_tol"),
        "polish_tol without polish": (lambda xi, p, pt: dict(polish_tol=1e-6), "polish_tol"),
    }


BAD = _bad_cases()


@pytest.mark.parametrize("case", list(BAD))
def test_bad_arguments_raise(priors, case):
    pr = priors["via-point"]
    pt = perturb("via-point", pr.p, 0.05)
    make, name = BAD[case]
    kwargs = dict(xi_prior=pr.xi, p_prior=pr.p, p_target=pt)
    kwargs.update(make(pr.xi, pr.p, pt))
    with pytest.raises(ValueError, match=name) as info:
        adapt(pr.problem, **kwargs)
    assert "expected" in str(info.value)


@pytest.mark.parametrize("case", ["xi_prior 2-d", "xi_prior T", "p_prior nan"])
def test_bad_prior_names_the_argument(priors, case):
    pr = priors["via-point"]
    pt = perturb("via-point", pr.p, 0.05)
    xi, p = pr.xi, pr.p
    if case == "xi_prior 2-d":
        xi = xi[0]
    elif case == "xi_prior T":
        xi = xi[:, :-1]
    else:
        p = p.clone()
        p[0, 0] = float("nan")
    name = case.split()[0]
    with pytest.raises(ValueError, match=name):
        adapt(pr.problem, xi, p, pt)


@pytest.mark.parametrize("shift", [0.0, 0.1])
def test_bad_hessian_option_raises(shift):
    prob = LinearSolution()
    p0 = torch.tensor([[0.3, -0.2]], dtype=F64)
    xi0 = (p0 @ prob.A.T).reshape(1, 1, 4)
    with pytest.raises(ValueError, match="hessian"):
        adapt(prob, xi0, p0, p0 + shift, hessian="sparse")


# -- context batches ---------------------------------------------------------------------------

def test_via_point_batched_context_matches_separate_problems(priors, panda):
    """q_start and x_goal of batch B (one per prior) against B problems built separately."""
    pr = priors["via-point"]
    assert pr.problem.batch_size == B
    pt = perturb("via-point", pr.p, MIXED, seed=7)
    full = adapt(pr.problem, pr.xi, pr.p, pt)
    check_result(pr.problem, full, pr.xi, pt, 30)
    for i in range(B):
        alone = ViaPoint(panda, q_start=pr.q0[i], x_goal=panda.fk(pr.q1[i:i + 1]).position, mid=MID, T=T)
        one = adapt(alone, pr.xi[i:i + 1], pr.p[i:i + 1], pt[i:i + 1])
        assert_same(full, one, rows=[i])


def test_via_point_broadcast_context(priors, panda):
    """One prior (context of batch 1) adapted to several targets at once equals the same with the
    context repeated and each target alone."""
    pr = priors["via-point"]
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
def test_float32(priors, panda, name):
    pr = priors[name]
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


def _dense_algorithm1(problem, xi, p_prior, p_target, etas, max_iters):
    """An independent Algorithm 1 on one problem: dense autograd Hessian and cross-Hessian, the
    full system solved by torch.linalg.solve (LU), the candidates scored one by one."""
    from torch_argmin import derivatives as Dv

    lo, hi = problem.lower, problem.upper
    x = torch.maximum(torch.minimum(xi.clone(), hi), lo)
    p_k = p_prior.clone()
    f = problem.cost(x, p_target)
    indefinite = False
    for _ in range(max_iters):
        h = Dv.hessian(problem, x, p_k, method="dense").to_dense()[0]
        indefinite |= bool(torch.linalg.eigvalsh(h)[0] < 0)
        c = Dv.cross_hessian(problem, x, p_k, method="dense").to_dense()[0]
        delta = -torch.linalg.solve(h, c @ (p_target - p_k)[0]).reshape(x.shape)
        costs = []
        for e in etas:
            cand = torch.maximum(torch.minimum(x + e * delta, hi), lo)
            costs.append((float(problem.cost(cand, p_target)), cand))
        fmin, cand = min(costs, key=lambda t: t[0])
        if not fmin < float(f):
            break
        x, f = cand, torch.tensor([fmin], dtype=x.dtype)
        p_k = problem.achieved(x)
    return x, indefinite


def test_faithful_default_matches_an_independent_dense_algorithm1(priors):
    """The default (LU, no damping) is the authors' Algorithm 1, also where H is indefinite: to
    1e-9 wherever the Hessian's condition number is <= 1e7 (among them at least four runs that
    meet indefinite Hessians); on worse conditioned ones (final position, ~1e8) to the round-off
    bound of a linear solve, 4 eps cond |x|: the structured and the dense Hessian differ by
    round-off, which a solve amplifies by the condition number."""
    strict_indefinite, cases = [], []
    for name in NAMES:
        pr = priors[name]
        p_target = perturb(name, pr.p, {"final-configuration": 1.5, "via-point": 0.3}.get(name, 0.2), seed=3)
        for i in range(B):
            idx = torch.tensor([i])
            prob = pr.problem.take(idx)
            # 8 steps: enough to meet indefinite Hessians, few enough that the round-off of two
            # different factorisations of ill-conditioned matrices stays within the bounds
            ref, indef = _dense_algorithm1(prob, pr.xi[idx], pr.p[idx], p_target[idx], PAPER_ETAS, 8)
            res = adapt(prob, pr.xi[idx], pr.p[idx], p_target[idx], max_iters=8)
            assert not bool(res.damped.any())
            ev = torch.linalg.eigvalsh(derivatives.hessian(prob, pr.xi[idx], pr.p[idx]).to_dense()[0]).abs()
            cond = float(ev.max() / ev.min())
            err = float((res.xi - ref).abs().max())
            cases.append((name, i, indef, f"cond {cond:.1e}", f"error {err:.1e}"))
            if cond <= 1e7:
                assert err <= 1e-9, cases[-1]
                if indef:
                    strict_indefinite.append((name, i))
            else:
                assert err <= 4 * torch.finfo(F64).eps * cond * float(ref.abs().max()), cases[-1]
    # (measured: 5 such runs, final configuration and via point, errors <= 1.3e-12)
    assert len(strict_indefinite) >= 4, f"the 1e-9 comparison should include indefinite Hessians, got {cases}"
