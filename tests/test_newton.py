"""The Newton solver's parts: box-QP steps, banded factorisations, bound-heavy problems, batches."""
from __future__ import annotations

import pytest
import torch

import torch_argmin as ta
from torch_argmin._newton import box_qp
from torch_argmin.derivatives import BlockBanded, DenseSymmetric
from torch_argmin.trajectory import Smoothness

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
        qp = box_qp(h, grad, l, u, rounds=20)
        d, at_lo, at_hi, damping, exact, rounds = qp.d, qp.at_lo, qp.at_hi, qp.damping, qp.exact, qp.rounds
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
            q2 = box_qp(DenseSymmetric(h.take(torch.tensor([i])).to_dense()), grad[i:i + 1],
                        l[i:i + 1], u[i:i + 1], at_lo[i:i + 1].clone(), at_hi[i:i + 1].clone())
            d2, ex2, r2 = q2.d, q2.exact, q2.rounds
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


# -- the Gauss-Newton model: where the exact Hessian needs damping --------------------------------

def _via_point(panda, T=6, shift=0.15):
    q = oriented_configurations(panda, 2, seed=11)
    prob, p, line = build("via-point", panda, q[:1], q[1:], T)
    solved = ta.solve(prob, p, line)
    assert solved.status == ["converged"]
    return prob, p, solved.xi, p + shift  # a prior and a target 26 cm away


def test_gauss_newton_matrix_matches_an_autograd_reference(panda):
    # kron(Q, I) + 2 sum_r J_r^T J_r over the pose residuals r (sqrt(rho_o) times the roll and
    # pitch errors at every way-point, sqrt(rho_x) times the position errors at the goal and the
    # via way-point), their joint-space Jacobians J_r by autograd through the FK
    from torch_argmin import derivatives as D
    from torch_argmin.orientation import roll_pitch

    prob, p, xi, pt = _via_point(panda)
    xi = xi + 0.05 * torch.randn(xi.shape, generator=torch.Generator().manual_seed(2), dtype=F64)
    _, _, h = D.evaluate(prob, xi, pt, gauss_newton=True)
    got = h.gauss_newton().to_dense()[0]
    T, d = xi.shape[1:]
    rho_o, rho_x = float(prob.weights["rho_o"]), float(prob.weights["rho_x"])
    at_position = {T - 1, prob.mid}
    ref = torch.kron(h.q, torch.eye(d, dtype=F64))
    for t in range(T):
        def residuals(q):
            pose = panda.fk(q[None])
            angles = torch.stack(roll_pitch(pose.rotation[..., 2, :]), -1)[0]  # (2,): the targets shift them only
            r = [rho_o ** 0.5 * angles]
            if t in at_position:
                r.append(rho_x ** 0.5 * pose.position[0])
            return torch.cat(r)
        jr = torch.autograd.functional.jacobian(residuals, xi[0, t])
        ref[t * d:(t + 1) * d, t * d:(t + 1) * d] += 2.0 * jr.T @ jr
    torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-8)
    assert float(torch.linalg.eigvalsh(got).min()) > 0  # Q is positive definite here: so is the model


def test_gauss_newton_only_where_the_joint_terms_anchor_the_trajectory(panda):
    from torch_argmin import derivatives as D

    q = oriented_configurations(panda, 2, seed=11)
    for name, expected in (("final-configuration", True), ("via-point", True), ("final-position", False)):
        prob, _, _ = build(name, panda, q[:1], q[1:], 8)
        assert D.gauss_newton_available(prob) is expected, name


def test_newton_with_gauss_newton_steps_reaches_the_exact_newton_optimum(panda, monkeypatch):
    # the same optimum as Newton with damped exact steps only, in fewer iterations here, and the
    # steps that left the exact Hessian are reported as damped
    from torch_argmin import _newton

    prob, _, xi, pt = _via_point(panda, T=12, shift=0.2)
    taken = []
    steps = _newton._steps
    monkeypatch.setattr(_newton, "_steps", lambda *a: (lambda out: (taken.append(bool(out.took.any())), out)[1])(steps(*a)))
    res = ta.solve(prob, pt, xi, engine="torch")
    assert any(taken) and res.status == ["converged"] and bool(res.damped[0])
    same = ta.solve(prob, pt, xi, engine="compiled")  # the compiled engine takes the same steps
    assert same.iterations.tolist() == res.iterations.tolist() and bool(same.damped[0])
    torch.testing.assert_close(same.xi, res.xi, rtol=0, atol=1e-10)
    monkeypatch.setattr(_newton.D, "gauss_newton_available", lambda *a, **k: False)
    exact = ta.solve(prob, pt, xi, engine="torch")
    assert exact.status == ["converged"]
    torch.testing.assert_close(res.cost, exact.cost, rtol=1e-10, atol=0)
    torch.testing.assert_close(res.xi, exact.xi, rtol=0, atol=1e-6)
    assert int(res.iterations[0]) <= int(exact.iterations[0])


def test_box_qp_without_the_damping_ladder():
    # ladder=False: only the given damping; a problem where it is not positive definite stops at
    # once (damping inf, d = 0, not exact); the others are solved as with the ladder
    h, g = _banded(3, 9, 3, seed=5)
    bad, _ = _banded(1, 9, 3, seed=6, indefinite=True)
    h = BlockBanded(h.band, torch.cat((h.blocks[:2], bad.blocks)))
    grad = torch.randn(3, 27, generator=g, dtype=F64)
    l, u = torch.full_like(grad, -0.5), torch.full_like(grad, 0.5)
    qp = box_qp(h, grad, l, u, ladder=False)
    d, lo_s, hi_s, damping, exact, rounds = qp.d, qp.at_lo, qp.at_hi, qp.damping, qp.exact, qp.rounds
    ref = box_qp(h, grad, l, u)
    d_ref, damping_ref, exact_ref = ref.d, ref.damping, ref.exact
    assert torch.isinf(damping[2]) and not bool(exact[2]) and bool((d[2] == 0).all())
    assert float(damping_ref[2]) > 0 and torch.isfinite(damping_ref[2])
    torch.testing.assert_close(d[:2], d_ref[:2], rtol=0, atol=1e-12)
    assert torch.equal(damping[:2], damping_ref[:2]) and bool(exact[:2].all())


def test_batch_with_gauss_newton_steps_equals_one_at_a_time(panda):
    # rows that take Gauss-Newton steps, end them, converge and leave at different iterations:
    # the batch gives each the iterates it gets alone
    q = oriented_configurations(panda, 2, seed=11)
    prob, p, line = build("via-point", panda, q[:1], q[1:], 12)
    xi = ta.solve(prob, p, line).xi
    shifts = torch.tensor([[0.2, 0.2, 0.2], [0.05, -0.02, 0.0], [-0.15, 0.1, 0.05]], dtype=F64)
    pt = p + shifts
    batch = ta.solve(prob, pt, xi.expand(3, -1, -1).clone())
    assert batch.status == ["converged"] * 3 and len(set(batch.iterations.tolist())) >= 2
    for i in range(3):
        alone = ta.solve(prob, pt[i:i + 1], xi)
        torch.testing.assert_close(batch.xi[i:i + 1], alone.xi, rtol=0, atol=1e-12)
        assert int(alone.iterations[0]) == int(batch.iterations[i])


def test_pose_derivatives_without_the_gauss_newton_keyword(panda):
    # a subclass that overrides pose_derivatives with the plain signature gets no Gauss-Newton
    # model, and the solver its damped exact steps
    from torch_argmin import derivatives as D

    class Plain(ta.ViaPoint):
        def pose_derivatives(self, position, rotation, p):
            return super().pose_derivatives(position, rotation, p)

    q = oriented_configurations(panda, 2, seed=11)
    prob, p, line = build("via-point", panda, q[:1], q[1:], 12)
    plain = Plain(panda, q_start=prob.context["q_start"], x_goal=prob.context["x_goal"], mid=prob.mid, T=12)
    assert D.gauss_newton_available(prob) and not D.gauss_newton_available(plain)
    xi = ta.solve(prob, p, line).xi
    a, b = ta.solve(prob, p + 0.2, xi), ta.solve(plain, p + 0.2, xi)
    assert a.status == b.status == ["converged"]
    torch.testing.assert_close(a.cost, b.cost, rtol=1e-10, atol=0)
