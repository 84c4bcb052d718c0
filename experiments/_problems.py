"""Small helpers to build the paper's problems around random feasible configurations.

Used by benchmarks and tests that need realistic Panda problems quickly; the reproduction's
data sets (with IK onto the target orientation and saved files) live in ``experiments.datasets``.
"""
from __future__ import annotations

import torch

from . import registry

BENCHMARKS = registry.BENCHMARKS


def random_configurations(robot, n: int, generator: torch.Generator | None = None, spread: float = 0.35):
    """``(n, dof)`` configurations around the middle of the joint range (``spread`` of its width)."""
    mid = 0.5 * (robot.lower + robot.upper)
    u = torch.rand(n, robot.dof, generator=generator, dtype=robot.dtype).to(robot.device)
    return mid + spread * (robot.upper - robot.lower) * (u - 0.5)


def make_problem(name: str, robot, batch: int, seed: int = 0, T: int = 50, orient: bool = True,
                 **kwargs):
    """A batch of problems of benchmark ``name`` with their parameters and a solver start.

    Start and goal configurations are random, moved onto the paper's target roll/pitch by a small
    IK solve (``orient=True``) so that the orientation term is far from its +-pi wrap.
    Returns ``(problem, p (B, m), xi0 (B, T, d))``.
    """
    g = torch.Generator().manual_seed(seed)
    q0 = random_configurations(robot, batch, g)
    q1 = random_configurations(robot, batch, g)
    if orient:
        from torch_argmin.tasks import orient as _orient

        q01, _ = _orient(robot, torch.cat((q0, q1)), tol=1e-6, max_iters=60)
        q0, q1 = q01[:batch], q01[batch:]
    prob, p, line, _ = registry.task_problem(name, robot, q0, q1, T, **kwargs)
    return prob, p, prob.clip(line)  # the straight line in the bounds (as it is when its ends are)
