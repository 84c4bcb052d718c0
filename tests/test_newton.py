"""The Newton solver's parts: box-QP steps, banded factorisations, bound-heavy problems, batches."""
from __future__ import annotations

import pytest
import torch

import torch_argmin as ta
from torch_argmin._newton import box_qp
from torch_argmin.derivatives import BlockBanded, DenseSymmetric
from torch_argmin.trajectory.terms import Smoothness

from _helpers import build, oriented_configurations

F64 = torch.float64


def _banded(B, T, d, seed, indefinite=False):
    g = torch.Generator().manual_seed(seed)
    band = Smoothness(torch.tensor(1.0), torch.tensor(10.0), torch.tensor(100.0)).band(T)
    band[:, 0] += 1.0
    a = torch.randn(B, T, d, d, generator=g, dtype=F64)
    blocks = a @ a.transpose(-1, -2)
    if indefinite:
        blocks = blocks - 8.0 * torch.eye(d, dtype=F64)
    return BlockBanded(band, blocks), g


@pytest.mark.parametrize("indefinite", [False, True])
def test_lapack_and_block_factorisations_agree(indefinite):
    h, g = _banded(4, 9, 3, seed=3, indefinite=indefinite)
    free = torch.rand(4, 27, generator=g) > 0.3
    rhs = torch.randn(4, 27, 2, generator=g, dtype=F64)
    fl, fb = h.factor(free, route="lapack"), h.factor(free, route="blocks")
    torch.testing.assert_close(fl.damping, fb.damping)
    assert bool(fl.damped.any()) == indefinite
    xl, xb = fl.solve(rhs), fb.solve(rhs)
    torch.testing.assert_close(xl, xb, rtol=1e-10, atol=1e-12)
    # and both solve the damped, free-restricted system
    dense = h.to_dense()
    f = free.to(F64)
    a = f[:, :, None] * dense * f[:, None, :] + torch.diag_embed(1.0 - f) + fl.damping[:, None, None] * torch.eye(27, dtype=F64)
    torch.testing.assert_close(a @ xl, rhs * f[..., None], rtol=1e-9, atol=1e-9)


def test_box_qp_meets_the_kkt_conditions():
    """Cold starts with about 2/3 of the variables at a bound: the primal-dual active set ends
    with the exact minimiser (KKT) in most cases; where it reaches its round cap (it can cycle on
    such matrices) the step is still feasible and a descent direction, and it says so."""
    exact_count, total = 0, 0
    for seed in range(4):
        h, g = _banded(3, 10, 2, seed=seed)
        n = 20
        grad = 50.0 * torch.randn(3, n, generator=g, dtype=F64)
        l = -torch.rand(3, n, generator=g, dtype=F64) * 0.05
        u = torch.rand(3, n, generator=g, dtype=F64) * 0.05
        d, at_lo, at_hi, damping, exact, rounds = box_qp(h, grad, l, u, rounds=20)
        assert bool((damping == 0).all())
        assert bool((d >= l).all()) and bool((d <= u).all())
        assert bool(((grad * d).sum(1) < 0).all())
        lam = grad + h.matvec(d)
        for i in torch.nonzero(exact).flatten().tolist():
            free = ~(at_lo[i] | at_hi[i])
            assert float(lam[i][free].abs().max()) <= 1e-9 * float(grad.abs().max())
            assert bool((lam[i][at_lo[i]] >= -1e-9).all()) and bool((lam[i][at_hi[i]] <= 1e-9).all())
            assert torch.equal(d[i][at_lo[i]], l[i][at_lo[i]]) and torch.equal(d[i][at_hi[i]], u[i][at_hi[i]])
            # the minimiser is unique (H positive definite): the dense form, started from the
            # final active set, must confirm it in one round
            d2, _, _, _, ex2, r2 = box_qp(DenseSymmetric(h.take(torch.tensor([i])).to_dense()), grad[i:i + 1],
                                          l[i:i + 1], u[i:i + 1], at_lo[i:i + 1].clone(), at_hi[i:i + 1].clone())
            assert bool(ex2[0]) and int(r2[0]) == 1
            torch.testing.assert_close(d2[0], d[i], rtol=1e-9, atol=1e-12)
        exact_count += int(exact.sum())
        total += 3
    assert exact_count >= 8, f"exact minimiser in {exact_count}/{total} cold starts (9/12 when written)"


_ORIENTED = {}


def _bound_heavy(panda, T=16):
    """Start and goal want joint 1 above its (narrowed) upper bound: every way-point of it sits at
    the bound, a chain of neighbouring active variables (joint 1 turns about the base's z axis,
    so the roll/pitch terms do not see it)."""
    if "q" not in _ORIENTED:
        _ORIENTED["q"] = oriented_configurations(panda, 2, seed=7)
    q = _ORIENTED["q"]
    lo, hi = panda.lower.clone(), panda.upper.clone()
    hi[0] = float(q[:, 0].min()) - 0.2
    lo[0] = hi[0] - 1.0
    return build("final-configuration", panda, q[:1], q[1:], T, bounds=(lo, hi))


def test_many_active_bounds_converge_to_the_ipopt_optimum(panda):
    pytest.importorskip("casadi")
    prob, p, xi = _bound_heavy(panda)
    res = ta.solve(prob, p, xi)
    assert res.status == ["converged"]
    # every way-point of joint 1 held at its upper bound (the inner ones with a zero gradient)
    assert torch.equal(res.xi[0, :, 0], prob.upper[:, 0]), res.xi[0, :, 0] - prob.upper[:, 0]
    assert int(res.iterations[0]) <= 30
    ref = ta.solve(prob, p, xi, method="ipopt")
    assert float(res.cost[0]) <= float(ref.cost[0]) * (1 + 1e-8)


def test_start_outside_bounds(panda):
    prob, p, xi = _bound_heavy(panda)
    xi = xi.clone()
    xi[..., 0] *= 3.0  # far outside joint 1's box
    res = ta.solve(prob, p, xi)
    assert res.clipped_start.tolist() == [True]
    assert res.status == ["converged"] and float(res.projected_gradient[0]) <= 1e-8
    assert int(res.iterations[0]) <= 40
    inside = ta.solve(prob, p, _bound_heavy(panda)[2])
    torch.testing.assert_close(res.cost, inside.cost, rtol=1e-9, atol=0)


def test_batch_members_converge_at_different_iterations(panda):
    prob, p, xi = _bound_heavy(panda)
    solved = ta.solve(prob, p, xi)
    # a batch of: the solution itself (no iteration), the straight line, a perturbed solution
    xs = torch.cat((solved.xi, xi, solved.xi + 0.05))
    batch = ta.solve(prob, p.expand(3, -1).clone(), xs)
    assert batch.status == ["converged"] * 3
    its = batch.iterations.tolist()
    assert its[0] == 0 and len(set(its)) >= 2, its
    for i in range(3):
        alone = ta.solve(prob, p, xs[i:i + 1])
        torch.testing.assert_close(batch.xi[i:i + 1], alone.xi, rtol=0, atol=1e-12)
        assert int(alone.iterations[0]) == its[i]


def test_float32_bound_heavy(panda):
    prob64, p, xi = _bound_heavy(panda)
    ref = ta.solve(prob64, p, xi)
    p32 = panda.to(dtype=torch.float32)
    lo, hi = prob64.lower.float(), prob64.upper.float()
    prob = ta.FinalConfiguration(p32, T=prob64.T, bounds=(lo[0], hi[0]))
    res = ta.solve(prob, p.float(), xi.float())
    assert res.status == ["converged"]
    assert abs(float(res.cost[0]) - float(ref.cost[0])) <= 1e-4 * float(ref.cost[0])


def test_damping_control():
    # Per problem: a full step the model predicted well relaxes the damping to a third; a damped
    # step the line search shortened raises it 4x (not to the poor-model floor, 1e-5 of the
    # curvature); an undamped shortened step stays undamped; a poor full step grows to that floor;
    # a rejected step is retried with 100x.
    from torch_argmin._newton import _next_damping

    f64 = dict(dtype=torch.float64)
    lam_used = torch.tensor([3.0, 1e-3, 0.0, 0.0, 2e-3], **f64)
    ok = torch.tensor([True, True, True, True, False])
    full = torch.tensor([True, False, False, True, False])
    f = torch.full((5,), 10.0, **f64)
    f_new = torch.tensor([9.0, 9.5, 9.9, 9.99], **f64)  # the accepted rows' new costs
    predicted = torch.tensor([1.0, 1.0, 1.0, 1.0, 1.0], **f64)
    curvature = torch.full((5,), 1e4 - 1.0, **f64)  # scale = 1 + curvature = 1e4
    length = torch.full((5,), 0.1, **f64)
    x = torch.zeros(5, 4, **f64)
    lam, retry = _next_damping(lam_used, ok, full, f, f_new, predicted, curvature, length, x)
    torch.testing.assert_close(lam, torch.tensor([1.0, 4e-3, 0.0, 0.1, 10.0], **f64))
    assert retry.tolist() == [False, False, False, False, True]
    # every step accepted (the shortcut): the same rules
    keep = torch.arange(4)
    lam4, retry4 = _next_damping(lam_used[keep], ok[keep], full[keep], f[keep], f_new, predicted[keep],
                                 curvature[keep], length[keep], x[keep])
    torch.testing.assert_close(lam4, lam[:4])
    assert not retry4.any()
