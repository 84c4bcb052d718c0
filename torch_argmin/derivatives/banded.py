"""Block-banded symmetric matrices ``kron(Q, I_d) + blockdiag(D_1 .. D_T)``: the Hessians of the
trajectory problems (:class:`BlockBanded`), and the dense ``Q`` of a band (:func:`dense_band`).

The matrix itself: products, the diagonal, rows of the batch, the Gauss-Newton model, the safe
damping of its way-point blocks. Its factorisations live beside it: LAPACK on the CPU
(:mod:`torch_argmin.derivatives.lapack`), a batched block-tridiagonal Cholesky in torch
elsewhere (:mod:`torch_argmin.derivatives.block_cholesky`); the damping rules in
:mod:`torch_argmin.derivatives.damping`.
"""
from __future__ import annotations

import torch

from . import block_cholesky, lapack
from .damping import SAFETY
from .dense_matrix import DenseSymmetric
from .factor import Factor


def dense_band(band: torch.Tensor) -> torch.Tensor:
    """The symmetric ``T x T`` matrix of the lower band ``(T, W)``, ``band[t, k] = Q[t, t-k]``."""
    q = torch.diag(band[:, 0])
    for k in range(1, band.shape[1]):
        q = q + torch.diag(band[k:, k], -k) + torch.diag(band[k:, k], k)
    return q


class BlockBanded:
    """``kron(Q, I_d) + blockdiag(D_1 .. D_T)`` for ``T`` way-points of ``d`` variables.

    ``band (T, W)``: ``band[t, k] = Q[t, t-k]``, the lower diagonals of a symmetric banded ``Q``
    shared by the batch; ``blocks (B, T, d, d)``: symmetric per-way-point blocks. Variables are
    time-major: flat index ``t * d + j``. The dense ``n x n`` matrix is never formed except by
    :meth:`to_dense`.
    """

    def __init__(self, band: torch.Tensor, blocks: torch.Tensor, q: torch.Tensor | None = None,
                 gauss_newton: tuple | None = None):
        self.band = band.to(dtype=blocks.dtype, device=blocks.device)
        self.blocks = blocks
        self._q = q  # the dense T x T matrix Q (built on first use when not given)
        # optional: what a Gauss-Newton model of the same cost is made of, built on demand by
        # gauss_newton() (see structured.evaluate): (c (B, T), J_x (B, T, 3, d), J_u (B, T, 3, d),
        # G_u (B, T, 3, 3)); carried along by take / assign
        self.gauss_newton_parts = gauss_newton
        self.B, self.T, self.d = blocks.shape[0], blocks.shape[1], blocks.shape[2]
        self.W = band.shape[1]
        # way-points per super-block of the factorisation: >= W - 1 keeps it block tridiagonal;
        # larger groups mean fewer sequential steps (what costs time at these sizes)
        # (measured here: 5 way-points per group is fastest for a few problems, 3 for large batches)
        self.group = max(self.W - 1, 1, 5 if self.B <= 8 else 3)

    @property
    def n(self) -> int:
        return self.T * self.d

    def diagonal(self) -> torch.Tensor:
        """``(B, n)``."""
        d = self.blocks.diagonal(dim1=-2, dim2=-1) + self.band[:, 0, None]
        return d.reshape(self.B, self.n)

    def finite(self) -> torch.Tensor:
        """``(B,)`` bool: every entry finite (the band is a finite constant)."""
        return torch.isfinite(self.blocks).flatten(1).all(1)

    def to_dense(self) -> torch.Tensor:
        T, d = self.T, self.d
        q = self.q
        eye = torch.eye(d, dtype=q.dtype, device=q.device)
        dense = torch.kron(q, eye).expand(self.B, self.n, self.n).clone()
        for t in range(T):
            dense[:, t * d:(t + 1) * d, t * d:(t + 1) * d] += self.blocks[:, t]
        return dense

    @property
    def q(self) -> torch.Tensor:
        """The dense ``T x T`` matrix ``Q`` (small: T^2 numbers)."""
        if self._q is None:
            self._q = dense_band(self.band)
        return self._q.to(dtype=self.blocks.dtype, device=self.blocks.device)

    def matvec(self, x: torch.Tensor) -> torch.Tensor:
        """``x (B, n)`` -> ``(B, n)``."""
        xt = x.reshape(self.B, self.T, self.d)
        y = (self.blocks @ xt[..., None]).squeeze(-1) + self.q @ xt
        return y.reshape(self.B, self.n)

    def solve_lu(self, rhs: torch.Tensor, free: torch.Tensor | None = None):
        """``A x = rhs`` exactly, no damping (indefinite is fine), as the paper's authors solve
        (by LU): on the CPU, LAPACK's banded Cholesky (``pbtrf``, half the work) for each problem
        where the undamped matrix is positive definite, else banded LU with partial pivoting
        (``gbsv``) -- the same solution to rounding (:func:`lapack.solve_lu`); a dense LU elsewhere.
        ``rhs (B, n)`` -> x ``(B, n)`` and singular ``(B,)`` bool (x = 0 there)."""
        if self.blocks.device.type != "cpu":
            return DenseSymmetric(self.to_dense()).solve_lu(rhs, free)
        return lapack.solve_lu(self, rhs, free)

    def take(self, rows: torch.Tensor) -> "BlockBanded":
        """The problems ``rows`` of the batch."""
        gn = self.gauss_newton_parts
        return BlockBanded(self.band, self.blocks[rows], self._q, None if gn is None else tuple(t[rows] for t in gn))

    def assign(self, rows: torch.Tensor, other: "BlockBanded") -> None:
        """Overwrite the problems ``rows`` with those of ``other`` (same band; in place)."""
        self.blocks[rows] = other.blocks
        mine, theirs = self.gauss_newton_parts, other.gauss_newton_parts
        if mine is not None and theirs is not None:  # the parts may be views: copies, then written
            self.gauss_newton_parts = tuple(t.index_copy(0, rows, o) for t, o in zip(mine, theirs))
        else:
            self.gauss_newton_parts = None

    def with_blocks(self, blocks: torch.Tensor) -> "BlockBanded":
        """The same ``Q`` with other way-point blocks ``(B, T, d, d)`` (no Gauss-Newton parts)."""
        return BlockBanded(self.band, blocks, self._q)

    def gauss_newton(self) -> "BlockBanded":
        """The Gauss-Newton matrix ``kron(Q, I_d) + blockdiag(c J_x^T J_x + J_u^T G_u J_u)``: ``c``
        the position terms' curvature, ``J_x``, ``J_u`` the Jacobians of a way-point's position
        and of its rotation's last row, ``G_u`` the orientation residuals' outer products (positive
        semi-definite, so the matrix is where ``Q`` is). Needs ``evaluate(..., gauss_newton=True)``."""
        if self.gauss_newton_parts is None:
            raise ValueError("gauss_newton: this matrix carries no Gauss-Newton model")
        c, jx, ju, gu = self.gauss_newton_parts
        blocks = c[..., None, None] * (jx.transpose(-1, -2) @ jx) + ju.transpose(-1, -2) @ (gu @ ju)
        return self.with_blocks(blocks)

    def lapack_band(self, free: torch.Tensor | None = None) -> torch.Tensor:
        """The free-restricted matrix in LAPACK's lower band storage, float64 on the CPU:
        ``(B, W d, n)``; fixed variables get an identity row and column (:func:`lapack.band_storage`)."""
        return lapack.band_storage(self, free)

    def factor(self, free: torch.Tensor | None = None, damping: torch.Tensor | None = None,
               route: str = "auto", start: torch.Tensor | None = None) -> Factor:
        """Cholesky of the free-restricted matrix; ``free (B, n)`` bool.

        ``route="lapack"`` (the default on the CPU): LAPACK's banded Cholesky (``dpbtrf``) problem
        by problem, in float64 (:func:`lapack.factor`); ``"blocks"`` (the default elsewhere): a
        batched block-tridiagonal Cholesky in torch (:func:`block_cholesky.factor`). Where plain
        Cholesky fails the matrix is damped (``H_FF + lambda I``) and the factor says so;
        ``damping (B,)`` forces a given damping instead; ``start (B,)`` is the least damping to
        try first (the rules: :mod:`torch_argmin.derivatives.damping`)."""
        if route not in ("auto", "lapack", "blocks"):
            raise ValueError(f"route: expected 'auto', 'lapack' or 'blocks', got {route!r}")
        if route == "lapack" or (route == "auto" and self.blocks.device.type == "cpu"):
            return lapack.factor(self, free, damping, start)
        return block_cholesky.factor(self, free, damping, start)

    def damping_guess(self, idx):
        # kron(Q, I_d) is positive semi-definite for the trajectory problems (Gram matrices of
        # differences, anchors), so H + lambda I is positive definite once lambda exceeds minus the
        # least eigenvalue of the way-point blocks: a safe damping to start the ladder from.
        blocks = torch.nan_to_num(self.blocks[idx], nan=0.0, posinf=0.0, neginf=0.0)
        return SAFETY * (-torch.linalg.eigvalsh(blocks).amin(dim=(1, 2))).clamp(min=0.0)
