"""``hessian="matrix-free"``: the projected Newton-CG solve and the layer's CG backward, which form
no Hessian (Hessian-vector products only), against the dense Newton and the dense backward."""
from __future__ import annotations

import pytest
import torch

import torch_argmin as ta
from torch_argmin.derivatives import dense

from _helpers import LeastSquares

F64 = torch.float64


def _refuse(*args, **kwargs):
    raise AssertionError("a Hessian matrix was formed")


def _case(n=30, b=4, seed=1):
    prob = LeastSquares(n)
    g = torch.Generator().manual_seed(seed)
    return prob, 0.9 * torch.tanh(torch.randn(b, n, generator=g, dtype=F64))


def test_the_matrix_free_solve_reaches_the_dense_newton_optimum(monkeypatch):
    prob, p = _case()
    ref = ta.solve(prob, p)
    monkeypatch.setattr(dense, "hessian", _refuse)  # from here on, a Hessian matrix formed is an error
    cg = ta.solve(prob, p, hessian="matrix-free")
    assert cg.status == ["converged"] * 4 and float(cg.projected_gradient.max()) <= 1e-8
    assert int(cg.info["hessian_products"].min()) > 0 and cg.info["engine"] == "torch"
    assert int(cg.active.sum()) > 0  # some variables end at a bound
    assert bool((cg.xi >= -0.5).all() and (cg.xi <= 0.5).all())
    torch.testing.assert_close(cg.cost, ref.cost, rtol=1e-12, atol=0)
    torch.testing.assert_close(cg.xi, ref.xi, rtol=0, atol=1e-6)


def test_negative_curvature_and_fixed_variables():
    class Wavy:
        """``sum(cos(3 xi)) + 0.1 |xi - p|^2`` (indefinite where cos is convex-down) in [-1, 1],
        the last variable fixed (lower = upper)."""

        lower = torch.tensor([-1.0, -1.0, -1.0, 0.25], dtype=F64)
        upper = torch.tensor([1.0, 1.0, 1.0, 0.25], dtype=F64)

        def cost(self, xi, p):
            return torch.cos(3 * xi).sum(-1) + 0.1 * (xi - p).square().sum(-1)

    p = torch.tensor([[0.0, 0.1, -0.2, 0.0], [0.5, -0.5, 0.9, 0.0]], dtype=F64)
    start = torch.zeros(2, 4, dtype=F64)  # cos(3 x) has its maximum at 0: negative curvature there
    res = ta.solve(Wavy(), p, start, hessian="matrix-free")
    assert res.status == ["converged"] * 2
    assert bool((res.cost < Wavy().cost(res.xi.new_tensor([[0.0, 0.0, 0.0, 0.25]] * 2), p)).all())
    assert bool((res.xi[:, 3] == 0.25).all())


def test_float32_and_the_options():
    prob, p = _case(n=12, b=2)
    prob.A, prob.lam = prob.A.float(), prob.lam.float()
    r = ta.solve(prob, p.float(), hessian="matrix-free", options={"cg_max_iters": 3})
    assert r.xi.dtype == torch.float32 and r.status == ["converged"] * 2
    with pytest.raises(ValueError, match=r"options\['cg_max_iters'\]: expected an int >= 1, got 0"):
        ta.solve(prob, p.float(), hessian="matrix-free", options={"cg_max_iters": 0})
    with pytest.raises(ValueError, match=r"options: method='newton' takes no solver options .*with "
                                         r"hessian='matrix-free', cg_max_iters\), got \['cg_max_iters'\]"):
        ta.solve(prob, p.float(), options={"cg_max_iters": 3})


def test_a_non_finite_cost_stops_with_its_status():
    class NaNHalf(LeastSquares):
        def cost(self, xi, p):  # NaN wherever xi_0 < 0 (the log of a negative number)
            return super().cost(xi, p) + 0.0 * torch.log(xi[:, 0] + 1.0 - 1.0)

    prob, p = NaNHalf(5), _case(n=5, b=2)[1]
    start = torch.full((2, 5), 0.2, dtype=F64)
    start[1, 0] = -0.2
    r = ta.solve(prob, p, start, hessian="matrix-free")
    assert r.status[1] == "nonfinite" and int(r.iterations[1]) == 0
    assert r.status[0] in ("converged", "line_search_failed")  # (the first may walk into the NaN region's edge)


def test_where_matrix_free_does_not_apply_it_says_so():
    prob, p = _case(n=5, b=1)
    with pytest.raises(ValueError, match=r"engine: 'compiled' does not apply: hessian='matrix-free'"):
        ta.solve(prob, p, hessian="matrix-free", engine="compiled")
    xi = ta.solve(prob, p).xi
    with pytest.raises(ValueError, match=r"hessian: adapt factors the Hessian"):
        ta.adapt(prob, xi, p, p, hessian="matrix-free")


def test_the_layer_backward_by_cg_equals_the_dense_one(monkeypatch):
    prob, p = _case(n=20, b=3)
    xi0 = ta.solve(prob, p, tol=1e-13).xi  # both layers start (and stop) at this solution
    w = torch.randn(xi0.shape, generator=torch.Generator().manual_seed(3), dtype=F64)
    pp = p.clone().requires_grad_(True)
    (g_dense,) = torch.autograd.grad((ta.ArgminLayer(prob)(pp, xi0) * w).sum(), pp)
    monkeypatch.setattr(dense, "hessian", _refuse)
    layer = ta.ArgminLayer(prob, hessian="matrix-free")
    pp2 = p.clone().requires_grad_(True)
    (g_cg,) = torch.autograd.grad((layer(pp2, xi0) * w).sum(), pp2)
    torch.testing.assert_close(g_cg, g_dense, rtol=1e-9, atol=1e-11)
    assert int(layer.last_result.active.sum()) > 0


def test_second_order_under_matrix_free_is_refused():
    prob, p = _case(n=6, b=1)
    pp = p.clone().requires_grad_(True)
    xi = ta.ArgminLayer(prob, hessian="matrix-free")(pp)
    with pytest.raises(ValueError, match=r"hessian: a backward with create_graph=True .*'matrix-free'"):
        torch.autograd.grad(xi.sum(), pp, create_graph=True)
    (g,) = torch.autograd.grad(ta.ArgminLayer(prob, hessian="matrix-free")(pp).sum(), pp)  # first order: fine
    assert bool(torch.isfinite(g).all())


def test_matrix_free_is_refused_on_trajectory_problems_with_the_reason(panda):
    """Newton-CG without a preconditioner does not converge on the trajectory problems' Hessians
    (condition ~1e6): refused, saying why and what to use, instead of running to max_iters."""
    import torch_argmin as ta
    from torch_argmin import tasks

    q0 = tasks.reference_configuration(panda)[None]
    problem = ta.FinalConfiguration(panda, T=8)
    with pytest.raises(ValueError, match="hessian: 'matrix-free' .* does not converge on the trajectory problems"):
        ta.solve(problem, torch.cat([q0, q0 + 0.1], 1), hessian="matrix-free")
    layer = ta.ArgminLayer(problem)
    assert "FinalConfiguration(robot='panda', T=8" in repr(layer)  # the layer shows its problem
