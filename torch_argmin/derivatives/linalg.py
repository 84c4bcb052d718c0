"""Symmetric matrices for the Newton and sensitivity solves: a dense one and a block-banded one.

Both offer ``matvec``, ``to_dense`` and ``factor(free)``: a Cholesky factorisation of the matrix
restricted to the free variables (fixed variables get an identity row/column), with a damped
fallback ``H + lambda I`` for problems whose matrix is not positive definite. Every factor reports,
per problem, the damping it needed, so nothing is damped silently.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

DAMPING_START = 1e-10  # relative to 1 + max |diag|
DAMPING_GROWTH = 100.0
DAMPING_TRIES = 8
SAFETY = 1.1  # damping = 1.1 x (minus the least eigenvalue): positive definite with margin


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


LADDER = (1e-3, 1e-1, 1.0)  # fractions of the safe damping tried at once


def _select(payload, rows):
    """Rows of an attempt's payload: a tensor or a tuple of tensors with the batch first."""
    return tuple(p[rows] for p in payload) if isinstance(payload, tuple) else payload[rows]


def _damped_retry(diag_scale: torch.Tensor, attempt, first=None,
                  fixed: torch.Tensor | None = None, start: torch.Tensor | None = None,
                  sequential: bool = False):
    """Run ``attempt(index, damping) -> (payload, ok)`` on the problems ``index``.

    First undamped; where that fails and a safe damping ``first`` is known (a ``(B,)`` tensor, or
    a function of the failed indices, so that it is computed only when needed), the ladder
    ``first * LADDER`` is tried in one batched attempt and the least damping that works is kept
    (over-damping slows Newton down); what still fails gets geometrically growing damping.
    ``sequential``: for an ``attempt`` that factors problem by problem anyway (LAPACK), the ladder
    is tried level by level from the least, each level only where the lower ones failed: the
    same damping is kept, with fewer factorisations.
    With ``fixed (B,)`` only that damping is tried; with ``start (B,)`` the first attempt uses
    that damping instead of none, and later ones at least 10 times it.
    Returns the damping per problem ``(B,)``, ok ``(B,)``, and (index, payload, ok) pieces."""
    b = diag_scale.shape[0]
    dev = diag_scale.device
    if fixed is not None:
        idx = torch.arange(b, device=dev)
        payload, ok = attempt(idx, fixed.to(diag_scale))
        return fixed.to(diag_scale), ok, [(idx, payload, ok)]
    damping = torch.zeros(b, dtype=diag_scale.dtype, device=dev) if start is None else start.to(diag_scale).clone()
    todo = torch.arange(b, device=dev)
    payload, ok = attempt(todo, damping)
    least = 10.0 * damping  # what a retry must exceed
    pieces = [(todo, payload, ok)]
    todo = todo[~ok]
    safe = torch.zeros_like(diag_scale)  # the safe damping, computed only where it is needed
    if todo.numel() and first is not None:
        safe[todo] = first(todo) if callable(first) else first[todo]
        levels = torch.tensor(LADDER, dtype=diag_scale.dtype, device=dev)
        floor = DAMPING_START * diag_scale[todo]
        lam = torch.maximum(safe[todo][None, :] * levels[:, None], torch.maximum(floor, least[todo])[None, :])
        if sequential:  # the levels are non-decreasing: the first that works is the least
            rest = torch.arange(todo.numel(), device=dev)
            for level in range(len(LADDER)):
                if rest.numel() == 0:
                    break
                payload, ok = attempt(todo[rest], lam[level, rest])
                pieces.append((todo[rest], payload, ok))
                damping[todo[rest[ok]]] = lam[level, rest[ok]]
                rest = rest[~ok]
            todo = todo[rest]
        else:  # one batched attempt of every level
            payload_l, ok_l = attempt(todo.repeat(len(LADDER)), lam.reshape(-1))
            ok_l = ok_l.reshape(len(LADDER), -1)
            pick = torch.where(ok_l.any(0), ok_l.float().argmax(0), torch.full_like(todo, len(LADDER) - 1))
            lam_pick = lam.gather(0, pick[None]).squeeze(0)
            cols = torch.arange(todo.numel(), device=dev)
            ok = ok_l[pick, cols]
            pieces.append((todo, _select(payload_l, pick * todo.numel() + cols), ok))
            damping[todo] = torch.where(ok, lam_pick, damping[todo])
            todo = todo[~ok]
    base = torch.maximum(torch.maximum(safe, DAMPING_START * diag_scale), least)
    for i in range(DAMPING_TRIES):
        if todo.numel() == 0:
            break
        lam = base[todo] * (DAMPING_GROWTH ** (i + 1 if first is not None else i))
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

    def diagonal(self) -> torch.Tensor:
        """``(B, n)``."""
        return self.matrix.diagonal(dim1=-2, dim2=-1)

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
        scale = 1.0 + a.diagonal(dim1=-2, dim2=-1).abs().amax(-1)
        eye = torch.eye(n, dtype=a.dtype, device=a.device)

        def attempt(idx, lam):
            chol, info = torch.linalg.cholesky_ex(a[idx] + lam[:, None, None] * eye)
            return chol, info == 0


        # the least eigenvalue says how much damping makes the matrix positive definite
        guess = lambda idx: SAFETY * (-torch.linalg.eigvalsh(a[idx])[:, 0]).clamp(min=0.0)
        damping, ok, pieces = _damped_retry(scale, attempt, guess, fixed=damping, start=start)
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


@functools.lru_cache(maxsize=32)
def _band_layout(T: int, d: int, W: int):
    """Index maps into LAPACK's lower band storage ``ab (W d, n)``, ``ab[i - j, j] = A[i, j]``,
    flattened: where the lower triangles of the way-point blocks ``(T, d, d)`` go (source and
    destination flat indices), and where ``kron(Q, I_d)`` goes (its entries ``Q[t, t - L]`` from
    the lower band ``(T, W)``: source and destination; they only fill the rows ``k = L d``)."""
    t, a, b = np.meshgrid(np.arange(T), np.arange(d), np.arange(d), indexing="ij")
    keep = a >= b
    t, a, b = t[keep], a[keep], b[keep]
    n = T * d
    src = (t * d + a) * d + b
    dst = (a - b) * n + t * d + b
    lag, col = [], []
    for L in range(W):
        j = np.arange(n - L * d)
        lag.append(np.full(j.shape, L))
        col.append(j)
    lag, col = np.concatenate(lag), np.concatenate(col)
    q_src = (lag + col // d) * W + lag  # band[t, L] with t = L + (column's way-point)
    q_dst = lag * d * n + col
    with torch.inference_mode(False), torch.no_grad():  # cached: ordinary constants, also in a solve
        return tuple(torch.as_tensor(x, dtype=torch.long) for x in (src, dst, q_src, q_dst))


def dense_band(band: torch.Tensor) -> torch.Tensor:
    """The symmetric ``T x T`` matrix of the lower band ``(T, W)``, ``band[t, k] = Q[t, t-k]``."""
    q = torch.diag(band[:, 0])
    for k in range(1, band.shape[1]):
        q = q + torch.diag(band[k:, k], -k) + torch.diag(band[k:, k], k)
    return q


def _block_tridiagonal_cholesky(dia: torch.Tensor, sub: torch.Tensor):
    """Cholesky of a batch of block-tridiagonal matrices: diagonal blocks ``dia (B, S, g, g)``,
    sub-diagonal blocks ``sub (B, S, g, g)`` (``sub[:, s]`` couples super-blocks s and s-1).
    Returns the diagonal factors ``L(s, s)``, the off-diagonal ``L(s, s-1)`` (zero at s = 0), and
    ``ok (B,)``; where a problem's factorisation fails, its remaining factors are identities."""
    b, S, gd = dia.shape[0], dia.shape[1], dia.shape[2]
    eye = torch.eye(gd, dtype=dia.dtype, device=dia.device)
    ok = torch.ones(b, dtype=torch.bool, device=dia.device)
    ls, offs = [], []
    off = None  # L(s, s-1)
    for s in range(S):
        a = dia[:, s] if off is None else dia[:, s] - off @ off.transpose(1, 2)
        l, info = torch.linalg.cholesky_ex(a)
        ok &= info == 0
        l = torch.where(ok[:, None, None], l, eye)  # failed problems are redone
        ls.append(l)
        offs.append(torch.zeros_like(l) if off is None else off)
        if s + 1 < S:  # L(s+1, s) = E(s+1) L(s, s)^-T
            off = torch.linalg.solve_triangular(l, sub[:, s + 1].transpose(1, 2), upper=False).transpose(1, 2)
    return torch.stack(ls, 1), torch.stack(offs, 1), ok


def _block_tridiagonal_solve(ldiag: torch.Tensor, loff: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """``L L^T x = r`` with the factors of :func:`_block_tridiagonal_cholesky`; ``r (B, S, g, k)``:
    forward substitution over the super-blocks, then backward."""
    S = ldiag.shape[1]
    ys = []
    for s in range(S):
        v = r[:, s] if s == 0 else r[:, s] - loff[:, s] @ ys[-1]
        ys.append(torch.linalg.solve_triangular(ldiag[:, s], v, upper=False))
    xs = [None] * S
    for s in range(S - 1, -1, -1):
        v = ys[s] if s == S - 1 else ys[s] - loff[:, s + 1].transpose(1, 2) @ xs[s + 1]
        xs[s] = torch.linalg.solve_triangular(ldiag[:, s].transpose(1, 2), v, upper=True)
    return torch.stack(xs, 1)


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

    def _superblocks(self, free, idx, lam):
        """The free-restricted, damped matrix of problems ``idx`` as a block-tridiagonal matrix of
        super-blocks of ``g`` way-points (``g >= W - 1``, so only neighbouring super-blocks couple):
        diagonal ``(b, S, g d, g d)`` and sub-diagonal ``(b, S, g d, g d)`` (block (s, s-1); s = 0 is
        zero). ``T`` is padded with identity way-points to ``S g``."""
        T, d, g = self.T, self.d, self.group
        dt, dev = self.blocks.dtype, self.blocks.device
        S = -(-T // g)
        tp = S * g
        q = torch.zeros(tp, tp, dtype=dt, device=dev)  # the scalar T x T band, padded: small
        q[:T, :T] = self.q
        blocks = torch.zeros(idx.numel(), tp, d, d, dtype=dt, device=dev)
        blocks[:, :T] = self.blocks[idx]
        f = torch.zeros(idx.numel(), tp, d, dtype=dt, device=dev)
        f[:, :T] = 1.0 if free is None else free.reshape(self.B, T, d)[idx].to(dt)
        eye = torch.eye(d, dtype=dt, device=dev)
        # (b, S, g, g', d, d'): way-point rows t = s g + i, columns s' g + j of super-block (s, s')
        qd = q.reshape(S, g, S, g)
        sd = torch.arange(S, device=dev)
        diag_q = qd[sd, :, sd, :]  # (S, g, g)
        sub_q = torch.zeros_like(diag_q)
        sub_q[1:] = qd[sd[1:], :, sd[1:] - 1, :]
        fr = f.reshape(-1, S, g, d)
        dia = diag_q[None, :, :, None, :, None] * eye[None, None, None, :, None, :]
        dia = dia.expand(fr.shape[0], S, g, d, g, d).clone()
        gi = torch.arange(g, device=dev)
        dia[:, :, gi, :, gi, :] += blocks.reshape(-1, S, g, d, d).permute(2, 0, 1, 3, 4)
        sub = (sub_q[None, :, :, None, :, None] * eye[None, None, None, :, None, :]).expand_as(dia)
        if free is not None or tp > T:
            dia = dia * fr[:, :, :, :, None, None] * fr[:, :, None, None, :, :]
            fprev = torch.zeros_like(fr)
            fprev[:, 1:] = fr[:, :-1]
            sub = sub * fr[:, :, :, :, None, None] * fprev[:, :, None, None, :, :]
        dia = dia.reshape(-1, S, g * d, g * d)
        dia = dia + torch.diag_embed(1.0 - fr.reshape(-1, S, g * d) + lam[:, None, None])
        return dia, sub.reshape(-1, S, g * d, g * d)

    def solve_lu(self, rhs: torch.Tensor, free: torch.Tensor | None = None):
        """``A x = rhs`` exactly, no damping (indefinite is fine), as the paper's authors solve
        (by LU): on the CPU, LAPACK's banded Cholesky (``pbtrf``, half the work) for each problem
        where the undamped matrix is positive definite, else banded LU with partial pivoting
        (``gbsv``) -- the same solution to rounding; a dense LU elsewhere.
        ``rhs (B, n)`` -> x ``(B, n)`` and singular ``(B,)`` bool (x = 0 there)."""
        if self.blocks.device.type != "cpu":
            return DenseSymmetric(self.to_dense()).solve_lu(rhs, free)
        from scipy.linalg import lapack

        low = self.lapack_band(free).numpy()  # (B, kd + 1, n) per problem, lower storage
        kd, n = low.shape[1] - 1, self.n
        r = rhs.detach().to("cpu", torch.float64).numpy()
        if free is not None:
            r = r * free.reshape(self.B, n).to("cpu", torch.float64).numpy()
        out = np.zeros_like(r)
        singular = np.zeros(self.B, dtype=bool)
        indefinite = []
        for i in range(self.B):
            chol, info = lapack.dpbtrf(low[i], lower=1)
            if info == 0:
                out[i], _ = lapack.dpbtrs(chol, r[i], lower=1)
            else:
                indefinite.append(i)
        if indefinite:
            # general band storage for gbsv (kd rows of workspace on top): full[2kd + i - j, j] = A[i, j]
            sub = low[indefinite]
            full = np.zeros((len(indefinite), 3 * kd + 1, n))
            for k in range(kd + 1):
                full[:, 2 * kd + k, :n - k] = sub[:, k, :n - k]
                full[:, 2 * kd - k, k:] = sub[:, k, :n - k]
            for row, i in enumerate(indefinite):
                _, _, x, info = lapack.dgbsv(kd, kd, full[row], r[i])
                if info == 0:
                    out[i] = x
                else:
                    singular[i] = True
        bad = singular | ~np.isfinite(out).all(1)
        out[bad] = 0.0
        return torch.from_numpy(out).to(dtype=self.blocks.dtype, device=rhs.device), torch.from_numpy(bad)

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
        ``(B, W d, n)``; fixed variables get an identity row and column."""
        T, d, W, n = self.T, self.d, self.W, self.n
        src, dst, q_src, q_dst = _band_layout(T, d, W)
        const = torch.zeros(W * d * n, dtype=torch.float64)
        const[q_dst] = self.band.detach().to("cpu", torch.float64).reshape(-1)[q_src]
        ab = const.expand(self.B, -1).clone()
        ab.index_add_(1, dst, self.blocks.detach().to("cpu", torch.float64).reshape(self.B, -1)[:, src])
        ab = ab.reshape(self.B, W * d, n)
        if free is not None:
            f = free.reshape(self.B, n).to("cpu", torch.float64)
            if not bool(f.all()):
                # entry (k, j) is A[j + k, j]: kept where both variables are free; f shifted by k
                # for every k at once (a strided view; zero past the end, where ab is zero anyway)
                shifted = torch.nn.functional.pad(f, (0, W * d - 1)).unfold(1, W * d, 1).transpose(1, 2)
                ab.mul_(f[:, None, :]).mul_(shifted)  # in place: ab is our own copy (no 14 MB temporaries at B=180)
                ab[:, 0] += 1.0 - f
        return ab

    def factor(self, free: torch.Tensor | None = None, damping: torch.Tensor | None = None,
               route: str = "auto", start: torch.Tensor | None = None) -> Factor:
        """Cholesky of the free-restricted matrix; ``free (B, n)`` bool.

        ``route="lapack"`` (the default on the CPU): LAPACK's banded Cholesky (``dpbtrf``) problem
        by problem, in float64; ``"blocks"`` (the default elsewhere): a batched block-tridiagonal
        Cholesky in torch. Where plain Cholesky fails the matrix is damped (``H_FF + lambda I``)
        and the factor says so; ``damping (B,)`` forces a given damping instead; ``start (B,)`` is
        the least damping to try first."""
        if route not in ("auto", "lapack", "blocks"):
            raise ValueError(f"route: expected 'auto', 'lapack' or 'blocks', got {route!r}")
        if route == "lapack" or (route == "auto" and self.blocks.device.type == "cpu"):
            return self._factor_lapack(free, damping, start)
        return self._factor_blocks(free, damping, start)

    def _damping_guess(self, idx):
        # kron(Q, I_d) is positive semi-definite for the trajectory problems (Gram matrices of
        # differences, anchors), so H + lambda I is positive definite once lambda exceeds minus the
        # least eigenvalue of the way-point blocks: a safe damping to start the ladder from.
        blocks = torch.nan_to_num(self.blocks[idx], nan=0.0, posinf=0.0, neginf=0.0)
        return SAFETY * (-torch.linalg.eigvalsh(blocks).amin(dim=(1, 2))).clamp(min=0.0)

    def _factor_lapack(self, free, damping, start=None) -> Factor:
        from scipy.linalg import lapack

        ab = self.lapack_band(free)
        abn = ab.numpy()

        done = {}  # factors already computed, by (problem, damping)

        def one(i: int, lam: float):
            if (i, lam) not in done:
                a = abn[i]
                if lam:
                    a = a.copy()
                    a[0] += lam
                done[(i, lam)] = lapack.dpbtrf(a, lower=1)
            return done[(i, lam)]

        def attempt(idx, lam):
            ok = torch.zeros(idx.numel(), dtype=torch.bool)
            out = np.empty((idx.numel(),) + abn.shape[1:])
            for k, (i, lam_k) in enumerate(zip(idx.tolist(), lam.detach().to("cpu", torch.float64).tolist())):
                out[k], info = one(i, lam_k)
                ok[k] = info == 0
            return torch.from_numpy(out), ok

        dev = self.blocks.device
        if damping is None:
            # the common case first: every problem at its starting damping (none without
            # ``start``), no bookkeeping; where some fail, the damped retry below reuses these
            lam0 = [0.0] * self.B if start is None else start.detach().to("cpu", torch.float64).tolist()
            first = [one(i, lam) for i, lam in enumerate(lam0)]
            if all(info == 0 for _, info in first):
                return self._lapack_factor(np.stack([c for c, _ in first]),
                                           torch.tensor(lam0, dtype=self.blocks.dtype, device=dev),
                                           np.ones(self.B, dtype=bool), free)
        guess = lambda idx: self._damping_guess(idx.to(dev)).to("cpu", torch.float64)
        scale = 1.0 + ab[:, 0].abs().amax(1)
        damping, ok, pieces = _damped_retry(scale, attempt, guess,
                                            fixed=None if damping is None else damping.to("cpu", torch.float64),
                                            start=None if start is None else start.to("cpu", torch.float64),
                                            sequential=True)
        if len(pieces) == 1:
            chol = pieces[0][1].numpy()
        else:
            chol = np.zeros_like(abn)
            for idx, c, good in pieces:
                chol[idx[good].numpy()] = c[good].numpy()
        return self._lapack_factor(chol, damping.to(dtype=self.blocks.dtype, device=dev), ok.numpy(), free)

    def _lapack_factor(self, chol, damping, ok_np, free) -> Factor:
        """A :class:`Factor` from LAPACK band factors ``chol (B, W d, n)``."""
        from scipy.linalg import lapack

        mask = None if free is None else free.reshape(self.B, self.n).to("cpu", torch.float64).numpy()
        dt = self.blocks.dtype

        def solve(rhs):  # (B, n, k)
            r = rhs.detach().to("cpu", torch.float64).numpy()
            if mask is not None:
                r = r * mask[:, :, None]
            out = np.zeros_like(r)
            for i in range(self.B):
                if ok_np[i]:
                    out[i], _ = lapack.dpbtrs(chol[i], r[i], lower=1)
            if mask is not None:
                out *= mask[:, :, None]
            return torch.from_numpy(out).to(dtype=dt, device=rhs.device)

        return Factor(damping, torch.from_numpy(ok_np).to(damping.device), solve)

    def _factor_blocks(self, free: torch.Tensor | None = None, damping: torch.Tensor | None = None,
                       start: torch.Tensor | None = None) -> Factor:
        """Batched block-banded Cholesky of the free-restricted matrix; ``free (B, n)`` bool.

        Way-points are grouped into super-blocks of ``group`` (>= W - 1) so that the matrix is
        block tridiagonal: a handful of batched Cholesky / triangular-solve steps, never the dense
        n x n matrix. Where plain Cholesky fails the matrix is damped (``H_FF + lambda I``) and the
        factor says so; ``damping (B,)`` forces a given damping instead."""
        T, d = self.T, self.d
        dt, dev = self.blocks.dtype, self.blocks.device
        f = None if free is None else free.reshape(self.B, T, d).to(dt)
        diag = self.blocks.diagonal(dim1=-2, dim2=-1) + self.band[:, 0, None]
        if f is not None:
            diag = diag * f + (1.0 - f)
        scale = 1.0 + diag.abs().amax(dim=(1, 2))
        gd = self.group * d

        all_idx = torch.arange(self.B, device=dev)
        base_dia, base_sub = self._superblocks(free, all_idx, torch.zeros(self.B, dtype=dt, device=dev))

        def attempt(idx, lam):
            everyone = idx.numel() == self.B and bool((idx == all_idx).all())
            dia = base_dia[idx] if not everyone else base_dia.clone()
            dia.diagonal(dim1=-2, dim2=-1).add_(lam[:, None, None])
            sub = base_sub if everyone else base_sub[idx]
            ldiag, loff, ok = _block_tridiagonal_cholesky(dia, sub)
            return (ldiag, loff), ok

        damping, ok, pieces = _damped_retry(scale, attempt, self._damping_guess, fixed=damping, start=start)
        if len(pieces) == 1:
            ldiag, loff = pieces[0][1]
        else:
            S = -(-T // self.group)
            ldiag = torch.eye(gd, dtype=dt, device=dev).expand(self.B, S, gd, gd).clone()
            loff = torch.zeros(self.B, S, gd, gd, dtype=dt, device=dev)
            for idx, (pd, po), good in pieces:
                ldiag[idx[good]] = pd[good]
                loff[idx[good]] = po[good]
        S = ldiag.shape[1]
        tp = S * self.group
        mask = f

        def solve(rhs):  # (B, n, k)
            k_rhs = rhs.shape[-1]
            r = torch.zeros(self.B, tp, d, k_rhs, dtype=dt, device=dev)
            r[:, :T] = rhs.reshape(self.B, T, d, k_rhs) if mask is None else \
                rhs.reshape(self.B, T, d, k_rhs) * mask[..., None]
            x = _block_tridiagonal_solve(ldiag, loff, r.reshape(self.B, S, gd, k_rhs))
            out = x.reshape(self.B, tp, d, k_rhs)[:, :T]
            out = torch.where(ok[:, None, None, None], out, torch.zeros_like(out))
            if mask is not None:
                out = out * mask[..., None]
            return out.reshape(self.B, self.n, k_rhs)

        return Factor(damping, ok, solve)
