"""One registry for the experiments: the benchmarks, the methods, how a problem is built from a
task, the straight-line start, and the paper's reported figures.

The runner, the report, the figures, the benchmarks, the learning examples and the tests all read
these names from here, so a method or a benchmark is defined once.
"""
from __future__ import annotations

import torch

from torch_argmin.orientation import roll_pitch
from torch_argmin.trajectory import PAPER_PITCH, PAPER_ROLL, FinalConfiguration, FinalPosition, ViaPoint

BENCHMARKS = ("final-configuration", "via-point", "final-position")

METHODS = {  # name -> adapt() options; "alg1-paper" is the paper's algorithm as the authors ran it
    "alg1-paper": dict(select="min-cost", bounds="ignore", polish=0, linear_solver="lu"),
    "alg1-damped": dict(select="min-cost", bounds="ignore", polish=0, linear_solver="damped"),
    "alg1-active": dict(select="min-cost", bounds="active", polish=0, linear_solver="damped"),
    "alg1-active-polish1": dict(select="min-cost", bounds="active", polish=1, linear_solver="damped"),
    # ours, faster line search: the largest eta that lowers the cost, tried from the largest down
    "alg1-active-maxeta": dict(select="max-eta", bounds="active", polish=0, linear_solver="damped"),
    # our exact adaptation: one bound-aware predictor step (Algorithm 1's direction and its 20-eta
    # line search), then Newton steps until each problem converges; more predictor steps cost more
    # than the Newton iterations they save (measured: docs/design.md, section 5)
    "alg1-exact": dict(select="min-cost", bounds="active", max_iters=1, polish="converge", linear_solver="damped"),
}
FAITHFUL = "alg1-paper"
EXACT = "alg1-exact"

PAPER = {  # Table I of the paper (JAX on an RTX 2080, one perturbation at a time)
    "final-configuration": dict(slsqp_s=43.91, alg1_s=0.039, orientation=100.0, residual=97.05),
    "via-point": dict(slsqp_s=53.05, alg1_s=0.09, orientation=100.0, residual=62.50),
    "final-position": dict(slsqp_s=35.91, alg1_s=0.18, orientation=69.41, residual=82.94),
}


# The task orientation of each arm: the roll/pitch its end link has at a reference configuration
# (joint angles in rad, in the URDF's joint order). The Panda's is the paper's (roll -87.2 deg,
# pitch -41 deg). For the other arms the reference configurations were chosen, once, as
# comfortable configurations (inside the joint limits by 15 degrees, the end effector at 35-80 %
# of the arm's reach and above the base) whose tool is tilted as in the paper's task; their
# roll/pitch (the arm's target) differ from the paper's by up to 3.4 degrees.
REFERENCE_CONFIGURATIONS = {
    "ur3": (-0.90, -2.48, -0.82, 0.13, -2.30, -0.76),
    "ur5": (-0.90, -2.48, -0.82, 0.13, -2.30, -0.76),
    "ur10": (-1.18, -2.07, 1.38, -2.16, 0.20, -0.98),
    "xarm7": (-0.94, 0.37, -1.39, 1.83, 2.48, -0.31, -1.30),
    "kinova": (2.28, 2.33, 2.07, 1.11, 3.81, 1.15),
    "z1": (-1.03, 1.16, -1.28, -0.62, 0.39, -1.25),
}


def orientation(robot) -> tuple:
    """The task's target ``(roll, pitch)`` (rad) for ``robot``: the paper's for the Panda, else the
    roll/pitch of its end link at :data:`REFERENCE_CONFIGURATIONS`."""
    name = getattr(robot, "name", None)
    if name == "panda":
        return PAPER_ROLL, PAPER_PITCH
    if name not in REFERENCE_CONFIGURATIONS:
        raise ValueError(f"robot: expected one of {['panda', *REFERENCE_CONFIGURATIONS]} (an arm with a "
                         f"reference configuration for its task orientation), got {name!r}")
    q = torch.tensor(REFERENCE_CONFIGURATIONS[name], dtype=robot.dtype, device=robot.device)
    roll, pitch = roll_pitch(robot.fk(q).rotation[2])
    return float(roll), float(pitch)


def bounds(robot) -> str:
    """The joint bounds of the benchmarks: the paper's for the Panda, the URDF's otherwise."""
    return "paper" if getattr(robot, "name", None) == "panda" else "urdf"


def check_benchmark(benchmark: str) -> str:
    if benchmark not in BENCHMARKS:
        raise ValueError(f"benchmark: expected one of {list(BENCHMARKS)}, got {benchmark!r}")
    return benchmark


def context_problem(benchmark: str, robot, T: int, bounds, context: dict, **kwargs):
    """The benchmark's problem from its context tensors: (A) none, (B) ``q_start (B|1, d)`` and
    ``x_goal (B|1, 3)`` (via way-point ``T // 2`` unless ``mid`` is given), (C) ``x_start``.
    ``kwargs``: weights and other options of the problem class."""
    check_benchmark(benchmark)
    if "roll" not in kwargs and "pitch" not in kwargs and getattr(robot, "name", None) in REFERENCE_CONFIGURATIONS:
        kwargs["roll"], kwargs["pitch"] = orientation(robot)  # (the problems' default: the paper's)
    if benchmark == "final-configuration":
        return FinalConfiguration(robot, T=T, bounds=bounds, **kwargs)
    if benchmark == "via-point":
        mid = kwargs.pop("mid", T // 2)
        return ViaPoint(robot, q_start=context["q_start"], x_goal=context["x_goal"], mid=mid, T=T,
                        bounds=bounds, **kwargs)
    return FinalPosition(robot, x_start=context["x_start"], T=T, bounds=bounds, **kwargs)


def straight_line(q_start: torch.Tensor, q_goal: torch.Tensor, T: int) -> torch.Tensor:
    """The straight line in joint space from ``q_start (B, d)`` to ``q_goal (B, d)``: ``(B, T, d)``
    (every solver's start for a prior; clipped into the bounds by the solver)."""
    s = torch.linspace(0.0, 1.0, T, dtype=q_start.dtype, device=q_start.device)[None, :, None]
    return q_start[:, None] + s * (q_goal - q_start)[:, None]


def task_problem(benchmark: str, robot, q_start: torch.Tensor, q_goal: torch.Tensor, T: int,
                 bounds="urdf", **kwargs):
    """The benchmark's problem for the task from ``q_start (B, d)`` to ``q_goal (B, d)``:
    ``(problem, p (B, m), straight line (B, T, d), context)``.

    (A) ``p = (q_start, q_goal)``; (B) the context is ``q_start`` and the goal's end-effector
    position, ``p`` the end-effector position of the line's via way-point; (C) the context is the
    start's end-effector position, ``p`` the goal's."""
    check_benchmark(benchmark)
    line = straight_line(q_start, q_goal, T)
    if benchmark == "final-configuration":
        ctx, p = {}, torch.cat((q_start, q_goal), 1)
    elif benchmark == "via-point":
        ctx = {"q_start": q_start, "x_goal": robot.fk(q_goal).position}
        p = robot.fk(line[:, kwargs.get("mid", T // 2)]).position
    else:
        ctx, p = {"x_start": robot.fk(q_start).position}, robot.fk(q_goal).position
    return context_problem(benchmark, robot, T, bounds, ctx, **kwargs), p, line, ctx


def ipopt_available() -> bool:
    """Whether CasADi (the ``baselines`` extra) is installed for the IPOPT re-solves."""
    import importlib.util

    return importlib.util.find_spec("casadi") is not None
