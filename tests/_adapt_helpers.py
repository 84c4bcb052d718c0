"""What the ``test_adapt_*.py`` files share: the Panda priors, perturbations and the invariants
every :class:`torch_argmin.AdaptResult` satisfies.

Priors are real optima: random Panda configurations moved onto the paper's target roll/pitch by a
small IK solve (``torch_argmin.tasks.orient``), paired 10-30 cm apart, and the prior problem solved with
``torch_argmin.solve`` from the straight line between them; only converged priors that stay clear of
the joint limits and of the roll wrap at +-pi are kept (:func:`solve_priors`). They are solved once
per test run (the session fixture ``adapt_priors`` of ``conftest.py``, through :func:`save_priors` and
:func:`load_priors`). Perturbations follow the paper (:func:`perturb`): the target point moves by a
few centimetres (via point, final position) or the goal configuration ``q_m`` moves slightly (final
configuration, ``p = (q_0, q_m)``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from _helpers import random_configurations
from torch_argmin import PAPER_ETAS, AdaptResult, derivatives, roll_pitch_yaw, solve
from torch_argmin.modes import STOP_REASONS
from torch_argmin.tasks import orient
from torch_argmin.trajectory import FinalConfiguration, FinalPosition, ViaPoint

F64 = torch.float64
F32 = torch.float32
T = 10
MID = T // 2
B = 4
NAMES = ("final-configuration", "via-point", "final-position")
ETAS = torch.tensor(PAPER_ETAS, dtype=F64)
MIXED = [0.03, 0.1, 0.2, 0.3]  # a few cm (rad) up to large, one per problem of the batch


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


def solve_priors(robot):
    """The priors' tensors: ``{"q0", "q1"}`` (every oriented pair) and, per benchmark, the rows
    ``idx`` kept and their optimum ``xi`` and parameter ``p``."""
    q0, q1 = oriented_pairs(robot, 2 * B, seed=0)
    out = {"q0": q0, "q1": q1}
    for name in NAMES:
        prob, p, line = make_problem(name, robot, q0, q1)
        res = solve(prob, p, line, max_iters=300)  # one final-position prior needs ~190 (IPOPT: 176)
        keep = res.converged & ~res.active.flatten(1).any(1) & far_from_wrap(robot, res.xi)
        idx = torch.nonzero(keep).flatten()[:B]
        assert idx.numel() == B, f"{name}: only {idx.numel()} usable priors"
        out[name] = {"idx": idx, "xi": res.xi[idx].clone(), "p": p[idx].clone()}
    return out


def save_priors(robot, path):
    torch.save(solve_priors(robot), path)


def load_priors(robot, path):
    """``{benchmark: Prior}`` from the tensors :func:`save_priors` wrote (the problems built again:
    they are cheap)."""
    data = torch.load(path)
    q0, q1 = data["q0"], data["q1"]
    out = {}
    for name in NAMES:
        idx = data[name]["idx"]
        prob, _, _ = make_problem(name, robot, q0, q1)
        out[name] = Prior(prob.take(idx), data[name]["xi"], data[name]["p"], q0[idx], q1[idx])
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


# -- invariants and comparisons ----------------------------------------------------------------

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
