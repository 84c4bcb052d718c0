"""The IPOPT baseline: its CasADi cost equals ours, it reaches Newton's optimum, clear errors."""
from __future__ import annotations

import math
from pathlib import Path
import sys

import pytest
import torch

import robots
import torch_argmin as ta
from torch_argmin import derivatives, ipopt

from _helpers import build, oriented_configurations

pytest.importorskip("casadi", reason="the IPOPT baseline needs the 'baselines' extra (casadi)")

NAMES = ("final-configuration", "via-point", "final-position")


def _random_problem(robot, name, T=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    lo, hi = robot.lower, robot.upper
    q = 0.5 * (lo + hi) + 0.4 * (hi - lo) * (torch.rand(2, 3, robot.dof, generator=g, dtype=lo.dtype) - 0.5)
    prob, p, line = build(name, robot, q[0], q[1], T)
    xi = line + 0.2 * torch.randn(line.shape, generator=g, dtype=lo.dtype)
    return prob, p, xi


@pytest.mark.parametrize("robot_name", ["panda", "ur5"])
@pytest.mark.parametrize("name", NAMES)
def test_casadi_cost_and_gradient_equal_torch(robot_name, name):
    robot = robots.load(robot_name)
    prob, p, xi = _random_problem(robot, name)
    cost, grad = ipopt.cost_and_gradient(prob, xi, p)
    ref = prob.cost(xi, p)
    gref = derivatives.gradient(prob, xi, p)
    torch.testing.assert_close(cost, ref, rtol=1e-12, atol=0)
    assert float((grad - gref).abs().max() / gref.abs().max()) <= 1e-12


@pytest.fixture(scope="module")
def oriented(panda):
    """Starts and goals on the target roll/pitch (clear of the roll's +-pi wrap)."""
    q = oriented_configurations(panda, 6, seed=4)
    return q[:3], q[3:]


@pytest.mark.parametrize("name", NAMES)
def test_ipopt_reaches_the_newton_optimum(panda, oriented, name):
    prob, p, xi = build(name, panda, *oriented, 10)
    newton = ta.solve(prob, p, xi)
    assert newton.status == ["converged"] * 3
    # warm start from Newton's solution: IPOPT must stay there
    res = ta.solve(prob, p, newton.xi, method="ipopt")
    assert res.status == ["converged"] * 3, res.info["messages"]
    torch.testing.assert_close(res.cost, newton.cost, rtol=1e-8, atol=0)
    times = res.info["solver_seconds"]  # IPOPT's own time per problem: reported, one per problem
    assert len(times) == 3 and all(isinstance(t, float) and math.isfinite(t) for t in times)
    # and Newton from IPOPT's answer converges to the same cost at once
    again = ta.solve(prob, p, res.xi)
    assert again.status == ["converged"] * 3
    torch.testing.assert_close(again.cost, newton.cost, rtol=1e-9, atol=0)


def test_ipopt_respects_the_bounds_and_reports_iterations(panda, oriented):
    q0, q1 = oriented[0][:1], oriented[1][:1]
    lo, hi = panda.lower.clone(), panda.upper.clone()
    hi[0] = 0.5 * (q0[0, 0] + q1[0, 0])  # the straight line crosses this bound: IPOPT must stop at it
    lo[0] = hi[0] - 1.0
    q1 = q1.clone()
    q1[0, 0] = hi[0] + 0.5
    prob, p, xi = build("final-configuration", panda, q0, q1, 8, bounds=(lo, hi))
    res = ta.solve(prob, p, xi, method="ipopt")
    assert bool((res.xi <= prob.upper + 1e-12).all()) and bool((res.xi >= prob.lower - 1e-12).all())
    assert int(res.iterations[0]) > 0
    newton = ta.solve(prob, p, xi)
    torch.testing.assert_close(res.cost, newton.cost, rtol=1e-7, atol=0)


def test_missing_casadi_names_the_extra(panda, monkeypatch):
    prob, p, xi = _random_problem(panda, "via-point")
    monkeypatch.setitem(sys.modules, "casadi", None)
    monkeypatch.setattr(ipopt, "_CACHE", {})
    with pytest.raises(ValueError, match=r"baselines"):
        ta.solve(prob, p, xi, method="ipopt")


def test_problem_without_casadi_form_raises():
    class Quadratic:
        lower, upper = torch.zeros(3), torch.ones(3)

        def cost(self, xi, p):
            return ((xi - p) ** 2).sum(-1)

    with pytest.raises(ValueError, match=r"method: 'ipopt' needs a problem with a CasADi form"):
        ta.solve(Quadratic(), torch.zeros(1, 3, dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64),
                 method="ipopt")


def test_a_subclass_that_redefines_the_cost_has_no_casadi_form(panda):
    # the baseline asks the problem for its CasADi form; it used to dispatch on isinstance and
    # solve the parent's cost for a subclass whose cost differs
    class Heavier(ta.ViaPoint):
        def cost(self, xi, p):
            return 2.0 * super().cost(xi, p)

    prob, p, xi = _random_problem(panda, "via-point")
    heavier = Heavier(panda, q_start=prob.context["q_start"], x_goal=prob.context["x_goal"], T=prob.T)
    with pytest.raises(ValueError, match=r"method: 'ipopt' needs a problem with a CasADi form .*got Heavier"):
        ta.solve(heavier, p, xi, method="ipopt")


@pytest.mark.skipif(not ipopt.jit_available(), reason="CasADi's JIT needs a C compiler")
def test_the_jit_builds_outside_the_working_directory(panda, oriented, tmp_path, monkeypatch):
    """CasADi's JIT writes its C files and libraries into the library's own temporary folder (its
    default is the current directory, where a killed process left them), and the compiled solver
    reaches the interpreted one's optimum."""
    monkeypatch.chdir(tmp_path)
    prob, p, xi = build("final-configuration", panda, oriented[0][:1], oriented[1][:1], 4)
    plain = ta.solve(prob, p, xi, method="ipopt")
    compiled = ta.solve(prob, p, xi, method="ipopt", options=ipopt.JIT)
    assert compiled.status == ["converged"], compiled.info["messages"]
    torch.testing.assert_close(compiled.cost, plain.cost, rtol=1e-8, atol=0)
    assert list(tmp_path.iterdir()) == []
    folder = ipopt.jit_directory()
    assert not folder.startswith(str(tmp_path)) and any(f.name.startswith("jit_tmp") for f in Path(folder).iterdir())
