"""The problem contract and the option checks, the same at every entry point.

A user-written problem provides ``cost(xi, p) -> (B,)`` and ``lower``/``upper`` broadcastable to
``xi`` without its batch dimension, ``lower <= upper``; ``adapt`` also needs ``achieved``. Every
violation, and every bad option, is a ``ValueError`` naming the argument before any work starts.
"""
from __future__ import annotations

import math

import pytest
import torch

from torch_argmin import ArgminLayer, adapt, solve

F64 = torch.float64


class Quadratic:
    """``f = 0.5 |xi - p|^2`` over ``xi (B, 1, 2)`` in ``[0, 1]^2``; ``achieved(xi) = xi``."""

    def __init__(self, lower=0.0, upper=1.0, shape=None, achieved=True):
        self.lower = torch.as_tensor(lower, dtype=F64)
        self.upper = torch.as_tensor(upper, dtype=F64)
        self.shape = shape
        if achieved:
            self.achieved = lambda xi: xi.reshape(xi.shape[0], -1)

    def cost(self, xi, p):
        f = 0.5 * (xi.reshape(xi.shape[0], -1) - p).square().sum(-1)
        return f if self.shape is None else self.shape(f)


def _inputs(b=3):
    g = torch.Generator().manual_seed(0)
    xi = torch.rand(b, 1, 2, generator=g, dtype=F64)
    return xi, torch.rand(b, 2, generator=g, dtype=F64)


def _solve(problem, **kw):
    xi, p = _inputs()
    return solve(problem, p, xi, **kw)


def _adapt(problem, **kw):
    xi, p = _inputs()
    return adapt(problem, xi, p, p + 0.1, **kw)


def _layer(problem, **kw):
    xi, p = _inputs()
    return ArgminLayer(problem, **kw)(p, xi)


ENTRIES = {"solve": _solve, "adapt": _adapt, "layer": _layer}


class NoCost:
    lower, upper = 0.0, 1.0


BAD_PROBLEMS = {
    "no cost": (NoCost(), "problem: expected an object with cost"),
    "inverted box": (Quadratic(lower=1.0, upper=0.0), "lower <= upper"),
    "inverted box per variable": (Quadratic(lower=torch.tensor([[0.0, 2.0]]), upper=1.0), "lower <= upper"),
    "lower of a wrong shape": (Quadratic(lower=torch.zeros(3)), r"problem.lower: expected a shape that broadcasts"),
    "upper of a wrong shape": (Quadratic(upper=torch.ones(2, 2, 2)), r"problem.upper: expected a shape that broadcasts"),
    "NaN in the box": (Quadratic(upper=float("nan")), r"problem.upper: expected no NaN"),
    "scalar cost": (Quadratic(shape=lambda f: f.sum()), r"problem.cost: expected a tensor of shape \(3,\)"),
    "column cost": (Quadratic(shape=lambda f: f[:, None]), r"problem.cost: expected a tensor of shape \(3,\)"),
    "cost as a float": (Quadratic(shape=lambda f: float(f.sum())), r"problem.cost: expected a tensor of shape"),
}


@pytest.mark.parametrize("entry", list(ENTRIES))
@pytest.mark.parametrize("case", list(BAD_PROBLEMS))
@pytest.mark.filterwarnings("ignore:Converting a tensor with requires_grad=True to a scalar")  # (the float cost's own)
def test_bad_problem_is_rejected_at_every_entry(entry, case):
    problem, match = BAD_PROBLEMS[case]
    with pytest.raises(ValueError, match=match):
        ENTRIES[entry](problem)


def test_adapt_needs_achieved_before_any_work():
    calls = []
    problem = Quadratic(achieved=False)
    cost = problem.cost
    problem.cost = lambda xi, p: calls.append(1) or cost(xi, p)
    with pytest.raises(ValueError, match="adapt needs achieved"):
        _adapt(problem)
    assert not calls  # found before the first cost evaluation


def test_good_problem_runs_everywhere():
    for entry in ENTRIES.values():
        entry(Quadratic())
    res = _solve(Quadratic(lower=torch.zeros(1, 2), upper=torch.ones(2)))
    assert bool(res.converged.all())


BAD_OPTIONS = [  # (entry, options, message)
    *[(e, dict(tol=v), "tol: expected a finite number >= 0") for e in ("solve", "adapt", "layer")
      for v in (math.inf, -1.0, True, "1e-6", math.nan)],
    *[(e, dict(max_iters=v), "max_iters: expected an int >= 0") for e in ("solve", "adapt", "layer")
      for v in (1.5, True, -1, "10")],
    *[(e, dict(hessian="sparse"), "hessian: expected one of") for e in ("solve", "adapt", "layer")],
    ("solve", dict(method="bfgs"), "method: expected one of"),
    ("layer", dict(method="bfgs"), "method: expected one of"),
    ("solve", dict(options=[("tol", 1)]), "options: expected a dict"),
    ("layer", dict(options="tol"), "options: expected a dict"),
    ("layer", dict(bounds="all"), "bounds: expected one of"),
    ("layer", dict(max_iter=5), r"solver_options: expected some of"),
    ("adapt", dict(etas=0.5), "etas: expected a sequence"),
    ("adapt", dict(etas="0.5"), "etas: expected a sequence"),
    ("adapt", dict(etas=()), "etas: expected at least one"),
    ("adapt", dict(etas=(0.0, 1.0)), "etas: expected positive finite"),
    ("adapt", dict(etas=(math.nan,)), "etas: expected positive finite"),
    ("adapt", dict(etas=(True,)), "etas: expected positive finite"),
    ("adapt", dict(polish=True), "polish: expected an int >= 0 or 'converge'"),
    ("adapt", dict(polish=-1), "polish: expected an int >= 0 or 'converge'"),
    ("adapt", dict(polish="always"), "polish: expected an int >= 0 or 'converge'"),
    ("adapt", dict(select="best"), "select: expected one of"),
    ("adapt", dict(bounds="all"), "bounds: expected one of"),
    ("adapt", dict(linear_solver="qr"), "linear_solver: expected one of"),
]


@pytest.mark.parametrize("entry,options,match", BAD_OPTIONS,
                         ids=[f"{e}-{next(iter(o))}={o[next(iter(o))]!r}" for e, o, _ in BAD_OPTIONS])
def test_bad_option(entry, options, match):
    with pytest.raises(ValueError, match=match):
        ENTRIES[entry](Quadratic(), **options)


@pytest.mark.parametrize("options", [dict(tol=math.inf), dict(method="bfgs"), dict(max_iters=-1), dict(bounds="x")])
def test_layer_options_are_checked_at_construction(options):
    with pytest.raises(ValueError):
        ArgminLayer(Quadratic(), **options)  # no forward needed


def test_etas_as_a_tensor_are_accepted():
    res = _adapt(Quadratic(), etas=torch.tensor([0.5, 1.0], dtype=F64))
    assert res.eta_history.shape[0] == 3


# -- edge batches and dtypes ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def panda():
    import robots

    return robots.load("panda")


def test_empty_batch_everywhere(panda):
    from torch_argmin import FinalConfiguration, sensitivity

    prob = FinalConfiguration(panda, T=8)
    xi = torch.zeros(0, 8, 7, dtype=F64)
    p = torch.zeros(0, 14, dtype=F64, requires_grad=True)
    res = solve(prob, p, xi)
    assert res.xi.shape == (0, 8, 7) and res.cost.shape == (0,) and res.status == []
    assert res.active.shape == (0, 8, 7) and res.converged.dtype == torch.bool
    assert adapt(prob, xi, p.detach(), p.detach()).xi.shape == (0, 8, 7)
    assert sensitivity(prob, xi, p.detach()).shape == (0, 56, 14)
    out = ArgminLayer(prob)(p, xi)
    out.sum().backward()
    assert out.shape == (0, 8, 7) and p.grad.shape == (0, 14)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.int64, "float64"])
def test_robot_dtype_must_be_float32_or_float64(panda, dtype):
    import robots

    with pytest.raises(ValueError, match="dtype: expected torch.float64"):
        robots.load("panda", dtype=dtype)
    with pytest.raises(ValueError, match="dtype: expected torch.float64"):
        panda.to(dtype=dtype)


@pytest.mark.parametrize("where", [(2, 1), (2, 2), (2, 0), (0, 0), (1, 0), (0, 1)])
def test_roll_pitch_yaw_keeps_nan(where):
    from torch_argmin import roll_pitch_yaw

    r = torch.eye(3, dtype=F64).repeat(2, 1, 1)
    r[0, where[0], where[1]] = float("nan")
    out = roll_pitch_yaw(r)
    assert bool(torch.isnan(out[0]).all())
    assert bool(torch.isfinite(out[1]).all())


# -- the written contracts --------------------------------------------------------------------------

def test_protocols_describe_the_objects(panda):
    from torch_argmin import FinalConfiguration, FinalPosition, ViaPoint
    from torch_argmin import protocols as P

    q = torch.zeros(1, 7, dtype=F64)
    x = panda.fk(q).position
    for prob in (FinalConfiguration(panda, T=8), ViaPoint(panda, q_start=q, x_goal=x, mid=4, T=8),
                 FinalPosition(panda, x_start=x, T=8)):
        assert isinstance(prob, P.ClosedFormProblem) and isinstance(prob, P.AdaptableProblem)
        assert P.is_closed_form(prob) and P.provides(prob, "achieved") and P.provides(prob, "check")
    assert isinstance(panda, P.SecondOrderRobot)
    user = Quadratic()
    assert isinstance(user, P.Problem) and not P.missing_problem_members(user) and not P.is_structured(user)
    assert not isinstance(Quadratic(achieved=False), P.AdaptableProblem)
    assert P.missing_problem_members(NoCost()) == ["cost"]
    assert not isinstance(NoCost(), P.Problem)


def test_a_subclass_that_redefines_a_term_gets_derivatives_of_its_own_cost(panda):
    # the inherited closed form differentiates the old term: it is not used, autograd is
    from torch_argmin import FinalConfiguration, derivatives
    from torch_argmin import protocols as P

    class Stronger(FinalConfiguration):
        def pose_terms(self, pos, rot, p):
            return {"orientation": 3.0 * super().pose_terms(pos, rot, p)["orientation"]}

    prob = Stronger(panda, T=8)
    assert P.is_closed_form(FinalConfiguration(panda, T=8)) and not P.is_closed_form(prob)
    g = torch.Generator().manual_seed(2)
    xi = 0.3 * torch.randn(2, 8, 7, dtype=F64, generator=g) + torch.tensor([0, 0, 0, -1.5, 0, 1.5, 0], dtype=F64)
    p = xi[:, [0, -1]].reshape(2, 14)
    cost, grad, _ = derivatives.evaluate(prob, xi, p)
    x = xi.clone().requires_grad_(True)
    want = torch.autograd.grad(prob.cost(x, p).sum(), x)[0]
    torch.testing.assert_close(cost, prob.cost(xi, p), rtol=1e-12, atol=0)
    torch.testing.assert_close(grad, want, rtol=1e-10, atol=1e-8)
    # and the solver converges on it, from a planner-like start
    from _helpers import build, oriented_configurations

    q = oriented_configurations(panda, 4, seed=5)
    _, p0, line = build("final-configuration", panda, q[:2], q[2:], 8)
    res = solve(prob, p0, line)
    assert bool(res.converged.all()), res.status
    assert float(res.projected_gradient.max()) <= 1e-8
