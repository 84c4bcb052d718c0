"""Where a task starts: each arm's task orientation, configurations at it, and the straight line.

The trajectory problems hold the end effector at a target roll/pitch (the paper's task: roll
-87.2 deg, pitch -41 deg, for the Panda). A trajectory whose start or goal is far from it starts far
from the optimum, so a task should begin at configurations that satisfy it:

- :func:`task_orientation`: an arm's target ``(roll, pitch)``;
- :func:`reference_configuration`: a comfortable configuration of the arm at that orientation;
- :func:`orient`: a batched IK that moves configurations onto the orientation (and, if asked, their
  end effector onto target positions), moving the joints least;
- :func:`reach`: the same IK in short straight end-effector steps, to keep one IK branch over a
  long move;
- :func:`straight_line`: the joint-space line every solver of the experiments starts from.
"""
from __future__ import annotations

import torch

from . import _checks
from .orientation import roll_pitch, roll_pitch_yaw
from .solve import SolveResult, solve
from .trajectory import PAPER_PITCH, PAPER_ROLL, Orientation

# A reference configuration per arm (joint angles in rad, in the URDF's joint order): inside the
# joint limits by 15 degrees, the end effector at 35-80 % of the arm's reach and above the base, the
# tool tilted as in the paper's task. The Panda's is the paper's orientation solved by IK from
# (0, -0.3, 0, -2.2, 0, 2, 0.8) and rounded (its roll/pitch are the paper's within 0.1 deg; the
# Panda's task orientation is the paper's exactly). The other arms' task orientations are the
# roll/pitch of their end link here; they differ from the paper's by up to 3.4 degrees.
REFERENCE_CONFIGURATIONS = {
    "panda": (0.000, -0.803, -0.017, -1.698, 0.027, 2.502, 0.822),
    "ur3": (-0.90, -2.48, -0.82, 0.13, -2.30, -0.76),
    "ur5": (-0.90, -2.48, -0.82, 0.13, -2.30, -0.76),
    "ur10": (-1.18, -2.07, 1.38, -2.16, 0.20, -0.98),
    "xarm7": (-0.94, 0.37, -1.39, 1.83, 2.48, -0.31, -1.30),
    "kinova": (2.28, 2.33, 2.07, 1.11, 3.81, 1.15),
    "z1": (-1.03, 1.16, -1.28, -0.62, 0.39, -1.25),
}


def _arm(robot) -> str:
    name = getattr(robot, "name", None)
    if not hasattr(robot, "fk") or not isinstance(name, str):
        hint = f" (robots.load({robot!r}) gives one)" if isinstance(robot, str) else ""
        raise TypeError(f"robot: expected a robot model (robots.load(name)){hint}, got {type(robot).__name__}")
    if name not in REFERENCE_CONFIGURATIONS:
        raise ValueError(f"robot: expected one of {list(REFERENCE_CONFIGURATIONS)} (an arm with a reference "
                         f"configuration for its task orientation), got {name!r}")
    return name


def _configurations(name: str, q, robot) -> None:
    """``q``: configurations ``(B, d)`` of ``robot``, finite, in its dtype and on its device."""
    _checks.tensor(name, q, ndim=2, last=(robot.dof,), dtype=robot.dtype, device=robot.device)


def _targets(x_target, q) -> None:
    """``x_target``: one end-effector position ``(B, 3)`` per configuration of ``q``."""
    _checks.tensor("x_target", x_target, ndim=2, last=(3,), dtype=q.dtype, device=q.device)
    if x_target.shape[0] != q.shape[0]:
        raise ValueError(f"x_target: expected batch size {q.shape[0]} (that of q), got {x_target.shape[0]}")


def reference_configuration(robot) -> torch.Tensor:
    """The arm's reference configuration ``(d,)`` (:data:`REFERENCE_CONFIGURATIONS`), in the robot's
    dtype and on its device."""
    return torch.tensor(REFERENCE_CONFIGURATIONS[_arm(robot)], dtype=robot.dtype, device=robot.device)


def task_orientation(robot) -> tuple[float, float]:
    """The arm's task ``(roll, pitch)`` in rad: the paper's for the Panda, else the roll/pitch of
    its end link at its reference configuration."""
    if _arm(robot) == "panda":
        return PAPER_ROLL, PAPER_PITCH
    roll, pitch = roll_pitch(robot.fk(reference_configuration(robot)).rotation[2])
    return float(roll), float(pitch)


def straight_line(q_start: torch.Tensor, q_goal: torch.Tensor, T: int) -> torch.Tensor:
    """The straight line in joint space from ``q_start (B, d)`` to ``q_goal (B, d)``: ``(B, T, d)``,
    both ends included."""
    _checks.tensor("q_start", q_start, ndim=2)
    _checks.tensor("q_goal", q_goal, ndim=2)
    if (q_goal.dtype, q_goal.device) != (q_start.dtype, q_start.device):
        raise ValueError(f"q_goal: expected {q_start.dtype} on {q_start.device} (that of q_start), got "
                         f"{q_goal.dtype} on {q_goal.device}")
    if q_start.shape != q_goal.shape:
        raise ValueError(f"q_goal: expected the shape of q_start, {tuple(q_start.shape)}, got {tuple(q_goal.shape)}")
    _checks.count("T", T, minimum=2)
    s = torch.linspace(0.0, 1.0, T, dtype=q_start.dtype, device=q_start.device)[None, :, None]
    return q_start[:, None] + s * (q_goal - q_start)[:, None]


class OrientationIK:
    """``f(q, p) = (roll - roll_d)^2 + (pitch - pitch_d)^2 + w_x |x(q) - p|^2 + w_r |q - q_ref|^2``.

    The targets ``roll_d``, ``pitch_d`` default to the arm's :func:`task_orientation`.
    ``q (B, d)`` within ``lower``/``upper`` (default: the robot's limits), ``p (B, 3)``: a target
    position (ignored when ``w_x = 0``); ``q_ref (B, d)``: the configuration to stay close to.
    """

    def __init__(self, robot, q_ref: torch.Tensor, w_x: float = 0.0, w_r: float = 1e-3,
                 roll: float | None = None, pitch: float | None = None, lower=None, upper=None):
        _arm(robot)
        _configurations("q_ref", q_ref, robot)
        self.robot, self.q_ref, self.w_x, self.w_r = robot, q_ref, w_x, w_r
        if roll is None or pitch is None:
            roll_d, pitch_d = task_orientation(robot)
            roll = roll_d if roll is None else roll
            pitch = pitch_d if pitch is None else pitch
        self.roll, self.pitch = roll, pitch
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
        er, ep, d_roll, d_pitch = Orientation.of(one, self.roll, self.pitch).slopes(exp.rotation)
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
           w_r: float = 1e-3, tol: float = 1e-10, max_iters: int = 100, lower=None,
           upper=None) -> tuple[torch.Tensor, SolveResult]:
    """Move ``q (B, d)`` onto the arm's task orientation (and its end effector onto ``x_target
    (B, 3)`` if given, weighted ``w_x``), moving the joints least (``w_r``), within
    ``lower``/``upper`` (default: the robot's limits).

    The result is a compromise between the orientation and staying near ``q`` (weight ``w_r``):
    with the defaults, within about 1e-4 rad of the orientation. Returns ``(q (B, d), result)``;
    ``result.converged`` tells which succeeded (a target out of reach converges to the nearest
    compromise: check the position reached)."""
    _arm(robot)
    _configurations("q", q, robot)
    if x_target is not None:
        _targets(x_target, q)
    p = torch.zeros(q.shape[0], 3, dtype=q.dtype, device=q.device) if x_target is None else x_target
    prob = OrientationIK(robot, q, w_x if x_target is not None else 0.0, w_r, lower=lower, upper=upper)
    res = solve(prob, p, q, tol=tol, max_iters=max_iters)
    return res.xi, res


def reach(robot, q: torch.Tensor, x_target: torch.Tensor, step: float = 0.03, lower=None, upper=None,
          w_x: float = 1e3, w_r: float = 1e-2, max_miss: float = 0.01) -> tuple[torch.Tensor, torch.Tensor]:
    """Move ``q (B, d)`` so that its end effector reaches ``x_target (B, 3)`` at the task
    orientation, in straight end-effector steps of at most ``step`` metres, each solved by
    :func:`orient` from the previous configuration (so the joints stay on one IK branch and move
    least). A configuration whose step does not converge or ends more than ``max_miss`` from its
    intermediate target is given up at once (the target is out of reach). Returns
    ``(q (B, d), ok (B,) bool)``: every step converged."""
    _arm(robot)
    _configurations("q", q, robot)
    _targets(x_target, q)
    _checks.tolerance("step", step)
    if not step > 0:
        raise ValueError(f"step: expected a length > 0 in metres, got {step!r}")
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
