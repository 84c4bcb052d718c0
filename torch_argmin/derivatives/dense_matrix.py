"""Dense symmetric matrices ``(B, n, n)`` for the Newton and sensitivity solves: products, an
undamped LU solve and the damped Cholesky factorisation (the damping rules:
:mod:`torch_argmin.derivatives.damping`). Not to be confused with
:mod:`torch_argmin.derivatives.dense`, the autograd derivatives that build such matrices."""
from __future__ import annotations

import torch

from .damping import SAFETY, damped_retry, matrix_scale
from .factor import Factor


class DenseSymmetric:
    """A batch of dense symmetric matrices ``(B, n, n)``."""

    def __init__(self, matrix: torch.Tensor):
        self.matrix = matrix

    def to_dense(self) -> torch.Tensor:
        return self.matrix

    def diagonal(self) -> torch.Tensor:
        """``(B, n)``."""
        return self.matrix.diagonal(dim1=-2, dim2=-1)

    def finite(self) -> torch.Tensor:
        """``(B,)`` bool: every entry finite."""
        return torch.isfinite(self.matrix).flatten(1).all(1)

    def matvec(self, x: torch.Tensor) -> torch.Tensor:
        """``x (B, n)`` -> ``(B, n)``."""
        return (self.matrix @ x.unsqueeze(-1)).squeeze(-1)

    def solve_lu(self, rhs: torch.Tensor, free: torch.Tensor | None = None):
        """``A x = rhs`` by LU with partial pivoting, no damping (indefinite is fine):
        ``rhs (B, n)`` -> x ``(B, n)`` and singular ``(B,)`` bool (x = 0 there). ``free (B, n)``:
        restrict to the free variables (fixed ones get an identity row and column, x = 0)."""
        a = self.matrix
        if free is not None:
            f = free.to(a.dtype)
            a = f[:, :, None] * a * f[:, None, :] + torch.diag_embed(1.0 - f)
            rhs = rhs * f
        lu, piv, info = torch.linalg.lu_factor_ex(a)
        singular = info != 0
        x = torch.linalg.lu_solve(lu, piv, rhs.unsqueeze(-1)).squeeze(-1)
        return torch.where(singular[:, None] | ~torch.isfinite(x), torch.zeros_like(x), x), singular | \
            ~torch.isfinite(x).all(1)

    def take(self, rows: torch.Tensor) -> "DenseSymmetric":
        """The problems ``rows`` of the batch."""
        return DenseSymmetric(self.matrix[rows])

    def assign(self, rows: torch.Tensor, other: "DenseSymmetric") -> None:
        """Overwrite the problems ``rows`` with those of ``other`` (in place)."""
        self.matrix[rows] = other.matrix

    def factor(self, free: torch.Tensor | None = None, damping: torch.Tensor | None = None,
               start: torch.Tensor | None = None) -> Factor:
        """``free (B, n)`` bool or None (all free); ``damping (B,)``: use exactly this damping;
        ``start (B,)``: the least damping to try first (more where it fails)."""
        a = self.matrix
        n = a.shape[-1]
        if free is not None:
            f = free.to(a.dtype)
            a = f[:, :, None] * a * f[:, None, :] + torch.diag_embed(1.0 - f)
        scale = matrix_scale(a.diagonal(dim1=-2, dim2=-1).abs().amax(-1))
        eye = torch.eye(n, dtype=a.dtype, device=a.device)

        def attempt(idx, lam):
            chol, info = torch.linalg.cholesky_ex(a[idx] + lam[:, None, None] * eye)
            return chol, info == 0

        # the least eigenvalue says how much damping makes the matrix positive definite
        guess = lambda idx: SAFETY * (-torch.linalg.eigvalsh(a[idx])[:, 0]).clamp(min=0.0)
        damping, ok, pieces = damped_retry(scale, attempt, guess, fixed=damping, start=start)
        chol = torch.zeros_like(a)
        for idx, c, good in pieces:
            chol[idx[good]] = c[good]
        return self._factor_from(chol, damping, ok, free)

    @staticmethod
    def _factor_from(chol, damping, ok, free) -> Factor:
        mask = None if free is None else free.to(chol.dtype)

        def solve(rhs):  # (B, n, k)
            r = rhs if mask is None else rhs * mask[:, :, None]
            x = torch.cholesky_solve(r, chol)
            x = torch.where(ok[:, None, None], x, torch.zeros_like(x))
            return x if mask is None else x * mask[:, :, None]

        return Factor(damping, ok, solve)
