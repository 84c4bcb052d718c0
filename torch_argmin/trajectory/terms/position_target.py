"""``PositionTarget``: one knot's end-effector position held near a target (a pose term).

``weight |x(q_knot) - target|^2``, the target a constant ``(3,)`` / ``(B, 3)`` or 3 columns of ``p``.
Closed form in the pose: gradient ``2 weight (x - target)``, Hessian ``2 weight I_3``. A trajectory
achieves it (``x(q_knot)`` in Algorithm 1's forward roll). Compiled: a position row of the kernels'
table (knot, weight, target).
"""
from __future__ import annotations

import torch

from .base import Term


class PositionTarget(Term):
    """``weight |x(q_knot) - target|^2`` (``knot=-1``: the last)."""

    role = "pose"
    kind = "position_target"
    width = 3
    kernel = True
    kernel_slot = "p"
    kernel_partials = {"weight": "p_rho", "target": "p"}
    closed_form = True
    achieves = True
    reads = "position"  # of the pose: the position at its knot only

    def __init__(self, knot: int, weight=1000.0, target=None, p=None):
        super().__init__(weight, knot=knot, target=target, p=p)

    def pose_value(self, position: torch.Tensor, rotation, p: torch.Tensor) -> torch.Tensor:
        """``position (B, T, 3)`` of every knot -> ``(B,)``."""
        return self.value_at(position[:, self.knot], p)

    def value_at(self, position: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """The same from the knot's own position ``(B, 3)``."""
        return self.weight * (position - self.target_at(p)).square().sum(-1)

    def pose_derivatives(self, position: torch.Tensor, rotation, p: torch.Tensor):
        """Value ``(B,)``, gradient in the knot's position ``(B, 3)`` and its (isotropic) curvature
        ``2 weight``."""
        r = position[:, self.knot] - self.target_at(p)
        return self.weight * r.square().sum(-1), 2.0 * self.weight * r, 2.0 * self.weight

    def lower(self, rows) -> None:
        rows.position_target(self.knot, float(self.weight.detach()))

    def achieved(self, xi: torch.Tensor, robot) -> torch.Tensor:
        return robot.fk(xi[:, self.knot]).position

    def symbolic(self, ca, sym):
        return float(self.weight.detach()) * ca.sumsqr(sym.pose(self.knot)[0] - self.symbolic_target(sym))
