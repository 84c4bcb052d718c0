"""One registry for the experiments: the benchmarks, the methods, how a problem is built from a
task, where a problem's parameter holds the task's target (:func:`target`, asked of the problem),
and the paper's reported figures (the arms' task orientations and the straight-line start are the
library's: :mod:`torch_argmin.tasks`).

The runner, the report, the figures, the benchmarks, the learning examples and the tests all read
these names from here, so a method or a benchmark is defined once.
"""
from __future__ import annotations

import torch

from torch_argmin import tasks
from torch_argmin.adapt import VARIANTS
from torch_argmin.trajectory import FinalConfiguration, FinalPosition, ViaPoint

from .obstacle_task import ViaPointObstacle, beside

# benchmark -> its problem class and the names of its context, each computed from a task's start
# and goal configurations by _CONTEXT; (A) final-configuration, (B) via-point, (C) final-position,
# and ours, (B) around a sphere obstacle (experiments.obstacle_task; p = (obstacle centre, via point))
PROBLEMS = {
    "final-configuration": (FinalConfiguration, ()),
    "via-point": (ViaPoint, ("q_start", "x_goal")),
    "final-position": (FinalPosition, ("x_start",)),
    "via-point-obstacle": (ViaPointObstacle, ("q_start", "x_goal")),
}
OBSTACLES = ("via-point-obstacle",)  # the benchmarks with obstacles (their metrics add the clearance)
BENCHMARKS = tuple(PROBLEMS)
_CONTEXT = {  # a context entry of the task from q_start to q_goal
    "q_start": lambda robot, q_start, q_goal: q_start,
    "x_goal": lambda robot, q_start, q_goal: robot.fk(q_goal).position,
    "x_start": lambda robot, q_start, q_goal: robot.fk(q_start).position,
}
# how the authors' code measured each benchmark's task residual: "largest" the largest difference
# of the target's coordinates (joints (A), metres (B)), "distance" (no other form in their code)
# the end-effector distance, as ours (see metrics.residual_authors)
AUTHORS_RESIDUAL = {"final-configuration": "largest", "via-point": "largest", "final-position": "distance",
                    "via-point-obstacle": "largest"}

# name -> adapt() options: each of torch_argmin.adapt.VARIANTS as "alg1-<variant>" ("alg1-paper": the
# paper's algorithm as the authors ran it; "alg1-exact": our exact adaptation)
METHODS = {f"alg1-{v}": dict(variant=v) for v in VARIANTS}
FAITHFUL = "alg1-paper"
EXACT = "alg1-exact"

PAPER = {  # Table I of the paper (JAX on an RTX 2080, one perturbation at a time)
    "final-configuration": dict(slsqp_s=43.91, alg1_s=0.039, orientation=100.0, residual=97.05),
    "via-point": dict(slsqp_s=53.05, alg1_s=0.09, orientation=100.0, residual=62.50),
    "final-position": dict(slsqp_s=35.91, alg1_s=0.18, orientation=69.41, residual=82.94),
    "via-point-obstacle": None,  # (not in the paper)
}


ARMS = tuple(tasks.REFERENCE_CONFIGURATIONS)  # the arms with a task orientation (torch_argmin.tasks)


def bounds(robot) -> str:
    """The joint bounds of the benchmarks: the paper's for the Panda, the URDF's otherwise."""
    return "paper" if getattr(robot, "name", None) == "panda" else "urdf"


def check_benchmark(benchmark: str) -> str:
    if benchmark not in BENCHMARKS:
        raise ValueError(f"benchmark: expected one of {list(BENCHMARKS)}, got {benchmark!r}")
    return benchmark


def benchmark_of(problem) -> str:
    """The benchmark whose problem class ``problem`` is an instance of (its own class first: the
    obstacle benchmark's is a ``ViaPoint``)."""
    for name, (cls, _) in PROBLEMS.items():
        if type(problem) is cls:
            return name
    for name, (cls, _) in PROBLEMS.items():
        if isinstance(problem, cls):
            return name
    raise ValueError(f"problem: expected a problem of one of the benchmarks {list(BENCHMARKS)} "
                     f"({', '.join(c.__name__ for c, _ in PROBLEMS.values())}), got {type(problem).__name__}")


def target_is_configuration(problem) -> bool:
    """Whether the task's target in ``problem``'s parameter (:func:`target`) is a configuration
    ((A): the goal ``q_m``) rather than an end-effector position ((B), (C))."""
    kind, _ = problem.kernel_achieved()[-1]
    return int(kind) == 0


def target(problem, p: torch.Tensor) -> torch.Tensor:
    """The task's target in a parameter ``p (B, m)`` of ``problem``, what a perturbation moves:
    the last block of the parameter as ``problem.kernel_achieved()`` lays out
    :meth:`~torch_argmin.trajectory.TrajectoryProblem.achieved`: (A) the goal configuration
    ``q_m (B, d)``, (B) the via point, (C) the goal position ``(B, 3)``."""
    width = problem.dof if target_is_configuration(problem) else 3
    return p[:, p.shape[1] - width:]


def target_position(problem, p: torch.Tensor) -> torch.Tensor:
    """The end-effector position ``(B, 3)`` of the task's target in ``p (B, m)`` (:func:`target`):
    the forward kinematics of a configuration (A), the point itself (B, C)."""
    t = target(problem, p)
    return problem.robot.fk(t).position if target_is_configuration(problem) else t


def context_problem(benchmark: str, robot, T: int, bounds, context: dict, **kwargs):
    """The benchmark's problem from its context tensors: (A) none, (B) ``q_start (B|1, d)`` and
    ``x_goal (B|1, 3)`` (the via way-point ``problem.mid``: ViaPoint's default ``T // 2`` unless
    ``mid`` is given), (C) ``x_start``. ``kwargs``: weights and other options of the problem class."""
    cls, names = PROBLEMS[check_benchmark(benchmark)]
    if "roll" not in kwargs and "pitch" not in kwargs and getattr(robot, "name", None) in ARMS:
        kwargs["roll"], kwargs["pitch"] = tasks.task_orientation(robot)  # (the problems' default: the paper's)
    return cls(robot, T=T, bounds=bounds, **{name: context[name] for name in names}, **kwargs)


def task_problem(benchmark: str, robot, q_start: torch.Tensor, q_goal: torch.Tensor, T: int,
                 bounds="urdf", **kwargs):
    """The benchmark's problem for the task from ``q_start (B, d)`` to ``q_goal (B, d)``:
    ``(problem, p (B, m), straight line (B, T, d), context)``.

    (A) no context; (B) the context is ``q_start`` and the goal's end-effector position; (C) the
    start's end-effector position. ``p`` is what the straight line achieves
    (``problem.achieved``), its ends exactly ``q_start`` and ``q_goal``: (A) ``(q_start,
    q_goal)``, (B) the end-effector position of its via way-point ``problem.mid``, (C) the goal's;
    the obstacle benchmark: ``(an obstacle centre beside the line, the via point)``."""
    check_benchmark(benchmark)
    line = tasks.straight_line(q_start, q_goal, T)
    ctx = {name: _CONTEXT[name](robot, q_start, q_goal) for name in PROBLEMS[benchmark][1]}
    problem = context_problem(benchmark, robot, T, bounds, ctx, **kwargs)
    ends = line.clone()  # (the line's last way-point is q_goal up to rounding)
    ends[:, 0], ends[:, -1] = q_start, q_goal
    p = problem.achieved(ends)
    if benchmark in OBSTACLES:  # the obstacle beside the straight line (the data sets place it from the prior)
        p[:, :3] = beside(problem, line, p[:, 3:])
    return problem, p, line, ctx


def ipopt_available() -> bool:
    """Whether CasADi (the ``baselines`` extra) is installed for the IPOPT re-solves."""
    import importlib.util

    return importlib.util.find_spec("casadi") is not None
