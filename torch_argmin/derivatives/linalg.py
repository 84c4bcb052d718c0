"""Symmetric matrices for the Newton and sensitivity solves: a dense one and a block-banded one.

Both offer ``matvec``, ``to_dense`` and ``factor(free)``: a Cholesky factorisation of the matrix
restricted to the free variables (fixed variables get an identity row/column), with a damped
fallback ``H + lambda I`` for problems whose matrix is not positive definite. Every factor reports,
per problem, the damping it needed, so nothing is damped silently.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

_DAMPING_START = 1e-10  # relative to 1 + max |diag|
_DAMPING_GROWTH = 100.0
_DAMPING_TRIES = 8


@dataclass
class Factor:
    """A factorisation of ``H_FF + damping I`` per problem; ``solve(rhs)`` works on flat ``(B, n)``.

    ``damping (B,)``: 0 where plain Cholesky succeeded; ``damped (B,)`` bool; ``ok (B,)`` False where
    even the largest damping failed (such problems get a zero solution).
    """

    damping: torch.Tensor
    ok: torch.Tensor
    _solve: object

    @property
    def damped(self) -> torch.Tensor:
        return self.damping > 0

    def solve(self, rhs: torch.Tensor) -> torch.Tensor:
        """``rhs (B, n)`` (zero on fixed variables is enforced) -> ``(B, n)``."""
        return self._solve(rhs)


def _damped_retry(diag_scale: torch.Tensor, attempt, first: torch.Tensor | None = None,
                  fixed: torch.Tensor | None = None):
    """Run ``attempt(index, damping) -> (payload, ok)`` on the problems ``index``, first undamped,
    then with damping ``first`` (a per-problem guess, if given) and then grown geometrically
    where it still failed.

    With ``fixed (B,)`` only that damping is tried.
    Returns the damping per problem ``(B,)``, ok ``(B,)``, and (index, payload, ok) pieces."""
    b = diag_scale.shape[0]
    if fixed is not None:
        idx = torch.arange(b, device=diag_scale.device)
        payload, ok = attempt(idx, fixed.to(diag_scale))
        return fixed.to(diag_scale), ok, [(idx, payload, ok)]
    damping = torch.zeros(b, dtype=diag_scale.dtype, device=diag_scale.device)
    todo = torch.arange(b, device=diag_scale.device)
    pieces = []
    lam = torch.zeros_like(diag_scale)
    base = _DAMPING_START * diag_scale if first is None else torch.maximum(first, _DAMPING_START * diag_scale)
    for i in range(_DAMPING_TRIES + 1):
        payload, ok = attempt(todo, lam[todo])
        pieces.append((todo, payload, ok))
        damping[todo] = torch.where(ok, lam[todo], damping[todo])
        todo = todo[~ok]
        if todo.numel() == 0:
            break
        lam = base * (_DAMPING_GROWTH ** i)
    ok_all = torch.ones(b, dtype=torch.bool, device=diag_scale.device)
    ok_all[todo] = False
    return damping, ok_all, pieces


class DenseSymmetric:
    """A batch of dense symmetric matrices ``(B, n, n)``."""

    def __init__(self, matrix: torch.Tensor):
        self.matrix = matrix

    def to_dense(self) -> torch.Tensor:
        return self.matrix

    def matvec(self, x: torch.Tensor) -> torch.Tensor:
        """``x (B, n)`` -> ``(B, n)``."""
        return (self.matrix @ x.unsqueeze(-1)).squeeze(-1)

    def factor(self, free: torch.Tensor | None = None, damping: torch.Tensor | None = None) -> Factor:
        """``free (B, n)`` bool or None (all free); ``damping (B,)``: use exactly this damping."""
        a = self.matrix
        b, n = a.shape[0], a.shape[-1]
        if free is not None:
            f = free.to(a.dtype)
            a = f[:, :, None] * a * f[:, None, :] + torch.diag_embed(1.0 - f)
        scale = 1.0 + a.diagonal(dim1=-2, dim2=-1).abs().amax(-1)
        eye = torch.eye(n, dtype=a.dtype, device=a.device)

        def attempt(idx, lam):
            chol, info = torch.linalg.cholesky_ex(a[idx] + lam[:, None, None] * eye)
            return chol, info == 0

        damping, ok, pieces = _damped_retry(scale, attempt, fixed=damping)
        chol = torch.zeros_like(a)
        for idx, c, good in pieces:
            chol[idx[good]] = c[good]
        mask = None if free is None else free.to(a.dtype)

        def solve(rhs):
            r = rhs if mask is None else rhs * mask
            x = torch.cholesky_solve(r.unsqueeze(-1), chol).squeeze(-1)
            x = torch.where(ok[:, None], x, torch.zeros_like(x))
            return x if mask is None else x * mask

        return Factor(damping, ok, solve)


class BlockBanded:
    """``kron(Q, I_d) + blockdiag(D_1 .. D_T)`` for ``T`` way-points of ``d`` variables.

    ``band (T, W)``: ``band[t, k] = Q[t, t-k]``, the lower diagonals of a symmetric banded ``Q``
    shared by the batch; ``blocks (B, T, d, d)``: symmetric per-way-point blocks. Variables are
    time-major: flat index ``t * d + j``. The dense ``n x n`` matrix is never formed except by
    :meth:`to_dense`.
    """

    def __init__(self, band: torch.Tensor, blocks: torch.Tensor):
        self.band = band.to(dtype=blocks.dtype, device=blocks.device)
        self.blocks = blocks
        self.B, self.T, self.d = blocks.shape[0], blocks.shape[1], blocks.shape[2]
        self.W = band.shape[1]

    @property
    def n(self) -> int:
        return self.T * self.d

    def to_dense(self) -> torch.Tensor:
        T, d = self.T, self.d
        q = torch.zeros(T, T, dtype=self.blocks.dtype, device=self.blocks.device)
        for k in range(self.W):
            diag = self.band[k:, k]
            q = q + torch.diag(diag, -k) + (torch.diag(diag, k) if k else 0)
        eye = torch.eye(d, dtype=q.dtype, device=q.device)
        dense = torch.kron(q, eye).expand(self.B, self.n, self.n).clone()
        for t in range(T):
            dense[:, t * d:(t + 1) * d, t * d:(t + 1) * d] += self.blocks[:, t]
        return dense

    def matvec(self, x: torch.Tensor) -> torch.Tensor:
        """``x (B, n)`` -> ``(B, n)``."""
        xt = x.reshape(self.B, self.T, self.d)
        y = torch.einsum("btij,btj->bti", self.blocks, xt) + self.band[:, 0, None] * xt
        for k in range(1, self.W):
            c = self.band[k:, k, None]
            y[:, k:] += c * xt[:, :-k]
            y[:, :-k] += c * xt[:, k:]
        return y.reshape(self.B, self.n)

    def _blocks_of(self, free):
        """Lower blocks ``A[t][k]`` (block (t, t-k)) of the free-restricted matrix, ``(B, d, d)`` each."""
        T, d, W = self.T, self.d, self.W
        eye = torch.eye(d, dtype=self.blocks.dtype, device=self.blocks.device)
        f = None if free is None else free.reshape(self.B, T, d).to(self.blocks.dtype)
        rows = []
        for t in range(T):
            row = []
            for k in range(min(W, t + 1)):
                if k == 0:
                    a = self.blocks[:, t] + self.band[t, 0] * eye
                    if f is not None:
                        a = f[:, t, :, None] * a * f[:, t, None, :] + torch.diag_embed(1.0 - f[:, t])
                else:
                    a = self.band[t, k] * eye.expand(self.B, d, d)
                    if f is not None:
                        a = a * (f[:, t, :, None] * f[:, t - k, None, :])
                row.append(a)
            rows.append(row)
        return rows

    def factor(self, free: torch.Tensor | None = None, damping: torch.Tensor | None = None) -> Factor:
        """Batched block-banded Cholesky of the free-restricted matrix; ``free (B, n)`` bool.

        Where plain Cholesky fails the matrix is damped (``H_FF + lambda I``) and the factor says so;
        ``damping (B,)`` forces a given damping instead."""
        T, d, W = self.T, self.d, self.W
        a = self._blocks_of(free)
        diag = torch.stack([a[t][0].diagonal(dim1=-2, dim2=-1) for t in range(T)], 1)
        scale = 1.0 + diag.abs().amax(dim=(1, 2))
        eye = torch.eye(d, dtype=self.blocks.dtype, device=self.blocks.device)

        def attempt(idx, lam):
            ok = torch.ones(idx.numel(), dtype=torch.bool, device=idx.device)
            low = []  # low[t][k] = L block (t, t-k)
            everyone = idx.numel() == self.B
            for t in range(T):
                row = [None] * min(W, t + 1)
                for k in range(len(row) - 1, 0, -1):
                    s = a[t][k] if everyone else a[t][k][idx]
                    for j in range(k + 1, len(row)):
                        s = s - row[j] @ low[t - k][j - k].transpose(-1, -2)
                    # row[k] @ L[t-k][0]^T = s
                    row[k] = torch.linalg.solve_triangular(low[t - k][0], s.transpose(-1, -2),
                                                           upper=False).transpose(-1, -2)
                s = (a[t][0] if everyone else a[t][0][idx]) + lam[:, None, None] * eye
                for k in range(1, len(row)):
                    s = s - row[k] @ row[k].transpose(-1, -2)
                row[0], info = torch.linalg.cholesky_ex(s)
                ok &= info == 0
                # keep later steps finite for failed problems; they are redone with damping
                row[0] = torch.where(ok[:, None, None], row[0], eye.expand_as(row[0]))
                low.append(row)
            return low, ok

        # kron(Q, I) is positive semi-definite for the trajectory problems (Gram matrices of
        # differences, anchors), so H + lambda I is positive definite once lambda exceeds minus the
        # least eigenvalue of the way-point blocks: a damping that works in one retry.
        least = torch.linalg.eigvalsh(self.blocks).amin(dim=(1, 2))
        guess = (-least).clamp(min=0.0) * (1.0 + 1e-6)
        damping, ok, pieces = _damped_retry(scale, attempt, guess, fixed=damping)
        low = [[None] * min(W, t + 1) for t in range(T)]
        for t in range(T):
            for k in range(len(low[t])):
                if len(pieces) == 1 and bool(pieces[0][2].all()):
                    low[t][k] = pieces[0][1][t][k]
                    continue
                blk = eye.expand(self.B, d, d).clone() if k == 0 else torch.zeros(self.B, d, d, dtype=eye.dtype, device=eye.device)
                for idx, piece, good in pieces:
                    blk[idx[good]] = piece[t][k][good]
                low[t][k] = blk
        mask = None if free is None else free.reshape(self.B, T, d).to(self.blocks.dtype)

        def solve(rhs):
            r = rhs.reshape(self.B, T, d)
            if mask is not None:
                r = r * mask
            y = []
            for t in range(T):
                s = r[:, t, :, None]
                for k in range(1, len(low[t])):
                    s = s - low[t][k] @ y[t - k]
                y.append(torch.linalg.solve_triangular(low[t][0], s, upper=False))
            x = [None] * T
            for t in range(T - 1, -1, -1):
                s = y[t]
                for k in range(1, W):
                    if t + k < T:
                        s = s - low[t + k][k].transpose(-1, -2) @ x[t + k]
                x[t] = torch.linalg.solve_triangular(low[t][0].transpose(-1, -2), s, upper=True)
            out = torch.cat(x, dim=-1).transpose(-1, -2).reshape(self.B, T, d)
            out = torch.where(ok[:, None, None], out, torch.zeros_like(out))
            if mask is not None:
                out = out * mask
            return out.reshape(self.B, self.n)

        return Factor(damping, ok, solve)
