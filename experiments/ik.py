"""Small batched IK problems solved with torch_argmin's own bound-constrained Newton solver.

Used to build data sets: configurations moved onto the target roll/pitch, and (for the
final-configuration benchmark) goal configurations for a displaced end-effector position.
"""
from __future__ import annotations

import torch

from torch_argmin.orientation import roll_pitch_yaw
from torch_argmin.solve import solve
from torch_argmin.trajectory import Orientation

from . import registry


class OrientationIK:
    """``f(q, p) = (roll - roll_d)^2 + (pitch - pitch_d)^2 + w_x |x(q) - p|^2 + w_r |q - q_ref|^2``.

    The targets ``roll_d``, ``pitch_d`` default to the arm's task orientation
    (:func:`experiments.registry.orientation`: the paper's for the Panda).

    ``q (B, d)`` within the robot's limits, ``p (B, 3)``: a target position (ignored when
    ``w_x = 0``); ``q_ref (B, d)``: the configuration to stay close to.
    """

    def __init__(self, robot, q_ref: torch.Tensor, w_x: float = 0.0, w_r: float = 1e-3,
                 roll: float | None = None, pitch: float | None = None, lower=None, upper=None):
        self.robot, self.q_ref, self.w_x, self.w_r = robot, q_ref, w_x, w_r
        roll_d, pitch_d = registry.orientation(robot) if roll is None or pitch is None else (roll, pitch)
        self.roll = roll_d if roll is None else roll
        self.pitch = pitch_d if pitch is None else pitch
        self.lower = robot.lower if lower is None else lower
        self.upper = robot.upper if upper is None else upper

    def take(self, index):
        return OrientationIK(self.robot, self.q_ref[index], self.w_x, self.w_r, self.roll, self.pitch,
                             self.lower, self.upper)

    def initial_guess(self, p):
        return self.q_ref.clone()

    def derivatives(self, q, p):
        """Cost ``(B,)``, gradient ``(B, d)`` and the Gauss-Newton Hessian ``(B, d, d)`` (positive
        definite: ``2 J^T J`` of the residuals roll, pitch, ``sqrt(w_x) x`` and ``sqrt(w_r) q``),
        in closed form from the analytic kinematics. IK is a least-squares problem with a small
        residual at its solution, where Gauss-Newton converges fast and never needs damping."""
        exp = self.robot.fk_second_order(q)
        one = torch.ones((), dtype=q.dtype, device=q.device)
        er, ep, d_roll, d_pitch = Orientation(one, self.roll, self.pitch).slopes(exp.rotation)
        ju = exp.dlast_row  # (B, 3, d): derivatives of the rotation's last row
        j_roll = (d_roll[:, :, None] * ju).sum(1)
        j_pitch = (d_pitch[:, :, None] * ju).sum(1)
        r = q - self.q_ref
        cost = er * er + ep * ep + self.w_r * r.square().sum(-1)
        grad = 2.0 * (er[:, None] * j_roll + ep[:, None] * j_pitch) + 2.0 * self.w_r * r
        eye = torch.eye(q.shape[-1], dtype=q.dtype, device=q.device)
        hess = 2.0 * (j_roll[:, :, None] * j_roll[:, None] + j_pitch[:, :, None] * j_pitch[:, None]) + 2.0 * self.w_r * eye
        if self.w_x:
            jx = exp.dposition  # (B, 3, d)
            e = exp.position - p
            cost = cost + self.w_x * e.square().sum(-1)
            grad = grad + 2.0 * self.w_x * (jx * e[..., None]).sum(1)
            hess = hess + 2.0 * self.w_x * jx.transpose(1, 2) @ jx
        return cost, grad, hess

    def cost(self, q, p):
        pose = self.robot.fk(q)
        rpy = roll_pitch_yaw(pose.rotation)
        f = (rpy[..., 0] - self.roll).square() + (rpy[..., 1] - self.pitch).square()
        f = f + self.w_r * (q - self.q_ref).square().sum(-1)
        if self.w_x:
            f = f + self.w_x * (pose.position - p).square().sum(-1)
        return f


def orient(robot, q: torch.Tensor, x_target: torch.Tensor | None = None, w_x: float = 100.0,
           w_r: float = 1e-3, tol: float = 1e-10, max_iters: int = 100, lower=None, upper=None):
    """Move ``q (B, d)`` onto the arm's target roll/pitch (and ``x_target (B, 3)`` if given),
    moving the joints least (``w_r``), within ``lower``/``upper`` (default: the robot's limits).

    Returns ``(q (B, d), result)``; ``result.converged`` tells which succeeded.
    """
    p = torch.zeros(q.shape[0], 3, dtype=q.dtype, device=q.device) if x_target is None else x_target
    prob = OrientationIK(robot, q, w_x if x_target is not None else 0.0, w_r, lower=lower, upper=upper)
    res = solve(prob, p, q, tol=tol, max_iters=max_iters)
    return res.xi, res


def continuation(robot, q: torch.Tensor, x_target: torch.Tensor, step: float = 0.03, lower=None,
                 upper=None, w_x: float = 1e3, w_r: float = 1e-2, max_miss: float = 0.01):
    """Move ``q (B, d)`` so that its end effector reaches ``x_target (B, 3)`` at the target
    roll/pitch, in straight end-effector steps of at most ``step`` metres, each solved by
    :func:`orient` from the previous configuration (so the joints stay on one IK branch and move
    least). A configuration whose step does not converge or ends more than ``max_miss`` from its
    intermediate target is given up at once (the target is out of reach). Returns
    ``(q (B, d), ok (B,) bool)``: every step converged."""
    if q.shape[0] == 0:
        return q.clone(), torch.ones(0, dtype=torch.bool, device=q.device)
    x0 = robot.fk(q).position
    n = max(1, int(torch.ceil((x_target - x0).norm(dim=1).max() / step)))
    ok = torch.ones(q.shape[0], dtype=torch.bool, device=q.device)
    q = q.clone()
    alive = torch.arange(q.shape[0], device=q.device)
    for k in range(1, n + 1):
        target = x0[alive] + (k / n) * (x_target[alive] - x0[alive])
        qk, res = orient(robot, q[alive], x_target=target, w_x=w_x, w_r=w_r, tol=1e-9, max_iters=30,
                         lower=lower, upper=upper)
        q[alive] = qk
        good = res.converged & ((robot.fk(qk).position - target).norm(dim=1) <= max_miss)
        ok[alive[~good]] = False
        alive = alive[good]
        if alive.numel() == 0:
            break
    return q, ok
