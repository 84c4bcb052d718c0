"""The layer's backward on the compiled engine: the Hessian solve and the partials of ``<grad_xi f,
u>`` in ``p``, the terms' constant targets and their weights (the orientation's roll and pitch too)
in one kernel call (``engine.vjp``), equal to the torch engine's autograd of the cost's gradient; a
tensor the kernels give no partial of (an obstacle's radius) takes the autograd path, as do the
torch engine and ``create_graph=True``."""
from __future__ import annotations

import pytest
import torch

import torch_argmin as ta
import torch_argmin.trajectory as tr
from torch_argmin import engine as E
from torch_argmin import tasks

F64 = torch.float64
T = 10
B = 3


@pytest.fixture(scope="module")
def scene(panda):
    q0 = tasks.reference_configuration(panda)[None]
    x0 = panda.fk(q0).position
    x_goal = x0 + torch.tensor([[0.2, 0.25, -0.1]], dtype=F64)
    via = 0.5 * (x0 + x_goal) + torch.tensor([[0.0, 0.0, 0.08]], dtype=F64)
    centre = 0.5 * (x0 + x_goal) + torch.tensor([[0.0, 0.06, 0.0]], dtype=F64)
    p = torch.cat([via, centre], 1).expand(B, 6).clone()
    p[1, :3] += 0.02
    p[2, 3:] -= 0.02
    roll, pitch = tasks.task_orientation(panda)
    return dict(q0=q0, x_goal=x_goal, p=p, roll=roll, pitch=pitch)


def _leaf(v) -> torch.Tensor:
    return torch.as_tensor(v, dtype=F64).clone().requires_grad_(True)


def every_compiled_kind(panda, s, radius=0.05):
    """Every compiled kind, each of its weights and constant targets a tensor that requires grad;
    the start's target broadcast over the batch, the goal's one row per problem."""
    w = {k: _leaf(v) for k, v in dict(v=100.0, a=1e3, j=1e4, start=1e3, orient=1e3, roll=s["roll"],
                                       pitch=s["pitch"], goal=1e3, via=1e3, obstacle=1e4).items()}
    w["q0"], w["x_goal"] = _leaf(s["q0"]), _leaf(s["x_goal"].expand(B, 3))
    problem = tr.TrajectoryProblem(panda, T, terms={
        "smooth": tr.Smoothness(w["v"], w["a"], w["j"]),
        "start": tr.JointTarget(0, w["start"], target=w["q0"]),
        "orient": tr.Orientation(w["orient"], w["roll"], w["pitch"]),
        "goal": tr.PositionTarget(-1, w["goal"], target=w["x_goal"]),
        "via": tr.PositionTarget(T // 2, w["via"], p=slice(0, 3)),
        "obstacle": tr.SphereObstacles(weight=w["obstacle"], radius=radius, margin=0.05, p=slice(3, 6))})
    return problem, w


def _grads(problem, p, xi, v, tensors, **kw):
    pp = p.clone().requires_grad_(True)
    out = ta.implicit_grad(problem, xi, pp, **kw)
    grads = torch.autograd.grad((out * v).sum(), [pp] + tensors)
    return grads


@pytest.fixture()
def counted(monkeypatch):
    calls = []
    real = E.vjp

    def vjp(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(E, "vjp", vjp)
    return calls


@pytest.mark.parametrize("bounds", ["active", "ignore"])
def test_every_kinds_partials_match_the_torch_engines_autograd(panda, scene, counted, bounds):
    problem, w = every_compiled_kind(panda, scene)
    res = ta.solve(problem, scene["p"], tol=1e-12)
    assert bool(res.converged.all())
    v = torch.randn(B, T, 7, generator=torch.Generator().manual_seed(3), dtype=F64)
    tensors = list(w.values())
    fast = _grads(problem, scene["p"], res.xi, v, tensors, bounds=bounds, engine="compiled")
    assert len(counted) == 1  # one kernel call: no autograd pass through the cost
    ref = _grads(problem, scene["p"], res.xi, v, tensors, bounds=bounds, engine="torch")
    assert len(counted) == 1
    for name, a, b in zip(["p"] + list(w), fast, ref):
        assert a.shape == b.shape and a.dtype == b.dtype, name
        assert bool(b.abs().max() > 0), name
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10 * float(b.abs().max()), msg=name)


def test_the_bounds_active_set_is_the_torch_engines(panda, scene, counted):
    q0, x_goal = scene["q0"], scene["x_goal"]
    rho_x = _leaf(1e3)
    upper = panda.upper.clone()
    upper[3] = float(q0[0, 3]) + 0.03  # a joint held at its bound along part of the trajectory
    problem = ta.ViaPoint(panda, q0, x_goal, T=T, bounds=(panda.lower, upper), rho_x=rho_x)
    p = scene["p"][:, :3]
    res = ta.solve(problem, p, tol=1e-12)
    assert bool(res.converged.all()) and bool((res.xi[..., 3] >= upper[3] - 1e-9).any())
    v = torch.randn(B, T, 7, generator=torch.Generator().manual_seed(4), dtype=F64)
    fast = _grads(problem, p, res.xi, v, [rho_x], engine="compiled")
    ref = _grads(problem, p, res.xi, v, [rho_x], engine="torch")
    assert len(counted) == 1
    for a, b in zip(fast, ref):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-12)


def test_a_tensor_without_a_compiled_partial_takes_the_autograd_path(panda, scene, counted):
    radius = _leaf(0.05)
    problem, w = every_compiled_kind(panda, scene, radius=radius)
    res = ta.solve(problem, scene["p"], tol=1e-12)
    v = torch.randn(B, T, 7, generator=torch.Generator().manual_seed(5), dtype=F64)
    got = _grads(problem, scene["p"], res.xi, v, [w["via"], radius], engine="compiled")
    assert counted == []  # the radius: no kernel partial, so autograd for all
    ref = _grads(problem, scene["p"], res.xi, v, [w["via"], radius], engine="torch")
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=0)
    assert bool(got[2].abs() > 0)


def test_a_presets_shared_weight_and_context_through_the_layer(panda, scene, counted):
    """A preset's weight feeds two terms (rho_x: the goal and the via point), its context the terms'
    targets: the layer's gradients, as nn.Parameters and tensors that require grad."""
    rho_x, rho_o = torch.nn.Parameter(torch.tensor(1e3, dtype=F64)), torch.nn.Parameter(torch.tensor(300.0, dtype=F64))
    x_goal = _leaf(scene["x_goal"])
    p = scene["p"][:, :3]
    grads = {}
    for engine in ("compiled", "torch"):
        layer = ta.ArgminLayer(ta.ViaPoint(panda, scene["q0"], x_goal, T=T, rho_x=rho_x, rho_o=rho_o), tol=1e-12,
                               engine=engine)
        pp = p.clone().requires_grad_(True)
        for t in (rho_x, rho_o, x_goal):
            t.grad = None
        (layer(pp) * torch.linspace(-1, 1, T * 7, dtype=F64).reshape(T, 7)).sum().backward()
        grads[engine] = [t.grad.clone() for t in (pp, rho_x, rho_o, x_goal)]
    assert len(counted) == 1
    for a, b in zip(grads["compiled"], grads["torch"]):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-12)


def test_float32(panda, scene):
    problem, w = every_compiled_kind(panda, scene)
    res = ta.solve(problem, scene["p"], tol=1e-12)
    v = torch.randn(B, T, 7, generator=torch.Generator().manual_seed(6), dtype=F64)
    ref = _grads(problem, scene["p"], res.xi, v, [w["via"], w["x_goal"]], engine="compiled")
    p32 = problem.to(torch.float32)
    leaves = {k: p32.tensors()[k].detach().float().requires_grad_(True) for k in ("via.weight", "goal.target")}
    p32 = p32.with_tensors(leaves)
    got = _grads(p32, scene["p"].float(), res.xi.float(), v.float(), list(leaves.values()), engine="compiled")
    for a, b in zip(got, ref):
        assert a.dtype == torch.float32
        torch.testing.assert_close(a.double(), b, rtol=2e-3, atol=2e-3 * float(b.abs().max()))
