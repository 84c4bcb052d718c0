"""The misuse net: every public call, every tensor argument through {wrong type, wrong shape, NaN,
inf, wrong dtype, integer dtype, empty batch}, and the scalar arguments through wrong types and
values out of range.

Each case must end in one of the documented outcomes, never in a traceback from deep inside:

- a ``ValueError`` or ``TypeError`` whose message names the argument (``"xi0: expected ..."``,
  or, for a mismatch between two arguments, ``"... (that of xi0)"``);
- or, where the call documents it, a result: an empty batch gives an empty result, and
  :func:`torch_argmin.roll_pitch_yaw` propagates non-finite values as the functions of torch do.

A new public call belongs in ``CALLS``; its tensor arguments are then tried with every misuse.
"""
from __future__ import annotations

import re

import pytest
import torch

import robots
import torch_argmin as ta
from torch_argmin import tasks

F64 = torch.float64
T = 6


@pytest.fixture(scope="module")
def case(panda):
    """A via-point task on the Panda (T = 6) and its solution: the good arguments of every call."""
    q0 = tasks.reference_configuration(panda)[None]
    q1 = (q0 + 0.2).clamp(panda.lower, panda.upper)
    x_goal = panda.fk(q1).position
    line = tasks.straight_line(q0, q1, T)
    via = ta.ViaPoint(panda, q_start=q0, x_goal=x_goal, T=T)
    p = panda.fk(line[:, T // 2]).position + 0.02
    sol = ta.solve(via, p, line)
    assert sol.status == ["converged"]
    return dict(robot=panda, q0=q0, q1=q1, x_goal=x_goal, line=line, problem=via, p=p, xi=sol.xi)


# call -> (its tensor arguments, their good values from the case, the call given those values)
CALLS = {
    "solve": (("p", "xi0"), lambda c: (c["p"], c["line"]), lambda c, a: ta.solve(c["problem"], a["p"], a["xi0"])),
    "adapt": (("xi_prior", "p_prior", "p_target"), lambda c: (c["xi"], c["p"], c["p"] + 0.01),
              lambda c, a: ta.adapt(c["problem"], a["xi_prior"], a["p_prior"], a["p_target"])),
    "sensitivity": (("xi", "p"), lambda c: (c["xi"], c["p"]), lambda c, a: ta.sensitivity(c["problem"], a["xi"], a["p"])),
    "implicit_grad": (("xi", "p"), lambda c: (c["xi"], c["p"]),
                      lambda c, a: ta.implicit_grad(c["problem"], a["xi"], a["p"])),
    "ArgminLayer": (("p", "xi0"), lambda c: (c["p"], c["line"]),
                    lambda c, a: ta.ArgminLayer(c["problem"])(a["p"], a["xi0"])),
    "Replanner": (("xi", "p"), lambda c: (c["xi"], c["p"]), lambda c, a: ta.Replanner(c["problem"], a["xi"], a["p"])),
    "Replanner.update": (("p_new",), lambda c: (c["p"] + 0.01,),
                         lambda c, a: ta.Replanner(c["problem"], c["xi"], c["p"]).update(a["p_new"])),
    "roll_pitch_yaw": (("rotation",), lambda c: (c["robot"].fk(c["q0"]).rotation,),
                       lambda c, a: ta.roll_pitch_yaw(a["rotation"])),
    "ViaPoint": (("q_start", "x_goal"), lambda c: (c["q0"], c["x_goal"]),
                 lambda c, a: ta.ViaPoint(c["robot"], q_start=a["q_start"], x_goal=a["x_goal"], T=T)),
    "FinalPosition": (("x_start",), lambda c: (c["robot"].fk(c["q0"]).position,),
                      lambda c, a: ta.FinalPosition(c["robot"], x_start=a["x_start"], T=T)),
    "tasks.straight_line": (("q_start", "q_goal"), lambda c: (c["q0"], c["q1"]),
                            lambda c, a: tasks.straight_line(a["q_start"], a["q_goal"], T)),
    "tasks.orient": (("q", "x_target"), lambda c: (c["q0"], c["robot"].fk(c["q0"]).position),
                     lambda c, a: tasks.orient(c["robot"], a["q"], a["x_target"])),
    "tasks.reach": (("q", "x_target"), lambda c: (c["q0"], c["x_goal"]),
                    lambda c, a: tasks.reach(c["robot"], a["q"], a["x_target"])),
    "tasks.OrientationIK": (("q_ref",), lambda c: (c["q0"],), lambda c, a: tasks.OrientationIK(c["robot"], a["q_ref"])),
    "Robot.fk": (("q",), lambda c: (c["q0"],), lambda c, a: c["robot"].fk(a["q"])),
    "Robot.jacobian": (("q",), lambda c: (c["q0"],), lambda c, a: c["robot"].jacobian(a["q"])),
    "Robot.fk_second_order": (("q",), lambda c: (c["q0"],), lambda c, a: c["robot"].fk_second_order(a["q"])),
}


def _good(case, call) -> dict:
    names, values, _ = CALLS[call]
    return dict(zip(names, values(case)))


def _nan(t):
    t = t.clone()
    t.view(-1)[0] = float("nan")
    return t


def _inf(t):
    t = t.clone()
    t.view(-1)[0] = float("inf")
    return t


MISUSES = {
    "wrong type": lambda t: t.tolist(),
    "wrong shape": lambda t: t[..., None],
    "NaN": _nan,
    "inf": _inf,
    "wrong dtype": lambda t: t.float(),
    "integer dtype": lambda t: t.long(),
    "empty": lambda t: t[:0],
}
# where a result is the documented outcome instead of an error
ANSWERS = {
    ("roll_pitch_yaw", "NaN"), ("roll_pitch_yaw", "inf"),  # NaN in, NaN out (its docstring), as torch.atan2
    ("roll_pitch_yaw", "wrong dtype"),  # a float32 rotation has float32 angles: nothing to match it against
}


def _batch(result):
    """The leading size of a call's result (a tensor, a result object, a pose, a pair)."""
    if isinstance(result, tuple):
        result = result[0]
    for name in ("xi", "position", "q_ref"):
        if hasattr(result, name):
            result = getattr(result, name)
    return result.shape[0] if isinstance(result, torch.Tensor) else None


ROWS = [(call, arg, misuse) for call, (names, _, _) in CALLS.items() for arg in names for misuse in MISUSES]


@pytest.mark.parametrize("call,arg,misuse", ROWS, ids=[f"{c}-{a}-{m}" for c, a, m in ROWS])
def test_every_tensor_argument_misused(case, call, arg, misuse):
    run = CALLS[call][2]
    good = _good(case, call)
    bad = dict(good, **{arg: MISUSES[misuse](good[arg])})
    try:
        result = run(case, bad)
    except (ValueError, TypeError) as err:
        assert re.search(rf"\b{arg}\b", str(err)), f"the error does not name {arg}: {err}"
        return
    if misuse == "empty":  # an empty batch of one argument is a result only where it is the batch of all
        assert _batch(result) in (0, None) or len(good) > 1 and _batch(result) == 0, result
        return
    assert (call, misuse) in ANSWERS, f"{call} took {arg} with {misuse} without an error: {result!r}"
    if misuse in ("NaN", "inf"):
        assert not bool(torch.isfinite(result).all()) or misuse == "inf"


@pytest.mark.parametrize("call", list(CALLS))
def test_an_empty_batch_of_every_argument_gives_an_empty_result_or_names_one(case, call):
    run = CALLS[call][2]
    good = _good(case, call)
    if call in ("ViaPoint", "FinalPosition", "Replanner.update"):
        with pytest.raises(ValueError, match=rf"\b({'|'.join(good)})\b"):  # a context of >= 1; p_new: the stream's batch
            run(case, {k: v[:0] for k, v in good.items()})
        return
    result = run(case, {k: v[:0] for k, v in good.items()})
    assert _batch(result) == 0, (call, result)


SCALARS = [  # (call, argument, bad value, message)
    (lambda c, v: robots.load(v), "name", "no-such-arm", r"unknown robot 'no-such-arm'"),
    (lambda c, v: robots.load(v), "name", 3, r"unknown robot 3"),
    (lambda c, v: robots.load("panda", dtype=v), "dtype", torch.int64, r"^dtype: expected torch.float64"),
    (lambda c, v: robots.load("panda", dtype=v), "dtype", "float64", r"^dtype: expected"),
    (lambda c, v: robots.load("panda", ee_link=v), "ee_link", "no-such-link", r"^ee_link: expected a link of the URDF"),
    (lambda c, v: c["robot"].fk(c["q0"], backend=v), "backend", "x", r"^backend: expected 'fast' or 'pk'"),
    *[(lambda c, v: ta.FinalConfiguration(c["robot"], T=v), "T", v, r"^T: expected an int >= 4")
      for v in (3, 0, "5", 2.5, True)],
    (lambda c, v: ta.FinalConfiguration(c["robot"], preset=v), "preset", "x", r"^preset: expected 'paper'"),
    (lambda c, v: ta.FinalConfiguration(c["robot"], bounds=v), "bounds", "x", r"^bounds: expected 'urdf', 'paper'"),
    (lambda c, v: ta.FinalConfiguration(c["robot"], roll=v), "roll", float("nan"), r"^roll: expected a finite number"),
    (lambda c, v: ta.FinalConfiguration(c["robot"], rho_v=v), "rho_v", -1.0, r"^rho_v: expected a weight >= 0"),
    (lambda c, v: ta.FinalConfiguration(c["robot"], rho_v=v), "rho_v", "1", r"^rho_v: expected a finite number"),
    (lambda c, v: ta.FinalConfiguration(c["robot"], rho_q=v), "rho_q", 1.0, r"^rho_q: not a weight of this problem"),
    (lambda c, v: ta.FinalConfiguration(v), "robot", "panda", r"^robot: .*robots.load"),
    (lambda c, v: ta.ViaPoint(c["robot"], c["q0"], c["x_goal"], mid=v, T=T), "mid", T, r"^mid: expected a way-point index"),
    (lambda c, v: ta.ViaPoint(c["robot"], c["q0"], c["x_goal"], mid=v, T=T), "mid", -1, r"^mid: expected a way-point index"),
    (lambda c, v: tasks.straight_line(c["q0"], c["q1"], v), "T", 1, r"^T: expected an int >= 2"),
    (lambda c, v: tasks.straight_line(c["q0"], c["q1"], v), "T", "6", r"^T: expected an int >= 2"),
    (lambda c, v: tasks.reach(c["robot"], c["q0"], c["x_goal"], step=v), "step", 0.0, r"^step: expected a length > 0"),
    (lambda c, v: tasks.reach(c["robot"], c["q0"], c["x_goal"], step=v), "step", "0.1", r"^step: expected"),
    (lambda c, v: tasks.orient(v, c["q0"]), "robot", None, r"^robot: expected a robot model"),
    (lambda c, v: tasks.orient(c["robot"], c["q0"], tol=v), "tol", -1.0, r"^tol: expected a finite number >= 0"),
    (lambda c, v: ta.Replanner(c["problem"], c["xi"], c["p"], method=v), "method", "fast", r"^method: expected one of"),
    (lambda c, v: ta.Replanner(c["problem"], c["xi"], c["p"], method="damped", correct_every=v), "correct_every", -1,
     r"^correct_every: expected an int >= 0"),
    (lambda c, v: ta.Replanner(c["problem"], c["xi"], c["p"], method="damped", etass=v), "etass", (0.5,),
     r"^etass: not an option"),
    (lambda c, v: ta.adapt(c["problem"], c["xi"], c["p"], c["p"], variant=v), "variant", "best", r"^variant: expected one of"),
    (lambda c, v: ta.sensitivity(c["problem"], c["xi"], c["p"], bounds=v), "bounds", "all", r"^bounds: expected one of"),
    (lambda c, v: ta.solve(v, c["p"], c["line"]), "problem", object(), r"^problem: expected an object with cost"),
]


def _id(arg, value) -> str:
    """A test id the same in every process (no object addresses: the workers must agree)."""
    shown = repr(value) if isinstance(value, (int, float, str, tuple, type(None), torch.dtype)) else type(value).__name__
    return f"{arg}={shown}"


@pytest.mark.parametrize("call,arg,value,match", SCALARS, ids=[_id(a, v) for _, a, v, _ in SCALARS])
def test_every_scalar_argument_misused(case, call, arg, value, match):
    with pytest.raises((ValueError, TypeError), match=match):
        call(case, value)
