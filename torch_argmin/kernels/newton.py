"""The Newton solve of one problem and of a batch (``_newton.newton``, the torch engine's
algorithm): the convergence test, the box-QP step with the damping ladder and the Gauss-Newton
switch, the line search with longer steps and halvings, the Levenberg-Marquardt damping control;
and the Hessian solves of implicit differentiation. The constants are the torch engine's, by
name (:class:`~.layout.NewtonConstants`, :class:`~.layout.LadderConstants`)."""
from __future__ import annotations

import math

import numpy as np
from ._cache import entry, kernel, step  # (first: numba's cache keyed on all the kernels' sources)

from .evaluate import cost, evaluate, row_targets
from .layout import CONVERGED, GOES_ON, LINE_SEARCH_FAILED, MAX_ITERS, NONFINITE
from .linalg import assign, band_matvec, band_solve, box_qp, factor


@kernel
def _clip_step(x, alpha, s, lo, hi, out):
    """``out = clip(x + alpha s, lo, hi)`` (flat)."""
    for i in range(x.shape[0]):
        out[i] = min(max(x[i] + alpha * s[i], lo[i]), hi[i])


@kernel
def _select(v, k):
    """The ``k``-th smallest entry of ``v (n,)`` (reordered in place; Hoare's selection)."""
    lo, hi = 0, v.shape[0] - 1
    while lo < hi:
        pivot = v[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while v[i] < pivot:
                i += 1
            while v[j] > pivot:
                j -= 1
            if i <= j:
                v[i], v[j] = v[j], v[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return v[k]


@kernel
def _lower_median_abs_diag(band, blocks, scratch):
    """The lower median of ``|diag H|`` (``scratch (n,)``), the curvature scale of the tests."""
    T, d = blocks.shape[0], blocks.shape[1]
    for t in range(T):
        for a in range(d):
            scratch[t * d + a] = abs(blocks[t, a, a] + band[t, 0])
    return _select(scratch, (scratch.shape[0] - 1) // 2)


@step
def _convergence(x, g, f, f_prev, lof, hif, band, blocks, tol, eps, nc):
    """The convergence test at the flat iterate ``x (n,)`` inside ``lof``, ``hif (n,)`` with
    gradient ``g (n,)``, cost ``f`` (``f_prev`` the last iterate's) and Hessian blocks ``blocks (T,
    d, d)`` (``_newton._converged``): returns (status, the projected gradient's infinity norm,
    ``max |x|``, the median curvature, the round-off floor of the projected gradient); status
    NONFINITE, CONVERGED, or GOES_ON."""
    n = x.shape[0]
    pg = 0.0
    xmax = 0.0
    finite = math.isfinite(f)
    for i in range(n):
        pg = max(pg, abs(x[i] - min(max(x[i] - g[i], lof[i]), hif[i])))
        xmax = max(xmax, abs(x[i]))
        finite = finite and math.isfinite(g[i])
    curvature = _lower_median_abs_diag(band, blocks, np.empty(n))
    floor = eps * curvature * (1.0 + xmax)
    stalled = (f_prev - f) <= nc.stalled_eps * eps * (1.0 + abs(f))
    if not finite:
        return NONFINITE, pg, xmax, curvature, floor
    if pg <= tol or (stalled and pg <= 10.0 * floor):
        return CONVERGED, pg, xmax, curvature, floor
    return GOES_ON, pg, xmax, curvature, floor


@step
def _newton_step(band, blocks, gnb, g, x, lof, hif, lam, gn_on, has_guess, eps, ab, nc, lc, step, at_lo, at_hi):
    """The Newton step from the flat ``x (n,)`` inside ``lof``, ``hif (n,)``: the box QP of the
    model ``g (n,)``, ``kron(Q, I_d) + blockdiag(blocks (T, d, d))`` damped by at least ``lam``
    (the damping ladder on); with ``gn_on``, the undamped-at-``lam`` exact model first and, where
    it is not positive definite, the Gauss-Newton model's (``gnb (T, d, d)``, ladder on) instead.
    ``step`` and the active sets ``at_lo``, ``at_hi (n,)`` (the first guess where ``has_guess``)
    written; returns (damping used, Gauss-Newton taken, factorisations)."""
    n = x.shape[0]
    l = np.empty(n)
    uu = np.empty(n)
    for i in range(n):
        l[i] = lof[i] - x[i]
        uu[i] = hif[i] - x[i]
    took = False
    tiny_eps = nc.qp_tiny * eps
    rounds = nc.qp_rounds
    if not gn_on:
        lam_used, _, used = box_qp(band, blocks, g, l, uu, at_lo, at_hi, has_guess, lam, True, rounds, tiny_eps, ab,
                                   lc, step, at_lo, at_hi)
    else:
        lam_used, _, used = box_qp(band, blocks, g, l, uu, at_lo, at_hi, has_guess, lam, False, rounds, tiny_eps, ab,
                                   lc, step, at_lo, at_hi)
        if math.isinf(lam_used):  # not positive definite at the least damping: Gauss-Newton
            took = True
            s2 = np.empty(n)
            lo2 = np.zeros(n, dtype=np.bool_)
            hi2 = np.zeros(n, dtype=np.bool_)
            lam_used, _, used2 = box_qp(band, gnb, g, l, uu, at_lo, at_hi, True, 0.0, True, rounds, tiny_eps, ab, lc,
                                        s2, lo2, hi2)
            assign(step, s2)
            assign(at_lo, lo2)
            assign(at_hi, hi2)
            used += used2
    return lam_used, took, used


@step
def _model(band, blocks, g, step):
    """The quadratic model along the flat ``step (n,)``: returns (slope ``g.step``, curvature
    ``step.H step``, ``max |step|``), ``g (n,)``, ``H = kron(Q, I_d) + blockdiag(blocks (T, d, d))``."""
    n = g.shape[0]
    hv = np.empty(n)
    slope = 0.0
    for i in range(n):
        slope += g[i] * step[i]
    band_matvec(band, blocks, step, hv)
    curv = 0.0
    length = 0.0
    for i in range(n):
        curv += step[i] * hv[i]
        length = max(length, abs(step[i]))
    return slope, curv, length


@step
def _extrapolate(x, step, f1, lof, hif, chain, table, tg, gn_eval, x1, g1, blocks1, gnb1, nc):
    """After a damped full step the model predicted well: the costs of the longer steps
    ``clip(x + alpha step)`` (``nc.extrapolate``: 2x, 4x, 8x; flat, ``(n,)``); where the least is
    below ``f1`` (the full step's) it replaces ``x1 (n,)``, evaluated into ``g1 (n,)``,
    ``blocks1``, ``gnb1 (T, d, d)``. Returns the cost of ``x1``."""
    T, d = blocks1.shape[0], blocks1.shape[1]
    cand = np.empty(x.shape[0])
    best = np.empty(x.shape[0])
    fb = np.inf
    for alpha in nc.extrapolate:
        _clip_step(x, alpha, step, lof, hif, cand)
        fc = cost(cand.reshape(T, d), chain, table, tg)
        if math.isfinite(fc) and fc < fb:
            fb = fc
            assign(best, cand)
    if fb < f1:
        assign(x1, best)
        f1 = evaluate(x1.reshape(T, d), chain, table, tg, g1.reshape(T, d), blocks1, gnb1, gn_eval)
    return f1


@step
def _halvings(x, step, f, f1, slope, slack, lof, hif, chain, table, tg, gn_eval, x1, g1, blocks1, gnb1, nc):
    """After a rejected full step: the steps ``alpha = 1/2, 1/4, ...`` (``nc.halvings`` of them)
    along the flat ``step (n,)`` from ``x (n,)``, the largest that passes the Armijo test
    (``f + armijo alpha slope + slack``) taken into ``x1 (n,)``, evaluated into ``g1 (n,)``,
    ``blocks1``, ``gnb1 (T, d, d)``. Returns (one passed, the cost of ``x1``; ``f1`` if none)."""
    T, d = blocks1.shape[0], blocks1.shape[1]
    cand = np.empty(x.shape[0])
    for m in range(1, nc.halvings + 1):
        alpha = 0.5 ** m
        _clip_step(x, alpha, step, lof, hif, cand)
        fc = cost(cand.reshape(T, d), chain, table, tg)
        if math.isfinite(fc) and fc <= f + nc.armijo * alpha * slope + slack:
            assign(x1, cand)
            f1 = evaluate(x1.reshape(T, d), chain, table, tg, g1.reshape(T, d), blocks1, gnb1, gn_eval)
            return True, f1
    return False, f1


@step
def _line_search(x, step, f, slope, predicted, longer, eps, lof, hif, chain, table, tg, gn_eval, x1, g1, blocks1,
                 gnb1, nc):
    """The line search along ``clip(x + alpha step)`` (flat, ``(n,)``; ``_newton._line_search``):
    the full step evaluated (with the Gauss-Newton blocks where ``gn_eval``) into ``x1``, ``g1
    (n,)``, ``blocks1``, ``gnb1 (T, d, d)``; accepted, it may give way to a longer one
    (:func:`_extrapolate`, where ``longer`` and the model ``predicted`` the decrease well);
    rejected, to the halvings. Returns (accepted, the full step accepted, the cost of ``x1``)."""
    T, d = blocks1.shape[0], blocks1.shape[1]
    slack = max(nc.slack_floor, nc.slack_eps * eps) * (1.0 + abs(f))
    _clip_step(x, 1.0, step, lof, hif, x1)
    f1 = evaluate(x1.reshape(T, d), chain, table, tg, g1.reshape(T, d), blocks1, gnb1, gn_eval)
    ok = math.isfinite(f1) and f1 <= f + nc.armijo * slope + slack
    full = ok
    if ok and longer and (f - f1) >= nc.extrapolate_model * predicted:
        f1 = _extrapolate(x, step, f1, lof, hif, chain, table, tg, gn_eval, x1, g1, blocks1, gnb1, nc)
    if not ok:
        ok, f1 = _halvings(x, step, f, f1, slope, slack, lof, hif, chain, table, tg, gn_eval, x1, g1, blocks1, gnb1,
                           nc)
    return ok, full, f1


@step
def _next_damping(lam_used, ok, full, ratio, curvature, nc):
    """The next step's least damping (Levenberg-Marquardt control, ``_newton._next_damping``)
    after a step damped by ``lam_used``: relaxed after a full step the model predicted well
    (``ratio``: actual / predicted decrease), raised after a poor or shortened one, zero below
    a floor; scales relative to ``1 + curvature``."""
    scale = 1.0 + curvature
    grown = nc.grow * lam_used
    grow = min(max(grown, nc.poor_floor * scale), nc.cap * scale)
    shorter = 0.0 if lam_used == 0 else min(max(grown, nc.short_floor * scale), nc.cap * scale)
    if full and ratio > nc.good_model:
        lam = lam_used / nc.relax
    elif full and ratio > nc.fair_model:
        lam = nc.halve * lam_used
    elif ok and not full:
        lam = shorter
    else:
        lam = grow
    if lam < nc.zero_below * scale:
        lam = 0.0
    return lam


@step
def _retry(lam_used, length, xmax, curvature, nc):
    """After a rejected step damped by ``lam_used`` (its length ``max |step|``; ``xmax = max |x|``):
    returns (whether it is retried: not negligible and the damping not exhausted, the retry's
    damping). Scales relative to ``1 + curvature``."""
    scale = 1.0 + curvature
    negligible = length <= nc.negligible * (1.0 + xmax)
    retry = (not negligible) and lam_used < nc.max_damping * scale
    return retry, max(nc.retry_growth * lam_used, nc.retry_floor * scale)


@kernel
def newton_one(x0, pr, tg, run, nc, lc, x_out, g_out):
    """The Newton solve of one problem (``pr``: :class:`~.layout.Problem`, targets ``tg``) from
    ``x0 (T, d)`` inside its box: ``x_out``, ``g_out (T, d)`` written; returns (cost, iterations,
    status, damped, factorisations)."""
    chain, table, band = pr.chain, pr.table, pr.band
    T, d = x0.shape
    n = T * d
    ab = np.empty((n, band.shape[1] * d))
    x = x0.copy().reshape(n)
    lof, hif = pr.lo.reshape(n), pr.hi.reshape(n)
    g = np.empty(n)
    blocks = np.empty((T, d, d))
    gnb = np.empty((T, d, d))
    x1 = np.empty(n)
    g1 = np.empty(n)
    blocks1 = np.empty((T, d, d))
    gnb1 = np.empty((T, d, d))
    step = np.empty(n)
    at_lo = np.zeros(n, dtype=np.bool_)
    at_hi = np.zeros(n, dtype=np.bool_)
    gn_allowed, eps = run.gauss_newton, run.eps
    f = evaluate(x.reshape(T, d), chain, table, tg, g.reshape(T, d), blocks, gnb, gn_allowed)
    f_prev = np.inf
    has_guess = False
    lam = 0.0
    gn_on = gn_allowed
    status = MAX_ITERS
    iterations = 0
    damped = False
    rounds = 0
    for it in range(run.max_iters + 1):
        code, pg, xmax, curvature, floor = _convergence(x, g, f, f_prev, lof, hif, band, blocks, run.tol, eps, nc)
        if code != GOES_ON:
            status = code
            break
        if it == run.max_iters:
            break
        lam_used, took, used = _newton_step(band, blocks, gnb, g, x, lof, hif, lam, gn_on, has_guess, eps, ab, nc, lc,
                                            step, at_lo, at_hi)
        has_guess = True
        damped = damped or took or lam_used > 0
        rounds += used
        slope, curv, length = _model(band, gnb if took else blocks, g, step)
        predicted = -(slope + 0.5 * curv)
        longer = lam_used > 0 and (curv <= 0 or -slope >= nc.longer_step * curv)
        ok, full, f1 = _line_search(x, step, f, slope, predicted, longer, eps, lof, hif, chain, table, tg, gn_on, x1,
                                    g1, blocks1, gnb1, nc)
        ratio = (f - f1) / max(predicted, nc.ratio_guard) if ok else 0.0
        if took and ((full and not (ok and ratio >= nc.gn_keep)) or not ok):  # Gauss-Newton over-predicted: off
            gn_on = False
        lam = _next_damping(lam_used, ok, full, ratio, curvature, nc)
        if ok:
            iterations += 1
            f_prev, f = f, f1
            assign(x, x1)
            assign(g, g1)
            assign(blocks.reshape(-1), blocks1.reshape(-1))
            assign(gnb.reshape(-1), gnb1.reshape(-1))
            continue
        retry, lam = _retry(lam_used, length, xmax, curvature, nc)
        if not retry:
            status = CONVERGED if pg <= 10.0 * floor else LINE_SEARCH_FAILED
            break
    assign(x_out.reshape(-1), x)
    assign(g_out.reshape(-1), g)
    return f, iterations, status, damped, rounds


@entry
def newton_batch(x0, tg, pr, run, nc, lc, out):
    """:func:`newton_one` for every problem of ``x0 (B, T, d)`` (targets ``tg``: a batch), one after
    another, into the rows of ``out`` (:class:`~.layout.NewtonOut`; the active set: within
    ``run.active_tol`` of a bound with the gradient pushing outward, ``derivatives.active_set``).
    Without the GIL: the engine runs slices of a batch on several threads."""
    T, d = x0.shape[1], x0.shape[2]
    lo, hi = pr.lo, pr.hi
    for i in range(x0.shape[0]):
        out.f[i], out.iters[i], out.status[i], out.damped[i], out.rounds[i] = newton_one(
            x0[i], pr, row_targets(tg, i), run, nc, lc, out.x[i], out.g[i])
        pg = 0.0
        for t in range(T):
            for j in range(d):
                xv, gv = out.x[i, t, j], out.g[i, t, j]
                pg = max(pg, abs(xv - min(max(xv - gv, lo[t, j]), hi[t, j])))
                out.active[i, t, j] = ((xv <= lo[t, j] + run.active_tol and gv > 0)
                                       or (xv >= hi[t, j] - run.active_tol and gv < 0))
        out.pg[i] = pg


@kernel
def free_solve(x, tg, pr, ignore_bounds, active_tol, lc, rhs, grad, blocks, gnb, free, ab, col):
    """``H_FF^{-1} rhs_F`` (zero on the active variables) at one solution ``x (T, d)``: ``rhs (n,
    K)`` overwritten; returns (ok, damping) (the damping ladder of :func:`.linalg.factor` where
    ``H_FF`` is not positive definite; a total failure gives zeros and ok False). The free
    variables: all with ``ignore_bounds``, else those not within ``active_tol`` of a bound with
    the gradient pushing outward (``implicit.free_mask``). ``grad``, ``blocks``, ``gnb``, ``free``,
    ``ab``, ``col``: scratch."""
    T, d = x.shape
    n = T * d
    lo, hi = pr.lo, pr.hi
    evaluate(x, pr.chain, pr.table, tg, grad, blocks, gnb, False)
    xf = x.reshape(n)
    gf = grad.reshape(n)
    lf, hf = lo.reshape(n), hi.reshape(n)
    for m in range(n):
        at = (xf[m] <= lf[m] + active_tol and gf[m] > 0) or (xf[m] >= hf[m] - active_tol and gf[m] < 0)
        free[m] = ignore_bounds or not at
    ok, damping = factor(pr.band, blocks, free, 0.0, True, ab, lc)
    for c in range(rhs.shape[1]):
        for m in range(n):
            col[m] = rhs[m, c] if free[m] else 0.0
        if ok:
            band_solve(ab, col)
        for m in range(n):
            rhs[m, c] = col[m] if (free[m] and ok) else 0.0
    return ok, damping


@kernel
def solve_scratch(T, d, W):
    """:func:`free_solve`'s scratch for ``T`` knots, ``d`` joints, a band of ``W`` blocks: ``(grad,
    blocks, gnb, free, ab, col)``."""
    n = T * d
    return (np.empty((T, d)), np.empty((T, d, d)), np.empty((T, d, d)), np.ones(n, dtype=np.bool_),
            np.empty((n, W * d)), np.empty(n))


@entry
def hessian_solve_batch(x0, tg, pr, ignore_bounds, active_tol, lc, rhs, damping, ok):
    """:func:`free_solve` at every solution ``x0 (B, T, d)`` (targets ``tg``: a batch): ``rhs (B, n,
    K)`` overwritten with the solutions; ``damping``, ``ok (B,)`` written."""
    grad, blocks, gnb, free, ab, col = solve_scratch(x0.shape[1], x0.shape[2], pr.band.shape[1])
    for i in range(x0.shape[0]):
        ok[i], damping[i] = free_solve(x0[i], row_targets(tg, i), pr, ignore_bounds, active_tol, lc, rhs[i], grad,
                                       blocks, gnb, free, ab, col)
