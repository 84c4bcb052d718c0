"""Algorithm 1 (``torch_argmin.adapt``) of one problem and of a batch: from a prior trajectory,
steps along ``delta = -H^{-1} C (p_target - p)``, each scored by a line search over the step
scales on the perturbed problem, the parameter rolled forward to what the trajectory achieves (and
the continuation columns, obstacle centres, moved with the step). The targets are linear in the
parameter: ``base + maps p`` (both :class:`~.layout.Targets`, ``maps`` with a trailing ``m``)."""
from __future__ import annotations

import math

import numpy as np
from ._cache import entry, kernel, step  # (first: numba's cache keyed on all the kernels' sources)

from .evaluate import achieved, cost, cross_jvp, evaluate, line_costs, row_targets
from .layout import (GOES_ON, NO_DECREASE, PART_CONTINUATION, PART_JOINTS, PART_POSITION, REACHED, SINGULAR,
                     STOP_MAX_ITERS, STOP_NONFINITE, Targets)
from .linalg import assign, band_cholesky, band_lu_solve, band_matrix, band_solve, factor


@kernel
def _affine(base, mp, p, out):
    """``out = base + mp p``: ``base (R, width)``, ``mp (R, width, m)``, ``p (m,)``."""
    for r in range(base.shape[0]):
        for i in range(base.shape[1]):
            s = base[r, i]
            for j in range(p.shape[0]):
                s += mp[r, i, j] * p[j]
            out[r, i] = s


@kernel
def targets_at(base, maps, p):
    """The targets ``base + maps p`` at ``p (m,)`` (new arrays)."""
    a = np.empty(base.a.shape)
    q = np.empty(base.p.shape)
    o = np.empty(base.o.shape)
    _affine(base.a, maps.a, p, a)
    _affine(base.p, maps.p, p, q)
    _affine(base.o, maps.o, p, o)
    return Targets(a, q, o)


@step
def _reached(p, p_target, tol):
    """The stop test: whether every entry of ``p (m,)`` is within ``tol`` of ``p_target (m,)``."""
    for j in range(p.shape[0]):
        if abs(p_target[j] - p[j]) > tol:
            return False
    return True


@step
def _system(x, p, p_target, pr, base, maps, grad, blocks, rhs):
    """The linear system ``H(x, p) delta = -C(x, p) (p_target - p)`` at ``x (T, d)``, ``p (m,)``:
    the gradient ``grad (T, d)`` and Hessian blocks ``blocks (T, d, d)`` of the problem at ``p`` and
    ``rhs = C dp (T, d)`` (:func:`.evaluate.cross_jvp`), written."""
    T, d = x.shape
    tg = targets_at(base, maps, p)
    evaluate(x, pr.chain, pr.table, tg, grad, blocks, np.empty((T, d, d)), False)
    dp = np.empty(p.shape[0])
    for j in range(p.shape[0]):
        dp[j] = p_target[j] - p[j]
    zero = Targets(np.zeros(base.a.shape), np.zeros(base.p.shape), np.zeros(base.o.shape))
    cross_jvp(x, pr.chain, pr.table, tg, targets_at(zero, maps, dp), rhs)


@step
def _direction(x, grad, pr, blocks, run, lc, rhs):
    """The direction from the system (:func:`_system`): ``rhs (T, d)`` overwritten with ``delta =
    -H_FF^{-1} rhs_F`` (zero on the held variables: none with ``run.ignore_bounds``, else those at
    a bound of the box with the gradient pushing outward, within ``run.active_tol``), ``H =
    kron(Q, I_d) + blockdiag(blocks (T, d, d))``; ``run.lu``: the undamped solve (Cholesky, else
    LU with pivoting), else the damped Cholesky (ladder ``lc``). Returns (stop code: SINGULAR,
    STOP_NONFINITE or GOES_ON; damped)."""
    T, d = x.shape
    n = T * d
    band = pr.band
    free = np.ones(n, dtype=np.bool_)
    ab = np.empty((n, band.shape[1] * d))
    r = rhs.reshape(n)
    xf = x.reshape(n)
    gf = grad.reshape(n)
    lof, hif = pr.lo.reshape(n), pr.hi.reshape(n)
    tol = run.active_tol
    for i in range(n):
        if run.ignore_bounds:
            free[i] = True
        else:
            at = (xf[i] <= lof[i] + tol and gf[i] > 0) or (xf[i] >= hif[i] - tol and gf[i] < 0)
            free[i] = not at
            if at:
                r[i] = 0.0
    ok = True
    damped = False
    if run.lu:
        band_matrix(band, blocks, free, 0.0, ab)
        if band_cholesky(ab):
            band_solve(ab, r)
        else:
            ok = band_lu_solve(band, blocks, free, r)
    else:
        ok, lam = factor(band, blocks, free, 0.0, True, ab, lc)
        if ok:
            band_solve(ab, r)
            damped = lam > 0
    if not ok:
        return SINGULAR, damped
    finite = True
    for i in range(n):
        r[i] = -r[i] if free[i] else 0.0
        finite = finite and math.isfinite(r[i])
    if not finite:  # (the undamped solve reports a non-finite solution as singular)
        return (SINGULAR if run.lu else STOP_NONFINITE), damped
    return GOES_ON, damped


@step
def _line_search(x, delta, f, pr, tg, run, best):
    """The line search over ``run.etas (E,)`` (in order) along ``delta (T, d)`` from ``x (T, d)``,
    every candidate ``clip(x + eta delta)`` scored on the perturbed problem (targets ``tg``): with
    ``run.min_cost`` the least-cost candidate, else the first that lowers the cost ``f``; ``best
    (T, d)`` written where it has a finite cost. Returns (its cost, inf for none; its eta; the
    candidates scored)."""
    T, d = x.shape
    etas = run.etas
    fcs = np.empty(etas.shape[0])
    n_sc = line_costs(x, delta, etas, pr.lo, pr.hi, pr.chain, pr.table, tg, fcs, -np.inf if run.min_cost else f)
    fb = np.inf
    eb = np.nan
    for e in range(n_sc):
        fc = fcs[e]
        if run.min_cost:
            if math.isfinite(fc) and fc < fb:
                fb, eb = fc, etas[e]
        elif math.isfinite(fc) and fc < f:
            fb, eb = fc, etas[e]
    if math.isfinite(fb):
        for t in range(T):
            for j in range(d):
                best[t, j] = min(max(x[t, j] + eb * delta[t, j], pr.lo[t, j]), pr.hi[t, j])
    return fb, eb, n_sc


@step
def _roll_forward(x, best, pr, p, p_target, eta):
    """The step taken: ``x (T, d)`` set to ``best (T, d)``, ``p (m,)`` to the parameter it achieves
    (:func:`.evaluate.achieved`) and, in the continuation columns, ``p + eta (p_target - p)``."""
    d = x.shape[1]
    assign(x.reshape(-1), best.reshape(-1))
    achieved(x, pr.chain, pr.parts, p)
    c = 0
    for r in range(pr.parts.shape[0]):
        kind, width = pr.parts[r, 0], pr.parts[r, 1]
        if kind == PART_JOINTS:
            c += d
        elif kind == PART_POSITION:
            c += 3
        else:
            for j in range(c, c + width):
                p[j] = p[j] + eta * (p_target[j] - p[j])
            c += width


@kernel
def adapt_one(x0, p0, p_target, base, maps, pr, run, lc, eta_hist, cost_hist, x_out, p_out):
    """Algorithm 1 for one problem from the prior ``x0 (T, d)`` (inside the box) at ``p0 (m,)``
    towards ``p_target (m,)`` (targets ``base + maps p``): ``eta_hist (max_iters,)``, ``cost_hist
    (max_iters + 1,)`` (NaN-filled by the caller), ``x_out (T, d)``, ``p_out (m,)`` written; returns
    (cost, iterations, stop code (:class:`~.layout.Stop`), damped, candidates scored). Each
    iteration: the stop test, the system, the direction, the line search, the roll forward."""
    T, d = x0.shape
    x = x0.copy()
    p = p0.copy()
    tb = targets_at(base, maps, p_target)
    grad = np.empty((T, d))
    blocks = np.empty((T, d, d))
    rhs = np.empty((T, d))
    best = np.empty((T, d))
    f = cost(x, pr.chain, pr.table, tb)
    cost_hist[0] = f
    damped = False
    scored = 0
    iters = 0
    code = STOP_MAX_ITERS
    if not math.isfinite(f):
        code = STOP_NONFINITE
    else:
        for it in range(run.max_iters + 1):
            if _reached(p, p_target, run.tol):
                code = REACHED
                break
            if it == run.max_iters:
                break
            _system(x, p, p_target, pr, base, maps, grad, blocks, rhs)
            stop, damped_now = _direction(x, grad, pr, blocks, run, lc, rhs)
            damped = damped or damped_now
            if stop != GOES_ON:
                code = stop
                break
            fb, eb, n_sc = _line_search(x, rhs, f, pr, tb, run, best)
            scored += n_sc
            if not (math.isfinite(fb) and fb < f):
                code = NO_DECREASE
                break
            _roll_forward(x, best, pr, p, p_target, eb)
            f = fb
            eta_hist[it] = eb
            cost_hist[it + 1] = f
            iters += 1
    assign(x_out.reshape(-1), x.reshape(-1))
    assign(p_out, p)
    return f, iters, code, damped, scored


@entry
def adapt_batch(x0, p0, p_target, base, maps, pr, run, lc, out):
    """:func:`adapt_one` for every problem of ``x0 (B, T, d)`` (``p0``, ``p_target (B, m)``, ``base``
    a batch), one after another (without the GIL, as :func:`.newton.newton_batch`), into the rows
    of ``out`` (:class:`~.layout.AdaptOut`; the histories NaN-filled by the caller)."""
    for i in range(x0.shape[0]):
        row = row_targets(base, i)
        out.f[i], out.iters[i], out.codes[i], out.damped[i], out.scored[i] = adapt_one(
            x0[i], p0[i], p_target[i], row, maps, pr, run, lc, out.eta_hist[i], out.cost_hist[i], out.x[i], out.p[i])
