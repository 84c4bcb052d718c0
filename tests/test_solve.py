"""Tests of ``torch_argmin.solve``: the batched projected Newton solver and the SciPy baselines.

Test problems are the paper's three benchmarks on the Panda at small T, built between random
configurations that are first picked near the target roll/pitch and then moved onto it by
``torch_argmin.tasks.orient``: trajectories between them stay far from the roll = +-pi wrap, where the
orientation cost jumps. Everything in float64 unless said otherwise.
"""
from __future__ import annotations

import math

import pytest
import torch

from _helpers import build, oriented_configurations
from torch_argmin import SolveResult, derivatives, roll_pitch_yaw, solve
from torch_argmin.modes import STATUSES

F64 = torch.float64
F32 = torch.float32
T_SMALL = 6
B_SMALL = 3
NAMES = ("final-configuration", "via-point", "final-position")
ROLL_D, PITCH_D = math.radians(-87.2), math.radians(-41.0)
# Instances (index into the batch of ``cases``) on which Newton and SLSQP, started from the same
# point, reach the same local minimum. The final-position problem has several local minima close
# together (no joint anchor); from the straight-line start the two solvers can end in different
# ones, which says nothing about either solver.
SAME_BASIN = {"final-configuration": 0, "via-point": 0, "final-position": 1}


# -- problem construction ----------------------------------------------------------------------

def assert_away_from_wrap(robot, xi, margin=0.3):
    roll = roll_pitch_yaw(robot.fk(xi).rotation)[..., 0]
    assert float(roll.abs().max()) < math.pi - margin, "trajectory too close to the roll wrap"


def kkt_violation(prob, res, p):
    """Largest violation of the box KKT conditions at ``res.xi``: |g| on interior variables,
    -g at lower bounds, +g at upper bounds (each clamped at 0)."""
    xi = res.xi
    g = derivatives.gradient(prob, xi, p)
    lo, hi = prob.lower, prob.upper
    at_lo, at_hi = xi <= lo + 1e-12, xi >= hi - 1e-12
    inner = ~(at_lo | at_hi)
    v = torch.zeros_like(g)
    v = torch.where(inner, g.abs(), v)
    v = torch.where(at_lo, (-g).clamp(min=0), v)
    v = torch.where(at_hi, g.clamp(min=0), v)
    return v.flatten(1).amax(1)


# -- fixtures ------------------------------------------------------------------------------------



@pytest.fixture(scope="module")
def configs(panda):
    q = oriented_configurations(panda, 2 * B_SMALL, seed=0)
    return q[:B_SMALL], q[B_SMALL:]


@pytest.fixture(scope="module")
def cases(panda, configs):
    q0, q1 = configs
    return {name: build(name, panda, q0, q1, T_SMALL) for name in NAMES}


@pytest.fixture(scope="module")
def solved(cases):
    return {name: solve(prob, p, xi0) for name, (prob, p, xi0) in cases.items()}


# -- Newton on the three problems ------------------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
def test_newton_converges(panda, cases, solved, name):
    prob, p, xi0 = cases[name]
    res = solved[name]
    B, T, d = xi0.shape
    assert isinstance(res, SolveResult)
    assert res.xi.shape == (B, T, d) and res.xi.dtype == F64
    assert res.cost.shape == (B,) and res.cost.dtype == F64
    assert res.iterations.shape == (B,) and res.iterations.dtype == torch.long
    for mask in (res.converged, res.clipped_start, res.damped):
        assert mask.shape == (B,) and mask.dtype == torch.bool
    assert res.active.shape == (B, T, d) and res.active.dtype == torch.bool
    assert res.projected_gradient.shape == (B,)
    assert res.status == ["converged"] * B
    assert res.converged.tolist() == [True] * B
    assert float(res.projected_gradient.max()) <= 1e-8
    assert bool((res.iterations > 0).all())
    # the reported numbers are those of the returned trajectory
    torch.testing.assert_close(res.cost, prob.cost(res.xi, p), rtol=1e-14, atol=0)
    g = derivatives.gradient(prob, res.xi, p)
    pg = derivatives.projected_gradient(res.xi, g, prob.lower, prob.upper).flatten(1).abs().amax(1)
    # the solver's closed-form gradient and autograd's differ by round-off only (|H| |xi| eps)
    torch.testing.assert_close(res.projected_gradient, pg, rtol=0, atol=1e-12)
    torch.testing.assert_close(res.active, derivatives.active_set(res.xi, g, prob.lower, prob.upper),
                               rtol=0, atol=0)
    assert bool((res.xi >= prob.lower).all() and (res.xi <= prob.upper).all())
    assert bool((res.cost <= prob.cost(prob.clip(xi0), p)).all())
    assert float(kkt_violation(prob, res, p).max()) <= 1e-8
    assert_away_from_wrap(panda, res.xi)


@pytest.mark.parametrize("name", NAMES)
def test_batched_equals_one_at_a_time(cases, solved, name):
    prob, p, xi0 = cases[name]
    res = solved[name]
    for i in range(B_SMALL):
        idx = torch.tensor([i])
        one = solve(prob.take(idx), p[idx], xi0[idx])
        assert one.status == [res.status[i]]
        err = float((one.xi[0] - res.xi[i]).abs().max())
        assert err < 1e-10, (i, err)
        assert float(one.cost[0]) == pytest.approx(float(res.cost[i]), rel=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_warm_start_from_solution_takes_no_iteration(cases, solved, name):
    prob, p, _ = cases[name]
    res = solved[name]
    warm = solve(prob, p, res.xi)
    assert warm.status == ["converged"] * B_SMALL
    assert warm.iterations.tolist() == [0] * B_SMALL
    assert warm.clipped_start.tolist() == [False] * B_SMALL
    torch.testing.assert_close(warm.xi, res.xi, rtol=0, atol=0)
    assert warm.xi.data_ptr() != res.xi.data_ptr()  # a new tensor, not the caller's


def test_start_outside_bounds_is_clipped_and_reported(cases, solved):
    prob, p, _ = cases["final-configuration"]
    res = solved["final-configuration"]
    start = res.xi.clone()
    start[0, 2, 3] = prob.upper[2, 3] + 0.3  # problem 0 starts above an upper bound
    start[2, 4, 1] = prob.lower[4, 1] - 0.2  # problem 2 below a lower bound
    before = start.clone()
    out = solve(prob, p, start)
    torch.testing.assert_close(start, before, rtol=0, atol=0)  # the caller's start is untouched
    assert out.clipped_start.tolist() == [True, False, True]
    assert out.status == ["converged"] * B_SMALL
    assert out.iterations[1] == 0 and bool((out.iterations[[0, 2]] > 0).all())
    assert bool((out.xi >= prob.lower).all() and (out.xi <= prob.upper).all())
    assert float((out.xi - res.xi).abs().max()) < 1e-7
    # a start inside the bounds but touching them is not "clipped"
    touching = res.xi.clone()
    touching[1, 0, 0] = prob.lower[0, 0]
    assert solve(prob, p, touching, max_iters=0).clipped_start.tolist() == [False] * B_SMALL


def test_max_iters_reports_without_raising(cases):
    prob, p, xi0 = cases["via-point"]
    res = solve(prob, p, xi0, max_iters=1)
    assert res.status == ["max_iters"] * B_SMALL
    assert res.converged.tolist() == [False] * B_SMALL
    assert res.iterations.tolist() == [1] * B_SMALL
    assert bool((res.projected_gradient > 1e-8).all())
    assert bool(torch.isfinite(res.cost).all())
    zero = solve(prob, p, xi0, max_iters=0)
    assert zero.status == ["max_iters"] * B_SMALL and zero.iterations.tolist() == [0] * B_SMALL
    torch.testing.assert_close(zero.xi, prob.clip(xi0), rtol=0, atol=0)


def test_only_the_unfinished_problems_hit_max_iters(cases, solved):
    """A batch mixing a converged start with cold ones: per-problem status."""
    prob, p, xi0 = cases["final-position"]
    start = xi0.clone()
    start[1] = solved["final-position"].xi[1]
    res = solve(prob, p, start, max_iters=1)
    assert res.status == ["max_iters", "converged", "max_iters"]
    assert res.converged.tolist() == [False, True, False]
    assert res.iterations.tolist() == [1, 0, 1]


def test_nan_in_p_raises_naming_p(cases):
    prob, p, xi0 = cases["final-configuration"]
    for bad in (float("nan"), float("inf")):
        q = p.clone()
        q[1, 3] = bad
        with pytest.raises(ValueError, match=r"^p: .*expected finite"):
            solve(prob, q, xi0)


@pytest.mark.parametrize("how", ["length", "dof", "ndim", "batch", "dtype"])
def test_wrong_xi0_raises(cases, how):
    prob, p, xi0 = cases["final-position"]
    bad = {"length": xi0[:, :-1], "dof": xi0[..., :-1], "ndim": xi0[0], "batch": xi0[:2],
           "dtype": xi0.to(F32)}[how]
    with pytest.raises(ValueError, match="expected"):
        solve(prob, p, bad)


def test_wrong_xi0_message_names_xi0(cases):
    prob, p, xi0 = cases["final-position"]
    with pytest.raises(ValueError, match=r"^xi0: "):
        solve(prob, p, xi0[:, :-1])


def test_wrong_p_shape_raises(cases):
    prob, p, xi0 = cases["final-configuration"]
    with pytest.raises(ValueError, match=r"^p: expected shape"):
        solve(prob, p[:, :7], xi0)


def test_unknown_method_and_bad_max_iters_raise(cases):
    prob, p, xi0 = cases["final-configuration"]
    with pytest.raises(ValueError, match=r"^method: expected one of"):
        solve(prob, p, xi0, method="adam")
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match=r"^max_iters: "):
            solve(prob, p, xi0, max_iters=bad)


@pytest.mark.parametrize("tol", [-1.0, float("nan"), "1e-8"])
def test_invalid_tol_raises(cases, tol):
    prob, p, xi0 = cases["final-configuration"]
    with pytest.raises(ValueError, match=r"^tol: "):
        solve(prob, p, xi0, tol=tol, max_iters=2)


def test_unknown_hessian_raises(cases):
    prob, p, xi0 = cases["final-configuration"]
    with pytest.raises(ValueError, match="hessian"):
        solve(prob, p, xi0, hessian="sparse", max_iters=2)


# -- active bounds ------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["final-configuration", "via-point"])
def test_active_bounds_kkt(panda, configs, solved, name):
    """Bounds through the unconstrained solutions: joint 1 capped from above and joint 5 from below
    at the batch mean of the unconstrained solution, so that some problems must hold them."""
    free_res = solved[name]
    mean = free_res.xi.mean(0)
    lower = panda.lower.expand(T_SMALL, 7).clone()
    upper = panda.upper.expand(T_SMALL, 7).clone()
    upper[:, 1] = mean[:, 1]
    lower[:, 5] = mean[:, 5]
    violates = ((free_res.xi > upper + 1e-3) | (free_res.xi < lower - 1e-3)).flatten(1).any(1)
    assert bool(violates.all()), "every unconstrained solution should violate the new bounds"
    q0, q1 = configs
    prob, p, xi0 = build(name, panda, q0, q1, T_SMALL, bounds=(lower, upper))
    torch.testing.assert_close(prob.lower, lower, rtol=0, atol=0)
    res = solve(prob, p, xi0)
    assert res.status == ["converged"] * B_SMALL
    assert float(res.projected_gradient.max()) <= 1e-8
    assert bool((res.xi >= lower).all() and (res.xi <= upper).all())
    n_active = res.active.flatten(1).sum(1)
    assert bool((n_active > 0).all()), n_active
    # active variables sit exactly at their bound (the solver clips onto it)
    at_bound = (res.xi == lower) | (res.xi == upper)
    assert bool(at_bound[res.active].all())
    # KKT: gradient >= 0 at lower-active, <= 0 at upper-active, ~0 on the free variables
    g = derivatives.gradient(prob, res.xi, p)
    lo_act = res.active & (res.xi == lower)
    hi_act = res.active & (res.xi == upper)
    assert bool((lo_act | hi_act).eq(res.active).all())
    assert bool((g[lo_act] > 0).all()) and bool((g[hi_act] < 0).all())
    assert float(g[~res.active].abs().max()) <= 1e-8
    assert float(kkt_violation(prob, res, p).max()) <= 1e-8
    # multipliers well away from zero: the active set is not degenerate
    assert float(g[res.active].abs().min()) > 1e-3
    # the bounds cost something, and nothing is cheaper than the unconstrained optimum
    assert bool((res.cost > free_res.cost).all())
    assert_away_from_wrap(panda, res.xi)


# -- Newton against the SciPy baselines -------------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
def test_newton_not_worse_than_slsqp(cases, name):
    prob, p, xi0 = cases[name]
    idx = torch.tensor([SAME_BASIN[name]])
    one, p1, x1 = prob.take(idx), p[idx], xi0[idx]
    newton = solve(one, p1, x1)
    slsqp = solve(one, p1, x1, method="slsqp")
    assert isinstance(slsqp, SolveResult)
    assert slsqp.status == ["converged"], slsqp.info
    assert slsqp.xi.shape == x1.shape and int(slsqp.iterations[0]) > 0
    assert len(slsqp.info["messages"]) == 1
    assert bool((slsqp.xi >= one.lower).all() and (slsqp.xi <= one.upper).all())
    assert float(newton.projected_gradient[0]) <= 1e-6
    assert float(newton.cost[0]) <= float(slsqp.cost[0]) * (1 + 1e-7)
    # the same minimum: SLSQP's cost is close and its projected gradient far larger
    assert float(slsqp.cost[0]) == pytest.approx(float(newton.cost[0]), rel=1e-5)


def test_lbfgsb_returns_a_solve_result(cases, solved):
    prob, p, xi0 = cases["final-configuration"]
    idx = torch.tensor([0, 1])
    res = solve(prob.take(idx), p[idx], xi0[idx], method="lbfgsb", max_iters=40)
    assert isinstance(res, SolveResult)
    assert res.xi.shape == (2, T_SMALL, 7) and res.xi.dtype == F64
    assert all(s in STATUSES for s in res.status) and len(res.status) == 2
    assert res.converged.tolist() == [s == "converged" for s in res.status]
    assert bool((res.iterations <= 40).all() and (res.iterations > 0).all())
    assert bool((res.xi >= prob.lower).all() and (res.xi <= prob.upper).all())
    assert len(res.info["messages"]) == 2
    newton_cost = solved["final-configuration"].cost[idx]
    start_cost = prob.cost(prob.clip(xi0[idx]), p[idx])
    assert bool((res.cost >= newton_cost * (1 - 1e-9)).all())
    assert bool((res.cost < start_cost).all())
    torch.testing.assert_close(res.cost, prob.cost(res.xi, p[idx]), rtol=1e-14, atol=0)


@pytest.fixture(scope="module")
def paper_size(panda):
    """The three problems at the paper's size (T = 50), three instances each, solved by Newton."""
    q = oriented_configurations(panda, 6, seed=0)
    q0, q1 = q[:3], q[3:]
    out = {}
    for name in NAMES:
        prob, p, xi0 = build(name, panda, q0, q1, 50)
        out[name] = (prob, p, xi0, solve(prob, p, xi0))
    return out


# One instance of each problem, and final-position 1: the instance on which the former projected
# Newton crawled (joint 4 near its upper bound at the last way-points; the box-QP steps converge
# there in 89 iterations). (Each case is a paper-size SLSQP solve of 10-20 s: four keep the slow
# tests within CI's time.)
PAPER_SIZE_CASES = [("final-configuration", 0), ("via-point", 2), ("final-position", 0), ("final-position", 1)]


@pytest.mark.slow
@pytest.mark.parametrize("name, i", PAPER_SIZE_CASES)
def test_newton_not_worse_than_slsqp_paper_size(paper_size, name, i):
    """The paper's size (T = 50): Newton against SLSQP (the paper's maxiter 600) from the same start."""
    prob, p, xi0, newton = paper_size[name]
    idx = torch.tensor([i])
    slsqp = solve(prob.take(idx), p[idx], xi0[idx], method="slsqp")
    print(f"\n{name} {i}: newton cost {float(newton.cost[i]):.10g} {newton.status[i]} "
          f"({int(newton.iterations[i])} iterations; {newton.seconds:.2f} s for the batch of 3), "
          f"slsqp cost {float(slsqp.cost[0]):.10g} {slsqp.status[0]} ({int(slsqp.iterations[0])} "
          f"iterations, {slsqp.seconds:.1f} s)")
    assert slsqp.status == ["converged"]
    assert newton.status[i] == "converged"
    assert float(newton.projected_gradient[i]) <= 1e-6
    assert float(newton.cost[i]) <= float(slsqp.cost[0]) * (1 + 1e-7)


# -- float32 ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def float32_results(panda, configs, solved):
    """Each problem in float32 (instances 1 and 2) with the default float32 tol. max_iters=30: the
    default tol is out of reach in float32 (see the xfail below) and the iterations after that stall."""
    panda32 = panda.to(dtype=F32)
    q0, q1 = configs
    idx = torch.tensor([1, 2])
    out = {}
    for name in NAMES:
        prob, p, xi0 = build(name, panda32, q0[idx].to(F32), q1[idx].to(F32), T_SMALL)
        out[name] = (prob, p, solve(prob, p, xi0, max_iters=30), solved[name].cost[idx])
    return out


@pytest.mark.parametrize("name", NAMES)
def test_float32_reaches_the_float64_cost(float32_results, name):
    prob, p, res, cost64 = float32_results[name]
    assert res.xi.dtype == F32 and res.cost.dtype == F32 and res.projected_gradient.dtype == F32
    assert bool(torch.isfinite(res.xi).all())
    # at the float32 round-off floor the line search may find no decrease any more
    assert all(s in ("converged", "max_iters", "line_search_failed") for s in res.status), res.status
    assert bool((res.xi >= prob.lower).all() and (res.xi <= prob.upper).all())
    rel = ((res.cost.double() - cost64) / cost64).abs()
    assert float(rel.max()) < 1e-5, rel


@pytest.mark.parametrize("name", NAMES)
def test_float32_converges_with_default_tol(float32_results, name):
    _, _, res, _ = float32_results[name]
    assert res.status == ["converged"] * 2


def _tensors(value):
    """Every tensor of a result (also inside nested results and dicts)."""
    import dataclasses

    if isinstance(value, torch.Tensor):
        return [value]
    if dataclasses.is_dataclass(value):
        return [t for f in dataclasses.fields(value) for t in _tensors(getattr(value, f.name))]
    if isinstance(value, dict):
        return [t for v in value.values() for t in _tensors(v)]
    return []


def test_closed_form_solves_return_ordinary_tensors(cases):
    # The Newton arithmetic of closed-form problems runs in inference mode; what it returns are
    # ordinary tensors (in-place changes and autograd work), and so is what it caches.
    import torch_argmin as ta
    from torch_argmin.derivatives.structured import _band

    prob, p, xi0 = cases["final-position"]
    assert derivatives.autograd_free(prob) and not derivatives.autograd_free(prob, "dense")
    res = solve(prob, p, xi0)
    assert not any(t.is_inference() for t in _tensors(res)) and len(_tensors(res)) >= 8
    res.xi[0, 0, 0] += 0.0  # in place: not allowed on an inference tensor
    w = torch.tensor(2.0, dtype=res.xi.dtype, requires_grad=True)
    (w * res.xi).sum().backward()  # saved for backward: not allowed on an inference tensor
    assert all(not t.is_inference() for t in _band(prob))
    ad = ta.adapt(prob, res.xi, p, p + 0.01, polish="converge", bounds="active")
    assert not any(t.is_inference() for t in _tensors(ad)) and ad.polish is not None
    assert not torch.is_inference_mode_enabled()


def test_band_cache_keeps_no_graph(cases):
    # A problem whose band() is built from weights that require grad: the cache a solve fills
    # holds a constant (no autograd graph kept alive, usable in later backward passes).
    from torch_argmin.derivatives.structured import _band

    prob, p, xi0 = cases["final-configuration"]

    class Graphy(type(prob)):
        def band(self):
            r = self.weights["rho_v"]
            return super().band() * (r / r.detach())  # equal values, with a graph

    g = Graphy.__new__(Graphy)  # the same problem, with the subclass's band()
    g.__dict__.update(prob.__dict__)
    g.cache = type(prob.cache)()  # a cache of its own
    g.weights = dict(prob.weights, rho_v=prob.weights["rho_v"].clone().requires_grad_(True))
    with torch.no_grad():
        solve(g, p, xi0, max_iters=2)
    band, q = _band(g)
    assert not band.requires_grad and not q.requires_grad and band.grad_fn is None


@pytest.mark.parametrize("method", ["slsqp", "lbfgsb"])
def test_a_nonfinite_cost_stops_a_scipy_solve_at_once(method):
    # the cost turns NaN once a variable passes 0.5: reported at once, at the last finite point
    class Cliff:
        lower, upper = -2.0, 2.0

        def cost(self, xi, p):
            f = ((xi - p) ** 2).sum(-1)
            return torch.where((xi > 0.5).any(-1), torch.full_like(f, float("nan")), f)

        def initial_guess(self, p):
            return torch.zeros_like(p)

    p = torch.tensor([[1.5, 1.5], [0.2, 0.1]], dtype=torch.float64)
    res = solve(Cliff(), p, method=method)
    assert res.status[0] == "nonfinite" and res.converged.tolist() == [False, True]
    assert int(res.iterations[0]) < 20  # not all its 600 iterations
    assert bool(torch.isfinite(res.xi).all()) and bool((res.xi[0] <= 0.5).all())
    assert "non-finite" in res.info["messages"][0]


def test_a_non_finite_hessian_stops_that_problem_as_nonfinite():
    """A cost whose Hessian is NaN where a step is needed (a norm at zero): ``nonfinite`` for that
    problem (it was ``line_search_failed``, or a LinAlgError from the damping guess), its neighbour
    solved as alone."""
    class NormAtZero:
        lower, upper = -10.0, 10.0

        def cost(self, xi, p):
            return torch.linalg.vector_norm(xi, dim=-1) + ((xi - p) ** 2).sum(-1)

    p = torch.tensor([[1.0, 0.5], [1.0, 0.5]], dtype=torch.float64)
    start = torch.tensor([[0.0, 0.0], [0.3, 0.2]], dtype=torch.float64)
    res = solve(NormAtZero(), p, start)
    alone = solve(NormAtZero(), p[1:], start[1:])
    assert res.status == ["nonfinite", "converged"]
    assert torch.equal(res.xi[1:], alone.xi)
