"""Tests of the paper's three trajectory problems (``torch_argmin.trajectory``).

Every cost is checked against an independent reference written here with explicit loops over
NumPy arrays (docs/design.md, section 4): smoothness from hand-written first, second and third differences,
the joint anchors, roll = atan2(R32, R33) and pitch = -asin(R31) of ``robot.fk``'s rotation, and
end-effector positions from ``robot.fk``. Then: ``achieved``, batching and broadcasting of the
context, ``take``, float32, bounds, argument checks and gradients with respect to weights/targets.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import robots
from torch_argmin.trajectory import FinalConfiguration, FinalPosition, ViaPoint
from torch_argmin import roll_pitch_yaw

F64 = torch.float64
F32 = torch.float32
KINDS = ("A", "B", "C")
T_SMALL = 8
MID = 3  # the via-point way-point of problem (B) at T_SMALL

# The authors' published weights (docs/design.md, section 4), written out independently of the library.
PAPER = {
    "A": dict(rho_v=100.0, rho_a=1000.0, rho_j=10000.0, rho_b=1000.0, rho_o=10.0),
    "B": dict(rho_v=100.0, rho_a=1000.0, rho_j=10000.0, rho_b=1000.0, rho_o=1000.0, rho_x=1000.0),
    "C": dict(rho_v=100.0, rho_a=1000.0, rho_j=10000.0, rho_o=10.0, rho_x=100.0),
}
PAPER_ROLL_RAD = -87.2 * math.pi / 180.0
PAPER_PITCH_RAD = -41.0 * math.pi / 180.0
TERM_NAMES = {
    "A": {"smoothness", "start", "goal", "orientation"},
    "B": {"smoothness", "start", "orientation", "goal", "via"},
    "C": {"smoothness", "orientation", "goal", "start"},
}


# -- helpers ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def panda32(panda):
    return panda.to(dtype=F32)


def random_q(robot, shape, seed, spread=0.5):
    """Random configurations ``(*shape, d)`` around the middle of the joint range, float64."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = robot.lower.double(), robot.upper.double()
    u = torch.rand(*shape, robot.dof, generator=g, dtype=F64)
    return 0.5 * (lo + hi) + spread * (hi - lo) * (u - 0.5)


def make_data(robot, kind, B, T=T_SMALL, seed=0):
    """Random trajectory ``xi (B, T, d)``, parameter ``p (B, m)`` and context (float64)."""
    xi = random_q(robot, (B, T), seed)
    if kind == "A":
        p = random_q(robot, (B, 2), seed + 1).reshape(B, 2 * robot.dof)
        ctx = {}
    elif kind == "B":
        p = robot.fk(random_q(robot, (B,), seed + 2)).position
        ctx = {"q_start": random_q(robot, (B,), seed + 3), "x_goal": robot.fk(random_q(robot, (B,), seed + 4)).position}
    else:
        p = robot.fk(random_q(robot, (B,), seed + 5)).position
        ctx = {"x_start": robot.fk(random_q(robot, (B,), seed + 6)).position}
    return xi, p, ctx


def build(kind, robot, T=T_SMALL, ctx=None, **kw):
    ctx = {} if ctx is None else ctx
    if kind == "A":
        return FinalConfiguration(robot, T=T, **kw)
    if kind == "B":
        return ViaPoint(robot, q_start=ctx["q_start"], x_goal=ctx["x_goal"], mid=kw.pop("mid", MID), T=T, **kw)
    return FinalPosition(robot, x_start=ctx["x_start"], T=T, **kw)


def cast(tensors: dict, dtype):
    return {k: v.to(dtype) for k, v in tensors.items()}


def reference_terms(kind, robot, xi, p, ctx, w, roll_d, pitch_d, mid=MID):
    """The problem's terms by explicit loops, float64 NumPy, name -> (B,) array."""
    pose = robot.fk(xi)
    pos = pose.position.detach().double().numpy()
    rot = pose.rotation.detach().double().numpy()
    q = xi.detach().double().numpy()
    pn = p.detach().double().numpy()
    c = {k: v.detach().double().numpy() for k, v in ctx.items()}
    B, T, d = q.shape
    out = {name: np.zeros(B) for name in TERM_NAMES[kind]}
    for b in range(B):
        vel = acc = jerk = 0.0
        for t in range(T - 1):
            vel += float(np.sum((q[b, t + 1] - q[b, t]) ** 2))
        for t in range(T - 2):
            acc += float(np.sum((q[b, t + 2] - 2.0 * q[b, t + 1] + q[b, t]) ** 2))
        for t in range(T - 3):
            jerk += float(np.sum((q[b, t + 3] - 3.0 * q[b, t + 2] + 3.0 * q[b, t + 1] - q[b, t]) ** 2))
        out["smoothness"][b] = w["rho_v"] * vel + w["rho_a"] * acc + w["rho_j"] * jerk
        orient = 0.0
        for t in range(T):
            R = rot[b, t]
            roll = math.atan2(R[2, 1], R[2, 2])
            pitch = -math.asin(R[2, 0])
            orient += (roll - roll_d) ** 2 + (pitch - pitch_d) ** 2
        out["orientation"][b] = w["rho_o"] * orient
        if kind == "A":
            out["start"][b] = w["rho_b"] * float(np.sum((q[b, 0] - pn[b, :d]) ** 2))
            out["goal"][b] = w["rho_b"] * float(np.sum((q[b, T - 1] - pn[b, d:]) ** 2))
        elif kind == "B":
            qs = c["q_start"][b if c["q_start"].shape[0] > 1 else 0]
            xg = c["x_goal"][b if c["x_goal"].shape[0] > 1 else 0]
            out["start"][b] = w["rho_b"] * float(np.sum((q[b, 0] - qs) ** 2))
            out["goal"][b] = w["rho_x"] * float(np.sum((pos[b, T - 1] - xg) ** 2))
            out["via"][b] = w["rho_x"] * float(np.sum((pos[b, mid] - pn[b]) ** 2))
        else:
            xs = c["x_start"][b if c["x_start"].shape[0] > 1 else 0]
            out["goal"][b] = w["rho_x"] * float(np.sum((pos[b, T - 1] - pn[b]) ** 2))
            out["start"][b] = w["rho_x"] * float(np.sum((pos[b, 0] - xs) ** 2))
    return out


def assert_rel(got, want, rtol, what=""):
    got = np.asarray(got.detach().double().numpy() if isinstance(got, torch.Tensor) else got)
    want = np.asarray(want.detach().double().numpy() if isinstance(want, torch.Tensor) else want)
    err = np.max(np.abs(got - want)) / max(np.max(np.abs(want)), 1e-300)
    assert err <= rtol, f"{what}: relative error {err:.3e} > {rtol:.1e}"


# -- costs against the independent formula ------------------------------------------------------

CUSTOM = {
    "A": dict(rho_v=2.0, rho_a=0.5, rho_j=7.0, rho_b=11.0, rho_o=3.0),
    "B": dict(rho_v=2.0, rho_a=0.5, rho_j=7.0, rho_b=11.0, rho_o=3.0, rho_x=13.0),
    "C": dict(rho_v=2.0, rho_a=0.5, rho_j=7.0, rho_o=3.0, rho_x=17.0),
}


@pytest.mark.parametrize("B", [1, 7])
@pytest.mark.parametrize("setting", ["paper", "rho_o", "custom"])
@pytest.mark.parametrize("kind", KINDS)
def test_cost_matches_reference(panda, kind, setting, B):
    xi, p, ctx = make_data(panda, kind, B, seed=10 * B + len(setting))
    if setting == "paper":
        kw, roll_d, pitch_d = {}, PAPER_ROLL_RAD, PAPER_PITCH_RAD
        w = PAPER[kind]
    elif setting == "rho_o":
        kw, roll_d, pitch_d = {"rho_o": 3.0}, PAPER_ROLL_RAD, PAPER_PITCH_RAD
        w = dict(PAPER[kind], rho_o=3.0)
    else:
        kw, roll_d, pitch_d = dict(CUSTOM[kind], roll=0.25, pitch=-0.6), 0.25, -0.6
        w = CUSTOM[kind]
    prob = build(kind, panda, ctx=ctx, **kw)
    assert {k: float(v) for k, v in prob.weights.items()} == w
    assert float(prob.roll) == pytest.approx(roll_d, abs=1e-15)
    assert float(prob.pitch) == pytest.approx(pitch_d, abs=1e-15)
    assert prob.check(xi, p) == B

    ref = reference_terms(kind, panda, xi, p, ctx, w, roll_d, pitch_d)
    terms = prob.term_costs(xi, p)
    assert set(terms) == TERM_NAMES[kind]
    for name, value in terms.items():
        assert value.shape == (B,) and value.dtype == F64
        assert_rel(value, ref[name], 1e-12, f"term {name}")
    cost = prob.cost(xi, p)
    assert cost.shape == (B,) and cost.dtype == F64
    assert_rel(cost, sum(ref.values()), 1e-12, "cost")
    torch.testing.assert_close(cost, sum(terms.values()), rtol=1e-14, atol=0)
    torch.testing.assert_close(prob.joint_cost(xi, p) + prob.waypoint_cost(xi, p), cost, rtol=1e-14, atol=0)


@pytest.mark.parametrize("kind", KINDS)
def test_joint_and_waypoint_split(panda, kind):
    """Joint terms are the quadratic ones (their Hessian is the band); the rest are way-point terms."""
    xi, p, ctx = make_data(panda, kind, 3)
    prob = build(kind, panda, ctx=ctx)
    joint = {"A": {"smoothness", "start", "goal"}, "B": {"smoothness", "start"}, "C": {"smoothness"}}[kind]
    assert set(prob.joint_terms(xi, p)) == joint
    assert set(prob.waypoint_terms(xi, p)) == TERM_NAMES[kind] - joint


# -- achieved ---------------------------------------------------------------------------------

@pytest.mark.parametrize("B", [1, 7])
@pytest.mark.parametrize("kind", KINDS)
def test_achieved(panda, kind, B):
    xi, p, ctx = make_data(panda, kind, B, seed=3)
    prob = build(kind, panda, ctx=ctx)
    got = prob.achieved(xi)
    assert got.shape == (B, prob.param_dim) == p.shape
    positions = panda.fk(xi).position
    if kind == "A":
        want = torch.cat((xi[:, 0, :], xi[:, T_SMALL - 1, :]), dim=1)
    elif kind == "B":
        want = positions[:, MID]
    else:
        want = positions[:, T_SMALL - 1]
    torch.testing.assert_close(got, want, rtol=0, atol=1e-14)


def test_param_dims(panda):
    ctx = make_data(panda, "B", 1)[2]
    ctx.update(make_data(panda, "C", 1)[2])
    assert build("A", panda).param_dim == 14
    assert build("B", panda, ctx=ctx).param_dim == 3
    assert build("C", panda, ctx=ctx).param_dim == 3
    assert build("A", robots.load("ur5")).param_dim == 12


# -- batching, broadcasting, take ---------------------------------------------------------------

@pytest.mark.parametrize("kind", ["B", "C"])
def test_context_broadcast(panda, kind):
    B = 7
    xi, p, ctx = make_data(panda, kind, B, seed=4)
    one = {k: v[:1] for k, v in ctx.items()}
    repeated = {k: v[:1].expand(B, -1).clone() for k, v in ctx.items()}
    flat = {k: v[0] for k, v in ctx.items()}  # 1-D (d,) / (3,)
    c_one = build(kind, panda, ctx=one).cost(xi, p)
    c_rep = build(kind, panda, ctx=repeated).cost(xi, p)
    prob_flat = build(kind, panda, ctx=flat)
    c_flat = prob_flat.cost(xi, p)
    assert c_one.shape == (B,)
    torch.testing.assert_close(c_one, c_rep, rtol=1e-15, atol=0)
    torch.testing.assert_close(c_flat, c_rep, rtol=1e-15, atol=0)
    assert prob_flat.batch_size == 1 and build(kind, panda, ctx=repeated).batch_size == B
    assert all(v.shape[0] == 1 for v in prob_flat.context.values())
    assert prob_flat.check(xi, p) == B
    ref = reference_terms(kind, panda, xi, p, one, PAPER[kind], PAPER_ROLL_RAD, PAPER_PITCH_RAD)
    assert_rel(c_one, sum(ref.values()), 1e-12, "broadcast cost")


def test_context_mixed_batch(panda):
    """ViaPoint with q_start of batch 1 and x_goal of batch B."""
    B = 7
    xi, p, ctx = make_data(panda, "B", B, seed=5)
    mixed = {"q_start": ctx["q_start"][:1], "x_goal": ctx["x_goal"]}
    full = {"q_start": ctx["q_start"][:1].expand(B, -1).clone(), "x_goal": ctx["x_goal"]}
    torch.testing.assert_close(build("B", panda, ctx=mixed).cost(xi, p), build("B", panda, ctx=full).cost(xi, p),
                               rtol=1e-15, atol=0)


@pytest.mark.parametrize("kind", KINDS)
def test_take(panda, kind):
    B = 7
    xi, p, ctx = make_data(panda, kind, B, seed=6)
    if kind == "B":  # one context broadcast, one batched
        ctx = {"q_start": ctx["q_start"][:1], "x_goal": ctx["x_goal"]}
    prob = build(kind, panda, ctx=ctx)
    index = torch.tensor([5, 0, 2])
    sub = prob.take(index)
    assert sub is not prob
    for k, v in prob.context.items():
        want = v if v.shape[0] == 1 else v[index]
        torch.testing.assert_close(sub.context[k], want, rtol=0, atol=0)
    assert sub.check(xi[index], p[index]) == 3
    torch.testing.assert_close(sub.cost(xi[index], p[index]), prob.cost(xi, p)[index], rtol=1e-15, atol=0)
    # the original keeps its full context
    for k, v in ctx.items():
        assert prob.context[k].shape[0] == v.shape[0]
    torch.testing.assert_close(prob.cost(xi, p), build(kind, panda, ctx=ctx).cost(xi, p), rtol=0, atol=0)


@pytest.mark.parametrize("kind", KINDS)
def test_float32(panda, panda32, kind):
    xi, p, ctx = make_data(panda, kind, 4, seed=7)
    prob64 = build(kind, panda, ctx=ctx)
    prob32 = build(kind, panda32, ctx=cast(ctx, F32))
    assert prob32.dtype == F32 and prob32.lower.dtype == F32 and prob32.upper.dtype == F32
    assert all(v.dtype == F32 for v in prob32.weights.values())
    xi32, p32 = xi.to(F32), p.to(F32)
    assert prob32.check(xi32, p32) == 4
    c32 = prob32.cost(xi32, p32)
    assert c32.dtype == F32 and bool(torch.isfinite(c32).all())
    assert_rel(c32, prob64.cost(xi, p), 1e-4, "float32 cost")
    for name, value in prob32.term_costs(xi32, p32).items():
        assert value.dtype == F32
    torch.testing.assert_close(prob32.achieved(xi32).double(), prob64.achieved(xi), rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="xi"):
        prob32.check(xi, p32)  # float64 xi for a float32 problem


# -- bounds -----------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", KINDS)
def test_default_bounds_are_urdf(panda, kind):
    ctx = {**make_data(panda, "B", 1)[2], **make_data(panda, "C", 1)[2]}
    for prob in (build(kind, panda, ctx=ctx), build(kind, panda, ctx=ctx, bounds="urdf")):
        assert prob.lower.shape == (T_SMALL, 7) and prob.upper.shape == (T_SMALL, 7)
        torch.testing.assert_close(prob.lower, panda.lower.expand(T_SMALL, 7), rtol=0, atol=0)
        torch.testing.assert_close(prob.upper, panda.upper.expand(T_SMALL, 7), rtol=0, atol=0)


def test_urdf_bounds_other_robot():
    ur5 = robots.load("ur5")
    prob = FinalConfiguration(ur5, T=6)
    assert prob.lower.shape == (6, 6)
    torch.testing.assert_close(prob.lower, ur5.lower.expand(6, 6), rtol=0, atol=0)
    torch.testing.assert_close(prob.upper, ur5.upper.expand(6, 6), rtol=0, atol=0)


@pytest.mark.parametrize("dtype", [F64, F32])
def test_paper_bounds(panda, dtype):
    robot = panda if dtype == F64 else panda.to(dtype=F32)
    prob = FinalConfiguration(robot, T=T_SMALL, bounds="paper")
    lower_deg = [-165.0, -100.0, -165.0, -165.0, -165.0, -1.0, -165.0]
    upper_deg = [165.0, 101.0, 165.0, 1.0, 165.0, 214.0, 165.0]
    lower = torch.tensor([math.radians(v) for v in lower_deg], dtype=dtype)
    upper = torch.tensor([math.radians(v) for v in upper_deg], dtype=dtype)
    assert prob.lower.shape == (T_SMALL, 7) and prob.lower.dtype == dtype
    tol = 1e-15 if dtype == F64 else 1e-6
    torch.testing.assert_close(prob.lower, lower.expand(T_SMALL, 7), rtol=0, atol=tol)
    torch.testing.assert_close(prob.upper, upper.expand(T_SMALL, 7), rtol=0, atol=tol)
    assert not torch.equal(prob.lower, panda.lower.to(dtype).expand(T_SMALL, 7))  # differs from the URDF


def test_paper_bounds_other_robot_raises():
    with pytest.raises(ValueError, match="bounds"):
        FinalConfiguration(robots.load("ur5"), T=6, bounds="paper")


def test_explicit_bounds(panda):
    lo = torch.full((7,), -1.0, dtype=F64)
    hi = torch.full((7,), 2.0, dtype=F64)
    prob = FinalConfiguration(panda, T=T_SMALL, bounds=(lo, hi))
    torch.testing.assert_close(prob.lower, lo.expand(T_SMALL, 7), rtol=0, atol=0)
    torch.testing.assert_close(prob.upper, hi.expand(T_SMALL, 7), rtol=0, atol=0)
    lo2 = -torch.rand(T_SMALL, 7, dtype=F64, generator=torch.Generator().manual_seed(1))
    hi2 = lo2 + 0.5
    prob2 = FinalConfiguration(panda, T=T_SMALL, bounds=(lo2, hi2))
    torch.testing.assert_close(prob2.lower, lo2, rtol=0, atol=0)
    torch.testing.assert_close(prob2.upper, hi2, rtol=0, atol=0)
    lo2 += 10.0  # the problem keeps its own copy
    assert float(prob2.lower.max()) <= 0.0
    # infinite bounds are allowed; float32 bounds are converted to the robot's dtype
    prob3 = FinalConfiguration(panda, T=T_SMALL, bounds=(torch.full((7,), -math.inf), torch.full((7,), math.inf)))
    assert prob3.lower.dtype == F64 and bool(torch.isinf(prob3.lower).all())
    # clip uses the bounds
    xi = torch.linspace(-3, 3, T_SMALL * 7, dtype=F64).reshape(1, T_SMALL, 7)
    torch.testing.assert_close(prob.clip(xi), xi.clamp(-1.0, 2.0), rtol=0, atol=0)


@pytest.mark.parametrize("bounds, match", [
    ((torch.zeros(7, dtype=F64), torch.full((7,), -0.1, dtype=F64)), "lower"),
    ((torch.zeros(T_SMALL, 7, dtype=F64), torch.zeros(T_SMALL, 7, dtype=F64).index_fill_(1, torch.tensor([3]), -1.0)), "lower"),
    ((torch.zeros(6, dtype=F64), torch.ones(6, dtype=F64)), "bounds"),
    ((torch.zeros(T_SMALL + 1, 7, dtype=F64), torch.ones(T_SMALL + 1, 7, dtype=F64)), "bounds"),
    ((torch.full((7,), math.nan, dtype=F64), torch.ones(7, dtype=F64)), "bounds"),
    ("nonsense", "bounds"),
    ((torch.zeros(7, dtype=F64),), "bounds"),
    (3.0, "bounds"),
])
def test_bad_bounds(panda, bounds, match):
    with pytest.raises(ValueError, match=match):
        FinalConfiguration(panda, T=T_SMALL, bounds=bounds)


def test_equal_bounds_allowed(panda):
    z = torch.zeros(7, dtype=F64)
    prob = FinalConfiguration(panda, T=T_SMALL, bounds=(z, z))
    assert bool((prob.lower == prob.upper).all())


@pytest.mark.parametrize("kind", KINDS)
def test_initial_guess_inside_bounds(panda, kind):
    xi, p, ctx = make_data(panda, kind, 3, seed=8)
    prob = build(kind, panda, ctx=ctx, bounds="paper")
    xi0 = prob.initial_guess(p)
    assert xi0.shape == (3, T_SMALL, 7) and xi0.dtype == F64
    assert bool((xi0 >= prob.lower).all()) and bool((xi0 <= prob.upper).all())
    assert prob.check(xi0, p) == 3


# -- argument checks --------------------------------------------------------------------------

@pytest.mark.parametrize("kind", KINDS)
def test_check_bad_inputs(panda, kind):
    B = 7
    xi, p, ctx = make_data(panda, kind, B, seed=9)
    prob = build(kind, panda, ctx=ctx)
    m = prob.param_dim
    assert prob.check(xi, p) == B
    assert prob.check(xi) == B and prob.check(p=p) == B
    cases = [
        (xi[:, :-1], p, "xi"),                      # wrong T
        (torch.cat((xi, xi[:, :1]), 1), p, "xi"),   # wrong T
        (xi[..., :-1], p, "xi"),                    # wrong d
        (xi[0], p, "xi"),                           # no batch dimension
        (xi, p[:, :-1], "p"),                       # wrong m
        (xi, p[0], "p"),                            # no batch dimension
        (xi, p[:5], "p"),                           # batch mismatch
        (xi[:5], p, "p"),                           # batch mismatch
        (xi.clone().index_put_((torch.tensor(2), torch.tensor(1), torch.tensor(3)), torch.tensor(math.nan, dtype=F64)), p, "xi"),
        (xi, p.clone().index_put_((torch.tensor(4), torch.tensor(m - 1)), torch.tensor(math.nan, dtype=F64)), "p"),
        (xi, p.clone().fill_(math.inf), "p"),
        (xi.to(F32), p, "xi"),                      # wrong dtype
        (xi.numpy(), p, "xi"),                      # not a tensor
        (xi.to(torch.int64), p, "xi"),              # not floating point
    ]
    for bad_xi, bad_p, name in cases:
        with pytest.raises(ValueError, match=rf"^{name}:"):
            prob.check(bad_xi, bad_p)


@pytest.mark.parametrize("kind, name", [("B", "q_start"), ("B", "x_goal"), ("C", "x_start")])
def test_check_context_batch(panda, kind, name):
    B = 7
    xi, p, ctx = make_data(panda, kind, B, seed=11)
    ctx = {k: v[:1] for k, v in ctx.items()}
    ctx[name] = make_data(panda, kind, 3, seed=12)[2][name]
    prob = build(kind, panda, ctx=ctx)
    assert prob.batch_size == 3
    with pytest.raises(ValueError, match=rf"^{name}:"):
        prob.check(xi, p)
    assert prob.check(xi[:3], p[:3]) == 3
    with pytest.raises(ValueError, match=rf"^{name}:"):
        prob.check(xi[:1], p[:1])


def test_constructor_context_errors(panda):
    _, _, ctx = make_data(panda, "B", 5)
    with pytest.raises(ValueError, match="context"):
        ViaPoint(panda, q_start=ctx["q_start"][:3], x_goal=ctx["x_goal"], mid=MID, T=T_SMALL)
    with pytest.raises(ValueError, match="q_start"):
        ViaPoint(panda, q_start=ctx["q_start"][:, :6], x_goal=ctx["x_goal"], mid=MID, T=T_SMALL)
    with pytest.raises(ValueError, match="x_goal"):
        ViaPoint(panda, q_start=ctx["q_start"], x_goal=ctx["q_start"], mid=MID, T=T_SMALL)
    with pytest.raises(ValueError, match="x_goal"):
        ViaPoint(panda, q_start=ctx["q_start"], x_goal=ctx["x_goal"].clone().fill_(math.nan), mid=MID, T=T_SMALL)
    with pytest.raises(ValueError, match="x_start"):
        FinalPosition(panda, x_start=ctx["x_goal"][None], T=T_SMALL)
    with pytest.raises(ValueError, match="x_start"):
        FinalPosition(panda, x_start=ctx["x_goal"].to(F32), T=T_SMALL)


@pytest.mark.parametrize("T", [3, 0, -5, 6.0, "8"])
def test_constructor_bad_T(panda, T):
    ctx = {**make_data(panda, "B", 1)[2], **make_data(panda, "C", 1)[2]}
    with pytest.raises(ValueError, match="T"):
        FinalConfiguration(panda, T=T)
    with pytest.raises(ValueError, match="T"):
        FinalPosition(panda, x_start=ctx["x_start"], T=T)
    with pytest.raises(ValueError):
        ViaPoint(panda, q_start=ctx["q_start"], x_goal=ctx["x_goal"], mid=1, T=T)


def test_viapoint_string_T_raises_valueerror(panda):
    ctx = make_data(panda, "B", 1)[2]
    with pytest.raises(ValueError, match="T"):
        ViaPoint(panda, q_start=ctx["q_start"], x_goal=ctx["x_goal"], mid=1, T="8")


def test_constructor_T4_is_smallest(panda):
    prob = FinalConfiguration(panda, T=4)
    xi, p, _ = make_data(panda, "A", 2, T=4)
    assert prob.cost(xi, p).shape == (2,)


@pytest.mark.parametrize("mid", [T_SMALL, T_SMALL + 3, -1, 2.0, True, "3"])
def test_constructor_bad_mid(panda, mid):
    ctx = make_data(panda, "B", 1)[2]
    with pytest.raises(ValueError, match="mid"):
        ViaPoint(panda, q_start=ctx["q_start"], x_goal=ctx["x_goal"], mid=mid, T=T_SMALL)


@pytest.mark.parametrize("T", [4, 9, 50])
def test_the_via_way_point_defaults_to_the_middle(panda, T):
    ctx = make_data(panda, "B", 1)[2]
    assert ViaPoint(panda, q_start=ctx["q_start"], x_goal=ctx["x_goal"], T=T).mid == T // 2  # 25 at the paper's T


def test_constructor_mid_edges(panda):
    ctx = make_data(panda, "B", 1)[2]
    for mid in (0, T_SMALL - 1):
        prob = ViaPoint(panda, q_start=ctx["q_start"], x_goal=ctx["x_goal"], mid=mid, T=T_SMALL)
        xi = random_q(panda, (2, T_SMALL), 1)
        torch.testing.assert_close(prob.achieved(xi), panda.fk(xi[:, mid]).position, rtol=0, atol=1e-14)


@pytest.mark.parametrize("kind, keyword", [("A", "rho_x"), ("A", "rho_z"), ("B", "rho_q"), ("C", "rho_b"), ("C", "weight")])
def test_constructor_unknown_weight(panda, kind, keyword):
    ctx = {**make_data(panda, "B", 1)[2], **make_data(panda, "C", 1)[2]}
    with pytest.raises(ValueError, match=keyword):
        build(kind, panda, ctx=ctx, **{keyword: 1.0})


@pytest.mark.parametrize("kind", KINDS)
def test_constructor_unknown_preset(panda, kind):
    ctx = {**make_data(panda, "B", 1)[2], **make_data(panda, "C", 1)[2]}
    with pytest.raises(ValueError, match="preset"):
        build(kind, panda, ctx=ctx, preset="authors")


@pytest.mark.parametrize("value", [math.nan, math.inf, "10", torch.ones(2, dtype=F64), torch.tensor(1.0, dtype=F32)])
def test_constructor_bad_weight_value(panda, value):
    with pytest.raises(ValueError, match="rho_o"):
        FinalConfiguration(panda, T=T_SMALL, rho_o=value)


def test_constructor_bad_target(panda):
    with pytest.raises(ValueError, match="roll"):
        FinalConfiguration(panda, T=T_SMALL, roll=math.nan)
    with pytest.raises(ValueError, match="pitch"):
        FinalConfiguration(panda, T=T_SMALL, pitch=torch.zeros(3, dtype=F64))


# -- weights and targets as tensors ------------------------------------------------------------

@pytest.mark.parametrize("kind", KINDS)
def test_gradient_wrt_weights(panda, kind):
    B = 3
    xi, p, ctx = make_data(panda, kind, B, seed=13)
    w = {k: torch.tensor(v, dtype=F64, requires_grad=True) for k, v in PAPER[kind].items()}
    prob = build(kind, panda, ctx=ctx, **w)
    for k in w:
        assert prob.weights[k].requires_grad
    terms = prob.term_costs(xi, p)
    cost = prob.cost(xi, p).sum()
    grads = dict(zip(w, torch.autograd.grad(cost, list(w.values()))))
    plain = build(kind, panda, ctx=ctx).term_costs(xi, p)
    torch.testing.assert_close(grads["rho_o"], plain["orientation"].sum() / PAPER[kind]["rho_o"], rtol=1e-12, atol=0)
    torch.testing.assert_close(grads["rho_o"], terms["orientation"].detach().sum() / w["rho_o"].detach(),
                               rtol=1e-12, atol=0)
    if "rho_b" in w:
        anchors = terms["start"] + (terms["goal"] if kind == "A" else 0.0)
        torch.testing.assert_close(grads["rho_b"], anchors.detach().sum() / w["rho_b"].detach(), rtol=1e-12, atol=0)
    if "rho_x" in w:
        positions = terms["goal"] + (terms["via"] if kind == "B" else terms["start"])
        torch.testing.assert_close(grads["rho_x"], positions.detach().sum() / w["rho_x"].detach(), rtol=1e-12, atol=0)
    # smoothness: d/d rho_v = sum |D1 q|^2, etc. (hand-written differences)
    d1 = xi[:, 1:] - xi[:, :-1]
    d2 = xi[:, 2:] - 2 * xi[:, 1:-1] + xi[:, :-2]
    d3 = xi[:, 3:] - 3 * xi[:, 2:-1] + 3 * xi[:, 1:-2] - xi[:, :-3]
    for name, diff in (("rho_v", d1), ("rho_a", d2), ("rho_j", d3)):
        torch.testing.assert_close(grads[name], diff.square().sum(), rtol=1e-12, atol=0)
    # the problem's value does not change by making weights tensors
    torch.testing.assert_close(prob.cost(xi, p).detach(), sum(plain.values()), rtol=1e-14, atol=0)


def test_gradient_wrt_custom_rho_o(panda):
    xi, p, _ = make_data(panda, "A", 2, seed=14)
    rho_o = torch.tensor(10.0, dtype=F64, requires_grad=True)
    prob = FinalConfiguration(panda, T=T_SMALL, rho_o=rho_o)
    cost = prob.cost(xi, p).sum()
    (g,) = torch.autograd.grad(cost, rho_o)
    ref = reference_terms("A", panda, xi, p, {}, PAPER["A"], PAPER_ROLL_RAD, PAPER_PITCH_RAD)
    assert float(g) == pytest.approx(float(ref["orientation"].sum()) / 10.0, rel=1e-12)
    assert "weight:rho_o" in prob.tensors() and prob.tensors()["weight:rho_o"] is prob.weights["rho_o"]


def test_gradient_wrt_targets(panda):
    """Roll/pitch targets and the context (x_goal) as tensors requiring grad."""
    B = 3
    xi, p, ctx = make_data(panda, "B", B, seed=15)
    roll = torch.tensor(PAPER_ROLL_RAD, dtype=F64, requires_grad=True)
    pitch = torch.tensor(PAPER_PITCH_RAD, dtype=F64, requires_grad=True)
    x_goal = ctx["x_goal"].clone().requires_grad_(True)
    prob = ViaPoint(panda, q_start=ctx["q_start"], x_goal=x_goal, mid=MID, T=T_SMALL, roll=roll, pitch=pitch)
    g_roll, g_pitch, g_goal = torch.autograd.grad(prob.cost(xi, p).sum(), (roll, pitch, x_goal))
    rot = panda.fk(xi).rotation
    rolls = torch.atan2(rot[..., 2, 1], rot[..., 2, 2])
    pitches = -torch.asin(rot[..., 2, 0])
    rho_o, rho_x = 1000.0, 1000.0
    torch.testing.assert_close(g_roll, (-2 * rho_o * (rolls - PAPER_ROLL_RAD)).sum(), rtol=1e-10, atol=1e-9)
    torch.testing.assert_close(g_pitch, (-2 * rho_o * (pitches - PAPER_PITCH_RAD)).sum(), rtol=1e-10, atol=1e-9)
    x_last = panda.fk(xi[:, -1]).position
    torch.testing.assert_close(g_goal, -2 * rho_x * (x_last - ctx["x_goal"]), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kind", KINDS)
def test_light_waypoint_cost_equals_full_pose(panda, kind):
    # The cost reads only the rotations' last rows and the positions of the position terms'
    # way-points; the same terms from the full pose at every way-point agree, gradient included.
    xi, p, ctx = make_data(panda, kind, 5, seed=21)
    prob = build(kind, panda, ctx=ctx)
    x = xi.clone().requires_grad_(True)
    light = prob.waypoint_terms(x, p)
    pose = panda.fk(x)
    full = prob.pose_terms(pose.position, pose.rotation, p)
    assert list(light) == list(full)
    for name in full:
        torch.testing.assert_close(light[name], full[name], rtol=1e-14, atol=1e-14)
    g_light = torch.autograd.grad(sum(light.values()).sum(), x)[0]
    g_full = torch.autograd.grad(sum(full.values()).sum(), x)[0]
    torch.testing.assert_close(g_light, g_full, rtol=1e-12, atol=1e-12)


def test_overridden_pose_terms_get_the_full_pose(panda):
    # A subclass with its own pose terms sees every way-point's full pose.
    class YawToo(FinalConfiguration):
        def pose_terms(self, pos, rot, p):
            out = super().pose_terms(pos, rot, p)
            out["yaw"] = roll_pitch_yaw(rot)[..., 2].square().sum(-1)
            return out

    xi, p, _ = make_data(panda, "A", 3, seed=22)
    prob = YawToo(panda, T=T_SMALL)
    terms = prob.term_costs(xi, p)
    want = roll_pitch_yaw(panda.fk(xi).rotation)[..., 2].square().sum(-1)
    torch.testing.assert_close(terms["yaw"], want, rtol=0, atol=0)
    torch.testing.assert_close(prob.cost(xi, p), sum(terms.values()), rtol=1e-14, atol=0)


@pytest.mark.parametrize("robot", ["panda", None, 3.0])
def test_a_problem_built_without_a_robot_names_robot(robot):
    match = r"robot: expected a robot model such as robots.load\(name\)" + (r" \(robots.load\('panda'\)" if robot == "panda" else "")
    for make in (lambda: FinalConfiguration(robot, T=8),
                 lambda: FinalPosition(robot, x_start=torch.zeros(1, 3, dtype=F64), T=8),
                 lambda: ViaPoint(robot, q_start=torch.zeros(1, 7, dtype=F64), x_goal=torch.zeros(1, 3, dtype=F64), T=8)):
        with pytest.raises(TypeError, match=match):
            make()
