"""Tests of ``torch_argmin.sensitivity`` and ``torch_argmin.ArgminLayer``.

Every derivative is checked against an independent computation in float64: ``gradcheck`` (finite
differences of the layer's forward, which re-solves), central finite differences of Newton
re-solves, and, with active bounds, the restricted system ``-H_FF^{-1} C_F`` written out densely.
Problems are the paper's three benchmarks on the Panda between configurations on the target
roll/pitch (``torch_argmin.tasks.orient``), far from the roll = +-pi wrap of the orientation cost.
"""
from __future__ import annotations

import math
import warnings

import pytest
import torch
from torch import nn

from _helpers import build, oriented_configurations
from torch_argmin import ArgminLayer, ViaPoint, derivatives, sensitivity, solve

F64 = torch.float64
NAMES = ("final-configuration", "via-point", "final-position")
ROLL_D, PITCH_D = math.radians(-87.2), math.radians(-41.0)
T_GRADCHECK = 6
T_PANDA = 16
# The float64 round-off floor of the projected gradient is ~3e-11 to 1e-10 at these sizes, so
# "tol=1e-11" re-solves stop at max_iters; from a warm start, 4 Newton steps reach that floor.
RESOLVE = dict(tol=1e-11, max_iters=4)
IGNORE_NOT_CONVERGED = "ignore:ArgminLayer.*did not converge:RuntimeWarning"
# With bounds="ignore" the full Hessian at a bound-constrained minimum need not be positive
# definite (the bounds hold the variables along which it curves down): a damped solve, and a warning.
IGNORE_DAMPED = "ignore:the Hessian is not positive definite:RuntimeWarning"


# -- problem construction ----------------------------------------------------------------------

def tight_bounds(robot, xi, cut=0.02):
    """``(lower, upper) (T, d)``: the robot's limits, with joint 1 capped from above and joint 5
    from below at way-points 1 .. T-2, ``cut`` rad inside the batch mean of the solutions ``xi``."""
    T = xi.shape[1]
    lower = robot.lower.expand(T, robot.dof).clone()
    upper = robot.upper.expand(T, robot.dof).clone()
    mean = xi.mean(0)
    upper[1:T - 1, 1] = mean[1:T - 1, 1] - cut
    lower[1:T - 1, 5] = mean[1:T - 1, 5] + cut
    return lower, upper


def fd_sensitivity(prob, p, xi, h=1e-5):
    """Central differences of warm-started Newton re-solves: ``(B, n, m)``, and the re-solves'
    active masks ``(2m, B, T, d)``. All 2m perturbations of all B problems are one batch."""
    B, m = p.shape
    shifts = torch.cat((torch.eye(m, dtype=p.dtype), -torch.eye(m, dtype=p.dtype))) * h  # (2m, m)
    big = prob.take(torch.arange(B).repeat(2 * m))
    pp = (p[None] + shifts[:, None]).reshape(2 * m * B, m)
    res = solve(big, pp, xi.repeat(2 * m, 1, 1), **RESOLVE)
    x = res.xi.reshape(2, m, B, -1)
    fd = ((x[0] - x[1]) / (2 * h)).permute(1, 2, 0)
    return fd, res.active.reshape(2 * m, *xi.shape)


def rel_err(got, want):
    """Per-problem max-norm relative error of ``(B, ...)`` tensors: ``(B,)``."""
    return (got - want).flatten(1).abs().amax(1) / want.flatten(1).abs().amax(1)


def dense_restricted_sensitivity(prob, xi, p, active):
    """``-H_FF^{-1} C_F`` (rows of A zero) with dense autograd derivatives, one problem at a time."""
    H = derivatives.hessian(prob, xi, p, method="dense").to_dense()
    C = derivatives.cross_hessian(prob, xi, p, method="dense").to_dense()
    out = torch.zeros_like(C)
    for b in range(xi.shape[0]):
        f = ~active[b].flatten()
        out[b, f] = -torch.linalg.solve(H[b][f][:, f], C[b, f])
    return out


# -- fixtures ------------------------------------------------------------------------------------



@pytest.fixture(scope="module")
def configs(panda):
    q = oriented_configurations(panda, 6, seed=0)
    return q[:3], q[3:]


@pytest.fixture(scope="module")
def panda_cases(panda, configs):
    """The three problems at T = 16, B = 3, solved: name -> (problem, p, SolveResult)."""
    q0, q1 = configs
    out = {}
    for name in NAMES:
        prob, p, xi0 = build(name, panda, q0, q1, T_PANDA)
        # max_iters=200: from the straight line, final-position's third problem approaches a joint
        # bound with neighbouring way-points alternately held and free, and projected Newton
        # needs ~110 iterations there (a known slow case of the active-set rule)
        res = solve(prob, p, xi0, max_iters=200)
        assert res.status == ["converged"] * 3, (name, res.status)
        out[name] = (prob, p, res)
    return out


@pytest.fixture(scope="module")
def tight_case(panda, configs, panda_cases):
    """The via-point problem at T = 16, B = 3 with tight bounds: every problem holds some."""
    q0, q1 = configs
    bounds = tight_bounds(panda, panda_cases["via-point"][2].xi)
    prob, p, xi0 = build("via-point", panda, q0, q1, T_PANDA, bounds=bounds)
    res = solve(prob, p, xi0)
    assert res.status == ["converged"] * 3, res.status
    assert bool((res.active.flatten(1).sum(1) > 0).all())
    return prob, p, res


def small_case(panda, configs, name, index=1, tight=False):
    """One problem (B = 1) at T = 6, solved; with ``tight``, bounds that it has to hold."""
    q0, q1 = configs
    idx = torch.tensor([index])
    prob, p, xi0 = build(name, panda, q0[idx], q1[idx], T_GRADCHECK)
    res = solve(prob, p, xi0)
    if tight:
        prob, p, _ = build(name, panda, q0[idx], q1[idx], T_GRADCHECK, bounds=tight_bounds(panda, res.xi))
        res = solve(prob, p, xi0)
    assert res.status == ["converged"]
    return prob, p, res


# -- gradcheck ------------------------------------------------------------------------------------

@pytest.mark.filterwarnings(IGNORE_NOT_CONVERGED)
@pytest.mark.parametrize("name", NAMES)
def test_gradcheck_no_active_bound(panda, configs, name):
    prob, p, res = small_case(panda, configs, name)
    assert int(res.active.sum()) == 0
    layer = ArgminLayer(prob, **RESOLVE)
    xi_star = res.xi
    pp = p.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda q: layer(q, xi_star), (pp,), eps=1e-6, atol=1e-6, rtol=1e-4)


@pytest.mark.filterwarnings(IGNORE_NOT_CONVERGED)
def test_gradcheck_active_bounds(panda, configs):
    prob, p, res = small_case(panda, configs, "final-configuration", tight=True)
    active = res.active
    assert int(active.sum()) >= 2
    g = derivatives.gradient(prob, res.xi, p)
    assert float(g[active].abs().min()) > 1.0  # clear multipliers: p +- eps keeps the active set
    layer = ArgminLayer(prob, **RESOLVE)
    xi_star = res.xi
    pp = p.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda q: layer(q, xi_star), (pp,), eps=1e-6, atol=1e-6, rtol=1e-4)
    # against central differences of re-solves, and the sensitivity's active rows are zero
    S = sensitivity(prob, res.xi, p)
    fd, fd_active = fd_sensitivity(prob, p, res.xi, h=1e-6)
    assert bool((fd_active == active).all())
    err = float(rel_err(S, fd).max())
    assert err < 1e-5, err
    assert float(S[0][active[0].flatten()].abs().max()) == 0.0
    # the paper's bound-ignoring derivative is wrong here
    S_ignore = sensitivity(prob, res.xi, p, bounds="ignore")
    assert float(rel_err(S_ignore, fd).max()) > 1e-2


# -- sensitivity on Panda problems ------------------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
def test_sensitivity_matches_finite_differences(panda_cases, name):
    prob, p, res = panda_cases[name]
    B, m = p.shape
    S = sensitivity(prob, res.xi, p)
    assert S.shape == (B, T_PANDA * 7, m) and S.dtype == F64
    fd, fd_active = fd_sensitivity(prob, p, res.xi)
    assert bool((fd_active == res.active).all()), "a re-solve changed the active set"
    err = rel_err(S, fd)
    assert float(err.max()) < 1e-5, err


@pytest.mark.parametrize("name", ["final-configuration", "via-point"])
def test_ignore_equals_active_without_active_bounds(panda_cases, name):
    prob, p, res = panda_cases[name]
    assert int(res.active.sum()) == 0
    S_active = sensitivity(prob, res.xi, p, bounds="active")
    S_ignore = sensitivity(prob, res.xi, p, bounds="ignore")
    torch.testing.assert_close(S_ignore, S_active, rtol=1e-10, atol=1e-12)


@pytest.mark.filterwarnings(IGNORE_DAMPED)
def test_sensitivity_with_active_bounds(tight_case):
    prob, p, res = tight_case
    B, m = p.shape
    act = res.active.reshape(B, -1)
    S = sensitivity(prob, res.xi, p)
    assert float(S.abs()[act].max()) == 0.0  # active rows are exactly zero
    assert float(S.abs().amax(-1)[~act].max()) > 0.0
    # the free rows: the restricted system, written out with dense autograd derivatives
    assert float(rel_err(S, dense_restricted_sensitivity(prob, res.xi, p, res.active)).max()) < 1e-9
    fd, fd_active = fd_sensitivity(prob, p, res.xi)
    assert bool((fd_active == res.active).all()), "a re-solve changed the active set"
    err = rel_err(S, fd)
    assert float(err.max()) < 1e-5, err
    # bounds="ignore" moves the held variables and disagrees with the re-solves
    S_ignore = sensitivity(prob, res.xi, p, bounds="ignore")
    assert float(S_ignore.abs()[act].max()) > 1e-3
    assert bool((rel_err(S_ignore, fd) > 1e-3).all())


def test_sensitivity_bad_bounds_argument(panda_cases):
    prob, p, res = panda_cases["via-point"]
    with pytest.raises(ValueError, match="bounds"):
        sensitivity(prob, res.xi, p, bounds="clip")
    with pytest.raises(ValueError, match="bounds"):
        ArgminLayer(prob, bounds="clip")


# -- the layer's gradients -----------------------------------------------------------------------

@pytest.mark.filterwarnings(IGNORE_DAMPED)
@pytest.mark.parametrize("bounds", ["active", "ignore"])
def test_layer_vjp_equals_sensitivity(tight_case, bounds):
    """``p.grad`` after ``(w * xi*).sum().backward()`` is ``S^T w`` for either bound mode."""
    prob, p, res = tight_case
    layer = ArgminLayer(prob, bounds=bounds)
    pp = p.clone().requires_grad_(True)
    xi = layer(pp, res.xi)
    assert layer.last_result.iterations.tolist() == [0, 0, 0]
    torch.testing.assert_close(xi, res.xi, rtol=0, atol=0)
    w = torch.randn(xi.shape, generator=torch.Generator().manual_seed(1), dtype=F64)
    (w * xi).sum().backward()
    S = sensitivity(prob, res.xi, p, bounds=bounds)
    want = (S.transpose(1, 2) @ w.reshape(3, -1, 1)).squeeze(-1)
    torch.testing.assert_close(pp.grad, want, rtol=1e-9, atol=1e-12)


def test_layer_gradient_wrt_cost_weight(panda, configs):
    """d loss / d rho_o (a weight tensor requiring grad) against re-solves of rebuilt problems."""
    q0, q1 = configs
    rho = torch.tensor(10.0, dtype=F64, requires_grad=True)
    prob, p, xi0 = build("final-configuration", panda, q0, q1, T_GRADCHECK, rho_o=rho)
    layer = ArgminLayer(prob, tol=1e-9)
    pp = p.clone().requires_grad_(True)
    xi = layer(pp, xi0)
    assert layer.last_result.status == ["converged"] * 3
    w = torch.randn(xi.shape, generator=torch.Generator().manual_seed(2), dtype=F64)
    (w * xi).sum().backward()
    assert rho.grad is not None and pp.grad is not None
    h = 1e-4

    def loss_at(value):
        again, _, _ = build("final-configuration", panda, q0, q1, T_GRADCHECK, rho_o=value)
        return float((w * solve(again, p, xi.detach(), **RESOLVE).xi).sum())

    fd = (loss_at(10.0 + h) - loss_at(10.0 - h)) / (2 * h)
    assert abs(float(rho.grad) - fd) <= 1e-5 * abs(fd), (float(rho.grad), fd)
    # the gradient in p from the same backward pass
    S = sensitivity(prob, xi.detach(), p)
    torch.testing.assert_close(pp.grad, (S.transpose(1, 2) @ w.reshape(3, -1, 1)).squeeze(-1),
                               rtol=1e-9, atol=1e-12)


def test_layer_gradient_wrt_context_target(panda, configs):
    """The via-point problem's fixed goal position ``x_goal (B, 3)`` as a tensor requiring grad."""
    q0, q1 = configs
    _, p, xi0 = build("via-point", panda, q0, q1, T_GRADCHECK)
    goal = panda.fk(q1).position.clone().requires_grad_(True)
    prob = ViaPoint(panda, q_start=q0, x_goal=goal, mid=T_GRADCHECK // 2, T=T_GRADCHECK)
    xi = ArgminLayer(prob, tol=1e-9)(p, xi0)
    w = torch.randn(xi.shape, generator=torch.Generator().manual_seed(3), dtype=F64)
    (w * xi).sum().backward()
    h = 1e-5
    fd = torch.zeros(3, 3, dtype=F64)
    for i in range(3):
        for j in range(3):
            e = torch.zeros(3, 3, dtype=F64)
            e[i, j] = h
            vals = []
            for s in (1.0, -1.0):
                again = ViaPoint(panda, q_start=q0, x_goal=goal.detach() + s * e, mid=T_GRADCHECK // 2,
                                 T=T_GRADCHECK)
                vals.append(float((w * solve(again, p, xi.detach(), **RESOLVE).xi).sum()))
            fd[i, j] = (vals[0] - vals[1]) / (2 * h)
    err = float((goal.grad - fd).abs().max() / fd.abs().max())
    assert err < 1e-5, err


# -- the layer in a model ---------------------------------------------------------------------------

def via_model(panda, configs, seed=4):
    """``nn.Sequential(Linear(4, 3), ArgminLayer)``: the linear map gives the via point of one
    via-point problem (context of batch 1), near the midpoint of its straight line."""
    q0, q1 = configs
    idx = torch.tensor([0])
    prob, p, _ = build("via-point", panda, q0[idx], q1[idx], T_GRADCHECK)
    torch.manual_seed(seed)
    linear = nn.Linear(4, 3).to(F64)
    with torch.no_grad():
        linear.weight.mul_(0.05)
        linear.bias.copy_(p[0])
    return nn.Sequential(linear, ArgminLayer(prob, tol=1e-9)), prob


def test_layer_in_sequential_training_step(panda, configs):
    model, prob = via_model(panda, configs)
    z = torch.randn(2, 4, generator=torch.Generator().manual_seed(5), dtype=F64)
    # the target: the optimal trajectories for via points 3 cm away from the model's initial ones
    with torch.no_grad():
        p_target = model[0](z) + torch.tensor([0.0, 0.03, -0.02], dtype=F64)
    reference = solve(prob, p_target)
    assert reference.status == ["converged"] * 2
    target = reference.xi
    xi = model(z)
    assert xi.shape == (2, T_GRADCHECK, 7) and xi.requires_grad
    assert model[1].last_result.status == ["converged"] * 2
    loss = (xi - target).square().sum()
    opt = torch.optim.SGD(model.parameters(), lr=2e-4)
    opt.zero_grad()
    loss.backward()
    grads = [q.grad for q in model.parameters()]
    assert all(gr is not None and bool(torch.isfinite(gr).all()) and float(gr.abs().max()) > 0 for gr in grads)
    before = [q.detach().clone() for q in model.parameters()]
    opt.step()
    assert all(not torch.equal(a, q) for a, q in zip(before, model.parameters()))
    with torch.no_grad():
        after = float((model(z) - target).square().sum())
    assert after < float(loss.detach()), (after, float(loss.detach()))


def test_second_order_backward_matches_finite_differences(panda, configs):
    # a penalty on the gradient (create_graph=True), backpropagated: the implicit backward built
    # from differentiable operations, against central differences of the first-order gradient
    model, _ = via_model(panda, configs)
    layer = model[1]
    p0 = model[0].bias.detach()[None].repeat(2, 1)
    w = torch.randn(2, T_GRADCHECK, 7, generator=torch.Generator().manual_seed(6), dtype=F64)

    def penalty(p):
        p = p.clone().requires_grad_(True)
        (gp,) = torch.autograd.grad((w * layer(p)).sum(), p, create_graph=True)
        return gp.square().sum(), p

    loss, p = penalty(p0)
    assert loss.requires_grad  # not silently detached
    loss.backward()
    fd = torch.zeros_like(p0)
    for i in range(p0.numel()):
        e = torch.zeros_like(p0).flatten()
        e[i] = 1e-6
        e = e.reshape(p0.shape)
        fd.view(-1)[i] = (penalty(p0 + e)[0].detach() - penalty(p0 - e)[0].detach()) / 2e-6
    assert torch.allclose(p.grad, fd, rtol=1e-4, atol=1e-6), (p.grad, fd)


def test_non_converged_problems_warn_with_indices(panda, configs, panda_cases):
    prob, p, res = panda_cases["final-position"]
    q0, q1 = configs
    _, _, line = build("final-position", panda, q0, q1, T_PANDA)
    start = line.clone()
    start[1] = res.xi[1]  # problem 1 starts at its solution, 0 and 2 from the straight line
    layer = ArgminLayer(prob, max_iters=1)
    pp = p.clone().requires_grad_(True)
    with pytest.warns(RuntimeWarning, match=r"problems \[0, 2\] did not converge") as record:
        xi = layer(pp, start)
    assert not any("[0, 1, 2]" in str(r.message) for r in record)
    assert layer.last_result.status == ["max_iters", "converged", "max_iters"]
    # still differentiable, at the returned point
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a possibly damped Hessian away from the optimum
        xi.sum().backward()
    assert pp.grad is not None and bool(torch.isfinite(pp.grad).all())
    # a converged forward pass does not warn
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        ArgminLayer(prob)(p, res.xi)


# -- the generic implicit backward, and the layer's hygiene ----------------------------------------

def _case():
    import robots

    robot = robots.load("panda")
    q = oriented_configurations(robot, 4, seed=11)
    prob, p, xi0 = build("via-point", robot, q[:2], q[2:], 8)
    return prob, p, xi0


def test_implicit_grad_on_a_solution_from_elsewhere_equals_the_layer():
    # the backward attached to IPOPT's solution (or any converged one) is the layer's
    import torch_argmin as ta

    prob, p, xi0 = _case()
    v = torch.randn(2, 8, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    p1 = p.clone().requires_grad_(True)
    (ta.ArgminLayer(prob)(p1, xi0) * v).sum().backward()
    sol = ta.solve(prob, p, xi0, method="ipopt")
    assert bool(sol.converged.all())
    p2 = p.clone().requires_grad_(True)
    xi = ta.implicit_grad(prob, sol.xi, p2)
    torch.testing.assert_close(xi, sol.xi, rtol=0, atol=0)
    (xi * v).sum().backward()
    torch.testing.assert_close(p2.grad, p1.grad, rtol=1e-5, atol=1e-8)


def test_layer_backward_uses_what_forward_saw():
    # changing the module's options or problem after forward does not change the gradient
    import torch_argmin as ta

    prob, p, xi0 = _case()
    layer = ta.ArgminLayer(prob)
    p1 = p.clone().requires_grad_(True)
    out1 = layer(p1, xi0)
    layer.bounds, layer.problem = "ignore", None
    out1.sum().backward()
    p2 = p.clone().requires_grad_(True)
    ta.ArgminLayer(prob)(p2, xi0).sum().backward()
    torch.testing.assert_close(p1.grad, p2.grad, rtol=0, atol=0)


def test_layer_return_info_and_to():
    import torch_argmin as ta

    prob, p, xi0 = _case()
    layer = ta.ArgminLayer(prob)
    xi, info = layer(p, xi0, return_info=True)
    assert isinstance(info, ta.SolveResult) and info is layer.last_result
    torch.testing.assert_close(xi, info.xi, rtol=0, atol=0)
    with pytest.raises(ValueError, match="return_info"):
        layer(p, xi0, return_info=1)
    layer32 = layer.to(torch.float32)
    assert layer32.problem.dtype == torch.float32 and layer32.problem.robot.dtype == torch.float32
    assert layer32.problem.lower.dtype == torch.float32
    out = layer32(p.float(), xi0.float())
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), xi, rtol=0, atol=2e-3)
    # a trajectory problem is an nn.Module: the layer's submodule, converted in place as nn.Module does
    assert layer32.problem is prob and prob.dtype == torch.float32
