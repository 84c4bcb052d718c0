"""``Orientation``: the end effector's roll and pitch held at targets at every knot (a pose term).

``weight sum_t (roll_t - roll)^2 + (pitch_t - pitch)^2`` (the paper's form; yaw free), roll =
atan2(R32, R33), pitch = -asin(R31) of the end-effector rotation (1-based indices): it reads the
rotation's last row only. ``wrap_roll=True`` wraps ``roll_t - roll`` to ``[-pi, pi)`` (for
trajectories whose roll crosses +-pi, where the plain difference jumps by 2 pi). Closed-form
derivatives in the last row, with a Gauss-Newton part. Compiled: the kernels' ``orient`` row
(weight, roll, pitch, wrap), at every knot.
"""
from __future__ import annotations

import math

import torch

from ...orientation import roll_pitch
from .base import Term


class Orientation(Term):
    """``weight sum_t (roll_t - roll)^2 + (pitch_t - pitch)^2`` over every knot; radians."""

    role = "pose"
    kind = "orientation"
    kernel = True
    kernel_partials = {"weight": ("orient", 0), "roll": ("orient", 1), "pitch": ("orient", 2)}
    closed_form = True
    reads = "last_row"  # of the pose: the rotation's last row at every knot
    tensors_named = ("weight", "roll", "pitch")
    _assignable = ("weight", "roll", "pitch", "wrap_roll")

    def __init__(self, weight=10.0, roll=0.0, pitch=0.0, wrap_roll: bool = False):
        super().__init__(weight)
        self._angles_given = dict(roll=roll, pitch=pitch, wrap_roll=wrap_roll)

    @classmethod
    def of(cls, weight: torch.Tensor, roll: torch.Tensor, pitch: torch.Tensor, wrap_roll: bool = False) -> "Orientation":
        """The term's formulas on the given tensors as they are, outside any problem (no checks,
        no conversion): the task helpers' IK uses its slopes."""
        new = cls(weight, roll, pitch, wrap_roll)
        for name, value in dict(name="orientation", weight=weight, roll=roll, pitch=pitch, wrap_roll=wrap_roll,
                                knot=None, columns=None, target=None).items():
            object.__setattr__(new, name, value)
        object.__setattr__(new, "_attached", True)
        return new

    def _attach_more(self, spec):
        given = spec._angles_given
        self.roll = self._scalar("roll", given["roll"])
        self.pitch = self._scalar("pitch", given["pitch"])
        self.wrap_roll = self._checked("wrap_roll", given["wrap_roll"])

    def _checked(self, name, value):
        if name == "wrap_roll":
            if not isinstance(value, bool):
                raise ValueError(f"wrap_roll: expected True or False, got {value!r}")
            return value
        return self._scalar(name, value, nonnegative=name == "weight")

    def lower(self, rows) -> None:
        rows.orientation(float(self.weight.detach()), float(self.roll.detach()), float(self.pitch.detach()),
                         self.wrap_roll)

    def describe(self) -> str:
        return (f"Orientation(weight={float(self.weight.detach()):g}, roll={float(self.roll.detach()):.4f}, "
                f"pitch={float(self.pitch.detach()):.4f}{', wrap_roll' if self.wrap_roll else ''})")

    def _roll_error(self, roll: torch.Tensor) -> torch.Tensor:
        e = roll - self.roll
        return torch.remainder(e + math.pi, 2.0 * math.pi) - math.pi if self.wrap_roll else e

    def pose_value(self, position, rotation: torch.Tensor, p) -> torch.Tensor:
        """``rotation (B, T, 3, 3)`` -> ``(B,)``."""
        return self.per_waypoint(rotation).sum(-1)

    def per_waypoint(self, rotation: torch.Tensor) -> torch.Tensor:
        """``rotation (B, T, 3, 3)`` -> ``(B, T)``."""
        return self.per_waypoint_row(rotation[..., 2, :])

    def per_waypoint_row(self, row: torch.Tensor) -> torch.Tensor:
        """The same from the rotations' last rows ``(R31, R32, R33)``: ``(B, T, 3)`` -> ``(B, T)``
        (the formulas and guards of :func:`~torch_argmin.roll_pitch_yaw`)."""
        roll, pitch = roll_pitch(row)
        return self.weight * (self._roll_error(roll).square() + (pitch - self.pitch).square())

    def _angles(self, rotation: torch.Tensor):
        """The last row ``(a, b, c)`` of ``rotation (..., 3, 3)``, ``1 / s^2`` (0 at ``s = 0``),
        the roll and pitch errors and their first derivatives in ``u``: ``p_a = d pitch / d a``,
        ``r_b, r_c = d roll / d b, d c`` (see :meth:`derivatives`)."""
        a, b, c = rotation[..., 2, :].unbind(-1)
        s2 = b * b + c * c
        ok = s2 > 0
        inv = torch.where(ok, 1.0 / torch.where(ok, s2, torch.ones_like(s2)), torch.zeros_like(s2))
        s = torch.sqrt(s2)
        er = self._roll_error(torch.atan2(b, c) * ok)
        ep = -torch.atan2(a, s) - self.pitch
        return a, b, c, inv, er, ep, -s * inv, c * inv, -b * inv

    def slopes(self, rotation: torch.Tensor):
        """Roll and pitch errors ``(...)`` and their gradients in the rotation's last row
        ``(..., 3)``: what a Gauss-Newton model of this term needs."""
        a, _, _, _, er, ep, p_a, r_b, r_c = self._angles(rotation)
        zero = torch.zeros_like(a)
        return er, ep, torch.stack((zero, r_b, r_c), -1), torch.stack((p_a, zero, zero), -1)

    def derivatives(self, rotation: torch.Tensor, gauss_newton: bool = False):
        """Closed-form value and derivatives in the rotation's last row ``u = (R31, R32, R33)``.

        ``rotation (B, T, 3, 3)`` -> value ``(B, T)``, gradient ``(B, T, 3)``, Hessian
        ``(B, T, 3, 3)`` in ``u`` and, with ``gauss_newton``, the Gauss-Newton part of that
        Hessian ``2 weight (grad e_r grad e_r^T + grad e_p grad e_p^T)`` (positive
        semi-definite), else None. On rotation matrices ``1 - R31^2 = R32^2 + R33^2 = s^2``, which
        the formulas use (so that, composed with ``R(q)``, they give the exact joint-space
        derivatives of :meth:`per_waypoint`). At ``s = 0`` the derivatives are set to zero, as
        :func:`roll_pitch_yaw` sets its roll gradient there.
        """
        a, b, c, inv, er, ep, p_a, r_b, r_c = self._angles(rotation)
        value = self.weight * (er * er + ep * ep)
        er_inv2 = er * inv * inv
        bc = 2.0 * b * c * er_inv2
        two = 2.0 * self.weight
        zero = torch.zeros_like(a)
        grad = two * torch.stack((ep * p_a, er * r_b, er * r_c), dim=-1)
        h_bc = r_b * r_c + (b * b - c * c) * er_inv2
        hess = two * torch.stack((p_a * p_a + ep * a * p_a * inv, zero, zero,
                                  zero, r_b * r_b - bc, h_bc,
                                  zero, h_bc, r_c * r_c + bc), dim=-1).reshape(*a.shape, 3, 3)
        gn = None
        if gauss_newton:
            gn = two * torch.stack((p_a * p_a, zero, zero, zero, r_b * r_b, r_b * r_c,
                                    zero, r_b * r_c, r_c * r_c), dim=-1).reshape(*a.shape, 3, 3)
        return value, grad, hess, gn

    def symbolic(self, ca, sym):
        out = 0
        for t in range(sym.T):
            rot = sym.pose(t)[1]
            roll = ca.atan2(rot[2, 1], rot[2, 2])
            pitch = -ca.atan2(rot[2, 0], ca.sqrt(rot[2, 1] ** 2 + rot[2, 2] ** 2))
            er = roll - float(self.roll.detach())
            if self.wrap_roll:
                er = ca.atan2(ca.sin(er), ca.cos(er))
            out = out + er ** 2 + (pitch - float(self.pitch.detach())) ** 2
        return float(self.weight.detach()) * out
