"""Banded linear algebra of one problem's Newton system ``kron(Q, I_d) + blockdiag(blocks)`` (``Q``
the joint terms' band ``(T, W)``, one ``d x d`` block per knot): assembly in LAPACK's lower band
storage (transposed so that rows are contiguous: ``ab (n, kd + 1)``, ``ab[j, k] = A[j + k, j]``),
Cholesky and its solve, banded LU with partial pivoting, the damping ladder, and the box QP of a
Newton step (a primal-dual active set). Each is tested against numpy / scipy in
``tests/test_kernels.py``."""
from __future__ import annotations

import math

import numpy as np
from ._cache import kernel  # (first: numba's cache keyed on all the kernels' sources)


@kernel
def assign(dst, src):
    """``dst[:] = src`` for flat arrays of one size (a loop: numba's slice assignment compiles its
    shape-mismatch message's string formatting into every caller)."""
    for i in range(dst.shape[0]):
        dst[i] = src[i]


@kernel
def band_matrix(band, blocks, free, lam, ab):
    """``kron(Q, I_d) + blockdiag(blocks) + lam I`` restricted to the ``free (n,)`` variables
    (fixed ones get an identity row and column), in lower band storage ``ab (n, W d)``."""
    T, d = blocks.shape[0], blocks.shape[1]
    W = band.shape[1]
    n = T * d
    ab[:, :] = 0.0
    for t in range(T):
        for a in range(d):
            col = t * d + a
            for b in range(a, d):  # the block's lower triangle: A[t d + b, t d + a]
                ab[col, b - a] = blocks[t, b, a]
            for L in range(1, W):  # Q[t + L, t] on the joint's own diagonal
                if t + L < T:
                    ab[col, L * d] = band[t + L, L]
            ab[col, 0] += band[t, 0]
    kw = W * d
    for j in range(n):
        if free[j]:
            for kk in range(1, kw):
                if j + kk < n and not free[j + kk]:
                    ab[j, kk] = 0.0
            ab[j, 0] += lam
        else:
            for kk in range(kw):
                ab[j, kk] = 0.0
            ab[j, 0] = 1.0


@kernel
def band_cholesky(ab):
    """In place: the lower Cholesky factor of the band matrix ``ab (n, kd + 1)``. Returns False
    (and leaves ``ab`` partly factored) where the matrix is not positive definite."""
    n, kw = ab.shape
    for j in range(n):
        ajj = ab[j, 0]
        if not (ajj > 0.0) or not math.isfinite(ajj):
            return False
        ajj = math.sqrt(ajj)
        ab[j, 0] = ajj
        kn = min(kw - 1, n - 1 - j)
        inv = 1.0 / ajj
        for i in range(1, kn + 1):
            ab[j, i] *= inv
        col = ab[j]
        for kk in range(1, kn + 1):  # the trailing triangle: column j + kk, rows j + kk .. j + kn
            lk = col[kk]
            dst = ab[j + kk, 0:kn + 1 - kk]
            src = col[kk:kn + 1]
            for i in range(kn + 1 - kk):  # (0-based loops over views: vectorised)
                dst[i] -= src[i] * lk
    return True


@kernel
def band_solve(l, r):
    """``L L^T x = r`` with a factor of :func:`band_cholesky`; ``r (n,)`` overwritten with x."""
    n, kw = l.shape
    for j in range(n):  # forward: L y = r
        yj = r[j] / l[j, 0]
        r[j] = yj
        kn = min(kw - 1, n - 1 - j)
        for i in range(1, kn + 1):
            r[j + i] -= l[j, i] * yj
    for j in range(n - 1, -1, -1):  # backward: L^T x = y
        s = r[j]
        kn = min(kw - 1, n - 1 - j)
        for i in range(1, kn + 1):
            s -= l[j, i] * r[j + i]
        r[j] = s / l[j, 0]


@kernel
def band_matvec(band, blocks, x, out):
    """``(kron(Q, I_d) + blockdiag(blocks)) x`` for flat ``x (n,)``; ``out (n,)`` written."""
    T, d = blocks.shape[0], blocks.shape[1]
    W = band.shape[1]
    for t in range(T):
        for a in range(d):
            s = band[t, 0] * x[t * d + a]
            for L in range(1, W):
                if t - L >= 0:
                    s += band[t, L] * x[(t - L) * d + a]
                if t + L < T:
                    s += band[t + L, L] * x[(t + L) * d + a]
            for b in range(d):
                s += blocks[t, a, b] * x[t * d + b]
            out[t * d + a] = s


# -- factorisations with the damping ladder -------------------------------------------------------
@kernel
def _positive_definite(a, work):
    """Whether the small symmetric ``a (d, d)`` has a Cholesky factor (``work (d, d)`` scratch)."""
    d = a.shape[0]
    for j in range(d):
        s = a[j, j]
        for m in range(j):
            s -= work[j, m] * work[j, m]
        if not (s > 0.0):
            return False
        r = math.sqrt(s)
        work[j, j] = r
        for i in range(j + 1, d):
            v = a[i, j]
            for m in range(j):
                v -= work[i, m] * work[j, m]
            work[i, j] = v / r
    return True


@kernel
def _safe_damping(blocks, safety):
    """``safety`` x minus the least eigenvalue of the way-point blocks (0 if none is negative):
    with ``kron(Q, I_d)`` positive semi-definite, a damping that makes the matrix positive
    definite (``BlockBanded.damping_guess``). Blocks with a Cholesky factor have no
    negative eigenvalue: only the others are decomposed."""
    T, d = blocks.shape[0], blocks.shape[1]
    least = np.inf
    a = np.empty((d, d))
    work = np.empty((d, d))
    for t in range(T):
        for i in range(d):
            for j in range(d):
                v = blocks[t, i, j]
                a[i, j] = v if math.isfinite(v) else 0.0
        if _positive_definite(a, work):
            continue
        ev = np.linalg.eigvalsh(a)
        if ev[0] < least:
            least = ev[0]
    return safety * max(-least, 0.0) if math.isfinite(least) else 0.0


@kernel
def factor(band, blocks, free, start, ladder, ab, lc):
    """Cholesky of ``H_FF + lambda I`` into ``ab (n, W d)``; returns (ok, lambda).

    ``ladder=False``: only ``lambda = start``. Else ``start`` first; where that fails, the
    torch engine's sequential ladder (``derivatives.damping.damped_retry``): ``max(safe * level, floor,
    retry_above_start x start)`` for each of the three levels, then ``base * growth^(i + 1)`` for
    ``tries`` more, ``safe`` from :func:`_safe_damping`, ``floor = damping_start * scale``,
    ``scale = max |diag H_FF| + scale_offset``. A total failure keeps ``lambda = start``, ok
    False. ``lc``: the ladder's constants (:class:`~.layout.LadderConstants`)."""
    damping_start, growth, tries = lc.damping_start, lc.damping_growth, lc.damping_tries
    band_matrix(band, blocks, free, start, ab)
    if band_cholesky(ab):
        return True, start
    if not ladder:
        return False, start
    band_matrix(band, blocks, free, 0.0, ab)
    scale = 0.0
    for j in range(ab.shape[0]):
        scale = max(scale, abs(ab[j, 0]))
    scale += lc.scale_offset
    safe = _safe_damping(blocks, lc.safety)
    least = lc.retry_above_start * start
    floor = damping_start * scale
    for level in lc.ladder:
        lam = max(safe * level, max(floor, least))
        band_matrix(band, blocks, free, lam, ab)
        if band_cholesky(ab):
            return True, lam
    base = max(max(safe, damping_start * scale), least)
    for i in range(tries):
        lam = base * growth ** (i + 1)
        band_matrix(band, blocks, free, lam, ab)
        if band_cholesky(ab):
            return True, lam
    return False, start


@kernel
def _first_sets(g, l, u, guess_lo, guess_hi, has_guess, lo_s, hi_s):
    """The box QP's first active sets ``lo_s``, ``hi_s (n,)`` (written): the guess, or the
    variables at a bound with the gradient pushing outward."""
    for i in range(g.shape[0]):
        glo = guess_lo[i] if has_guess else (l[i] >= 0 and g[i] > 0)
        ghi = guess_hi[i] if has_guess else (u[i] <= 0 and g[i] < 0)
        lo_s[i] = glo and math.isfinite(l[i])
        hi_s[i] = ghi and math.isfinite(u[i]) and not glo


@kernel
def _finish_qp(dd, g, l, u, c, lo_s, hi_s, fallback, d_out, at_lo, at_hi):
    """The step clipped into ``[l, u]``, ``d_out``, and the sets it ended with (written); where it
    does not descend (a cycling active set) and ``fallback``, a scaled projected gradient step."""
    n = g.shape[0]
    slope = 0.0
    for i in range(n):
        v = min(max(dd[i], l[i]), u[i])
        d_out[i] = v
        slope += g[i] * v
        at_lo[i] = lo_s[i]
        at_hi[i] = hi_s[i]
    if not (slope < 0) and fallback:
        for i in range(n):
            d_out[i] = min(max(-g[i] / c[i], l[i]), u[i])


@kernel
def box_qp(band, blocks, g, l, u, guess_lo, guess_hi, has_guess, damping, ladder, rounds, tiny_eps, ab, lc,
           d_out, at_lo, at_hi):
    """``min_d g.d + 1/2 d.H d`` s.t. ``l <= d <= u`` for one problem, by the torch engine's
    primal-dual active set (``_newton.box_qp``): ``d_out``, ``at_lo``, ``at_hi (n,)`` written;
    returns (damping used, exact, rounds). ``damping``: the least damping (the ladder's start);
    ``ladder=False``: that damping only, and where it fails d = 0 and the damping is inf."""
    n = g.shape[0]
    T, d = blocks.shape[0], blocks.shape[1]
    c = np.empty(n)
    for t in range(T):
        for a in range(d):
            c[t * d + a] = max(abs(blocks[t, a, a] + band[t, 0]), 1e-12)
    lo_s = np.empty(n, dtype=np.bool_)
    hi_s = np.empty(n, dtype=np.bool_)
    new_lo = np.empty(n, dtype=np.bool_)
    new_hi = np.empty(n, dtype=np.bool_)
    free = np.empty(n, dtype=np.bool_)
    dfix = np.empty(n)
    rhs = np.empty(n)
    hd = np.empty(n)
    dd = np.empty(n)
    _first_sets(g, l, u, guess_lo, guess_hi, has_guess, lo_s, hi_s)
    used_damping = damping
    exact = False
    used = 0
    for r in range(rounds):
        anyfixed = False
        for i in range(n):
            free[i] = not (lo_s[i] or hi_s[i])
            anyfixed = anyfixed or not free[i]
            dfix[i] = l[i] if lo_s[i] else (u[i] if hi_s[i] else 0.0)
        ok, lam_f = factor(band, blocks, free, damping, ladder, ab, lc)
        if anyfixed:
            band_matvec(band, blocks, dfix, hd)
            for i in range(n):
                rhs[i] = (g[i] + hd[i]) if free[i] else 0.0
        else:
            for i in range(n):
                rhs[i] = g[i]
        if ok:
            band_solve(ab, rhs)
            for i in range(n):
                dd[i] = dfix[i] if not free[i] else -rhs[i]
        else:
            for i in range(n):
                dd[i] = dfix[i] if not free[i] else 0.0
        stable = True
        if anyfixed:
            band_matvec(band, blocks, dd, hd)
        for i in range(n):
            lam_i = (g[i] + hd[i]) if (anyfixed and not free[i]) else 0.0
            tiny = tiny_eps * (1.0 + c[i])
            new_lo[i] = (lam_i + c[i] * (l[i] - dd[i]) > tiny) and math.isfinite(l[i])
            new_hi[i] = (lam_i + c[i] * (u[i] - dd[i]) < -tiny) and math.isfinite(u[i]) and not new_lo[i]
            if new_lo[i] != lo_s[i] or new_hi[i] != hi_s[i]:
                stable = False
        failed = (not ladder) and (not ok)
        if failed:
            dd[:] = 0.0
            stable = False
            lam_f = np.inf
        used += 1
        used_damping = max(used_damping, lam_f)
        if stable or r == rounds - 1 or failed:
            exact = stable
            break
        assign(lo_s, new_lo)
        assign(hi_s, new_hi)
    _finish_qp(dd, g, l, u, c, lo_s, hi_s, math.isfinite(used_damping), d_out, at_lo, at_hi)
    return used_damping, exact, used



@kernel
def band_lu_solve(band, blocks, free, r):
    """``A x = r`` by banded LU with partial pivoting and no damping (LAPACK's ``gbsv``; an
    indefinite matrix is fine), ``A`` the free-restricted ``kron(Q, I_d) + blockdiag(blocks)``:
    ``r (n,)`` overwritten with x; returns False where a pivot is exactly zero (singular)."""
    T, d = blocks.shape[0], blocks.shape[1]
    W = band.shape[1]
    n = T * d
    kl = W * d - 1
    width = 3 * kl + 1
    lower = np.empty((n, kl + 1))
    band_matrix(band, blocks, free, 0.0, lower)
    # row-wise band storage: a[i, c] = A[i, i - kl + c], c in [0, 3 kl] (room for the fill-in)
    a = np.zeros((n, width))
    for j in range(n):
        for kk in range(kl + 1):
            i = j + kk
            if i < n:
                a[i, j - i + kl] = lower[j, kk]  # A[i, j], below the diagonal
                a[j, i - j + kl] = lower[j, kk]  # A[j, i], its mirror
    for k in range(n):
        last = min(n - 1, k + kl)
        p = k
        big = abs(a[k, kl])
        for i in range(k + 1, last + 1):
            v = abs(a[i, k - i + kl])
            if v > big:
                big, p = v, i
        if big == 0.0:
            return False
        span = min(n - 1, k + 2 * kl) - k  # columns k + 1 .. k + span of the pivot row
        rk = a[k]
        if p != k:
            rp = a[p]
            for j in range(span + 1):  # columns k .. k + span
                t = rk[j + kl]
                rk[j + kl] = rp[j + k - p + kl]
                rp[j + k - p + kl] = t
            t = r[k]
            r[k] = r[p]
            r[p] = t
        piv = rk[kl]
        src = rk[kl + 1:kl + span + 1]  # the pivot row's columns k + 1 .. k + span
        for i in range(k + 1, last + 1):
            off = k - i + kl  # row i's offset of column k
            l = a[i, off] / piv
            if l != 0.0:
                dst = a[i, off + 1:off + span + 1]
                for j in range(span):  # (0-based loops over views: no negative-index checks, vectorised)
                    dst[j] -= l * src[j]
                r[i] -= l * r[k]
    for k in range(n - 1, -1, -1):
        s = r[k]
        rk = a[k]
        for j in range(1, min(n - 1, k + 2 * kl) - k + 1):
            s -= rk[kl + j] * r[k + j]
        r[k] = s / rk[kl]
    for i in range(n):
        if not math.isfinite(r[i]):
            return False
    return True
