"""A problem is solved, differentiated and adapted with the derivatives of the cost it is judged
by, on every entry point; its attributes that shape the cost are honoured when assigned or refused;
no cache serves a stale answer.

- A subclass that redefines ``cost`` (a term added to the parent's) is not given the parent's
  closed-form or structured derivatives: ``solve``, ``sensitivity``, ``ArgminLayer`` and
  ``adapt`` answer for the subclass's own cost (checked against its own projected gradient and
  finite differences of its own re-solves).
- ``roll``, ``pitch``, ``wrap_roll``, the bounds, ``weights`` and ``context`` (whole or an entry)
  assigned after construction give the answer of a problem built with them; the attributes a
  problem is built around refuse assignment.
- A fresh weight tensor at every call (ids of freed tensors are reused) gives every call the answer
  of a problem built from that weight.
"""
from __future__ import annotations

import gc

import pytest
import torch

import torch_argmin as ta
from torch_argmin import protocols as P
from torch_argmin import tasks

F64 = torch.float64
T = 6


@pytest.fixture(scope="module")
def setup(panda):
    q0 = tasks.reference_configuration(panda)[None]
    x0 = panda.fk(q0).position
    x_goal = x0 + torch.tensor([[0.15, 0.1, -0.15]], dtype=F64)
    p = 0.5 * (x0 + x_goal) + torch.tensor([[0.0, 0.05, 0.0]], dtype=F64)
    return q0, x_goal, p


class Pulled(ta.ViaPoint):
    """The via-point cost plus ``1e3 |xi - 0.3|^2``: a term the parent's derivatives do not know."""

    def cost(self, xi, p):
        return super().cost(xi, p) + 1e3 * (xi - 0.3).square().sum((-1, -2))


def own_projected_gradient(problem, xi, p):
    """The projected gradient of ``problem.cost`` itself at ``xi``, by autograd: ``(B,)`` max-norm."""
    x = xi.detach().clone().requires_grad_(True)
    (g,) = torch.autograd.grad(problem.cost(x, p).sum(), x)
    step = torch.maximum(torch.minimum(x.detach() - g, problem.upper), problem.lower)
    return (x.detach() - step).abs().amax(dim=(1, 2))


def test_a_redefined_cost_loses_the_inherited_shortcuts(panda, setup):
    q0, x_goal, _ = setup
    offers = P.offers(Pulled(panda, q0, x_goal, T=T))
    assert not offers.structured and not offers.closed_form and not offers.casadi
    with pytest.raises(ValueError, match="hessian: 'structured' needs a trajectory problem whose cost"):
        ta.solve(Pulled(panda, q0, x_goal, T=T), setup[2], hessian="structured")


@pytest.mark.parametrize("engine", ["auto", "torch"])
def test_solve_answers_for_the_subclass_cost(panda, setup, engine):
    q0, x_goal, p = setup
    parent = ta.solve(ta.ViaPoint(panda, q0, x_goal, T=T), p)
    pulled = Pulled(panda, q0, x_goal, T=T)
    res = ta.solve(pulled, p, parent.xi, engine=engine)
    assert res.status == ["converged"]
    assert res.info["engine"] == "torch"
    assert float(own_projected_gradient(pulled, res.xi, p)) < 1e-6
    assert float((res.xi - parent.xi).abs().max()) > 0.1  # the added term moves the optimum


def test_sensitivity_and_layer_follow_the_subclass_cost(panda, setup):
    q0, x_goal, p = setup
    pulled = Pulled(panda, q0, x_goal, T=T)
    xi = ta.solve(pulled, p).xi
    sens = ta.sensitivity(pulled, xi, p)  # (1, T d, 3)
    h = 1e-5
    for k in range(3):
        dp = torch.zeros_like(p)
        dp[0, k] = h
        plus = ta.solve(pulled, p + dp, xi, tol=1e-12).xi
        minus = ta.solve(pulled, p - dp, xi, tol=1e-12).xi
        fd = ((plus - minus) / (2 * h)).reshape(1, -1)
        assert torch.allclose(sens[..., k], fd, atol=1e-5, rtol=1e-4), k
    layer = ta.ArgminLayer(pulled)
    p_req = p.clone().requires_grad_(True)
    w = torch.linspace(-1.0, 1.0, T * 7, dtype=F64).reshape(1, T, 7)
    (layer(p_req, xi) * w).sum().backward()
    assert torch.allclose(p_req.grad, torch.einsum("bn,bnm->bm", w.reshape(1, -1), sens), atol=1e-8)


def test_exact_adaptation_lands_on_the_subclass_optimum(panda, setup):
    q0, x_goal, p = setup
    pulled = Pulled(panda, q0, x_goal, T=T)
    prior = ta.solve(pulled, p).xi
    target = p + torch.tensor([[0.02, -0.01, 0.01]], dtype=F64)
    res = ta.adapt(pulled, prior, p, target, variant="exact")
    resolved = ta.solve(pulled, target, prior, tol=1e-10)
    assert res.stop_reason == ["converged"]
    assert float(own_projected_gradient(pulled, res.xi, target)) < 1e-5
    assert abs(float(res.cost - resolved.cost)) <= 1e-9 * float(resolved.cost)


def _same_as_built(panda, setup, edit, **built):
    """Solve after ``edit(problem)``; it must equal a problem built with ``built``."""
    q0, x_goal, p = setup
    prior = ta.solve(ta.ViaPoint(panda, q0, x_goal, T=T), p)
    problem = ta.ViaPoint(panda, q0, x_goal, T=T)
    edit(problem)
    fresh = ta.ViaPoint(panda, built.pop("q_start", q0), built.pop("x_goal", x_goal), T=T, **built)
    for engine in ("compiled", "torch"):
        got = ta.solve(problem, p, prior.xi, engine=engine)
        want = ta.solve(fresh, p, prior.xi, engine=engine)
        assert float((got.xi - prior.xi).abs().max()) > 1e-3, engine  # the edit changed the answer
        assert torch.allclose(got.xi, want.xi, atol=1e-10, rtol=0), engine
        assert torch.allclose(problem.cost(got.xi, p), fresh.cost(got.xi, p), rtol=1e-13), engine


def test_an_assigned_roll_is_honoured(panda, setup):
    roll = float(ta.trajectory.PAPER_ROLL) + 0.3

    def edit(problem):
        problem.roll = roll

    _same_as_built(panda, setup, edit, roll=roll)


def test_an_assigned_weight_entry_is_honoured(panda, setup):
    def edit(problem):
        problem.weights["rho_o"] = torch.tensor(10.0, dtype=F64)

    _same_as_built(panda, setup, edit, rho_o=10.0)


def test_replaced_weights_and_context_are_honoured(panda, setup):
    q0, x_goal, _ = setup
    goal = x_goal + torch.tensor([[0.0, 0.0, 0.05]], dtype=F64)

    def edit(problem):
        problem.weights = {**problem.weights, "rho_x": torch.tensor(300.0, dtype=F64)}
        problem.context["x_goal"] = goal

    _same_as_built(panda, setup, edit, rho_x=300.0, x_goal=goal)


def test_assigned_bounds_are_honoured(panda, setup):
    q0, x_goal, p = setup
    prior = ta.solve(ta.ViaPoint(panda, q0, x_goal, T=T), p)
    upper = prior.xi[0].amax(0) - 0.05  # (d,): cuts through the prior

    def edit(problem):
        problem.upper = upper

    _same_as_built(panda, setup, edit, bounds=(panda.lower, upper))


def test_in_place_edits_are_honoured(panda, setup):
    def edit(problem):
        problem.weights["rho_o"].fill_(10.0)

    _same_as_built(panda, setup, edit, rho_o=10.0)


@pytest.mark.parametrize("name", ["robot", "T", "dof", "param_dim", "dtype", "device", "mid"])
def test_the_attributes_a_problem_is_built_around_refuse_assignment(panda, setup, name):
    problem = ta.ViaPoint(panda, *setup[:2], T=T)
    with pytest.raises(AttributeError, match=f"{name}: ViaPoint.{name} is fixed at construction"):
        setattr(problem, name, getattr(problem, name))


def test_a_cost_method_refuses_assignment(panda, setup):
    problem = ta.ViaPoint(panda, *setup[:2], T=T)
    with pytest.raises(AttributeError, match="cost: a problem's cost is its class's"):
        problem.cost = lambda xi, p: xi.sum((1, 2))


@pytest.mark.parametrize("edit, error, match", [
    (lambda pr: setattr(pr, "roll", "north"), ValueError, "roll: expected a finite number"),
    (lambda pr: setattr(pr, "wrap_roll", 1), ValueError, "wrap_roll: expected True or False"),
    (lambda pr: pr.weights.__setitem__("rho_o", -1.0), ValueError, "rho_o: expected a weight >= 0"),
    (lambda pr: pr.weights.__setitem__("rho_z", 1.0), ValueError, "rho_z: not one of the problem's weights"),
    (lambda pr: pr.weights.pop("rho_o"), TypeError, "the names of a problem's weights are fixed"),
    (lambda pr: setattr(pr, "weights", {"rho_o": 1.0}), ValueError, "weights: expected a dict with the names"),
    (lambda pr: pr.context.__setitem__("x_goal", torch.zeros(2, dtype=F64)), ValueError, "x_goal: expected"),
    (lambda pr: setattr(pr, "lower", torch.full((7,), 9.0, dtype=F64)), ValueError, "bounds: expected lower <= upper"),
])
def test_assigned_values_get_the_constructors_checks(panda, setup, edit, error, match):
    problem = ta.ViaPoint(panda, *setup[:2], T=T)
    before = problem.cost(problem.initial_guess(setup[2]), setup[2])
    with pytest.raises(error, match=match):
        edit(problem)
    assert torch.equal(problem.cost(problem.initial_guess(setup[2]), setup[2]), before)  # unchanged


def test_copies_keep_their_own_entries(panda, setup):
    import copy
    import pickle

    problem = ta.ViaPoint(panda, *setup[:2], T=T)
    for other in (copy.copy(problem), copy.deepcopy(problem), pickle.loads(pickle.dumps(problem)),
                  problem.take(torch.tensor([0]))):
        other.weights["rho_o"] = torch.tensor(3.0, dtype=F64)
        assert float(other.terms["orientation"].weight) == 3.0
        assert float(problem.weights["rho_o"]) == 1000.0 and float(problem.terms["orientation"].weight) == 1000.0


@pytest.mark.parametrize("engine", ["compiled", "torch"])
def test_a_fresh_weight_tensor_per_call_is_never_mistaken_for_a_freed_one(panda, setup, engine):
    """A training loop's pattern: ``log_w.exp()`` at every call, freed after it (CPython then hands
    its id to the next one)."""
    q0, x_goal, p = setup
    problem = ta.ViaPoint(panda, q0, x_goal, T=T)
    prior = ta.solve(problem, p).xi
    layer = ta.ArgminLayer(problem, engine=engine)
    log_w = torch.log(torch.tensor([1000.0, 10.0, 300.0, 10.0, 3000.0, 1.0, 1000.0, 30.0], dtype=F64))
    got = []
    for k in range(log_w.numel()):
        got.append(layer(p, prior, params={"weight:rho_o": log_w[k].exp()}))  # a fresh tensor each call
        gc.collect()  # its id is free for the next one
    for k, w in enumerate(log_w.exp().tolist()):
        want = ta.solve(ta.ViaPoint(panda, q0, x_goal, T=T, rho_o=w), p, prior, engine=engine).xi
        assert torch.allclose(got[k], want, atol=1e-10, rtol=0), (k, w)


@pytest.mark.parametrize("name, value, match", [
    ("weight:rho_o", -5.0, "params: 'weight:rho_o': rho_o: expected a weight >= 0"),
    ("roll", float("nan"), "params: 'roll': roll: expected finite values"),
    ("x_goal", [[float("nan")] * 3], "params: 'x_goal': x_goal: expected finite values"),
])
def test_params_get_the_constructors_checks(panda, setup, name, value, match):
    layer = ta.ArgminLayer(ta.ViaPoint(panda, *setup[:2], T=T))
    with pytest.raises(ValueError, match=match):
        layer(setup[2], params={name: torch.tensor(value, dtype=F64)})


def test_params_of_a_composed_problem_get_its_terms_checks(panda, setup):
    from torch_argmin import trajectory as tr

    q0, x_goal, p = setup
    problem = tr.TrajectoryProblem(panda, T=T, terms={
        "smooth": tr.Smoothness(), "start": tr.JointTarget(knot=0, target=q0),
        "goal": tr.PositionTarget(knot=-1, target=x_goal), "via": tr.PositionTarget(knot=T // 2, p=slice(0, 3))})
    layer = ta.ArgminLayer(problem)
    with pytest.raises(ValueError, match="params: 'goal.weight': goal.weight: expected a weight >= 0"):
        layer(p, params={"goal.weight": torch.tensor(-1.0, dtype=F64)})
    w = torch.tensor(300.0, dtype=F64, requires_grad=True)
    xi = layer(p, params={"goal.weight": w})
    xi.sum().backward()
    assert w.grad is not None and torch.isfinite(w.grad)


@pytest.mark.parametrize("method", ["slsqp", "ipopt"])
def test_the_hessian_option_is_refused_where_it_would_be_ignored(panda, setup, method):
    if method == "ipopt":
        pytest.importorskip("casadi")
    problem = ta.ViaPoint(panda, *setup[:2], T=T)
    with pytest.raises(ValueError, match=f"hessian: 'dense' chooses the Newton solver's Hessian; method='{method}'"):
        ta.solve(problem, setup[2], method=method, hessian="dense")
    layer = ta.ArgminLayer(problem, hessian="dense", method=method, max_iters=5)  # the backward's, kept apart
    assert layer.hessian == "dense"
