"""Tests of ``experiments.registry``: the benchmarks' problems take each arm's task orientation
(``torch_argmin.tasks``) and its bounds (the paper's for the Panda, the URDF's otherwise).
"""
from __future__ import annotations

from experiments import registry


def test_every_arm_gets_its_task_orientation_and_bounds():
    # the benchmarks' problems take each arm's task orientation (torch_argmin.tasks) and its
    # bounds: the paper's for the Panda, the URDF's otherwise
    import robots
    from torch_argmin import tasks

    assert registry.bounds(robots.load("panda")) == "paper"
    for name in registry.ARMS:
        robot = robots.load(name)
        prob = registry.context_problem("final-configuration", robot, 8, registry.bounds(robot), {})
        assert (float(prob.roll), float(prob.pitch)) == tasks.task_orientation(robot)
        assert name == "panda" or registry.bounds(robot) == "urdf"
