"""Cost terms of trajectory problems over ``xi (B, T, d)``.

Two kinds: *joint* terms are quadratic in ``xi`` with a constant Hessian ``kron(Q, I_d)``, ``Q`` a
symmetric banded ``T x T`` matrix returned by ``band(T)`` as its lower diagonals ``(T, 4)``
(``band[t, k] = Q[t, t-k]``); *way-point* terms are sums over way-points of a function of one
way-point's end-effector pose, so their Hessian is block diagonal with ``d x d`` blocks.
Weights are tensors and may require grad.
"""
from __future__ import annotations

import math

import torch

from ..orientation import roll_pitch_yaw

BANDS = 4  # third differences couple four consecutive way-points


def _diff(xi: torch.Tensor, order: int) -> torch.Tensor:
    for _ in range(order):
        xi = xi[:, 1:] - xi[:, :-1]
    return xi


def _difference_gram(T: int, order: int) -> torch.Tensor:
    """``D^T D`` for the ``order``-th difference matrix ``D`` of length ``T`` (float64)."""
    d = torch.eye(T, dtype=torch.float64)
    for _ in range(order):
        d = d[1:] - d[:-1]
    return d.T @ d


def _lower_band(q: torch.Tensor) -> torch.Tensor:
    T = q.shape[0]
    band = torch.zeros(T, BANDS, dtype=q.dtype)
    for k in range(BANDS):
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

    def band(self, T: int) -> torch.Tensor:
        band = torch.zeros(T, BANDS, dtype=torch.float64)
        band[self.waypoint % T, 0] = 2.0 * float(self.rho.detach())
        return band


class Orientation:
    """``rho sum_t (roll_t - roll_d)^2 + (pitch_t - pitch_d)^2``; yaw is free. Angles in radians."""

    name = "orientation"

    def __init__(self, rho: torch.Tensor, roll: torch.Tensor, pitch: torch.Tensor):
        self.rho, self.roll, self.pitch = rho, roll, pitch

    def per_waypoint(self, rotation: torch.Tensor) -> torch.Tensor:
        """``rotation (B, T, 3, 3)`` -> ``(B, T)``."""
        rpy = roll_pitch_yaw(rotation)
        return self.rho * ((rpy[..., 0] - self.roll).square() + (rpy[..., 1] - self.pitch).square())


class Position:
    """``rho |x(q_t) - target|^2`` for one way-point ``t``."""

    def __init__(self, name: str, waypoint: int, rho: torch.Tensor):
        self.name, self.waypoint, self.rho = name, waypoint, rho

    def value(self, position: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """``position (B, T, 3)`` of every way-point, ``target (B, 3)`` -> ``(B,)``."""
        return self.rho * (position[:, self.waypoint] - target).square().sum(-1)


def degrees(x: float) -> float:
    return x * math.pi / 180.0
