"""One registry for the experiments: the benchmarks, the methods, how a problem is built from a
task, and the paper's reported figures (the arms' task orientations and the straight-line start
are the library's: :mod:`torch_argmin.tasks`).

The runner, the report, the figures, the benchmarks, the learning examples and the tests all read
these names from here, so a method or a benchmark is defined once.
"""
from __future__ import annotations

import torch

from torch_argmin import tasks
from torch_argmin.adapt import VARIANTS
from torch_argmin.trajectory import FinalConfiguration, FinalPosition, ViaPoint

BENCHMARKS = ("final-configuration", "via-point", "final-position")

# name -> adapt() options: each of torch_argmin.adapt.VARIANTS as "alg1-<variant>" ("alg1-paper": the
# paper's algorithm as the authors ran it; "alg1-exact": our exact adaptation)
METHODS = {f"alg1-{v}": dict(variant=v) for v in VARIANTS}
FAITHFUL = "alg1-paper"
EXACT = "alg1-exact"

PAPER = {  # Table I of the paper (JAX on an RTX 2080, one perturbation at a time)
    "final-configuration": dict(slsqp_s=43.91, alg1_s=0.039, orientation=100.0, residual=97.05),
    "via-point": dict(slsqp_s=53.05, alg1_s=0.09, orientation=100.0, residual=62.50),
    "final-position": dict(slsqp_s=35.91, alg1_s=0.18, orientation=69.41, residual=82.94),
}


ARMS = tuple(tasks.REFERENCE_CONFIGURATIONS)  # the arms with a task orientation (torch_argmin.tasks)


def bounds(robot) -> str:
    """The joint bounds of the benchmarks: the paper's for the Panda, the URDF's otherwise."""
    return "paper" if getattr(robot, "name", None) == "panda" else "urdf"


def check_benchmark(benchmark: str) -> str:
    if benchmark not in BENCHMARKS:
        raise ValueError(f"benchmark: expected one of {list(BENCHMARKS)}, got {benchmark!r}")
    return benchmark


def context_problem(benchmark: str, robot, T: int, bounds, context: dict, **kwargs):
    """The benchmark's problem from its context tensors: (A) none, (B) ``q_start (B|1, d)`` and
    ``x_goal (B|1, 3)`` (via way-point ``T // 2`` unless ``mid`` is given: ViaPoint's default), (C) ``x_start``.
    ``kwargs``: weights and other options of the problem class."""
    check_benchmark(benchmark)
    if "roll" not in kwargs and "pitch" not in kwargs and getattr(robot, "name", None) in ARMS:
        kwargs["roll"], kwargs["pitch"] = tasks.task_orientation(robot)  # (the problems' default: the paper's)
    if benchmark == "final-configuration":
        return FinalConfiguration(robot, T=T, bounds=bounds, **kwargs)
    if benchmark == "via-point":
        return ViaPoint(robot, q_start=context["q_start"], x_goal=context["x_goal"], T=T, bounds=bounds, **kwargs)
    return FinalPosition(robot, x_start=context["x_start"], T=T, bounds=bounds, **kwargs)


def task_problem(benchmark: str, robot, q_start: torch.Tensor, q_goal: torch.Tensor, T: int,
                 bounds="urdf", **kwargs):
    """The benchmark's problem for the task from ``q_start (B, d)`` to ``q_goal (B, d)``:
    ``(problem, p (B, m), straight line (B, T, d), context)``.

    (A) ``p = (q_start, q_goal)``; (B) the context is ``q_start`` and the goal's end-effector
    position, ``p`` the end-effector position of the line's via way-point; (C) the context is the
    start's end-effector position, ``p`` the goal's."""
    check_benchmark(benchmark)
    line = tasks.straight_line(q_start, q_goal, T)
    if benchmark == "final-configuration":
        ctx = {}
    elif benchmark == "via-point":
        ctx = {"q_start": q_start, "x_goal": robot.fk(q_goal).position}
    else:
        ctx = {"x_start": robot.fk(q_start).position}
    problem = context_problem(benchmark, robot, T, bounds, ctx, **kwargs)
    if benchmark == "final-configuration":
        p = torch.cat((q_start, q_goal), 1)
    else:  # what the line achieves: its via way-point's position (B), its last way-point's (C)
        p = robot.fk(line[:, problem.mid]).position if benchmark == "via-point" else robot.fk(q_goal).position
    return problem, p, line, ctx


def ipopt_available() -> bool:
    """Whether CasADi (the ``baselines`` extra) is installed for the IPOPT re-solves."""
    import importlib.util

    return importlib.util.find_spec("casadi") is not None
