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
_SAFETY = 1.1  # damping = 1.1 x (minus the least eigenvalue): positive definite with margin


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
        """``rhs (B, n)`` or ``(B, n, k)`` (zero on fixed variables is enforced) -> same shape."""
        if rhs.dim() == 2:
            return self._solve(rhs.unsqueeze(-1)).squeeze(-1)
        return self._solve(rhs)


_LADDER = (1e-4, 1e-3, 1e-2, 1e-1, 1.0)  # fractions of the safe damping tried at once


def _damped_retry(diag_scale: torch.Tensor, attempt, first: torch.Tensor | None = None,
                  fixed: torch.Tensor | None = None):
    """Run ``attempt(index, damping) -> (payload, ok)`` on the problems ``index``.

    First undamped; where that fails and a safe damping ``first (B,)`` is known, the ladder
    ``first * _LADDER`` is tried in one batched attempt and the least damping that works is kept
    (over-damping slows Newton down); what still fails gets geometrically growing damping.
    With ``fixed (B,)`` only that damping is tried.
    Returns the damping per problem ``(B,)``, ok ``(B,)``, and (index, payload, ok) pieces."""
    b = diag_scale.shape[0]
    dev = diag_scale.device
    if fixed is not None:
        idx = torch.arange(b, device=dev)
        payload, ok = attempt(idx, fixed.to(diag_scale))
        return fixed.to(diag_scale), ok, [(idx, payload, ok)]
    damping = torch.zeros(b, dtype=diag_scale.dtype, device=dev)
    todo = torch.arange(b, device=dev)
    payload, ok = attempt(todo, damping)
    pieces = [(todo, payload, ok)]
    todo = todo[~ok]
    if todo.numel() and first is not None:
        levels = torch.tensor(_LADDER, dtype=diag_scale.dtype, device=dev)
        floor = _DAMPING_START * diag_scale[todo]
        lam = torch.maximum(first[todo][None, :] * levels[:, None], floor[None, :])  # (L, F)
        _, ok_l = attempt(todo.repeat(len(_LADDER)), lam.reshape(-1))
        ok_l = ok_l.reshape(len(_LADDER), -1)
        pick = torch.where(ok_l.any(0), ok_l.float().argmax(0), torch.full_like(todo, len(_LADDER) - 1))
        lam_pick = lam.gather(0, pick[None]).squeeze(0)
        payload, ok = attempt(todo, lam_pick)
        pieces.append((todo, payload, ok))
        damping[todo] = torch.where(ok, lam_pick, damping[todo])
        todo = todo[~ok]
    base = _DAMPING_START * diag_scale if first is None else torch.maximum(first, _DAMPING_START * diag_scale)
    for i in range(_DAMPING_TRIES):
        if todo.numel() == 0:
            break
        lam = base[todo] * (_DAMPING_GROWTH ** (i + 1 if first is not None else i))
        payload, ok = attempt(todo, lam)
        pieces.append((todo, payload, ok))
        damping[todo] = torch.where(ok, lam, damping[todo])
        todo = todo[~ok]
    ok_all = torch.ones(b, dtype=torch.bool, device=dev)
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


        guess = None
        if damping is None:
            chol0, info = torch.linalg.cholesky_ex(a)
            if bool((info == 0).all()):
                return self._factor_from(chol0, torch.zeros_like(scale), info == 0, free)
            # the least eigenvalue says how much damping makes the matrix positive definite
            guess = _SAFETY * (-torch.linalg.eigvalsh(a)[:, 0]).clamp(min=0.0)
        damping, ok, pieces = _damped_retry(scale, attempt, guess, fixed=damping)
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

    def _columns(self, free, idx, lam):
        """Block columns of the free-restricted, damped matrix for problems ``idx``, padded with
        ``W - 1`` identity blocks before and after: ``(b, T + 2(W-1), W*d, d)``, where column ``s``
        holds the blocks ``(s-W+1 .. s, s)``."""
        T, d, W = self.T, self.d, self.W
        dt, dev = self.blocks.dtype, self.blocks.device
        eye = torch.eye(d, dtype=dt, device=dev)
        blocks = self.blocks[idx]
        b = blocks.shape[0]
        f = torch.ones(b, T, d, dtype=dt, device=dev) if free is None else \
            free.reshape(self.B, T, d)[idx].to(dt)
        diag = blocks + self.band[:, 0, None, None] * eye
        diag = f[..., :, None] * diag * f[..., None, :] + torch.diag_embed(1.0 - f) \
            + lam[:, None, None, None] * eye
        pad = W - 1
        tp = T + 2 * pad
        cols = torch.zeros(b, tp, W, d, d, dtype=dt, device=dev)
        cols[:, :pad, W - 1] = eye
        cols[:, tp - pad:, W - 1] = eye
        cols[:, pad:pad + T, W - 1] = diag
        for k in range(1, W):  # block (s-k, s) = band[s, k] * diag(f_{s-k} f_s), s >= k
            c = self.band[k:, k, None] * f[:, k:] * f[:, :-k]  # (b, T-k, d)
            cols[:, pad + k:pad + T, W - 1 - k] = torch.diag_embed(c)
        return cols.reshape(b, tp, W * d, d)

    def factor(self, free: torch.Tensor | None = None, damping: torch.Tensor | None = None) -> Factor:
        """Batched block-banded Cholesky of the free-restricted matrix; ``free (B, n)`` bool.

        Where plain Cholesky fails the matrix is damped (``H_FF + lambda I``) and the factor says so;
        ``damping (B,)`` forces a given damping instead."""
        T, d, W = self.T, self.d, self.W
        pad, wd = W - 1, W * d
        dt, dev = self.blocks.dtype, self.blocks.device
        eye = torch.eye(d, dtype=dt, device=dev)
        f = None if free is None else free.reshape(self.B, T, d).to(dt)
        diag = self.blocks.diagonal(dim1=-2, dim2=-1) + self.band[:, 0, None]
        if f is not None:
            diag = diag * f + (1.0 - f)
        scale = 1.0 + diag.abs().amax(dim=(1, 2))

        def attempt(idx, lam):
            """Right-looking block Cholesky over a rolling window of W block rows."""
            cols = self._columns(free, idx, lam)  # (b, Tp, W d, d)
            b = cols.shape[0]
            window = torch.zeros(b, wd, wd, dtype=dt, device=dev)
            for j in range(W):  # the first W padded columns, both triangles
                for i in range(j + 1):
                    blk = cols[:, j, (W - 1 - j + i) * d:(W - j + i) * d]  # block (i, j)
                    window[:, i * d:(i + 1) * d, j * d:(j + 1) * d] = blk
                    window[:, j * d:(j + 1) * d, i * d:(i + 1) * d] = blk.transpose(1, 2)
            l00s, lcs = [], []
            ok = torch.ones(b, dtype=torch.bool, device=dev)
            for t in range(T + pad):
                l00, info = torch.linalg.cholesky_ex(window[:, :d, :d].contiguous())
                ok &= info == 0
                l00 = torch.where(ok[:, None, None], l00, eye)  # failed problems are redone
                lc = torch.linalg.solve_triangular(l00, window[:, d:, :d].transpose(1, 2),
                                                   upper=False).transpose(1, 2)  # (b, (W-1) d, d)
                trailing = window[:, d:, d:] - lc @ lc.transpose(1, 2)
                l00s.append(l00)
                lcs.append(lc)
                if t + W < T + 2 * pad:
                    new = cols[:, t + W]  # blocks (t+1 .. t+W, t+W)
                    window = torch.cat((torch.cat((trailing, new[:, :-d]), 2),
                                        new.transpose(1, 2)), 1)
            return (torch.stack(l00s, 1), torch.stack(lcs, 1)), ok

        # kron(Q, I_d) is positive semi-definite for the trajectory problems (Gram matrices of
        # differences, anchors), so H + lambda I is positive definite once lambda exceeds minus the
        # least eigenvalue of the way-point blocks: a safe damping to start the ladder from.
        guess = None
        if damping is None:
            least = torch.linalg.eigvalsh(self.blocks).amin(dim=(1, 2))
            guess = _SAFETY * (-least).clamp(min=0.0)
        damping, ok, pieces = _damped_retry(scale, attempt, guess, fixed=damping)
        if len(pieces) == 1:
            l00, lc = pieces[0][1]
        else:
            steps = T + pad
            l00 = eye.expand(self.B, steps, d, d).clone()
            lc = torch.zeros(self.B, steps, wd - d, d, dtype=dt, device=dev)
            for idx, (p00, pc), good in pieces:
                l00[idx[good]] = p00[good]
                lc[idx[good]] = pc[good]
        mask = f

        def solve(rhs):  # (B, n, k)
            k_rhs = rhs.shape[-1]
            r = rhs.reshape(self.B, T, d, k_rhs)
            if mask is not None:
                r = r * mask[..., None]
            r = torch.cat((torch.zeros(self.B, pad, d, k_rhs, dtype=dt, device=dev), r), 1)
            pending = torch.zeros(self.B, wd - d, k_rhs, dtype=dt, device=dev)
            zeros = torch.zeros(self.B, d, k_rhs, dtype=dt, device=dev)
            ys = []
            for t in range(T + pad):
                y = torch.linalg.solve_triangular(l00[:, t], r[:, t] + pending[:, :d], upper=False)
                pending = torch.cat((pending[:, d:], zeros), 1) - lc[:, t] @ y
                ys.append(y)
            xs = []
            later = torch.zeros(self.B, wd - d, k_rhs, dtype=dt, device=dev)  # x_{t+1 .. t+W-1}
            for t in range(T + pad - 1, -1, -1):
                x = torch.linalg.solve_triangular(l00[:, t].transpose(1, 2),
                                                  ys[t] - lc[:, t].transpose(1, 2) @ later, upper=True)
                later = torch.cat((x, later[:, :-d]), 1)
                xs.append(x)
            out = torch.stack(xs[::-1][pad:], 1)  # (B, T, d, k)
            out = torch.where(ok[:, None, None, None], out, torch.zeros_like(out))
            if mask is not None:
                out = out * mask[..., None]
            return out.reshape(self.B, self.n, k_rhs)

        return Factor(damping, ok, solve)
