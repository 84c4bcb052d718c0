"""Re-planning (torch_argmin.Replanner) and the named adaptation variants (adapt(variant=...)).

The stream: a Panda via-point task (T = 20) from the arm's reference configuration to a goal at
the task orientation, its via point moving 5 mm a step along a circle."""
from __future__ import annotations

import math

import pytest
import torch

import torch_argmin as ta
from torch_argmin import VARIANTS, Replanner, adapt, modes, solve, tasks
from torch_argmin.trajectory import ViaPoint

F64 = torch.float64
T, STEPS = 20, 25


@pytest.fixture(scope="module")
def task(panda):
    q0 = tasks.reference_configuration(panda)[None].repeat(2, 1)
    q0[1, 0] += 0.2
    q_start, _ = tasks.orient(panda, q0)
    x0 = panda.fk(q_start).position
    q_goal, ok = tasks.reach(panda, q_start, x0 + torch.tensor([[0.25, 0.1, -0.25], [0.2, -0.15, -0.25]], dtype=F64))
    assert ok.all()
    line = tasks.straight_line(q_start, q_goal, T)
    prob = ViaPoint(panda, q_start=q_start, x_goal=panda.fk(q_goal).position, T=T, bounds="paper")
    p0 = panda.fk(line[:, T // 2]).position
    prior = solve(prob, p0, line, tol=1e-10)
    assert all(prior.converged)
    th = torch.arange(STEPS + 1, dtype=F64)[:, None, None] * (0.005 / 0.08)
    stream = p0 + 0.08 * torch.cat((torch.cos(th) - 1, torch.sin(th), 0.4 * torch.sin(th)), -1)
    return prob, prior.xi, stream


def _gap(prob, p, xi, cost):
    """Relative gap of ``cost`` to a tight Newton solve warm from ``xi`` (the optimum of its basin)."""
    best = solve(prob, p, xi, tol=1e-10).cost
    return ((cost - torch.minimum(best, cost)) / best.abs()).max().item()


# ---- variants -------------------------------------------------------------------------------

def test_variant_names_are_one_source():
    assert tuple(VARIANTS) == modes.VARIANT_NAMES
    assert VARIANTS["paper"] == dict(select="min-cost", bounds="ignore", max_iters=30, polish=0, linear_solver="lu")
    assert VARIANTS["exact"]["polish"] == "converge" and VARIANTS["exact"]["max_iters"] == 1


@pytest.mark.parametrize("variant", modes.VARIANT_NAMES)
def test_a_variant_is_its_options(task, variant):
    prob, xi, stream = task
    named = adapt(prob, xi, stream[0], stream[3], variant=variant)
    spelled = adapt(prob, xi, stream[0], stream[3], **VARIANTS[variant])
    assert torch.equal(named.xi, spelled.xi) and named.stop_reason == spelled.stop_reason
    assert named.info["variant"] == variant and named.info["options"] == VARIANTS[variant]


def test_the_default_is_the_paper_and_an_option_overrides_its_variant(task):
    prob, xi, stream = task
    assert torch.equal(adapt(prob, xi, stream[0], stream[3]).xi,
                       adapt(prob, xi, stream[0], stream[3], variant="paper").xi)
    res = adapt(prob, xi, stream[0], stream[3], variant="exact", max_iters=2)
    assert res.info["options"]["max_iters"] == 2 and res.info["options"]["polish"] == "converge"
    with pytest.raises(ValueError, match="variant: expected one of"):
        adapt(prob, xi, stream[0], stream[3], variant="fast")


def test_a_converged_corrector_says_converged(task):
    prob, xi, stream = task
    res = adapt(prob, xi, stream[0], stream[3], variant="exact")
    assert res.polish.status == ["converged"] * 2
    assert res.stop_reason == ["converged"] * 2
    assert res.info["predictor_stop_reason"] == ["max_iters"] * 2  # Algorithm 1's own: its one step
    capped = adapt(prob, xi, stream[0], stream[10], variant="exact", polish_cap=1)
    for s, ps in zip(capped.stop_reason, capped.polish.status):
        assert (s == "converged") == (ps == "converged")


# ---- the stream -----------------------------------------------------------------------------

@pytest.mark.parametrize("method", ["exact", "solve"])
def test_an_exact_stream_is_at_the_optimum_at_every_step(task, method):
    prob, xi, stream = task
    rp = Replanner(prob, xi, stream[0], method=method)
    for k in range(1, STEPS + 1):
        out = rp.update(stream[k])
        step = rp.last
        assert step.index == k and step.status == ["converged"] * 2 and bool(step.ok.all())
        assert torch.equal(out, rp.xi) and torch.equal(rp.p, stream[k])
        assert _gap(prob, stream[k], out, step.cost) <= 1e-6, k
        assert torch.allclose(step.cost, prob.cost(out, stream[k]), rtol=1e-12)


def test_the_faithful_stream_drifts_and_the_corrector_bounds_it(task):
    prob, xi, stream = task
    open_loop = Replanner(prob, xi, stream[0], method="paper", correct_every=0)
    corrected = Replanner(prob, xi, stream[0], method="paper", correct_every=5)
    gaps_open, gaps_corr = [], []
    for k in range(1, STEPS + 1):
        open_loop.update(stream[k])
        corrected.update(stream[k])
        assert corrected.last.corrected == (k % 5 == 0) and not open_loop.last.corrected
        gaps_open.append(_gap(prob, stream[k], open_loop.xi, open_loop.last.cost))
        gaps_corr.append(_gap(prob, stream[k], corrected.xi, corrected.last.cost))
        if k % 5 == 0:  # a corrector step: one Newton step from near the optimum
            assert gaps_corr[-1] <= 1e-6, (k, gaps_corr[-1])
    assert max(gaps_corr) < 0.2 * gaps_open[-1], (max(gaps_corr), gaps_open[-1])
    assert gaps_open[-1] > 1e-4  # the open loop does drift (else this test shows nothing)


def test_the_prior_parameter_is_the_previous_target(task):
    # by hand: each adaptation from the previous one, p_prior = the previous target
    prob, xi, stream = task
    rp = Replanner(prob, xi, stream[0], method="paper", correct_every=0)
    x = xi
    for k in range(1, 6):
        rp.update(stream[k])
        x = adapt(prob, x, stream[k - 1], stream[k]).xi
        assert torch.allclose(rp.xi, x, atol=1e-12, rtol=0)


@pytest.mark.parametrize("method, every", [("exact", None), ("solve", None), ("paper", 3), ("active-maxeta", 3)])
def test_both_engines_follow_the_same_stream(task, method, every):
    prob, xi, stream = task
    a = Replanner(prob, xi, stream[0], method=method, correct_every=every, engine="compiled")
    b = Replanner(prob, xi, stream[0], method=method, correct_every=every, engine="torch")
    for k in range(1, 8):
        a.update(stream[k])
        b.update(stream[k])
        assert a.last.status == b.last.status and torch.equal(a.last.iterations, b.last.iterations)
        assert torch.allclose(a.xi, b.xi, atol=1e-8, rtol=0), (k, (a.xi - b.xi).abs().max())


def test_options_reach_the_adaptation(task):
    prob, xi, stream = task
    rp = Replanner(prob, xi, stream[0], method="paper", correct_every=0, max_iters=1, select="max-eta")
    for k in range(1, 4):
        rp.update(stream[k])
        assert bool((rp.last.iterations <= 1).all())
        ref = adapt(prob, xi if k == 1 else ref.xi, stream[k - 1], stream[k], max_iters=1, select="max-eta")
        assert torch.allclose(rp.xi, ref.xi, atol=1e-12, rtol=0)


def test_float32_stream(task):
    prob, xi, stream = task
    p32 = ViaPoint(prob.robot.to(torch.float32), q_start=prob.context["q_start"].float(),
                   x_goal=prob.context["x_goal"].float(), T=T, bounds="paper")
    rp = Replanner(p32, xi.float(), stream[0].float(), method="exact")
    for k in range(1, 4):
        out = rp.update(stream[k].float())
        assert out.dtype == torch.float32 and rp.last.cost.dtype == torch.float32 and bool(rp.last.ok.all())
        assert _gap(prob, stream[k], out.double(), prob.cost(out.double(), stream[k])) <= 1e-4


def test_gradients_flow_through_an_update(task):
    prob, xi, stream = task
    rp = Replanner(prob, xi, stream[0], method="exact")
    p = stream[1].clone().requires_grad_(True)
    out = rp.update(p)
    out[:, T // 2].sum().backward()
    ref_p = stream[1].clone().requires_grad_(True)
    ta.implicit_grad(prob, rp.xi, ref_p)[:, T // 2].sum().backward()
    assert p.grad is not None and torch.allclose(p.grad, ref_p.grad)
    assert not rp.xi.requires_grad  # the state stays detached


def test_bad_input_is_named(task):
    prob, xi, stream = task
    with pytest.raises(ValueError, match="method: expected one of"):
        Replanner(prob, xi, stream[0], method="ipopt")
    with pytest.raises(ValueError, match="correct_every: expected None or 0 with method='exact'"):
        Replanner(prob, xi, stream[0], method="exact", correct_every=5)
    with pytest.raises(ValueError, match="correct_every"):
        Replanner(prob, xi, stream[0], method="paper", correct_every=-1)
    with pytest.raises(ValueError, match="select: method='solve' takes no adaptation options"):
        Replanner(prob, xi, stream[0], method="solve", select="max-eta")
    with pytest.raises(ValueError, match="hessian: not an option of a Replanner"):
        Replanner(prob, xi, stream[0], method="paper", hessian="dense")
    with pytest.raises(ValueError, match="xi"):
        Replanner(prob, xi[:, :5], stream[0])
    with pytest.raises(ValueError, match="select"):
        Replanner(prob, xi, stream[0], method="paper", select="best")
    rp = Replanner(prob, xi, stream[0])
    with pytest.raises(ValueError, match=r"p_new: expected shape \(2, 3\)"):
        rp.update(stream[1][:1])
    with pytest.raises(ValueError, match="p_new"):
        rp.update(stream[1].float())
    with pytest.raises(ValueError, match="p_new"):
        rp.update(torch.full_like(stream[1], math.nan))
    assert rp.updates == 0 and rp.last is None  # a refused update changes nothing


def test_a_step_prints_compactly(task):
    prob, xi, stream = task
    rp = Replanner(prob, xi, stream[0])
    rp.update(stream[1])
    text = repr(rp.last)
    assert text.startswith("ReplanStep(index=1, B=2, status={'converged': 2}") and "\n" not in text


# ---- bounded latency, quality at every update, state that does not leak ---------------------

@pytest.mark.parametrize("engine", ["compiled", "torch"])
def test_max_iters_and_a_deadline_bound_an_update(task, engine):
    prob, xi, stream = task
    jump = stream[0] + torch.tensor([0.3, -0.2, 0.1], dtype=F64)  # a jump the re-solve needs many steps for
    capped = Replanner(prob, xi, stream[0], method="solve", max_iters=2, engine=engine)
    capped.update(jump)
    assert capped.last.iterations.max() <= 2 and "max_iters" in capped.last.status
    cut = Replanner(prob, xi, stream[0], method="solve", deadline=1e-9, engine=engine)  # past at the first boundary
    out = cut.update(jump)
    assert cut.last.status == ["deadline"] * 2 and cut.last.iterations.tolist() == [1, 1] and bool(cut.last.ok.all())
    assert (prob.cost(out, jump) < prob.cost(xi, jump)).all()  # the best iterate so far
    exact = Replanner(prob, xi, stream[0], method="exact", deadline=1e-9, engine=engine)
    exact.update(jump)
    assert set(exact.last.status) <= {"deadline", "converged"}
    free = Replanner(prob, xi, stream[0], method="solve", engine=engine)
    free.update(jump)
    assert free.last.status == ["converged"] * 2 and int(free.last.iterations.max()) > 2


@pytest.mark.parametrize("engine", ["compiled", "torch"])
def test_rti_takes_one_iteration_an_update_and_converges_along_the_stream(task, engine):
    prob, xi, stream = task
    rp = Replanner(prob, xi, stream[0], method="rti", engine=engine)
    for k in range(1, 8):
        rp.update(stream[k])
        assert rp.last.iterations.max() <= 1
    gaps = []
    for _ in range(6):  # the task holds still: the iterations converge onto its optimum
        rp.update(stream[7])
        gaps.append(_gap(prob, stream[7], rp.xi, rp.last.cost))
    assert gaps[-1] <= 1e-9 and gaps[-1] <= gaps[0]
    with pytest.raises(ValueError, match="max_iters: method='rti' takes one Newton iteration an update"):
        Replanner(prob, xi, stream[0], method="rti", max_iters=3)


@pytest.mark.parametrize("engine", ["compiled", "torch"])
def test_each_update_reports_its_quality(task, engine, panda):
    prob, xi, stream = task
    rp = Replanner(prob, xi, stream[0], method="paper", engine=engine, drift_tol=float("inf"))
    out = rp.update(stream[2])
    step = rp.last
    want = solve(prob, stream[2], out, max_iters=0).projected_gradient
    torch.testing.assert_close(step.projected_gradient, want, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(step.residual, torch.linalg.vector_norm(panda.fk(out[:, T // 2]).position - stream[2], dim=1))
    assert not step.out_of_reach.any()
    far = Replanner(prob, xi, stream[0], method="solve", engine=engine, reach_tol=0.05)
    far.update(stream[0] + torch.tensor([2.0, 0.0, 0.0], dtype=F64))  # 2 m out: the arm cannot reach it
    assert far.last.status == ["converged"] * 2 and far.last.out_of_reach.all() and float(far.last.residual.min()) > 0.5
    for k in range(3, 6):
        rp.update(stream[k])
    stats = rp.stats()
    assert stats["updates"] == 4 == len(rp.history) and rp.last is rp.history[-1]
    assert stats["median"] <= stats["p99"] <= stats["max"] and stats["residual"] >= float(step.residual.max())


def test_a_drifted_adaptation_is_corrected_at_once(task):
    prob, xi, stream = task
    rp = Replanner(prob, xi, stream[0], method="paper", correct_every=0, drift_tol=1e-12)
    rp.update(stream[3])
    assert rp.last.corrected and float(rp.last.projected_gradient.max()) < 1e-3
    never = Replanner(prob, xi, stream[0], method="paper", correct_every=0, drift_tol=float("inf"))
    never.update(stream[3])
    assert not never.last.corrected


@pytest.mark.parametrize("engine", ["compiled", "torch"])
def test_the_state_does_not_leak(task, engine):
    prob, xi, stream = task
    rp = Replanner(prob, xi, stream[0], method="solve", engine=engine)
    assert rp.engine == engine and rp.last is None and engine in repr(rp) and "solve" in repr(rp)
    out = rp.update(stream[1])
    before = rp.xi.clone()
    out.add_(1.0)
    rp.xi.add_(1.0)
    rp.p.add_(1.0)
    rp.last.xi.add_(0.0)
    assert torch.equal(rp.xi, before) and torch.equal(rp.p, stream[1])
    with pytest.raises(AttributeError):
        rp.problem = prob


def test_a_prior_that_is_not_a_solution_warns(task):
    prob, xi, stream = task
    with pytest.warns(RuntimeWarning, match="the prior is not a solution of the problem at p"):
        Replanner(prob, xi + 0.05, stream[0], method="solve")


@pytest.mark.parametrize("kwargs, match", [
    (dict(method="paper", deadline=0.01), "deadline: expected one of the methods"),
    (dict(method="solve", deadline=0.0), "deadline: expected a positive number of seconds"),
    (dict(method="solve", max_iters=0), "max_iters: expected an int >= 1"),
    (dict(method="paper", max_iters=2, **{"max_iters_": 1}), "max_iters_: not an option"),
    (dict(method="solve", reach_tol=-1.0), "reach_tol: expected a number > 0"),
    (dict(method="paper", drift_tol=0), "drift_tol: expected a number > 0"),
    (dict(method="solve", history=0), "history: expected an int >= 1"),
])
def test_the_new_options_are_checked_and_named(task, kwargs, match):
    prob, xi, stream = task
    with pytest.raises(ValueError, match=match):
        Replanner(prob, xi, stream[0], **kwargs)


def test_an_update_at_an_unchanged_parameter_from_a_converged_state_does_nothing_but_records(task):
    """The same p again after a converged update: the same trajectories, no iteration, a record;
    a changed problem at that p is not skipped, nor a p that differs by one ulp."""
    prob, xi, path = task
    prob = ViaPoint(prob.robot, q_start=prob.context["q_start"], x_goal=prob.context["x_goal"], T=prob.T,
                    bounds="paper")  # (a problem of its own: its weight changes below)
    rp = Replanner(prob, xi, path[0], method="solve")
    first = rp.update(path[1])
    assert rp.last.status == ["converged"] * 2 and rp.engine == "compiled"
    again = rp.update(path[1].clone())
    assert torch.equal(again, first) and again is not first
    assert rp.last.iterations.tolist() == [0, 0] and rp.last.status == ["converged"] * 2 and rp.updates == 2
    torch.testing.assert_close(rp.last.cost, solve(prob, path[1], first).cost)
    nudged = path[1].clone()
    nudged[0, 0] = torch.nextafter(nudged[0, 0], nudged[0, 0] + 1)
    rp.update(nudged)
    assert float(rp.last.projected_gradient.max()) <= rp.tol
    prob.weights["rho_o"] = prob.weights["rho_o"] * 2  # the problem changed at the same p: solved again
    changed = rp.update(nudged)
    assert not torch.equal(changed, first)
    want = solve(prob, nudged, changed)
    assert want.iterations.tolist() == [0, 0] and want.status == ["converged"] * 2
