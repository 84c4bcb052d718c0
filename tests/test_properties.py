"""Property-based tests (hypothesis) of ``solve``, ``adapt`` and the layer on random small problems.

The problems: a batch of ``f(xi, p) = 0.5 (xi - p)^T A (xi - p) + alpha sum(sin(3 xi))`` over
``xi (B, n)`` in a random box (some widths zero: fixed variables), ``A`` random symmetric positive
definite, ``alpha`` zero (a convex problem) or not (the Hessian may be indefinite: the damped
paths), ``achieved(xi) = xi``. Random sizes, values and dtypes. What must hold, whatever the draw:
only documented errors, and every status true:

- ``solve``: the solution inside the box; ``converged`` exactly where the status says so, and
  there the projected gradient (recomputed here by autograd) below the tolerance (float32: below
  the round-off floor the solver documents); on a convex problem, a converged cost no higher than
  SciPy's L-BFGS-B's at a tight tolerance;
- ``adapt``: ``p_reached`` equal to ``achieved(xi)``; a ``reached`` problem's ``p_k`` within
  ``tol`` of the target (``p_prior`` before any step, else ``p_reached``); a ``converged`` one's
  polishing status converged;
- the layer: where the solution is strictly complementary (each bound either clearly active or
  clearly inactive), its gradient agrees with central finite differences of re-solves.

The draws are derandomized (the same examples in every run, so CI is reproducible).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, assume, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import torch_argmin as ta  # noqa: E402
from torch_argmin import modes  # noqa: E402

SETTINGS = settings(max_examples=40, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


class Quadratic:
    """``0.5 (xi - p)^T A (xi - p) + alpha sum(sin(3 xi))`` in ``[lower, upper]``; ``achieved = xi``."""

    def __init__(self, a, lower, upper, alpha):
        self.a, self.lower, self.upper, self.alpha = a, lower, upper, alpha

    def cost(self, xi, p):
        e = xi - p
        return 0.5 * (e[:, None, :] @ self.a @ e[:, :, None]).reshape(-1) + self.alpha * torch.sin(3 * xi).sum(-1)

    def achieved(self, xi):
        return xi.clone()

    def take(self, index):
        return Quadratic(self.a[index], self.lower, self.upper, self.alpha)


@st.composite
def problems(draw, convex=None):
    """(problem, p (B, n), xi0 (B, n)) of a random size, dtype and box."""
    b = draw(st.integers(1, 4))
    n = draw(st.integers(1, 5))
    dtype = draw(st.sampled_from([torch.float64, torch.float64, torch.float32]))
    seed = draw(st.integers(0, 2 ** 31 - 1))
    g = torch.Generator().manual_seed(seed)
    m = torch.randn(b, n, n, generator=g, dtype=torch.float64)
    cond = draw(st.sampled_from([1e-2, 1.0, 10.0]))
    a = m @ m.transpose(1, 2) / n + cond * torch.eye(n, dtype=torch.float64)
    lower = -draw(st.floats(0.0, 3.0)) * torch.rand(n, generator=g, dtype=torch.float64)
    widths = torch.rand(n, generator=g, dtype=torch.float64) * draw(st.floats(0.0, 4.0))
    widths[torch.rand(n, generator=g) < draw(st.floats(0.0, 0.3))] = 0.0  # some variables fixed
    alpha = 0.0 if (convex or draw(st.booleans())) and convex is not False else draw(st.floats(0.05, 2.0))
    scale = draw(st.sampled_from([1.0, 5.0]))
    p = scale * torch.randn(b, n, generator=g, dtype=torch.float64)
    xi0 = lower + widths * torch.rand(b, n, generator=g, dtype=torch.float64) + draw(st.floats(-1.0, 1.0))
    prob = Quadratic(a.to(dtype), lower.to(dtype), (lower + widths).to(dtype), alpha)
    return prob, p.to(dtype), xi0.to(dtype)


def _projected_gradient(prob, xi, p):
    x = xi.detach().double().requires_grad_(True)
    big = Quadratic(prob.a.double(), prob.lower.double(), prob.upper.double(), prob.alpha)
    (grad,) = torch.autograd.grad(big.cost(x, p.double()).sum(), x)
    pg = x.detach() - (x.detach() - grad).clamp(big.lower, big.upper)
    return pg.abs().amax(-1), grad, big


@SETTINGS
@given(problems())
def test_solve_statuses_are_true(case):
    prob, p, xi0 = case
    res = ta.solve(prob, p, xi0)
    assert all(s in modes.STATUSES for s in res.status)
    assert res.converged.tolist() == [s == "converged" for s in res.status]
    assert bool((res.xi >= prob.lower).all() and (res.xi <= prob.upper).all())
    pg, _, big = _projected_gradient(prob, res.xi, p)
    tol = ta.solve.__globals__["default_tol"](p.dtype)
    if p.dtype == torch.float32:  # the documented round-off floor: eps * max |H_ii| * (1 + max |xi|)
        h_ii = big.a.diagonal(dim1=1, dim2=2).abs().amax(-1) + 9 * prob.alpha
        tol = torch.clamp(10 * torch.finfo(torch.float32).eps * h_ii * (1 + res.xi.double().abs().amax(-1)), min=tol)
    ok = pg <= tol * (1 + 1e-6)
    assert bool(ok[res.converged].all()), (pg, res.status)


@SETTINGS
@given(problems(convex=True))
def test_a_converged_convex_solve_is_the_minimum(case):
    from scipy.optimize import minimize

    prob, p, xi0 = case
    assume(p.dtype == torch.float64)
    res = ta.solve(prob, p, xi0)
    assert res.status == ["converged"] * p.shape[0]  # a convex box QP: Newton must converge
    for i in range(p.shape[0]):
        a, c = prob.a[i].numpy(), p[i].numpy()
        ref = minimize(lambda x: (0.5 * (x - c) @ a @ (x - c), a @ (x - c)), xi0[i].clamp(prob.lower, prob.upper).numpy(),
                       jac=True, method="L-BFGS-B", bounds=list(zip(prob.lower.numpy(), prob.upper.numpy())),
                       options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 5000})
        assert float(res.cost[i]) <= ref.fun + 1e-9 * (1 + abs(ref.fun))


@SETTINGS
@given(problems(), st.floats(0.0, 0.5), st.sampled_from(list(ta.VARIANTS)))
def test_adapt_stop_reasons_are_true(case, move, variant):
    prob, p, xi0 = case
    prior = ta.solve(prob, p, xi0)
    assume(bool(prior.converged.all()))
    target = p + move
    res = ta.adapt(prob, prior.xi, p, target, variant=variant)
    assert all(s in modes.STOP_REASONS for s in res.stop_reason)
    assert bool((res.xi >= prob.lower).all() and (res.xi <= prob.upper).all())
    torch.testing.assert_close(res.p_reached, prob.achieved(res.xi), rtol=0, atol=0)
    tol = 1e-6
    for i, reason in enumerate(res.stop_reason):
        if reason == "reached":  # p_k within tol of the target: p_prior before the first step, else achieved(xi_k)
            p_k = p[i] if int(res.iterations[i]) == 0 else res.p_reached[i]
            assert float((p_k - target[i]).abs().max()) <= tol
        if reason == "converged":
            assert res.polish is not None and res.polish.status[i] == "converged"


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(problems(convex=True), st.integers(0, 2 ** 31 - 1))
def test_the_layer_gradient_agrees_with_finite_differences(case, seed):
    prob, p, xi0 = case
    assume(p.dtype == torch.float64)
    sol = ta.solve(prob, p, xi0, tol=1e-13)
    assume(bool(sol.converged.all()))
    _, grad, _ = _projected_gradient(prob, sol.xi, p)
    gap = torch.minimum(sol.xi - prob.lower, prob.upper - sol.xi)
    free = gap > 1e-3
    fixed = prob.upper == prob.lower
    # strictly complementary: every variable clearly free, or at a bound with a clear gradient (or fixed)
    assume(bool((free | fixed | (grad.abs() > 1e-3)).all()))
    w = torch.randn(p.shape, generator=torch.Generator().manual_seed(seed), dtype=p.dtype)
    pp = p.clone().requires_grad_(True)
    (ta.ArgminLayer(prob, tol=1e-13)(pp, sol.xi) * w).sum().backward()
    h = 1e-6
    fd = torch.zeros_like(p)
    for j in range(p.shape[1]):
        e = torch.zeros_like(p)
        e[:, j] = h
        up = ta.solve(prob, p + e, sol.xi, tol=1e-13).xi
        down = ta.solve(prob, p - e, sol.xi, tol=1e-13).xi
        fd[:, j] = ((up - down) * w).sum(-1) / (2 * h)  # (each problem of the batch depends on its own p only)
    np.testing.assert_allclose(pp.grad.numpy(), fd.numpy(), rtol=1e-5, atol=1e-6)
