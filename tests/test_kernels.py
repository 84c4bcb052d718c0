"""Each compiled kernel on its own against a plain numpy / scipy / torch reference (pynndescent's
habit: every kernel tested against the library it replaces): the banded linear algebra, the box
QP, forward kinematics and its derivatives, each term kind's value, gradient and Hessian blocks,
the cross term, the line search's costs. The engines' agreement on whole solves is in
``test_engine.py``."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
import torch

pytest.importorskip("numba")

from torch_argmin import derivatives as D  # noqa: E402
from torch_argmin import engine as E  # noqa: E402
from torch_argmin import tasks  # noqa: E402
from torch_argmin import trajectory as tr  # noqa: E402
from torch_argmin.kernels import evaluate as KE  # noqa: E402
from torch_argmin.kernels import kinematics as KK  # noqa: E402
from torch_argmin.kernels import linalg as KL  # noqa: E402
from torch_argmin.kernels.layout import Partials, Targets  # noqa: E402

F64 = torch.float64
T, D_ = 6, 3  # a small banded system: 6 knots of 3 joints, band width 4 knots


def _system(seed, definite=True):
    """``band (T, 4)``, ``blocks (T, d, d)`` and the dense matrix ``kron(Q, I) + blockdiag(blocks)``."""
    rng = np.random.default_rng(seed)
    band = 0.5 * rng.uniform(-1.0, 1.0, size=(T, 4))  # Q diagonally dominant: positive definite, as
    band[:, 0] = 10.0 + rng.random(T)  # the joint terms' Q is semi-definite
    blocks = rng.normal(size=(T, D_, D_))
    blocks = blocks + blocks.transpose(0, 2, 1)
    if not definite:
        blocks[2] -= 40.0 * np.eye(D_)
    Q = np.zeros((T, T))
    for t in range(T):
        for k in range(4):
            if t - k >= 0:
                Q[t, t - k] = Q[t - k, t] = band[t, k]
    A = np.kron(Q, np.eye(D_)) + scipy.linalg.block_diag(*blocks)
    return band, blocks, A


def _lower_band(ab):
    n, kw = ab.shape
    A = np.zeros((n, n))
    for j in range(n):
        for k in range(kw):
            if j + k < n:
                A[j + k, j] = A[j, j + k] = ab[j, k]
    return A


def test_band_matrix_is_the_dense_matrix_with_the_fixed_variables_taken_out():
    band, blocks, A = _system(0)
    n = T * D_
    free = np.ones(n, dtype=bool)
    free[[2, 7, 11]] = False
    ab = np.empty((n, 4 * D_))
    KL.band_matrix(band, blocks, free, 0.5, ab)
    want = A + 0.5 * np.eye(n)
    want[~free, :] = 0.0
    want[:, ~free] = 0.0
    want[~free, ~free] = 1.0
    np.testing.assert_allclose(_lower_band(ab), want, rtol=0, atol=1e-13)


def test_band_cholesky_and_solve_against_scipy():
    band, blocks, A = _system(1)
    A = A + 20.0 * np.eye(A.shape[0])  # positive definite
    ab = np.empty((A.shape[0], 4 * D_))
    KL.band_matrix(band, blocks, np.ones(A.shape[0], dtype=bool), 20.0, ab)
    assert KL.band_cholesky(ab)
    L = np.tril(_lower_band(ab))
    np.testing.assert_allclose(L, scipy.linalg.cholesky(A, lower=True), rtol=0, atol=1e-12)
    r = np.random.default_rng(2).normal(size=A.shape[0])
    x = r.copy()
    KL.band_solve(ab, x)
    np.testing.assert_allclose(x, scipy.linalg.solve(A, r, assume_a="pos"), rtol=1e-12, atol=1e-13)


def test_band_cholesky_refuses_an_indefinite_matrix_and_lu_solves_it():
    band, blocks, A = _system(3, definite=False)
    assert np.linalg.eigvalsh(A)[0] < 0
    n = A.shape[0]
    ab = np.empty((n, 4 * D_))
    KL.band_matrix(band, blocks, np.ones(n, dtype=bool), 0.0, ab)
    assert not KL.band_cholesky(ab)
    r = np.random.default_rng(4).normal(size=n)
    x = r.copy()
    assert KL.band_lu_solve(band, blocks, np.ones(n, dtype=bool), x)
    np.testing.assert_allclose(x, np.linalg.solve(A, r), rtol=1e-10, atol=1e-12)


def test_band_matvec_is_the_dense_product():
    band, blocks, A = _system(5)
    v = np.random.default_rng(6).normal(size=A.shape[0])
    out = np.empty_like(v)
    KL.band_matvec(band, blocks, v, out)
    np.testing.assert_allclose(out, A @ v, rtol=1e-13, atol=1e-12)


def test_the_damping_ladder_makes_an_indefinite_matrix_positive_definite():
    band, blocks, A = _system(7, definite=False)
    n = A.shape[0]
    _, lc = E.constants()
    ab = np.empty((n, 4 * D_))
    ok, lam = KL.factor(band, blocks, np.ones(n, dtype=bool), 0.0, True, ab, lc)
    least = np.linalg.eigvalsh(A)[0]
    safe = lc.safety * -min(np.linalg.eigvalsh(b)[0] for b in blocks)  # (Q's part is positive definite)
    assert ok and lam > -least  # the damped matrix is positive definite ...
    assert lam <= safe + 1e-9  # ... damped by at most the safe damping of the blocks
    L = np.tril(_lower_band(ab))
    np.testing.assert_allclose(L @ L.T, A + lam * np.eye(n), rtol=0, atol=1e-10)
    ok, lam = KL.factor(band, blocks, np.ones(n, dtype=bool), 0.0, False, ab, lc)
    assert not ok and lam == 0.0  # without the ladder: refused


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_box_qp_against_scipy(seed):
    band, blocks, A = _system(10 + seed)
    A = A + 5.0 * np.eye(A.shape[0])
    blocks = blocks + 5.0 * np.eye(D_)
    n = A.shape[0]
    rng = np.random.default_rng(seed)
    g = 10.0 * rng.normal(size=n)
    lo, hi = -rng.random(n) * 0.3, rng.random(n) * 0.3
    _, lc = E.constants()
    d = np.empty(n)
    at_lo, at_hi = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    ab = np.empty((n, 4 * D_))
    _, exact, _ = KL.box_qp(band, blocks, g, lo, hi, at_lo, at_hi, False, 0.0, True, 20, 1e-14, ab, lc, d, at_lo,
                            at_hi)
    ref = scipy.optimize.minimize(lambda v: g @ v + 0.5 * v @ A @ v, np.zeros(n), jac=lambda v: g + A @ v,
                                  bounds=list(zip(lo, hi)), method="L-BFGS-B", options=dict(ftol=1e-15, gtol=1e-12))
    assert exact
    np.testing.assert_allclose(d, ref.x, rtol=0, atol=1e-6)
    assert np.all(d >= lo) and np.all(d <= hi)


# -- kinematics and the terms ------------------------------------------------------------------
@pytest.fixture(scope="module")
def arm(panda):
    chain = panda.folded_chain()
    from torch_argmin.kernels.layout import Chain

    return panda, Chain(chain.k, chain.u, chain.w, chain.tail, np.array(chain.revolute, dtype=np.float64))


def _frames(chain, q):
    d = q.shape[0]
    pos, rot, axes, origins = np.empty(3), np.empty((3, 3)), np.empty((d, 3)), np.empty((d, 3))
    KK.fk_frames(q, chain, pos, rot, axes, origins, np.empty((7, 3)))
    return pos, rot, axes, origins


def test_forward_kinematics_is_the_robots(arm):
    robot, chain = arm
    q = tasks.reference_configuration(robot) + 0.2
    pos, rot, _, origins = _frames(chain, q.numpy())
    pose = robot.fk(q[None])
    np.testing.assert_allclose(pos, pose.position[0].numpy(), rtol=0, atol=1e-13)
    np.testing.assert_allclose(rot, pose.rotation[0].numpy(), rtol=0, atol=1e-13)
    np.testing.assert_allclose(origins, robot.joint_positions(q[None])[0].numpy(), rtol=0, atol=1e-13)


def test_the_jacobians_are_autograds(arm):
    robot, chain = arm
    q = (tasks.reference_configuration(robot) - 0.1).numpy()
    pos, rot, axes, origins = _frames(chain, q)
    d = q.shape[0]
    dpos, ju = np.empty((d, 3)), np.empty((d, 3))
    KK.jacobian_columns(pos, rot, axes, origins, chain.rev, dpos, ju)
    qt = torch.tensor(q, dtype=F64)
    jx = torch.autograd.functional.jacobian(lambda v: robot.fk(v[None]).position[0], qt)
    jr = torch.autograd.functional.jacobian(lambda v: robot.fk(v[None]).rotation[0, 2], qt)
    np.testing.assert_allclose(dpos, jx.T.numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(ju, jr.T.numpy(), rtol=0, atol=1e-12)
    # a point two thirds along the segment from joint 3 to joint 4
    point = lambda v: (lambda o: o[3] + (2 / 3) * (o[4] - o[3]))(robot.joint_positions(v[None])[0])  # noqa: E731
    jac = np.empty((d, 3))
    KK.point_columns(origins[3] + (2 / 3) * (origins[4] - origins[3]), 3, axes, origins, chain.rev, jac)
    np.testing.assert_allclose(jac, torch.autograd.functional.jacobian(point, qt).T.numpy(), rtol=0, atol=1e-12)


def _single(robot, name, term, T=5):
    """A problem of one term (and the smoothness the band needs) at a bent trajectory."""
    problem = tr.TrajectoryProblem(robot, T=T, terms={name: term})
    q0 = tasks.reference_configuration(robot)
    xi = (q0 + torch.linspace(0, 0.3, T, dtype=F64)[:, None] * torch.linspace(-1, 1, robot.dof, dtype=F64))[None]
    return problem, xi


TERMS = {
    "smooth": lambda s: tr.Smoothness(velocity=3.0, acceleration=20.0, jerk=100.0),
    "joint": lambda s: tr.JointTarget(knot=1, weight=50.0, p=slice(0, 7)),
    "position": lambda s: tr.PositionTarget(knot=-1, weight=300.0, p=slice(0, 3)),
    "orientation": lambda s: tr.Orientation(weight=40.0, roll=s["roll"], pitch=s["pitch"], wrap_roll=True),
    "obstacles": lambda s: tr.SphereObstacles(weight=1e3, radius=[0.05, 0.1], margin=0.05, p=slice(0, 6)),
}


@pytest.fixture(scope="module")
def orient(panda):
    roll, pitch = tasks.task_orientation(panda)
    return dict(roll=roll + 0.3, pitch=pitch - 0.2)


def _p_for(robot, name, xi):
    if name == "joint":
        return xi[:, 1] + 0.05
    if name == "position":
        return robot.fk(xi[:, -1]).position + 0.04
    if name == "obstacles":  # one obstacle near the elbow at knot 2, one near the hand at the last knot
        a = robot.joint_positions(xi[:, 2])[:, 3] + torch.tensor([[0.05, 0.0, 0.02]], dtype=F64)
        b = robot.fk(xi[:, -1]).position + torch.tensor([[0.0, 0.08, 0.0]], dtype=F64)
        return torch.cat((a, b), 1)
    return torch.zeros(1, 0, dtype=F64)


def _kernel_eval(problem, xi, p):
    form = problem.kernel_form(p)
    tg = Targets(*(a[0] for a in form.targets))
    n_t, d = xi.shape[1], xi.shape[2]
    g, blocks, gn = np.zeros((n_t, d)), np.zeros((n_t, d, d)), np.zeros((n_t, d, d))
    f = KE.evaluate(xi[0].numpy().copy(), form.chain, form.table, tg, g, blocks, gn, False)
    Q = np.zeros((n_t, n_t))
    for t in range(n_t):
        for k in range(form.band.shape[1]):
            if t - k >= 0:
                Q[t, t - k] = Q[t - k, t] = form.band[t, k]
    H = np.kron(Q, np.eye(d)) + scipy.linalg.block_diag(*blocks)
    return form, tg, f, g, H


@pytest.mark.parametrize("name", list(TERMS))
def test_each_term_kinds_value_gradient_and_hessian_against_autograd(panda, orient, name):
    problem, xi = _single(panda, name, TERMS[name](orient))
    p = _p_for(panda, name, xi)
    form, tg, f, g, H = _kernel_eval(problem, xi, p)
    assert problem.why_not_compiled() is None
    ref_f = float(problem.cost(xi, p))
    assert ref_f > 0  # the term acts here (for the obstacles: both within reach)
    np.testing.assert_allclose(f, ref_f, rtol=1e-12)
    np.testing.assert_allclose(KE.cost(xi[0].numpy().copy(), form.chain, form.table, tg), ref_f, rtol=1e-12)
    x = xi.clone().requires_grad_(True)
    ref_g = torch.autograd.grad(problem.cost(x, p).sum(), x)[0][0].numpy()
    np.testing.assert_allclose(g, ref_g, rtol=1e-10, atol=1e-9 * max(1.0, np.abs(ref_g).max()))
    ref_h = D.hessian(problem, xi, p, method="dense").to_dense()[0].numpy()
    np.testing.assert_allclose(H, ref_h, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(ref_h).max()))


@pytest.mark.parametrize("name", ["joint", "position", "obstacles"])
def test_the_cross_term_against_autograd(panda, orient, name):
    problem, xi = _single(panda, name, TERMS[name](orient))
    p = _p_for(panda, name, xi)
    form, tg, _, _, _ = _kernel_eval(problem, xi, p)
    dp = torch.linspace(0.3, -0.7, p.shape[1], dtype=F64)[None]
    moved = Targets(*(np.einsum("rwm,m->rw", mp, dp[0].numpy()) for mp in form.maps))
    out = np.empty(xi.shape[1:])
    KE.cross_jvp(xi[0].numpy().copy(), form.chain, form.table, tg, moved, out)
    x = xi.clone().requires_grad_(True)

    def gradient(q):
        return torch.autograd.grad(problem.cost(x, q).sum(), x, create_graph=True)[0]

    ref = torch.autograd.functional.jvp(gradient, (p,), (dp,))[1][0].detach().numpy()  # d(grad f)/dp . dp
    assert np.abs(ref).max() > 0
    np.testing.assert_allclose(out, ref, rtol=1e-10, atol=1e-9 * max(1.0, np.abs(ref).max()))


@pytest.mark.parametrize("name", list(TERMS))
def test_the_cross_terms_transpose_and_the_weights_partials_against_autograd(panda, orient, name):
    """``cross_vjp``: ``<d/d theta grad_x f, u>`` for each target and weight the kind lowers (the
    orientation's roll and pitch too), against autograd of the term built from tensors."""
    problem, xi = _single(panda, name, TERMS[name](orient))
    p = _p_for(panda, name, xi)
    form, tg, _, _, _ = _kernel_eval(problem, xi, p)
    u = torch.linspace(-1.0, 0.7, xi[0].numel(), dtype=F64).reshape(xi.shape)
    t = form.table
    dt = Targets(np.empty_like(tg.a), np.empty_like(tg.p), np.empty_like(tg.o))
    dw = Partials(np.empty(3), np.empty(t.a_way.shape[0]), np.empty(3), np.empty(t.p_way.shape[0]),
                  np.empty(t.o_first.shape[0]))
    KE.cross_vjp(xi[0].numpy().copy(), form.chain, t, tg, u[0].numpy().copy(), dt, dw)
    term = problem.terms[name]
    constants = {n: term.__dict__[n].detach().clone().requires_grad_(True) for n in term.kernel_partials
                 if n != "target"}
    pp = p.clone().requires_grad_(True)
    rebuilt = problem.with_tensors({f"{name}.{n}": v for n, v in constants.items()})
    x = xi.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(rebuilt.cost(x, pp).sum(), x, create_graph=True)
    inputs = [pp] + list(constants.values())
    refs = torch.autograd.grad((g * u).sum(), inputs, allow_unused=True, materialize_grads=True)
    got_p = sum(np.einsum("rw,rwm->m", getattr(dt, s), getattr(form.maps, s)) for s in ("a", "p", "o"))
    ref_p = refs[0][0].numpy()
    if p.shape[1]:
        assert np.abs(ref_p).max() > 0
        np.testing.assert_allclose(got_p, ref_p, rtol=1e-10, atol=1e-10 * max(1.0, np.abs(ref_p).max()))
    for (n, _), ref in zip(constants.items(), refs[1:]):
        field, start, stop = form.owners[name][n]
        got = getattr(dw, field)[start:stop].sum()
        assert float(ref) != 0.0, n
        np.testing.assert_allclose(got, float(ref), rtol=1e-10, atol=1e-12, err_msg=n)


def test_line_costs_are_the_costs_of_the_clipped_candidates(panda, orient):
    terms = {k: TERMS[k](orient) for k in ("smooth", "position", "orientation")}
    problem = tr.TrajectoryProblem(panda, T=5, terms=terms)
    _, xi = _single(panda, "smooth", TERMS["smooth"](orient))
    p = panda.fk(xi[:, -1]).position + 0.04
    form = problem.kernel_form(p)
    tg = Targets(*(a[0] for a in form.targets))
    x = xi[0].numpy().copy()
    delta = np.random.default_rng(0).normal(size=x.shape) * 0.5
    for etas in (np.linspace(0.05, 1.0, 20), np.array([1.0, 0.3, 0.01])):
        out = np.empty(etas.shape[0])
        assert KE.line_costs(x, delta, etas, form.lower, form.upper, form.chain, form.table, tg, out, -np.inf) == len(etas)
        for e, f in zip(etas, out):
            cand = np.clip(x + e * delta, form.lower, form.upper)
            np.testing.assert_allclose(f, KE.cost(cand, form.chain, form.table, tg), rtol=1e-12)
