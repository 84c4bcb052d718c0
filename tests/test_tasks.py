"""The task helpers (torch_argmin.tasks): each arm's task orientation and reference configuration,
the IK onto that orientation, the stepwise reach, the straight line."""
from __future__ import annotations

import math

import pytest
import torch

import robots
from torch_argmin import tasks
from torch_argmin.orientation import roll_pitch
from torch_argmin.trajectory import PAPER_PITCH, PAPER_ROLL

F64 = torch.float64
INSIDE = math.radians(15.0)  # the reference configurations' distance to the joint limits


def _roll_pitch(robot, q):
    roll, pitch = roll_pitch(robot.fk(q).rotation[..., 2, :])
    return roll, pitch


@pytest.mark.parametrize("name", list(tasks.REFERENCE_CONFIGURATIONS))
def test_every_arm_has_a_reference_configuration_at_its_task_orientation(name):
    robot = robots.load(name)
    q = tasks.reference_configuration(robot)
    assert q.shape == (robot.dof,) and q.dtype == robot.dtype
    assert bool((q >= robot.lower + INSIDE).all() and (q <= robot.upper - INSIDE).all())
    target = tasks.task_orientation(robot)
    roll, pitch = _roll_pitch(robot, q)
    if name == "panda":  # the paper's orientation exactly; the rounded configuration within 0.1 degree
        assert target == (PAPER_ROLL, PAPER_PITCH)
        assert abs(float(roll) - PAPER_ROLL) < math.radians(0.1) and abs(float(pitch) - PAPER_PITCH) < math.radians(0.1)
    else:  # the reference configuration's own, tilted as in the paper's task
        assert (float(roll), float(pitch)) == target
        assert abs(target[0] - PAPER_ROLL) < math.radians(4) and abs(target[1] - PAPER_PITCH) < math.radians(4)
    x = robot.fk(q).position
    assert float(x[2]) > 0.0  # above the base


@pytest.mark.parametrize("bad, error, match", [
    ("panda", TypeError, r"robot: expected a robot model.*robots.load\('panda'\)"),
    (None, TypeError, "robot: expected a robot model"),
    (type("Arm", (), {"name": "iiwa", "fk": None})(), ValueError, "robot: expected one of"),
])
def test_a_wrong_robot_is_named(bad, error, match):
    for fn in (tasks.task_orientation, tasks.reference_configuration):
        with pytest.raises(error, match=match):
            fn(bad)
    with pytest.raises(error, match=match):
        tasks.orient(bad, torch.zeros(1, 7, dtype=F64))


def test_orient_moves_configurations_onto_the_task_orientation(panda):
    g = torch.Generator().manual_seed(0)
    q0 = tasks.reference_configuration(panda) + 0.3 * (2 * torch.rand(5, panda.dof, generator=g, dtype=F64) - 1)
    q, res = tasks.orient(panda, q0)
    assert res.converged.all()
    roll, pitch = _roll_pitch(panda, q)  # (within the compromise with staying near q0, weight w_r)
    assert torch.allclose(roll, torch.full_like(roll, PAPER_ROLL), atol=5e-4)
    assert torch.allclose(pitch, torch.full_like(pitch, PAPER_PITCH), atol=5e-4)
    assert bool(((q >= panda.lower) & (q <= panda.upper)).all())
    # with a target position too, reached at the orientation
    x = panda.fk(q).position + torch.tensor([0.03, -0.02, 0.01], dtype=F64)
    q2, res2 = tasks.orient(panda, q, x_target=x)
    assert res2.converged.all() and float((panda.fk(q2).position - x).norm(dim=1).max()) < 1e-3


def test_orient_checks_its_tensors(panda):
    with pytest.raises(ValueError, match=r"q: expected 2 dimensions \(B, 7\)"):
        tasks.orient(panda, torch.zeros(7, dtype=F64))
    with pytest.raises(ValueError, match=r"x_target: expected 2 dimensions \(B, 3\)"):
        tasks.orient(panda, torch.zeros(2, 7, dtype=F64), x_target=torch.zeros(3, dtype=F64))


def test_reach_follows_a_long_move_at_the_orientation(panda):
    q = tasks.reference_configuration(panda)[None].repeat(2, 1)
    x0 = panda.fk(q).position
    far = x0 + torch.tensor([[0.2, 0.2, -0.2], [3.0, 0.0, 0.0]], dtype=F64)  # the second: out of reach
    qg, ok = tasks.reach(panda, q, far)
    assert ok.tolist() == [True, False]
    assert float((panda.fk(qg[:1]).position - far[:1]).norm()) < 0.01
    roll, pitch = _roll_pitch(panda, qg[:1])
    assert abs(float(roll) - PAPER_ROLL) < 1e-3 and abs(float(pitch) - PAPER_PITCH) < 1e-3


def test_reach_of_an_empty_batch(panda):
    q, ok = tasks.reach(panda, torch.zeros(0, panda.dof, dtype=F64), torch.zeros(0, 3, dtype=F64))
    assert q.shape == (0, panda.dof) and ok.shape == (0,)


def test_straight_line():
    a, b = torch.zeros(2, 3, dtype=F64), torch.ones(2, 3, dtype=F64)
    line = tasks.straight_line(a, b, 5)
    assert line.shape == (2, 5, 3)
    assert torch.equal(line[:, 0], a) and torch.equal(line[:, -1], b) and torch.allclose(line[:, 2], 0.5 * b)
    with pytest.raises(ValueError, match="q_goal: expected the shape of q_start"):
        tasks.straight_line(a, torch.ones(2, 4, dtype=F64), 5)
