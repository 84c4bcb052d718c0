"""``JointTarget``: one knot's configuration held near a target (a joint term).

``weight |q_knot - target|^2``, the target a constant ``(d,)`` / ``(B, d)`` or ``d`` columns of ``p``.
Its Hessian adds ``2 weight`` to the band's diagonal at the knot. A trajectory achieves it: its
``p`` columns are ``q_knot`` in Algorithm 1's forward roll. Compiled: an anchor row of the kernels'
table (knot, weight, target).
"""
from __future__ import annotations

import torch

from .base import BAND_WIDTH, Term


class JointTarget(Term):
    """``weight |q_knot - target|^2`` (``knot=-1``: the last)."""

    role = "joint"
    kind = "joint_target"
    kernel = True
    kernel_slot = "a"
    kernel_partials = {"weight": "a_rho", "target": "a"}
    achieves = True

    def __init__(self, knot: int, weight=1000.0, target=None, p=None):
        self.width = None  # set at attachment (the robot's d); Target checks it then
        super().__init__(weight, knot=knot)
        self._given = (target, p)

    def attach(self, name, T, d, dtype, device):
        from .base import Target

        object.__setattr__(self, "width", d)
        object.__setattr__(self, "_target", Target(d, *self._given, name=f"{name}.target"))
        return super().attach(name, T, d, dtype, device)

    def value(self, xi: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """``xi (B, T, d)``, ``p (B, m)`` -> ``(B,)``."""
        return self.weight * (xi[:, self.knot] - self.target_at(p)).square().sum(-1)

    def value_and_gradient(self, xi: torch.Tensor, p: torch.Tensor):
        """Value ``(B,)`` and gradient ``(B, T, d)`` (non-zero at the knot only)."""
        r = xi[:, self.knot] - self.target_at(p)
        grad = torch.zeros_like(xi)
        grad[:, self.knot] = 2.0 * self.weight * r
        return self.weight * r.square().sum(-1), grad

    def band(self, T: int) -> torch.Tensor:
        band = torch.zeros(T, BAND_WIDTH, dtype=torch.float64)
        band[self.knot, 0] = 2.0 * float(self.weight.detach())
        return band

    def lower(self, rows) -> None:
        rows.joint_target(self.knot, float(self.weight.detach()))

    def achieved(self, xi: torch.Tensor, robot) -> torch.Tensor:
        return xi[:, self.knot]

    def symbolic(self, ca, sym):
        return float(self.weight.detach()) * ca.sumsqr(sym.x[self.knot, :].T - self.symbolic_target(sym))
