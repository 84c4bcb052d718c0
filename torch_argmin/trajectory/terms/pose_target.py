"""``PoseTarget``: one knot's full end-effector pose, position and rotation (yaw included), held
near a target (a pose term).

``weight |x(q_knot) - target|^2 + rotation_weight |R(q_knot) - rotation|_F^2``; the position target a
constant ``(3,)`` / ``(B, 3)`` or 3 columns of ``p``, the rotation a constant ``(3, 3)`` / ``(B, 3, 3)``.
``|R - R_d|_F^2 = 2 (3 - trace(R_d^T R)) = 4 (1 - cos angle)``: smooth everywhere, the angle of the
rotation between them squared near the target (times 2). A trajectory achieves its position
(Algorithm 1's forward roll). Its derivatives in the pose go through autograd (12 numbers a knot);
no compiled form yet (a problem with it runs on the torch engine).
"""
from __future__ import annotations

import torch

from ... import _checks
from ..parameters import is_parameter, refuse_reshaped
from .base import Term


class PoseTarget(Term):
    """``weight |x(q_knot) - target|^2 + rotation_weight |R(q_knot) - rotation|_F^2``."""

    role = "pose"
    kind = "pose_target"
    width = 3
    achieves = True
    reads = "pose"
    tensors_named = ("weight", "rotation_weight", "rotation")
    _assignable = ("weight", "target", "rotation_weight", "rotation")

    def __init__(self, knot: int, weight=1000.0, rotation=None, rotation_weight=None, target=None, p=None):
        super().__init__(weight, knot=knot, target=target, p=p)
        if rotation is None:
            raise ValueError("rotation: expected the target rotation, (3, 3) or (B, 3, 3), got None")
        self._rotation_given = (rotation, weight if rotation_weight is None else rotation_weight)

    def _attach_more(self, spec):
        rotation, rw = spec._rotation_given
        self.rotation_weight = self._scalar("rotation_weight", rw, nonnegative=True)
        self.rotation = self._checked("rotation", rotation)

    def _checked(self, name, value):
        if name != "rotation":
            return self._scalar(name, value, nonnegative=True)
        label = f"{self.name}.rotation"
        r = _checks.tensor(label, value, last=(3, 3), dtype=self.dtype, device=self.device)
        if r.ndim == 2 and is_parameter(r):
            refuse_reshaped(label, r, "(1, 3, 3) or (B, 3, 3)")
        r = r.reshape(1, 3, 3) if r.ndim == 2 else _checks.tensor(label, r, ndim=3)
        if r.shape[0] == 0:
            raise ValueError(f"{label}: expected (3, 3) or a batch of at least one, (B, 3, 3), got an empty batch")
        eye = torch.eye(3, dtype=r.dtype, device=r.device)
        if float((r.transpose(-1, -2) @ r - eye).abs().max()) > 1e-6 or bool((torch.linalg.det(r) < 0).any()):
            raise ValueError(f"{label}: expected rotation matrices (R^T R = I, det R = 1)")
        return r

    def batched(self):
        out = super().batched()
        out["rotation"] = self.rotation
        return out

    def pose_value(self, position: torch.Tensor, rotation: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """``position (B, T, 3)``, ``rotation (B, T, 3, 3)`` -> ``(B,)``."""
        x, r = position[:, self.knot], rotation[:, self.knot]
        return (self.weight * (x - self.target_at(p)).square().sum(-1)
                + self.rotation_weight * (r - self.rotation).square().sum((-1, -2)))

    def achieved(self, xi: torch.Tensor, robot) -> torch.Tensor:
        return robot.fk(xi[:, self.knot]).position

    def symbolic(self, ca, sym):
        pos, rot = sym.pose(self.knot)
        if self.rotation.shape[0] != 1:
            raise ValueError(f"{self.name}.rotation: the CasADi form takes one rotation for the whole batch")
        r_d = ca.DM(self.rotation[0].detach().cpu().double().numpy())
        return (float(self.weight.detach()) * ca.sumsqr(pos - self.symbolic_target(sym))
                + float(self.rotation_weight.detach()) * ca.sumsqr(rot - r_d))
