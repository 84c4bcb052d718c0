"""The compiled engine against the torch engine: the same optima (Newton), the same choices
(Algorithm 1: the paper's algorithm is a sequence of discrete choices, which both engines must
make alike).

Every benchmark, bounds active, starts outside the bounds, float32, every registry arm, every
option of Algorithm 1; and the engine's boundary: where it applies, what it says where it does
not, the fallback without numba. Each kernel on its own: test_kernels.py.
"""
from __future__ import annotations

import warnings

import pytest
import torch

import robots
import torch_argmin as ta
from torch_argmin import engine as E
from torch_argmin.trajectory import FinalConfiguration

from _helpers import build, oriented_configurations

F64 = torch.float64
BENCHMARKS = ("final-configuration", "via-point", "final-position")


def _tol(name):
    # the final-position Hessian's condition number is ~1e8: its solves agree to cond x eps
    return 1e-7 if name == "final-position" else 1e-10


@pytest.fixture(scope="module")
def tasks(panda):
    """Three problems of each benchmark between oriented configurations, T = 16, and a start."""
    q = oriented_configurations(panda, 6, seed=21)
    out = {}
    for name in BENCHMARKS:
        prob, p, line = build(name, panda, q[:3], q[3:], 16)
        xi0 = prob.initial_guess(p) if name == "final-configuration" else line
        out[name] = prob, p, xi0
    return out


def _same_solve(prob, p, xi0, tol, **kw):
    """Both engines solve the problems to the same optimum and say the same of them. (Not the same
    iterates: the kernels are free to take another path; each kernel is tested on its own in
    test_kernels.py.)"""
    rt = ta.solve(prob, p, xi0, engine="torch", **kw)
    rc = ta.solve(prob, p, xi0, engine="compiled", **kw)
    assert rt.info["engine"] == "torch" and rc.info["engine"] == "compiled"
    assert rc.status == rt.status
    assert rc.clipped_start.tolist() == rt.clipped_start.tolist()
    done = rt.converged
    torch.testing.assert_close(rc.xi[done], rt.xi[done], rtol=0, atol=tol)
    torch.testing.assert_close(rc.cost[done], rt.cost[done], rtol=1e-12, atol=0)
    assert rc.active[done].tolist() == rt.active[done].tolist()
    torch.testing.assert_close(rc.projected_gradient[done], rt.projected_gradient[done], rtol=0, atol=1e-9)
    return rt, rc


@pytest.mark.parametrize("name", BENCHMARKS)
def test_newton_engines_reach_the_same_optimum(tasks, name):
    prob, p, xi0 = tasks[name]
    rt, _ = _same_solve(prob, p, xi0, _tol(name))
    assert rt.status == ["converged"] * 3


@pytest.mark.parametrize("name", BENCHMARKS)
def test_newton_engines_agree_with_bounds_active_and_a_start_outside(panda, tasks, name):
    prob, p, xi0 = tasks[name]
    # bounds that cut through the trajectories: many variables end at a bound
    mid = xi0.mean(dim=(0, 1))
    lo, hi = mid - 0.15, mid + 0.15
    tight = type(prob).__new__(type(prob))
    tight.__dict__.update(prob.__dict__)
    tight.lower, tight.upper = lo.expand(prob.T, -1).clone(), hi.expand(prob.T, -1).clone()
    tight.cache = type(prob.cache)()  # a cache of its own
    start = xi0 + 0.3  # partly outside: clipped and reported
    rt, _ = _same_solve(tight, p, start, _tol(name), max_iters=40)
    assert bool(rt.clipped_start.all()) and int(rt.active.sum()) > 0


def test_newton_engines_agree_in_float32(tasks):
    prob, p, xi0 = tasks["via-point"]
    p32, x32 = p.float(), xi0.float()
    prob32 = prob.to(torch.float32)
    rc = ta.solve(prob32, p32, x32, engine="compiled")
    rt = ta.solve(prob32, p32, x32, engine="torch")
    # the compiled engine computes in float64 with float32's tolerance (and float64's round-off
    # floors, its arithmetic's): both converge, to the float64 optimum within float32's resolution
    assert rc.xi.dtype == torch.float32 and rc.cost.dtype == torch.float32
    assert rc.status == ["converged"] * 3 and rt.status == ["converged"] * 3
    ref = ta.solve(prob, p, xi0, engine="torch")
    torch.testing.assert_close(rc.xi.double(), ref.xi, rtol=0, atol=2e-3)
    torch.testing.assert_close(rc.cost.double(), ref.cost, rtol=1e-4, atol=0)


def test_a_float32_problem_on_the_compiled_engine_converges_truly(panda):
    """The compiled engine's arithmetic is float64 whatever the problem's dtype: its round-off floor
    is float64's, so a float32 problem stops where the projected gradient is within the tolerance
    (its status true of the answer), not at float32's floor (a FinalPosition from its default start
    was reported converged with a projected gradient of 0.4-2, 1 % costlier than the optimum)."""
    from torch_argmin import tasks as T

    robot = panda.to(dtype=torch.float32)
    q0 = T.reference_configuration(robot)[None]
    x0 = robot.fk(q0).position
    g = torch.Generator().manual_seed(0)
    d = torch.randn(4, 3, generator=g, dtype=torch.float64).float()
    goals = x0 + 0.3 * d / d.norm(dim=1, keepdim=True)
    prob = ta.FinalPosition(robot, x_start=x0, T=30)
    res = ta.solve(prob, goals, engine="compiled")
    ref = ta.solve(prob.to(torch.float64), goals.double(), engine="compiled")
    done = torch.tensor([s == "converged" for s in res.status])
    assert int(done.sum()) >= 3
    assert bool((res.projected_gradient[done] <= 1e-3).all()), res.projected_gradient
    same = ref.converged & done
    torch.testing.assert_close(res.cost[same].double(), ref.cost[same], rtol=1e-4, atol=0)


@pytest.mark.parametrize("arm", [a for a in robots.available() if a != "panda"])
def test_newton_engines_agree_on_every_arm(arm):
    robot = robots.load(arm)
    g = torch.Generator().manual_seed(3)
    mid = 0.5 * (robot.lower + robot.upper)
    q = mid + 0.3 * (robot.upper - robot.lower) * (torch.rand(4, robot.dof, generator=g, dtype=F64) - 0.5)
    for name in BENCHMARKS:
        prob, p, line = build(name, robot, q[:2], q[2:], 10)  # at the arm's task orientation
        xi0 = prob.initial_guess(p) if name == "final-configuration" else line
        rt, _ = _same_solve(prob, p, xi0, _tol(name), max_iters=30)
        assert bool(rt.converged.any())


ADAPT_OPTIONS = [dict(), dict(select="max-eta"), dict(bounds="active"), dict(linear_solver="damped"),
                 dict(bounds="active", linear_solver="damped", select="max-eta"),
                 dict(bounds="active", max_iters=1, polish="converge"), dict(polish=2)]


@pytest.fixture(scope="module")
def priors(tasks):
    out = {}
    for name, (prob, p, xi0) in tasks.items():
        res = ta.solve(prob, p, xi0)
        target = p.clone()
        if name == "final-configuration":
            target[:, prob.dof:] += 0.2
        else:
            target += 0.08
        out[name] = prob, p, res.xi, target
    return out


@pytest.mark.parametrize("name", BENCHMARKS)
@pytest.mark.parametrize("opts", ADAPT_OPTIONS, ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()) or "paper")
def test_adapt_engines_make_the_same_choices(priors, name, opts):
    prob, p, xi, target = priors[name]
    at = ta.adapt(prob, xi, p, target, engine="torch", **opts)
    ac = ta.adapt(prob, xi, p, target, engine="compiled", **opts)
    assert at.info["engine"] == "torch" and ac.info["engine"] == "compiled"
    assert ac.iterations.tolist() == at.iterations.tolist()
    assert ac.stop_reason == at.stop_reason
    assert ac.damped.tolist() == at.damped.tolist()
    assert torch.equal(torch.nan_to_num(ac.eta_history, -1.0), torch.nan_to_num(at.eta_history, -1.0))
    tol = 1e-6 if name == "final-position" else 1e-9
    torch.testing.assert_close(ac.xi, at.xi, rtol=0, atol=tol)
    torch.testing.assert_close(ac.p_reached, at.p_reached, rtol=0, atol=tol)
    torch.testing.assert_close(ac.cost_history, at.cost_history, rtol=1e-9, atol=0, equal_nan=True)
    if at.polish is not None:
        assert ac.polish.iterations.tolist() == at.polish.iterations.tolist()
        assert ac.polish.status == at.polish.status


def test_adapt_compiled_reports_a_prior_outside_the_bounds(priors):
    prob, p, xi, target = priors["via-point"]
    out = xi.clone()
    out[0, 3] = prob.upper[3] + 0.1
    at = ta.adapt(prob, out, p, target, engine="torch")
    ac = ta.adapt(prob, out, p, target, engine="compiled")
    assert ac.clipped_prior.tolist() == at.clipped_prior.tolist() == [True, False, False]
    assert ac.iterations.tolist() == at.iterations.tolist()


def test_auto_takes_the_compiled_engine_for_the_library_problems(tasks):
    prob, p, xi0 = tasks["final-configuration"]
    assert ta.solve(prob, p, xi0).info["engine"] == "compiled"
    assert ta.solve(prob, p, xi0, hessian="dense", max_iters=2).info["engine"] == "torch"


class _Redefined(FinalConfiguration):
    """A subclass with its own orientation weight in the cost: the kernels do not compute it."""

    def waypoint_terms(self, xi, p):
        return {k: 2.0 * v for k, v in super().waypoint_terms(xi, p).items()}


def test_compiled_engine_refuses_what_it_does_not_compute(panda, tasks):
    prob, p, xi0 = tasks["final-configuration"]
    sub = _Redefined(panda, T=prob.T)
    assert sub.kernel_form(p) is None
    with pytest.raises(ValueError, match="engine: 'compiled' does not apply: _Redefined redefines"):
        ta.solve(sub, p, xi0, engine="compiled")
    assert ta.solve(sub, p, xi0, max_iters=2).info["engine"] == "torch"
    with pytest.raises(ValueError, match="engine: 'compiled' does not apply: hessian='dense'"):
        ta.solve(prob, p, xi0, engine="compiled", hessian="dense")
    with pytest.raises(ValueError, match="engine: 'compiled' runs method='newton' only"):
        ta.solve(prob, p, xi0, engine="compiled", method="slsqp")
    with pytest.raises(ValueError, match="engine: expected one of"):
        ta.solve(prob, p, xi0, engine="numba")
    with pytest.raises(ValueError, match="engine: expected one of"):
        ta.adapt(prob, xi0, p, p, engine="fast")

    class Quadratic:
        lower, upper = -1.0, 1.0

        def cost(self, xi, p):
            return ((xi - p[:, :, None]) ** 2).sum((1, 2))

    with pytest.raises(ValueError, match="Quadratic gives no kernel_form"):
        ta.solve(Quadratic(), torch.zeros(2, 3, dtype=F64), torch.zeros(2, 3, 1, dtype=F64), engine="compiled")


def test_without_numba_the_torch_engine_runs_and_says_so_once(tasks, monkeypatch):
    prob, p, xi0 = tasks["final-configuration"]
    monkeypatch.setattr(E, "_numba_reason", lambda: "numba could not be imported (test)")
    E._warn_unavailable.cache_clear()
    with pytest.warns(RuntimeWarning, match="compiled engine is unavailable .numba could not be imported"):
        res = ta.solve(prob, p, xi0)
    assert res.info["engine"] == "torch" and res.status == ["converged"] * 3
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once: no second warning
        ta.solve(prob, p, xi0, max_iters=1)
    with pytest.raises(ValueError, match="engine: 'compiled' is unavailable here: numba could not"):
        ta.solve(prob, p, xi0, engine="compiled")
    E._warn_unavailable.cache_clear()


@pytest.mark.parametrize("bounds", ["active", "ignore"])
def test_sensitivity_and_layer_gradients_agree_across_engines(tasks, bounds):
    prob, p, xi0 = tasks["via-point"]
    res = ta.solve(prob, p, xi0)
    st = ta.sensitivity(prob, res.xi, p, bounds=bounds, engine="torch")
    sc = ta.sensitivity(prob, res.xi, p, bounds=bounds, engine="compiled")
    torch.testing.assert_close(sc, st, rtol=0, atol=1e-10 * float(st.abs().max()))  # round-off of two solves
    grads = {}
    for engine in ("torch", "compiled"):
        pp = p.clone().requires_grad_(True)
        xi = ta.implicit_grad(prob, res.xi, pp, bounds=bounds, engine=engine)
        (xi[:, -1] ** 2).sum().backward()
        grads[engine] = pp.grad
        layer = ta.ArgminLayer(prob, bounds=bounds, engine=engine)
        pl = p.clone().requires_grad_(True)
        (layer(pl, res.xi)[:, 5] ** 2).sum().backward()
        grads[engine + " layer"] = pl.grad
        assert layer.last_result.info["engine"] == engine
    for key in ("", " layer"):
        ref = grads["torch" + key]
        torch.testing.assert_close(grads["compiled" + key], ref, rtol=0, atol=1e-10 * float(ref.abs().max()))
    with pytest.raises(ValueError, match="engine: 'compiled' runs method='newton' only"):
        ta.ArgminLayer(prob, engine="compiled", method="ipopt")
    with pytest.raises(ValueError, match="engine: expected one of"):
        ta.sensitivity(prob, res.xi, p, engine="gpu")


def test_a_cold_kernel_cache_is_announced(tmp_path, monkeypatch):
    """The first use on a machine compiles the kernels for about a minute: it says so, once, where
    numba's cache holds no valid compilation of the kernels a first call runs."""
    pytest.importorskip("numba")
    from torch_argmin import kernels as K

    cache = K.newton_batch._cache._cache_file
    monkeypatch.setattr(type(cache), "_load_index", lambda self: {"an entry": 1})  # as a warm cache reads
    assert E.cold_cache(K) is None
    monkeypatch.setattr(type(cache), "_load_index", lambda self: {})  # as a fresh machine's cache reads
    assert E.cold_cache(K) == str(cache._cache_path)
    from torch_argmin import _compile

    calls = []
    monkeypatch.setattr(_compile, "compile_kernels", lambda: calls.append(1))  # (what test_compile.py runs)
    E._numba_reason.cache_clear()
    try:
        with pytest.warns(E.CompileWarning, match="compiling the compiled engine's CPU kernels for this machine"):
            assert E._numba_reason() is None
    finally:
        E._numba_reason.cache_clear()
    assert calls == [1]  # and compiled at once, on two processes where there are two cores
