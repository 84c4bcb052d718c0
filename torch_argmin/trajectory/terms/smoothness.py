"""``Smoothness``: velocity, acceleration and jerk of every joint along time (a joint term).

``velocity sum |D1 q|^2 + acceleration sum |D2 q|^2 + jerk sum |D3 q|^2``, ``D_k`` the k-th
differences along time. Its Hessian is ``kron(Q, I_d)`` with ``Q = 2 sum_k rho_k D_k^T D_k``
(banded, :meth:`Smoothness.band`). Compiled: the kernels' ``rho_s`` and the band.
"""
from __future__ import annotations

import functools

import torch

from .base import Term, diff, diff_transpose, lower_band


@functools.lru_cache(maxsize=64)
def _difference_gram(T: int, order: int) -> torch.Tensor:
    """``D^T D`` for the ``order``-th difference matrix ``D`` of length ``T`` (float64; cached,
    not to be modified)."""
    with torch.inference_mode(False), torch.no_grad():  # cached: an ordinary constant, also in a solve
        d = torch.eye(T, dtype=torch.float64)
        for _ in range(order):
            d = d[1:] - d[:-1]
        return d.T @ d


class Smoothness(Term):
    """``velocity |D1 q|^2 + acceleration |D2 q|^2 + jerk |D3 q|^2`` summed over time and joints.
    The paper's weights: 100, 1000, 10000."""

    role = "joint"
    kind = "smoothness"
    kernel = True
    kernel_partials = {"velocity": ("rho_s", 0), "acceleration": ("rho_s", 1), "jerk": ("rho_s", 2)}
    tensors_named = ("velocity", "acceleration", "jerk")
    _assignable = ("velocity", "acceleration", "jerk")

    def __init__(self, velocity=100.0, acceleration=1000.0, jerk=10000.0):
        super().__init__(weight=0.0)
        self._rates = dict(velocity=velocity, acceleration=acceleration, jerk=jerk)
        self.velocity, self.acceleration, self.jerk = velocity, acceleration, jerk  # as given, until attached

    def _attach_more(self, spec):
        for name, value in spec._rates.items():
            setattr(self, name, self._scalar(name, value, nonnegative=True))

    def _checked(self, name, value):
        return self._scalar(name, value, nonnegative=True)

    def lower(self, rows) -> None:
        rows.smoothness([float(torch.as_tensor(r).detach()) for r in self.rho])

    @property
    def rho(self) -> tuple:
        return self.velocity, self.acceleration, self.jerk

    def value(self, xi: torch.Tensor, p: torch.Tensor | None = None) -> torch.Tensor:
        """``xi (B, T, d)`` -> ``(B,)``."""
        return sum(r * diff(xi, k + 1).square().sum(dim=(1, 2)) for k, r in enumerate(self.rho))

    def value_and_gradient(self, xi: torch.Tensor, p: torch.Tensor | None = None):
        """Value ``(B,)`` and gradient ``(B, T, d)`` in closed form: with ``r_k = D_k xi``, the
        gradient ``sum_k 2 rho_k D_k^T r_k``, from the highest order down (``D_k^T = D_1^T D_{k-1}^T``)."""
        r1 = diff(xi, 1)
        r2 = r1[:, 1:] - r1[:, :-1]
        r3 = r2[:, 1:] - r2[:, :-1]
        rv, ra, rj = self.rho
        value = rv * r1.square().sum(dim=(1, 2)) + ra * r2.square().sum(dim=(1, 2)) + rj * r3.square().sum(dim=(1, 2))
        g = diff_transpose(2.0 * rj * r3) + 2.0 * ra * r2
        g = diff_transpose(g) + 2.0 * rv * r1
        return value, diff_transpose(g)

    def band(self, T: int) -> torch.Tensor:
        """Lower band ``(T, 4)`` of the Hessian's ``Q`` (float64, detached)."""
        q = sum(2.0 * float(torch.as_tensor(r).detach()) * _difference_gram(T, k + 1) for k, r in enumerate(self.rho))
        return lower_band(q)

    def describe(self) -> str:
        return (f"Smoothness(velocity={float(self.velocity.detach()):g}, acceleration={float(self.acceleration.detach()):g}, "
                f"jerk={float(self.jerk.detach()):g})")

    def symbolic(self, ca, sym):
        f, diff_ = 0, sym.x
        for r in self.rho:
            diff_ = diff_[1:, :] - diff_[:-1, :]
            f = f + float(r) * ca.sumsqr(diff_)
        return f
