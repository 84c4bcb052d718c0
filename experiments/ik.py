"""Small batched IK problems solved with torch_argmin's own bound-constrained Newton solver.

Used to build data sets: configurations moved onto the target roll/pitch, and (for the
final-configuration benchmark) goal configurations for a displaced end-effector position.
"""
from __future__ import annotations

import torch

from torch_argmin.orientation import roll_pitch_yaw
from torch_argmin.solve import solve
from torch_argmin.trajectory import PAPER_PITCH, PAPER_ROLL


class OrientationIK:
    """``f(q, p) = (roll - roll_d)^2 + (pitch - pitch_d)^2 + w_x |x(q) - p|^2 + w_r |q - q_ref|^2``.

    ``q (B, d)`` within the robot's limits, ``p (B, 3)``: a target position (ignored when
    ``w_x = 0``); ``q_ref (B, d)``: the configuration to stay close to.
    """

    def __init__(self, robot, q_ref: torch.Tensor, w_x: float = 0.0, w_r: float = 1e-3,
                 roll: float = PAPER_ROLL, pitch: float = PAPER_PITCH):
        self.robot, self.q_ref, self.w_x, self.w_r = robot, q_ref, w_x, w_r
        self.roll, self.pitch = roll, pitch
        self.lower, self.upper = robot.lower, robot.upper

    def take(self, index):
        new = OrientationIK(self.robot, self.q_ref[index], self.w_x, self.w_r, self.roll, self.pitch)
        return new

    def initial_guess(self, p):
        return self.q_ref.clone()

    def cost(self, q, p):
        pose = self.robot.fk(q)
        rpy = roll_pitch_yaw(pose.rotation)
        f = (rpy[..., 0] - self.roll).square() + (rpy[..., 1] - self.pitch).square()
        f = f + self.w_r * (q - self.q_ref).square().sum(-1)
        if self.w_x:
            f = f + self.w_x * (pose.position - p).square().sum(-1)
        return f


def orient(robot, q: torch.Tensor, x_target: torch.Tensor | None = None, w_x: float = 100.0,
           w_r: float = 1e-3, tol: float = 1e-10, max_iters: int = 100):
    """Move ``q (B, d)`` onto the paper's target roll/pitch (and ``x_target (B, 3)`` if given).

    Returns ``(q (B, d), result)``; ``result.converged`` tells which succeeded.
    """
    p = torch.zeros(q.shape[0], 3, dtype=q.dtype, device=q.device) if x_target is None else x_target
    prob = OrientationIK(robot, q, w_x if x_target is not None else 0.0, w_r)
    res = solve(prob, p, q, tol=tol, max_iters=max_iters)
    return res.xi, res
