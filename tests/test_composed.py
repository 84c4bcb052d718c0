"""Trajectory problems composed of named terms (``torch_argmin.trajectory``).

- Each term kind's value against a naive reference written here (loops over knots, spheres and
  obstacles; stumpy's habit: the plain version kept in the tests).
- The presets equal the same terms composed by hand, on the compiled engine too.
- Structured derivatives of a problem with every kind against dense autograd; its CasADi form
  against its torch cost and gradient.
- Obstacles: a solve clears them, on both engines at the same optimum; the layer's gradient with respect to an obstacle's centre against
  finite differences of re-solves; the exact adaptation to a moved obstacle lands on the re-solve;
  the Replanner follows a moving obstacle.
- Construction errors, assignments to attached terms, float32.
"""
from __future__ import annotations

import math

import pytest
import torch

import torch_argmin as ta
from torch_argmin import derivatives, tasks
from torch_argmin import trajectory as tr
from torch_argmin.orientation import roll_pitch_yaw

F64 = torch.float64
T = 8


@pytest.fixture(scope="module")
def scene(panda):
    """A start, a goal 35 cm away at the task orientation and a via point between them."""
    q0 = tasks.reference_configuration(panda)[None]
    x0 = panda.fk(q0).position
    x_goal = x0 + torch.tensor([[0.2, 0.25, -0.1]], dtype=F64)
    x_via = 0.5 * (x0 + x_goal) + torch.tensor([[0.0, 0.0, 0.08]], dtype=F64)
    roll, pitch = tasks.task_orientation(panda)
    return dict(q0=q0, x0=x0, x_goal=x_goal, x_via=x_via, roll=roll, pitch=pitch)


def via_terms(s, T=T, **extra):
    return {"smooth": tr.Smoothness(velocity=100.0, acceleration=1000.0, jerk=10000.0),
            "start": tr.JointTarget(knot=0, weight=1000.0, target=s["q0"]),
            "orient": tr.Orientation(weight=1000.0, roll=s["roll"], pitch=s["pitch"]),
            "goal": tr.PositionTarget(knot=-1, weight=1000.0, target=s["x_goal"]),
            "via": tr.PositionTarget(knot=T // 2, weight=1000.0, p=slice(0, 3)), **extra}


def every_kind(s, panda, T=T):
    """A problem with every term kind, p = (via (3), obstacle centre (3))."""
    rot = panda.fk(s["q0"]).rotation[0]
    return tr.TrajectoryProblem(panda, T=T, terms={
        **via_terms(s, T),
        "pose": tr.PoseTarget(knot=2, weight=300.0, target=s["x0"], rotation=rot, rotation_weight=30.0),
        "obstacle": tr.SphereObstacles(weight=1e4, radius=0.05, margin=0.05, p=slice(3, 6)),
    })


def naive_cost(problem, xi, p):
    """Every term of ``problem`` by loops, name -> (B,)."""
    robot, out = problem.robot, {}
    for name, t in problem.terms.items():
        v = torch.zeros(xi.shape[0], dtype=xi.dtype)
        for b in range(xi.shape[0]):
            q = xi[b]
            if t.kind == "smoothness":
                for k, w in enumerate((t.velocity, t.acceleration, t.jerk)):
                    d = q
                    for _ in range(k + 1):
                        d = d[1:] - d[:-1]
                    v[b] += w * (d ** 2).sum()
            elif t.kind == "joint_target":
                y = p[b, t.columns] if t.columns is not None else t.target[min(b, t.target.shape[0] - 1)]
                v[b] = t.weight * ((q[t.knot] - y) ** 2).sum()
            elif t.kind == "position_target":
                y = p[b, t.columns] if t.columns is not None else t.target[min(b, t.target.shape[0] - 1)]
                v[b] = t.weight * ((robot.fk(q[t.knot][None]).position[0] - y) ** 2).sum()
            elif t.kind == "orientation":
                for k in range(problem.T):
                    rpy = roll_pitch_yaw(robot.fk(q[k][None]).rotation)[0]
                    v[b] += t.weight * ((rpy[0] - t.roll) ** 2 + (rpy[1] - t.pitch) ** 2)
            elif t.kind == "pose_target":
                pose = robot.fk(q[t.knot][None])
                y = p[b, t.columns] if t.columns is not None else t.target[0]
                v[b] = (t.weight * ((pose.position[0] - y) ** 2).sum()
                        + t.rotation_weight * ((pose.rotation[0] - t.rotation[0]) ** 2).sum())
            elif t.kind == "sphere_obstacles":
                centres = (p[b, t.columns] if t.columns is not None else t.target[0]).reshape(-1, 3)
                for k in range(problem.T):
                    pts = torch.cat((robot.joint_positions(q[k][None])[0], robot.fk(q[k][None]).position), 0)
                    for seg, f in zip(t.segment.tolist(), t.fraction.tolist()):
                        c = pts[seg] + f * (pts[seg + 1] - pts[seg])
                        for o in centres:
                            gap = torch.linalg.norm(c - o) - t.sphere_radius - t.radius
                            v[b] += t.weight * max(0.0, float(t.margin - gap)) ** 2
        out[name] = v
    return out


@pytest.fixture(scope="module")
def obstacle_case(panda, scene):
    """The via-point problem's optimum, and an obstacle 3 cm from its path at the via knot."""
    prior = ta.solve(tr.TrajectoryProblem(panda, T=T, terms=via_terms(scene)), scene["x_via"]).xi
    centre = panda.fk(prior[:, T // 2]).position + torch.tensor([[0.0, 0.0, 0.03]], dtype=F64)
    problem = tr.TrajectoryProblem(panda, T=T, terms={
        **via_terms(scene), "obstacle": tr.SphereObstacles(weight=1e4, radius=0.05, margin=0.03, p=slice(3, 6))})
    p = torch.cat((scene["x_via"], centre), 1)
    solved = ta.solve(problem, p, prior, tol=1e-10)
    return problem, prior, p, solved


def test_each_kind_against_a_naive_reference(panda, scene):
    problem = every_kind(scene, panda)
    g = torch.Generator().manual_seed(3)
    xi = scene["q0"][:, None].expand(2, T, 7) + 0.3 * torch.randn(2, T, 7, generator=g, dtype=F64)
    p = torch.cat((scene["x_via"], panda.fk(xi[:, 4]).position[:1] + 0.02), 1).expand(2, 6).clone()
    got, want = problem.term_costs(xi, p), naive_cost(problem, xi, p)
    assert set(got) == set(problem.terms)
    assert float(want["obstacle"].min()) > 0  # the obstacle touches the arm: the hinge is active
    for name in problem.terms:
        torch.testing.assert_close(got[name], want[name], rtol=1e-12, atol=1e-12, msg=name)
    torch.testing.assert_close(problem.cost(xi, p), sum(want.values()), rtol=1e-12, atol=0)


@pytest.mark.parametrize("engine", ["compiled", "torch"])
def test_a_preset_is_its_terms_composed(panda, scene, engine):
    preset = ta.ViaPoint(panda, scene["q0"], scene["x_goal"], T=T, roll=scene["roll"], pitch=scene["pitch"])
    composed = tr.TrajectoryProblem(panda, T=T, terms=via_terms(scene))
    xi = preset.initial_guess(scene["x_via"]) + 0.1
    torch.testing.assert_close(composed.cost(xi, scene["x_via"]), preset.cost(xi, scene["x_via"]), rtol=1e-12, atol=0)
    a = ta.solve(preset, scene["x_via"], engine=engine)
    b = ta.solve(composed, scene["x_via"], engine=engine)
    assert b.info["engine"] == engine and b.status == ["converged"]
    torch.testing.assert_close(b.xi, a.xi, rtol=0, atol=1e-10)


def test_structured_derivatives_of_every_kind_match_dense_autograd(panda, scene):
    problem = every_kind(scene, panda)
    g = torch.Generator().manual_seed(5)
    xi = scene["q0"][:, None].expand(2, T, 7) + 0.2 * torch.randn(2, T, 7, generator=g, dtype=F64)
    p = torch.cat((scene["x_via"], panda.fk(xi[:, 4]).position[:1] + 0.03), 1).expand(2, 6).clone()
    assert ta.protocols.offers(problem).structured and not ta.protocols.offers(problem).closed_form
    h = derivatives.hessian(problem, xi, p).to_dense()
    dense = derivatives.hessian(problem, xi, p, method="dense").to_dense()
    torch.testing.assert_close(h, dense, rtol=1e-9, atol=1e-8)
    c = derivatives.cross_hessian(problem, xi, p).to_dense()
    torch.testing.assert_close(c, derivatives.cross_hessian(problem, xi, p, method="dense").to_dense(),
                               rtol=1e-9, atol=1e-8)


def test_the_casadi_form_of_every_kind_is_the_torch_cost(panda, scene):
    pytest.importorskip("casadi")
    from torch_argmin import ipopt

    problem = every_kind(scene, panda)
    g = torch.Generator().manual_seed(7)
    xi = scene["q0"][:, None].expand(2, T, 7) + 0.2 * torch.randn(2, T, 7, generator=g, dtype=F64)
    p = torch.cat((scene["x_via"], panda.fk(xi[:, 4]).position[:1] + 0.02), 1).expand(2, 6).clone()
    cost, grad = ipopt.cost_and_gradient(problem, xi, p)
    torch.testing.assert_close(cost, problem.cost(xi, p), rtol=1e-11, atol=0)
    torch.testing.assert_close(grad, derivatives.gradient(problem, xi, p), rtol=1e-9, atol=1e-8)


def test_a_solve_clears_the_obstacle_on_both_engines_at_the_same_optimum(obstacle_case):
    problem, prior, p, solved = obstacle_case
    assert float(problem.clearance(prior, p)) < -0.02  # the prior runs through it by centimetres
    assert solved.status == ["converged"] and solved.info["engine"] == "compiled"
    assert float(problem.clearance(solved.xi, p)) >= -0.002
    on_torch = ta.solve(problem, p, prior, tol=1e-10, engine="torch")
    assert on_torch.status == ["converged"] and on_torch.info["engine"] == "torch"
    torch.testing.assert_close(on_torch.xi, solved.xi, rtol=0, atol=1e-8)
    torch.testing.assert_close(on_torch.cost, solved.cost, rtol=1e-10, atol=0)


def test_the_layers_gradient_in_the_obstacle_centre_matches_finite_differences(obstacle_case):
    problem, _, p, solved = obstacle_case
    layer = ta.ArgminLayer(problem)
    w = torch.linspace(-1.0, 1.0, T * 7, dtype=F64).reshape(1, T, 7)
    p_req = p.clone().requires_grad_(True)
    (layer(p_req, solved.xi) * w).sum().backward()
    h = 1e-5
    for k in range(3, 6):
        dp = torch.zeros_like(p)
        dp[0, k] = h
        plus = ta.solve(problem, p + dp, solved.xi, tol=1e-12).xi
        minus = ta.solve(problem, p - dp, solved.xi, tol=1e-12).xi
        fd = float(((plus - minus) * w).sum()) / (2 * h)
        assert abs(float(p_req.grad[0, k]) - fd) <= 1e-4 * max(1.0, abs(fd)), k


def test_the_exact_adaptation_to_a_moved_obstacle_lands_on_the_re_solve(obstacle_case):
    problem, _, p, solved = obstacle_case
    moved = p.clone()
    moved[0, 3:6] += torch.tensor([0.0, 0.03, 0.0], dtype=F64)
    resolved = ta.solve(problem, moved, solved.xi, tol=1e-10)
    exact = ta.adapt(problem, solved.xi, p, moved, variant="exact")
    assert exact.stop_reason == ["converged"]
    assert abs(float(exact.cost - resolved.cost)) <= 1e-6 * float(resolved.cost)
    torch.testing.assert_close(exact.p_reached[:, 3:6], moved[:, 3:6])  # the continuation parameter
    paper = ta.adapt(problem, solved.xi, p, moved)  # the faithful algorithm runs on it too
    assert torch.isfinite(paper.cost).all() and float(paper.cost) <= float(problem.cost(solved.xi, moved))
    assert problem.continuation.tolist() == [False] * 3 + [True] * 3


def test_the_replanner_follows_a_moving_obstacle(obstacle_case):
    problem, _, p, solved = obstacle_case
    rp = ta.Replanner(problem, solved.xi, p, method="exact")
    for k in range(1, 4):
        step = p.clone()
        step[0, 4] += 0.005 * k
        xi = rp.update(step)
        assert rp.last.status == ["converged"]
        want = ta.solve(problem, step, xi, tol=1e-10)
        assert abs(float(problem.cost(xi, step) - want.cost)) <= 1e-8 * float(want.cost)


def test_sensitivity_in_the_obstacle_centre_is_the_layers(obstacle_case):
    problem, _, p, solved = obstacle_case
    s = ta.sensitivity(problem, solved.xi, p)
    assert s.shape == (1, T * 7, 6) and float(s[..., 3:].abs().max()) > 0


@pytest.mark.parametrize("terms, match", [
    (lambda: {}, "terms: expected a dict of named terms"),
    (lambda: {"a b": tr.Smoothness()}, "terms: expected names that are identifiers"),
    (lambda: {"smooth": 3.0}, r"terms\['smooth'\]: expected a term"),
    (lambda: {"via": tr.PositionTarget(knot=1, p=slice(1, 4))}, "terms: column 0 of p is bound by no term"),
    (lambda: {"via": tr.PositionTarget(knot=9, p=slice(0, 3))}, r"via.knot: expected a knot index in \[-8, 8\)"),
    (lambda: {"start": tr.JointTarget(knot=1)}, "start.target: expected a constant .* or columns of p"),
    (lambda: {"o": tr.Orientation(weight=-1.0)}, "o.weight: expected a weight >= 0"),
    (lambda: {"o": tr.Orientation(wrap_roll=1)}, "wrap_roll: expected True or False"),
])
def test_construction_errors_name_the_term(panda, terms, match):
    with pytest.raises(ValueError, match=match):
        tr.TrajectoryProblem(panda, T=T, terms=terms())


@pytest.mark.parametrize("make, match", [
    (lambda: tr.PositionTarget(knot=1, target=torch.zeros(3), p=slice(0, 3)), "exactly one, got both"),
    (lambda: tr.PositionTarget(knot=1, p=slice(0, 2)), r"p: expected 3 columns"),
    (lambda: tr.PositionTarget(knot=1, p=(0, 3)), r"p: expected slice\(a, b\)"),
    (lambda: tr.SphereObstacles(p=slice(0, 4)), "p: expected 3 K columns"),
    (lambda: tr.SphereObstacles(centers=torch.zeros(2, 2)), r"centers: expected \(K, 3\)"),
    (lambda: tr.PoseTarget(knot=1, target=torch.zeros(3)), "rotation: expected the target rotation"),
    (lambda: tr.PositionTarget(knot=1), "target: expected a constant .* exactly one, got neither"),
])
def test_term_specs_refuse_bad_arguments(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_a_pose_target_keeps_the_problem_off_the_compiled_engine_and_says_why(panda, scene):
    problem = every_kind(scene, panda)
    assert "its term 'pose' (PoseTarget) has no compiled form yet" in problem.why_not_compiled()
    p = torch.cat((scene["x_via"], scene["x_via"] + 0.1), 1)
    with pytest.raises(ValueError, match="pose"):
        ta.solve(problem, p, engine="compiled")
    assert ta.solve(problem, p, max_iters=2).info["engine"] == "torch"


def test_two_obstacle_terms_and_a_constant_obstacle_run_compiled(panda, scene, obstacle_case):
    """Several SphereObstacles terms (their own link spheres, constant or bound centres) share the
    kernels' table; the engines reach the same optimum."""
    _, prior, p, _ = obstacle_case
    far = p[:, 3:6] + torch.tensor([[0.0, 0.12, -0.05]], dtype=F64)
    problem = tr.TrajectoryProblem(panda, T=T, terms={
        **via_terms(scene),
        "obstacle": tr.SphereObstacles(weight=1e4, radius=0.05, margin=0.03, p=slice(3, 6)),
        "wall": tr.SphereObstacles(weight=3e3, radius=[0.04, 0.06], margin=0.02, link_radius=0.04, spacing=0.03,
                                   centers=torch.cat((far, far + 0.1), 0))})
    assert problem.why_not_compiled() is None
    rc = ta.solve(problem, p, prior, tol=1e-10, engine="compiled")
    rt = ta.solve(problem, p, prior, tol=1e-10, engine="torch")
    assert rc.status == rt.status == ["converged"]
    torch.testing.assert_close(rc.xi, rt.xi, rtol=0, atol=1e-8)
    assert float(problem.clearance(rc.xi, p)) >= -0.002


@pytest.mark.parametrize("engine", ["compiled", "torch"])
def test_assignments_to_attached_terms_are_honoured(panda, scene, engine):
    problem = tr.TrajectoryProblem(panda, T=T, terms=via_terms(scene))
    start = ta.solve(problem, scene["x_via"], engine=engine).xi
    problem.terms["orient"].weight = 10.0
    problem.terms["goal"] = tr.PositionTarget(knot=-1, weight=300.0, target=scene["x_goal"] + 0.05)
    got = ta.solve(problem, scene["x_via"], start, engine=engine)
    want = ta.solve(tr.TrajectoryProblem(panda, T=T, terms={
        **via_terms(scene), "orient": tr.Orientation(weight=10.0, roll=scene["roll"], pitch=scene["pitch"]),
        "goal": tr.PositionTarget(knot=-1, weight=300.0, target=scene["x_goal"] + 0.05)}), scene["x_via"], start,
        engine=engine)
    assert float((got.xi - start).abs().max()) > 1e-3
    torch.testing.assert_close(got.xi, want.xi, rtol=0, atol=1e-10)
    with pytest.raises(AttributeError, match="goal.knot: fixed when the term was given to its problem"):
        problem.terms["goal"].knot = 3
    with pytest.raises(AttributeError, match=r"via.target: this term's target is p\[:, 0:3\]"):
        problem.terms["via"].target = scene["x_via"]
    with pytest.raises(ValueError, match="orient.weight: expected a weight >= 0"):
        problem.terms["orient"].weight = -1.0
    with pytest.raises(ValueError, match="clearance: TrajectoryProblem has no SphereObstacles term"):
        problem.clearance(start, scene["x_via"])


def test_a_spec_is_not_changed_by_the_problems_it_is_given_to(panda, scene):
    spec = tr.PositionTarget(knot=-1, weight=1000.0, p=slice(0, 3))
    a = tr.TrajectoryProblem(panda, T=T, terms={"goal": spec, "smooth": tr.Smoothness()})
    b = tr.TrajectoryProblem(panda, T=6, terms={"goal": spec, "smooth": tr.Smoothness()})
    a.terms["goal"].weight = 1.0
    assert a.terms["goal"].knot == T - 1 and b.terms["goal"].knot == 5 and float(b.terms["goal"].weight) == 1000.0


def test_float32_composed_with_an_obstacle(panda, scene, obstacle_case):
    problem, prior, p, solved = obstacle_case
    p32 = problem.to(torch.float32)
    res = ta.solve(p32, p.float(), solved.xi.float())
    assert res.xi.dtype == torch.float32 and torch.isfinite(res.cost).all()
    assert abs(float(res.cost) - float(solved.cost)) <= 1e-3 * float(solved.cost)


def test_link_spheres_cover_each_arm(all_robots):
    for name, robot in all_robots.items():
        segment, fraction, radius = tr.arm_spheres(robot)
        pts = torch.cat((robot.joint_positions(robot.lower[None] * 0)[0], robot.fk(robot.lower[None] * 0).position), 0)
        lengths = torch.linalg.norm(pts[1:] - pts[:-1], dim=-1)
        for i, length in enumerate(lengths.tolist()):
            f = fraction[segment == i]
            if length > 1e-9:  # the whole segment, spheres no further apart than the radius
                assert float(f.min()) == 0.0 and float(f.max()) == 1.0, name
                assert float(torch.diff(f).max()) * length <= radius + 1e-12, name
        assert math.isclose(radius, 0.05)


# ---- found in review: no assignment, copy or subclass of a term gives a stale answer -----------

def test_a_term_subclass_that_changes_its_value_gets_the_generic_path(panda, scene):
    class Shifted(tr.PositionTarget):  # the goal 10 cm higher than its target says
        def value_at(self, position, p):
            return super().value_at(position - torch.tensor([0.0, 0.0, 0.1], dtype=F64), p)

        def pose_value(self, position, rotation, p):
            return self.value_at(position[:, self.knot], p)

    problem = tr.TrajectoryProblem(panda, T=T, terms={**via_terms(scene),
                                                       "goal": Shifted(knot=-1, weight=1000.0, target=scene["x_goal"])})
    offers = ta.protocols.offers(problem)
    assert not offers.structured and not offers.closed_form
    assert "is not a registered kind" in problem.why_not_compiled()
    res = ta.solve(problem, scene["x_via"])
    x = res.xi.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(problem.cost(x, scene["x_via"]).sum(), x)
    pg = (res.xi - torch.maximum(torch.minimum(res.xi - g, problem.upper), problem.lower)).abs().max()
    assert res.status == ["converged"] and float(pg) < 1e-6


def test_a_re_attached_term_keeps_its_assigned_values_and_copies_keep_their_own(panda, scene):
    import copy

    first = tr.TrajectoryProblem(panda, T=T, terms=via_terms(scene))
    first.terms["goal"].weight = 3.0
    first.terms["goal"].target = scene["x0"]
    first.terms["smooth"].jerk = 1.0
    again = tr.TrajectoryProblem(panda, T=T, terms=dict(first.terms))
    assert float(again.terms["goal"].weight) == 3.0 and float(again.terms["smooth"].jerk) == 1.0
    torch.testing.assert_close(again.terms["goal"].target, scene["x0"])
    shallow = copy.copy(first)
    shallow.terms["goal"].weight = 5.0
    assert float(first.terms["goal"].weight) == 3.0
    first.terms |= {"goal": tr.PositionTarget(knot=-1, weight=7.0, target=scene["x_goal"])}  # attached, checked
    assert float(first.terms["goal"].weight) == 7.0 and first.terms["goal"].knot == T - 1
    with pytest.raises(ValueError, match="terms\\['goal'\\]: expected the columns of p of the term it replaces"):
        first.terms |= {"goal": tr.PositionTarget(knot=-1, p=slice(0, 3))}


def test_a_presets_terms_and_a_composed_problems_missing_names_refuse_assignment(panda, scene):
    preset = ta.ViaPoint(panda, scene["q0"], scene["x_goal"], T=T)
    with pytest.raises(AttributeError, match="orientation.weight: a ViaPoint's terms follow its weights"):
        preset.terms["orientation"].weight = 0.0
    with pytest.raises(AttributeError, match="terms: a ViaPoint's terms follow its weights"):
        preset.terms["goal"] = tr.PositionTarget(knot=-1, target=scene["x_goal"])
    composed = tr.TrajectoryProblem(panda, T=T, terms=via_terms(scene))
    for name in ("roll", "weights"):
        with pytest.raises(AttributeError, match=f"{name}: a TrajectoryProblem's cost is its terms"):
            setattr(composed, name, 0.3)
    for name in ("kernel_form", "achieved", "term_costs"):
        with pytest.raises(AttributeError, match=f"{name}: a problem's {name} is its class's"):
            setattr(composed, name, lambda *a: None)


@pytest.mark.parametrize("engine", ["compiled", "torch"])
def test_a_replanner_sees_a_changed_problem(panda, scene, engine):
    problem = tr.TrajectoryProblem(panda, T=T, terms=via_terms(scene))
    xi = ta.solve(problem, scene["x_via"]).xi
    rp = ta.Replanner(problem, xi, scene["x_via"], method="solve", engine=engine)
    problem.terms["orient"].weight = 0.0
    out = rp.update(scene["x_via"] + 1e-3)
    want = ta.solve(problem, scene["x_via"] + 1e-3, out, tol=1e-10)
    assert abs(float(rp.last.cost - want.cost)) <= 1e-9 * float(want.cost)
    out.add_(1.0)
    assert not torch.equal(rp.last.xi, out)  # the record is not the returned tensor
