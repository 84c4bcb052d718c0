"""Cost terms of trajectory problems over ``xi (B, T, d)``.

Two kinds: *joint* terms are quadratic in ``xi`` with a constant Hessian ``kron(Q, I_d)``, ``Q`` a
symmetric banded ``T x T`` matrix returned by ``band(T)`` as its lower diagonals ``(T, 4)``
(``band[t, k] = Q[t, t-k]``); *way-point* terms are sums over way-points of a function of one
way-point's end-effector pose, so their Hessian is block diagonal with ``d x d`` blocks.
Weights are tensors and may require grad.
"""
from __future__ import annotations

import functools
import math

import torch

from ..orientation import roll_pitch

BAND_WIDTH = 4  # diagonals of the joint terms' band: third differences couple four way-points


def _diff(xi: torch.Tensor, order: int) -> torch.Tensor:
    for _ in range(order):
        xi = xi[:, 1:] - xi[:, :-1]
    return xi


def _diff_transpose(r: torch.Tensor) -> torch.Tensor:
    """``D_1^T r`` for first differences along time: ``(B, L, d)`` -> ``(B, L + 1, d)``."""
    return torch.nn.functional.pad(r, (0, 0, 1, 0)) - torch.nn.functional.pad(r, (0, 0, 0, 1))


@functools.lru_cache(maxsize=64)
def _difference_gram(T: int, order: int) -> torch.Tensor:
    """``D^T D`` for the ``order``-th difference matrix ``D`` of length ``T`` (float64; cached,
    not to be modified)."""
    with torch.inference_mode(False), torch.no_grad():  # cached: an ordinary constant, also in a solve
        d = torch.eye(T, dtype=torch.float64)
        for _ in range(order):
            d = d[1:] - d[:-1]
        return d.T @ d


def _lower_band(q: torch.Tensor) -> torch.Tensor:
    T = q.shape[0]
    band = torch.zeros(T, BAND_WIDTH, dtype=q.dtype)
    for k in range(BAND_WIDTH):
        band[k:, k] = torch.diagonal(q, -k)
    return band


class Smoothness:
    """``rho_v sum |D1 q|^2 + rho_a sum |D2 q|^2 + rho_j sum |D3 q|^2`` over time, every joint."""

    name = "smoothness"

    def __init__(self, rho_v: torch.Tensor, rho_a: torch.Tensor, rho_j: torch.Tensor):
        self.rho = (rho_v, rho_a, rho_j)

    def value(self, xi: torch.Tensor) -> torch.Tensor:
        """``xi (B, T, d)`` -> ``(B,)``."""
        return sum(r * _diff(xi, k + 1).square().sum(dim=(1, 2)) for k, r in enumerate(self.rho))

    def value_and_gradient(self, xi: torch.Tensor):
        """``xi (B, T, d)`` -> value ``(B,)`` and gradient ``(B, T, d)``, in closed form.

        With ``r_k = D_k xi`` the k-th differences, the gradient is ``sum_k 2 rho_k D_k^T r_k``,
        evaluated from the highest order down (``D_k^T = D_1^T D_{k-1}^T``)."""
        r1 = _diff(xi, 1)
        r2 = r1[:, 1:] - r1[:, :-1]
        r3 = r2[:, 1:] - r2[:, :-1]
        rv, ra, rj = self.rho
        value = rv * r1.square().sum(dim=(1, 2)) + ra * r2.square().sum(dim=(1, 2)) + rj * r3.square().sum(dim=(1, 2))
        g = _diff_transpose(2.0 * rj * r3) + 2.0 * ra * r2
        g = _diff_transpose(g) + 2.0 * rv * r1
        return value, _diff_transpose(g)

    def band(self, T: int) -> torch.Tensor:
        """Lower band ``(T, 4)`` of the Hessian's ``Q`` (float64, detached)."""
        q = sum(2.0 * float(r.detach()) * _difference_gram(T, k + 1) for k, r in enumerate(self.rho))
        return _lower_band(q)


class JointAnchor:
    """``rho |q_t - target|^2`` for one way-point ``t`` (``t = -1``: the last)."""

    def __init__(self, name: str, waypoint: int, rho: torch.Tensor):
        self.name, self.waypoint, self.rho = name, waypoint, rho

    def value(self, xi: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """``xi (B, T, d)``, ``target (B, d)`` -> ``(B,)``."""
        return self.rho * (xi[:, self.waypoint] - target).square().sum(-1)

    def value_and_gradient(self, xi: torch.Tensor, target: torch.Tensor):
        """Value ``(B,)`` and the gradient at the anchored way-point ``(B, d)`` (zero elsewhere)."""
        r = xi[:, self.waypoint] - target
        return self.rho * r.square().sum(-1), 2.0 * self.rho * r

    def band(self, T: int) -> torch.Tensor:
        band = torch.zeros(T, BAND_WIDTH, dtype=torch.float64)
        band[self.waypoint % T, 0] = 2.0 * float(self.rho.detach())
        return band


class Orientation:
    """``rho sum_t (roll_t - roll_d)^2 + (pitch_t - pitch_d)^2``; yaw is free. Angles in radians.

    ``wrap_roll=True`` wraps ``roll_t - roll_d`` to ``[-pi, pi)`` (for trajectories whose roll
    crosses +-pi, where the paper's plain difference jumps by 2 pi); the paper's form is the default.
    """

    name = "orientation"

    def __init__(self, rho: torch.Tensor, roll: torch.Tensor, pitch: torch.Tensor, wrap_roll: bool = False):
        self.rho, self.roll, self.pitch, self.wrap_roll = rho, roll, pitch, bool(wrap_roll)

    def _roll_error(self, roll: torch.Tensor) -> torch.Tensor:
        e = roll - self.roll
        return torch.remainder(e + math.pi, 2.0 * math.pi) - math.pi if self.wrap_roll else e

    def per_waypoint(self, rotation: torch.Tensor) -> torch.Tensor:
        """``rotation (B, T, 3, 3)`` -> ``(B, T)``."""
        return self.per_waypoint_row(rotation[..., 2, :])

    def per_waypoint_row(self, row: torch.Tensor) -> torch.Tensor:
        """The same from the rotations' last rows ``(R31, R32, R33)``: ``(B, T, 3)`` -> ``(B, T)``
        (roll and pitch depend on nothing else; the formulas and guards of
        :func:`~torch_argmin.roll_pitch_yaw`)."""
        roll, pitch = roll_pitch(row)
        return self.rho * (self._roll_error(roll).square() + (pitch - self.pitch).square())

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
        Hessian ``2 rho (grad e_r grad e_r^T + grad e_p grad e_p^T)`` (positive semi-definite; the
        residuals' own curvature left out), else None. roll = atan2(R32, R33) and pitch = -asin(R31) depend on ``u``
        only; on rotation matrices ``1 - R31^2 = R32^2 + R33^2 = s^2``, which the formulas use
        (so that, composed with a rotation ``R(q)``, they give the exact joint-space derivatives
        of :meth:`per_waypoint`). At the singularity ``s = 0`` the derivatives are set to zero,
        as :func:`roll_pitch_yaw` sets its roll gradient there.
        """
        a, b, c, inv, er, ep, p_a, r_b, r_c = self._angles(rotation)
        value = self.rho * (er * er + ep * ep)
        er_inv2 = er * inv * inv
        bc = 2.0 * b * c * er_inv2
        two = 2.0 * self.rho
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


class Position:
    """``rho |x(q_t) - target|^2`` for one way-point ``t``."""

    def __init__(self, name: str, waypoint: int, rho: torch.Tensor):
        self.name, self.waypoint, self.rho = name, waypoint, rho

    def value(self, position: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """``position (B, T, 3)`` of every way-point, ``target (B, 3)`` -> ``(B,)``."""
        return self.rho * (position[:, self.waypoint] - target).square().sum(-1)

    def value_at(self, position: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """The same from the way-point's own position ``(B, 3)``."""
        return self.rho * (position - target).square().sum(-1)

    def derivatives(self, position: torch.Tensor, target: torch.Tensor):
        """Value ``(B,)``, gradient in the way-point's position ``(B, 3)`` and its (isotropic)
        curvature ``2 rho`` (the Hessian in the position is ``2 rho I_3``)."""
        r = position[:, self.waypoint] - target
        return self.rho * r.square().sum(-1), 2.0 * self.rho * r, 2.0 * self.rho


def radians_from_degrees(x: float) -> float:
    return x * math.pi / 180.0
