"""Helpers shared by the test files: the library's problems built from the library alone, and a
folder computed once per test run.

Only ``torch_argmin`` (its task helpers in :mod:`torch_argmin.tasks` and the trajectory problems)
and ``robots`` are used here: the library's tests build their problems without the ``experiments``
package (whose tests, in ``tests/experiments_tests/``, may use it).

- :func:`random_configurations`: configurations around the middle of the joint range;
- :func:`oriented_configurations`: random configurations moved onto the paper's target roll/pitch;
- :func:`build`: a benchmark problem between two batches of configurations, its parameter and the
  straight line between them;
- :class:`LeastSquares`: a generic (autograd) box-constrained nonlinear least-squares problem;
- :func:`shared_folder`: a folder computed once per test run for all pytest-xdist workers (for
  session fixtures that several test files share).
"""
from __future__ import annotations

import os
import shutil

import torch
from filelock import FileLock

from torch_argmin import roll_pitch_yaw, tasks
from torch_argmin.tasks import orient
from torch_argmin.trajectory import PAPER_PITCH as PITCH_D
from torch_argmin.trajectory import PAPER_ROLL as ROLL_D
from torch_argmin.trajectory import FinalConfiguration, FinalPosition, ViaPoint

F64 = torch.float64
BENCHMARKS = ("final-configuration", "via-point", "final-position")


def random_configurations(robot, n: int, generator: torch.Generator | None = None, spread: float = 0.35):
    """``(n, dof)`` configurations around the middle of the joint range (``spread`` of its width),
    uniform, in the robot's dtype."""
    mid = 0.5 * (robot.lower + robot.upper)
    u = torch.rand(n, robot.dof, generator=generator, dtype=robot.dtype).to(robot.device)
    return mid + spread * (robot.upper - robot.lower) * (u - 0.5)


def oriented_configurations(robot, n, seed, spread=0.5, pool=4000, window=0.6):
    """``(n, d)`` configurations on the paper's target roll/pitch: random ones in the middle of the
    joint range whose roll/pitch are within ``window`` rad of the targets (rejection from a random
    pool), then moved exactly onto them by a small IK solve."""
    lo, hi = robot.lower, robot.upper
    g = torch.Generator().manual_seed(seed)
    q = 0.5 * (lo + hi) + spread * (hi - lo) * (torch.rand(pool, robot.dof, generator=g, dtype=lo.dtype) - 0.5)
    rpy = roll_pitch_yaw(robot.fk(q).rotation)
    keep = ((rpy[:, 0] - ROLL_D).abs() < window) & ((rpy[:, 1] - PITCH_D).abs() < window)
    assert int(keep.sum()) >= n, "not enough configurations near the target orientation"
    q, res = orient(robot, q[keep][:n])
    assert bool(res.converged.all()), res.status
    return q


def build(name, robot, q0, q1, T, bounds="urdf", **kwargs):
    """``(problem, p, xi0)`` of benchmark ``name`` between start ``q0 (B, d)`` and goal ``q1 (B, d)``
    (in the robot's dtype), ``kwargs`` the problem's options (weights, ``roll``/``pitch``, ...):

    - final configuration: ``p = (q0, q1)``;
    - via point: the context is ``q0`` and the goal's end-effector position, ``p`` the end-effector
      position of the line's via way-point moved 3 cm off it;
    - final position: the context is the start's end-effector position, ``p`` the goal's.

    An arm with a task orientation (``torch_argmin.tasks``) is held at it unless ``roll`` or
    ``pitch`` is given. ``xi0`` is the straight line from ``q0`` to ``q1`` (clipped by the solver)."""
    if name not in BENCHMARKS:
        raise ValueError(f"name: expected one of {list(BENCHMARKS)}, got {name!r}")
    if "roll" not in kwargs and "pitch" not in kwargs and getattr(robot, "name", None) in tasks.REFERENCE_CONFIGURATIONS:
        kwargs["roll"], kwargs["pitch"] = tasks.task_orientation(robot)
    line = tasks.straight_line(q0, q1, T)
    if name == "final-configuration":
        return FinalConfiguration(robot, T=T, bounds=bounds, **kwargs), torch.cat((q0, q1), 1), line
    if name == "via-point":
        prob = ViaPoint(robot, q_start=q0, x_goal=robot.fk(q1).position, T=T, bounds=bounds, **kwargs)
        return prob, robot.fk(line[:, prob.mid]).position + 0.03, line
    prob = FinalPosition(robot, x_start=robot.fk(q0).position, T=T, bounds=bounds, **kwargs)
    return prob, robot.fk(q1).position, line


class LeastSquares:
    """``f(xi, p) = |tanh(xi A^T) - p|^2 + lam |xi|^2`` within ``[-0.5, 0.5]``; ``xi (B, n)``, ``p (B, n)``:
    a user's problem without derivatives of its own (the generic, autograd path)."""

    def __init__(self, n: int, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.A = torch.randn(n, n, generator=g, dtype=F64) * (2.0 / n ** 0.5)
        self.lam = torch.tensor(0.05, dtype=F64)
        self.lower, self.upper = -0.5, 0.5

    def cost(self, xi, p):
        return ((torch.tanh(xi @ self.A.T) - p) ** 2).sum(-1) + self.lam * (xi ** 2).sum(-1)

    def initial_guess(self, p):
        return torch.zeros(p.shape[0], self.A.shape[0], dtype=p.dtype, device=p.device)


def shared_folder(tmp_path_factory, name: str, fill):
    """The folder ``name``, filled by ``fill(folder)`` once per test run: the first pytest-xdist
    worker to ask fills it (the others wait for it, under a file lock) and every worker gets the same
    folder. Without workers (``-n 0``), a fresh temporary folder filled at once. Users read it,
    never change it (copy it first)."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        folder = tmp_path_factory.mktemp(name)
        fill(folder)
        return folder
    folder = tmp_path_factory.getbasetemp().parent / name  # the run's temporary folder, shared by its workers
    with FileLock(str(folder) + ".lock"):
        if not (folder / ".done").is_file():
            if folder.exists():  # a worker that failed to fill it
                shutil.rmtree(folder)
            folder.mkdir()
            fill(folder)
            (folder / ".done").touch()
    return folder


class UnitBoxQuadratic:
    """``f = 0.5 |xi - p|^2`` over ``xi (B, 2)`` in ``[0, 1]^2``; ``achieved(xi) = xi``: the
    smallest user problem (no check, take or derivatives of its own)."""

    lower, upper = torch.zeros(2, dtype=torch.float64), torch.ones(2, dtype=torch.float64)

    def cost(self, xi, p):
        return 0.5 * (xi - p).square().sum(-1)

    def achieved(self, xi):
        return xi.clone()
