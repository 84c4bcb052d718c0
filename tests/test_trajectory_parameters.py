"""Trajectory problems are ``nn.Module``\\ s: a weight (or target) given as an ``nn.Parameter`` is
listed by the problem's and the layer's ``parameters()`` under the names of ``tensors()``, saved and
loaded by ``state_dict``, converted in place by ``layer.to``, gets its gradient from
``loss.backward()`` (checked against finite differences of re-solves), is checked again at each solve
(an optimizer writes it past the constructor), and ``params=`` takes the same names."""
from __future__ import annotations

import copy
import pickle

import pytest
import torch
from torch import nn

import torch_argmin as ta
import torch_argmin.trajectory as tr
from torch_argmin import tasks

F64 = torch.float64
T = 8


@pytest.fixture(scope="module")
def setup(panda):
    q0 = tasks.reference_configuration(panda)[None]
    x0 = panda.fk(q0).position
    x_goal = x0 + torch.tensor([[0.15, 0.1, -0.15]], dtype=F64)
    p = 0.5 * (x0 + x_goal) + torch.tensor([[0.0, 0.05, 0.0], [0.02, -0.03, 0.04]], dtype=F64)
    return q0, x_goal, p


def weight(v: float) -> nn.Parameter:
    return nn.Parameter(torch.tensor(v, dtype=F64))


def test_a_preset_weight_given_as_a_parameter_is_the_layers_parameter(panda, setup):
    q0, x_goal, p = setup
    rho_o = weight(300.0)
    problem = ta.ViaPoint(panda, q0, x_goal, T=T, rho_o=rho_o)
    assert isinstance(problem, nn.Module)
    assert [n for n, _ in problem.named_parameters()] == ["weight:rho_o"]
    layer = ta.ArgminLayer(problem)
    assert [(n, t) for n, t in layer.named_parameters()] == [("problem.weight:rho_o", rho_o)]
    assert list(layer.parameters())[0] is rho_o
    assert problem.terms["orientation"].weight is rho_o  # the term holds the caller's object
    # a problem without parameters has none (its plain tensors are not the module's)
    assert list(ta.ViaPoint(panda, q0, x_goal, T=T).parameters()) == []


def _loss_and_grad(layer, p, v):
    xi = layer(p)
    loss = (xi * v).sum()
    params = list(layer.parameters())
    for t in params:
        t.grad = None
    loss.backward()
    return loss, [t.grad.clone() for t in params]


def test_a_parameters_gradient_matches_finite_differences_of_re_solves(panda, setup):
    q0, x_goal, p = setup
    rho_o, rho_x = weight(300.0), weight(2000.0)
    layer = ta.ArgminLayer(ta.ViaPoint(panda, q0, x_goal, T=T, rho_o=rho_o, rho_x=rho_x), tol=1e-12)
    v = torch.randn(p.shape[0], T, 7, generator=torch.Generator().manual_seed(0), dtype=F64)
    _, grads = _loss_and_grad(layer, p, v)
    for prm, g in zip((rho_o, rho_x), grads):
        h = 1e-4 * float(prm.detach())
        f = []
        for s in (h, -h):
            with torch.no_grad():
                prm += s
            f.append(float((ta.solve(layer.problem, p, tol=1e-12).xi * v).sum()))
            with torch.no_grad():
                prm -= s
        fd = (f[0] - f[1]) / (2 * h)
        assert abs(float(g) - fd) <= 1e-4 * max(1.0, abs(fd)), (float(g), fd)


def test_composed_terms_parameters_are_named_as_their_tensors_and_saved(panda, setup):
    q0, x_goal, p = setup
    velocity, via_w, goal = weight(100.0), weight(1000.0), nn.Parameter(x_goal.clone())
    problem = tr.TrajectoryProblem(panda, T, terms={
        "smooth": tr.Smoothness(velocity=velocity, acceleration=1e3, jerk=1e4),
        "start": tr.JointTarget(0, 1e3, target=q0),
        "goal": tr.PositionTarget(-1, 1e3, target=goal),
        "via": tr.PositionTarget(T // 2, via_w, p=slice(0, 3))})
    names = [n for n, _ in problem.named_parameters()]
    assert names == ["smooth.velocity", "goal.target", "via.weight"]
    assert set(names) <= set(problem.tensors())
    state = problem.state_dict()
    assert list(state) == names
    # load_state_dict writes the problem's own objects in place (strict): the solve sees the values
    new = {k: v.clone() for k, v in state.items()}
    new["via.weight"] = torch.tensor(50.0, dtype=F64)
    problem.load_state_dict(new, strict=True)
    assert float(via_w.detach()) == 50.0 and problem.terms["via"].weight is via_w
    built = tr.TrajectoryProblem(panda, T, terms={
        "smooth": tr.Smoothness(velocity=100.0, acceleration=1e3, jerk=1e4),
        "start": tr.JointTarget(0, 1e3, target=q0), "goal": tr.PositionTarget(-1, 1e3, target=x_goal),
        "via": tr.PositionTarget(T // 2, 50.0, p=slice(0, 3))})
    for engine in ("torch", "compiled"):
        torch.testing.assert_close(ta.solve(problem, p, tol=1e-12, engine=engine).xi,
                                   ta.solve(built, p, tol=1e-12, engine=engine).xi, rtol=0, atol=1e-10)
    # the target's parameter gets its gradient through the layer
    layer = ta.ArgminLayer(problem)
    layer(p).square().sum().backward()
    assert goal.grad is not None and goal.grad.shape == (1, 3) and bool(goal.grad.abs().sum() > 0)


def test_params_takes_the_parameter_names_the_problems_and_the_layers(panda, setup):
    q0, x_goal, p = setup
    problem = tr.TrajectoryProblem(panda, T, terms={
        "smooth": tr.Smoothness(velocity=100.0, acceleration=1e3, jerk=1e4),
        "start": tr.JointTarget(0, 1e3, target=q0), "goal": tr.PositionTarget(-1, 1e3, target=x_goal),
        "via": tr.PositionTarget(T // 2, weight(1000.0), p=slice(0, 3))})
    layer = ta.ArgminLayer(problem, tol=1e-12)
    built = tr.TrajectoryProblem(panda, T, terms={
        "smooth": tr.Smoothness(velocity=100.0, acceleration=1e3, jerk=1e4),
        "start": tr.JointTarget(0, 1e3, target=q0), "goal": tr.PositionTarget(-1, 1e3, target=x_goal),
        "via": tr.PositionTarget(T // 2, 40.0, p=slice(0, 3))})
    want = ta.solve(built, p, tol=1e-12).xi
    for name in ("via.weight", "problem.via.weight"):
        w = torch.tensor(40.0, dtype=F64, requires_grad=True)
        got = layer(p, params={name: w})
        torch.testing.assert_close(got, want, rtol=0, atol=1e-10)
        got.sum().backward()
        assert w.grad is not None
    assert float(problem.terms["via"].weight.detach()) == 1000.0  # the call's tensor, not the problem's
    with pytest.raises(ValueError, match="via.weight.*expected a weight >= 0"):
        layer(p, params={"via.weight": torch.tensor(-1.0, dtype=F64)})


def test_a_parameter_written_out_of_range_is_refused_at_the_next_solve(panda, setup):
    q0, x_goal, p = setup
    rho_o, via = weight(300.0), weight(1000.0)
    layer = ta.ArgminLayer(ta.ViaPoint(panda, q0, x_goal, T=T, rho_o=rho_o))
    with torch.no_grad():
        rho_o.fill_(-5.0)  # as an optimizer's step may
    with pytest.raises(ValueError, match="rho_o: expected a weight >= 0"):
        layer(p)
    with torch.no_grad():
        rho_o.fill_(float("nan"))
    with pytest.raises(ValueError, match="rho_o: expected finite values"):
        ta.solve(layer.problem, p)
    composed = tr.TrajectoryProblem(panda, T, terms={"smooth": tr.Smoothness(1.0, 1.0, 1.0),
                                                   "via": tr.PositionTarget(T // 2, via, p=slice(0, 3))})
    with torch.no_grad():
        via.fill_(-1.0)
    with pytest.raises(ValueError, match="via.weight: expected a weight >= 0"):
        ta.solve(composed, p, engine="compiled")


def test_a_parameter_that_would_be_reshaped_is_refused(panda, setup):
    q0, x_goal, p = setup
    with pytest.raises(ValueError, match="rho_o: an nn.Parameter is used as it is"):
        ta.ViaPoint(panda, q0, x_goal, T=T, rho_o=nn.Parameter(torch.tensor([300.0], dtype=F64)))
    with pytest.raises(ValueError, match=r"goal.target: an nn.Parameter is used as it is.*\(1, 3\)"):
        tr.TrajectoryProblem(panda, T, terms={"smooth": tr.Smoothness(1.0, 1.0, 1.0),
                                              "goal": tr.PositionTarget(-1, 1.0, target=nn.Parameter(x_goal[0]))})
    with pytest.raises(ValueError, match="x_goal: an nn.Parameter is used as it is"):
        ta.ViaPoint(panda, q0, nn.Parameter(x_goal[0].clone()), T=T)


def test_layer_to_converts_the_problem_in_place_keeping_the_parameters(panda, setup):
    q0, x_goal, p = setup
    rho_o = weight(300.0)
    problem = ta.ViaPoint(panda, q0, x_goal, T=T, rho_o=rho_o)
    layer = ta.ArgminLayer(problem, tol=1e-10)
    want = layer(p).detach()
    opt = torch.optim.SGD(layer.parameters(), lr=1.0)
    layer.to(torch.float32)
    assert layer.problem is problem and problem.dtype == torch.float32 and problem.robot.dtype == torch.float32
    assert rho_o.dtype == torch.float32 and problem.terms["orientation"].weight is rho_o
    assert list(layer.parameters())[0] is rho_o and opt.param_groups[0]["params"][0] is rho_o
    xi = layer(p.float())
    torch.testing.assert_close(xi.double(), want, rtol=0, atol=2e-3)
    xi.sum().backward()
    assert rho_o.grad is not None and rho_o.grad.dtype == torch.float32
    layer.double()
    assert problem.dtype == F64 and rho_o.dtype == F64 and rho_o.grad.dtype == F64
    # problem.to(...) itself returns a converted copy; the original and its parameter are unchanged
    copy32 = problem.to(torch.float32)
    assert copy32 is not problem and problem.dtype == F64 and rho_o.dtype == F64


def test_copies_and_pickles_keep_their_parameters(panda, setup):
    q0, x_goal, p = setup
    problem = ta.ViaPoint(panda, q0, x_goal, T=T, rho_o=weight(300.0))
    deep = copy.deepcopy(problem)
    back = pickle.loads(pickle.dumps(problem))
    for other in (deep, back):
        (name, prm), = other.named_parameters()
        assert name == "weight:rho_o" and isinstance(prm, nn.Parameter) and prm is not problem.weights["rho_o"]
        assert other.terms["orientation"].weight is prm
        torch.testing.assert_close(ta.solve(other, p, tol=1e-12).xi, ta.solve(problem, p, tol=1e-12).xi,
                                   rtol=0, atol=1e-12)
    rows = problem.take(torch.tensor([1]))  # the rows a batched solver takes hold the same parameter
    assert rows.weights["rho_o"] is problem.weights["rho_o"]


def test_an_optimizer_over_the_layers_parameters_learns_a_hidden_weight(panda, setup):
    q0, x_goal, p = setup
    demo = ta.solve(ta.ViaPoint(panda, q0, x_goal, T=T, rho_o=100.0), p, tol=1e-12).xi
    rho_o = weight(1000.0)
    layer = ta.ArgminLayer(ta.ViaPoint(panda, q0, x_goal, T=T, rho_o=rho_o), tol=1e-12)
    opt = torch.optim.Adam(layer.parameters(), lr=50.0)
    losses, weights = [], []
    for _ in range(25):
        loss = (layer(p) - demo).square().sum()
        losses.append(float(loss))
        weights.append(float(rho_o.detach()))
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            rho_o.clamp_(min=1.0)
    assert min(losses[-5:]) < 0.1 * losses[0]  # (Adam's momentum oscillates about the optimum)
    assert min(abs(w - 100.0) for w in weights) < 25.0


def test_a_presets_tensors_by_their_attribute_paths(panda, setup):
    q0, x_goal, p = setup
    layer = ta.ArgminLayer(ta.ViaPoint(panda, q0, x_goal, T=T), tol=1e-12)
    want = ta.solve(ta.ViaPoint(panda, q0, x_goal + 0.01, T=T, rho_o=50.0), p, tol=1e-12).xi
    for names in (("weight:rho_o", "x_goal"), ("weights.rho_o", "context.x_goal")):
        got = layer(p, params={names[0]: torch.tensor(50.0, dtype=F64), names[1]: x_goal + 0.01})
        torch.testing.assert_close(got, want, rtol=0, atol=1e-10)


def test_second_order_gradients_through_params_on_a_trajectory_module(panda, setup):
    """A trajectory problem is an nn.Module now: params= and create_graph=True through it (gradcheck
    and gradgradcheck with respect to p and a weight given with the call)."""
    q0, x_goal, p = setup
    layer = ta.ArgminLayer(ta.ViaPoint(panda, q0, x_goal, T=5, rho_o=weight(300.0)), tol=1e-13)

    def f(pp, w):
        return layer(pp, params={"weight:rho_o": w})

    pp = p[:1].clone().requires_grad_(True)
    w = torch.tensor(300.0, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(f, (pp, w), eps=1e-6, atol=1e-4, rtol=1e-3)
    assert torch.autograd.gradgradcheck(f, (pp, w), eps=1e-6, atol=1e-4, rtol=1e-3)


def test_parameters_of_the_other_kinds_are_kept_or_refused_never_reshaped(panda, setup):
    q0, x_goal, p = setup
    with pytest.raises(ValueError, match="centers: an nn.Parameter would be reshaped"):
        tr.SphereObstacles(centers=nn.Parameter(x_goal.clone()))
    rot = panda.fk(q0).rotation[0]
    with pytest.raises(ValueError, match="pose.rotation: an nn.Parameter is used as it is"):
        tr.TrajectoryProblem(panda, T, terms={"smooth": tr.Smoothness(1.0, 1.0, 1.0),
                                              "pose": tr.PoseTarget(2, 1.0, target=x_goal, rotation=nn.Parameter(rot))})
    rotation = nn.Parameter(rot[None].clone())  # (1, 3, 3): the stored shape, kept as it is
    problem = tr.TrajectoryProblem(panda, T, terms={"smooth": tr.Smoothness(1.0, 1.0, 1.0),
                                                    "pose": tr.PoseTarget(2, 1.0, target=x_goal, rotation=rotation)})
    assert [n for n, _ in problem.named_parameters()] == ["pose.rotation"] and problem.terms["pose"].rotation is rotation


def test_load_state_dict_with_assign_is_refused_not_ignored(panda, setup):
    q0, x_goal, p = setup
    problem = ta.ViaPoint(panda, q0, x_goal, T=T, rho_o=weight(300.0))
    state = {k: v.clone() * 2 for k, v in problem.state_dict().items()}
    with pytest.raises(ValueError, match="assign=True is not supported"):
        problem.load_state_dict(state, assign=True)
    assert float(problem.weights["rho_o"].detach()) == 300.0


def test_a_conversion_that_cannot_be_done_converts_nothing(panda, setup):
    q0, x_goal, p = setup
    rho_o = weight(300.0)
    problem = ta.ViaPoint(panda, q0, x_goal, T=T, rho_o=rho_o)

    class Rigid:  # a robot without to(dtype, device)
        def __init__(self, robot):
            self._r = robot

        def __getattr__(self, name):
            if name == "to":
                raise AttributeError(name)
            return getattr(self._r, name)

    object.__setattr__(problem, "robot", Rigid(panda))
    with pytest.raises(ValueError, match="has no to"):
        problem.float()
    assert rho_o.dtype == F64 and problem.dtype == F64
