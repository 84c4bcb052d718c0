"""Batched Newton for bound-constrained problems, with exact box-QP steps.

Each iteration, for every running problem of the batch:

1. **evaluate** cost, gradient and Hessian at once (one kinematics pass for trajectory problems);
2. **test** convergence on the projected gradient; a converged problem leaves the batch at once;
3. **step**: the Newton step is the solution of the box-constrained quadratic model
   ``min_d g.d + 1/2 d.(H + lambda I) d`` s.t. ``lower - x <= d <= upper - x``, found by a
   primal-dual active set iteration (each round one banded factorisation on the free variables;
   the multipliers ``g + H d`` of the variables held at a bound decide which are released).
   Variables enter and leave the active set together, so a chain of way-points at a joint bound
   is settled in one or two rounds instead of one variable per iteration. The active set of the
   last step is the next step's first guess;
4. **damping** ``lambda``: the least that makes ``H_FF`` positive definite (found by the
   factorisation's damping ladder and reported); after a step the quadratic model predicted well
   the next one starts from a third of it (as IPOPT's inertia correction does), after a poor or
   shortened one from 4x, and a rejected step is retried with 100x more (a shorter, more
   gradient-like step) until the damping is exhausted. **Gauss-Newton** instead, for problems
   whose joint terms alone are strongly convex (``derivatives.gauss_newton_available``): where
   ``H_FF`` is not positive definite at the least damping, the step of the Gauss-Newton model
   (the pose terms' residual curvature and second-order kinematics left out: positive definite,
   no ladder). Far from a solution, where the perturbed task's large residuals make ``H``
   indefinite, its steps are long and well predicted (the via-point re-solves take 40 % fewer
   iterations); a full Gauss-Newton step that the model over-predicted (less than a quarter of
   the predicted decrease) ends them for that problem, whose exact steps then converge
   quadratically;
5. **line search** along the feasible segment ``x + alpha d``: ``alpha = 1`` is evaluated with
   its derivatives (they are the next iteration's when it is accepted, as it nearly always is
   near a solution); otherwise halvings are scored in two batched cost calls (1/2 .. 1/8, then
   down to 1/4096); after a damped full step the model predicted well, where the undamped
   model's best step along it is at least 1.5x longer, 2x, 4x and 8x longer steps are scored in
   one more.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import torch

from . import derivatives as D
from . import protocols as P
from ._problem import candidates, clip, take

ARMIJO = 1e-4
HALVINGS = 12  # alpha down to 1/4096, scored in two batched cost calls
QP_ROUNDS = 8  # primal-dual active-set rounds per Newton step
EXTRAPOLATE = torch.tensor([2.0, 4.0, 8.0])  # longer steps tried after a damped full step
MAX_DAMPING = 1e8  # relative to the median curvature: beyond it a rejected step ends the solve
# The damping's control from one Newton step to the next (_next_damping; docs/design.md, the
# damping). Scales are relative to s = 1 + the median curvature. The compiled kernels get these
# very names (engine.constants: the fields of kernels.layout.NewtonConstants, lower case).
GOOD_MODEL = 0.75  # actual / predicted decrease above this after a full step: relax the damping to a third
FAIR_MODEL = 0.25  # above this (and at most GOOD_MODEL): halve it
RELAX = 3.0  # a good full step divides the damping by this
HALVE = 0.5  # a fair full step multiplies it by this
GROW = 4.0  # a poor or shortened step multiplies it by this ...
POOR_FLOOR = 1e-5  # ... to at least this x s after a poor step
SHORT_FLOOR = 1e-8  # ... or this x s after a damped step the line search shortened
CAP = 1e3  # and at most this x s
ZERO_BELOW = 1e-8  # a damping below this x s is taken as none
RETRY_GROWTH = 100.0  # a rejected step is retried with this x its damping ...
RETRY_FLOOR = 1e-3  # ... and at least this x s
NEGLIGIBLE = 1e-12  # a step shorter than this x (1 + max |x|) is not retried
# The line search's and the convergence test's allowances (both engines read these names too):
SLACK_FLOOR = 1e-13  # the Armijo test allows f's round-off near the optimum: max(SLACK_FLOOR, SLACK_EPS eps) (1 + |f|)
SLACK_EPS = 10.0
EXTRAPOLATE_MODEL = 0.75  # longer steps are scored where the full step's decrease is at least this x the predicted one
LONGER_STEP = 1.5  # ... and the damped step's model minimum along it is at least this x longer
GN_KEEP = 0.25  # a Gauss-Newton full step that falls short of this x its predicted decrease turns it off
RATIO_GUARD = 1e-300  # actual / predicted decrease with the prediction at least this
STALLED_EPS = 10.0  # a step lowering f by at most this x eps (1 + |f|) has stalled
QP_TINY = 64.0  # the box QP's multiplier test allows this x eps (1 + curvature) of round-off


@dataclass
class NewtonOutput:
    """Per problem: xi (B, *S), cost (B,), gradient (B, *S), iterations (B,), status (B strings),
    damped (B,) bool, qp_rounds (B,) long: factorisations spent on the steps."""

    xi: torch.Tensor
    cost: torch.Tensor
    gradient: torch.Tensor
    iterations: torch.Tensor
    status: list
    damped: torch.Tensor
    qp_rounds: torch.Tensor


@dataclass
class BoxQPStep:
    """The box-QP step of every problem: d ``(B, n)``, the sets at_lo / at_hi ``(B, n)`` bool it
    ended with, the damping used ``(B,)`` (inf where ``ladder=False`` gave up), exact ``(B,)``
    bool (the active set settled) and the rounds (factorisations) ``(B,)`` long."""

    d: torch.Tensor
    at_lo: torch.Tensor
    at_hi: torch.Tensor
    damping: torch.Tensor
    exact: torch.Tensor
    rounds: torch.Tensor


def _flat(x):
    return x.reshape(x.shape[0], -1)


def box_qp(h, g, l, u, at_lo=None, at_hi=None, rounds: int = QP_ROUNDS, damping=None, ladder: bool = True):
    """Solve ``min_d g.d + 1/2 d.H d`` s.t. ``l <= d <= u`` for every problem of the batch.

    h: a :class:`~torch_argmin.derivatives.BlockBanded` or ``DenseSymmetric`` ``(B, n, n)``;
    g, l, u: ``(B, n)`` (``l <= 0 <= u``); at_lo / at_hi ``(B, n)`` bool: a first guess of the
    variables at their lower / upper bound (default: at the bound with ``g`` pushing outward).
    Primal-dual active set (Hintermueller, Ito, Kunisch 2003) with the scaling ``c = diag H``:
    a variable is at its lower bound next round if ``lam + c (l - d) > 0``, at its upper bound
    if ``lam + c (u - d) < 0``, ``lam = g + H d`` its multiplier. Stops when the sets repeat
    (the exact minimiser of the damped model) or after ``rounds`` (then ``clip(d)``; the rounds
    can cycle on matrices like these: ``exact`` says where they did not).
    ``damping (B,)``: the least damping ``H + lambda I`` to use (more where that is not
    positive definite on the free variables); with ``ladder=False`` only that damping (none
    without it) is tried, and a problem where it is not positive definite stops at once with
    d = 0, damping ``inf`` and exact False.
    Returns a :class:`BoxQPStep`.
    """
    b, n = g.shape
    dev = g.device
    fin_l, fin_u = torch.isfinite(l), torch.isfinite(u)
    if at_lo is None:
        at_lo = (l >= 0) & (g > 0)
        at_hi = (u <= 0) & (g < 0)
    lo_s, hi_s = at_lo & fin_l, at_hi & fin_u & ~at_lo
    c = h.diagonal().abs().clamp(min=1e-12)
    tiny = QP_TINY * torch.finfo(g.dtype).eps * (1.0 + c)  # round-off of d, relative to the scale
    d_out = torch.zeros_like(g)
    at_lo, at_hi = lo_s.clone(), hi_s.clone()
    used_damping = torch.zeros(b, dtype=g.dtype, device=dev) if damping is None else damping.clone()
    exact = torch.zeros(b, dtype=torch.bool, device=dev)
    used = torch.zeros(b, dtype=torch.long, device=dev)
    todo = None  # None: every problem of the batch is still in the loop
    hh, gg, ll, uu, cc, tt, fl, fu, lam_s = h, g, l, u, c, tiny, fin_l, fin_u, damping
    for r in range(rounds):
        d, new_lo, new_hi, stable, fac, failed = _qp_round(hh, gg, ll, uu, cc, tt, fl, fu, lo_s, hi_s, lam_s,
                                                           ladder)
        same = stable | (r == rounds - 1) | (failed if failed is not None else False)
        if todo is None:
            used += 1
            used_damping = torch.maximum(used_damping, fac.damping)
            if bool(same.all()):  # the common case: every problem done at once
                d_out, at_lo, at_hi, exact = d, lo_s, hi_s, stable
                break
            todo = torch.arange(b, device=dev)
        else:
            used[todo] += 1
            used_damping[todo] = torch.maximum(used_damping[todo], fac.damping)
        fin = torch.nonzero(same).flatten()
        rows = todo[fin]
        d_out[rows], at_lo[rows], at_hi[rows], exact[rows] = d[fin], lo_s[fin], hi_s[fin], stable[fin]
        if fin.numel() == todo.numel():
            break
        keep = torch.nonzero(~same).flatten()
        todo = todo[keep]
        hh, gg, ll, uu, cc, tt, fl, fu = hh.take(keep), gg[keep], ll[keep], uu[keep], cc[keep], tt[keep], \
            fl[keep], fu[keep]
        lam_s = None if lam_s is None else lam_s[keep]
        lo_s, hi_s = new_lo[keep], new_hi[keep]
    d_out = _descending(clip(d_out, l, u), g, l, u, c, used_damping)
    return BoxQPStep(d_out, at_lo, at_hi, used_damping, exact, used)


def _qp_round(hh, gg, ll, uu, cc, tt, fl, fu, lo_s, hi_s, lam_s, ladder: bool):
    """One round of :func:`box_qp` on the problems still in its loop: the step with the sets
    ``lo_s`` / ``hi_s`` held, the next sets, whether they repeat, the factor, and (``ladder=False``)
    where the given damping failed (d = 0 there, damping ``inf``)."""
    fixed = lo_s | hi_s
    if bool(fixed.any()):
        dfix = torch.where(lo_s, ll, torch.where(hi_s, uu, torch.zeros_like(gg)))
        fac = hh.factor(~fixed, start=lam_s) if ladder else hh.factor(~fixed, damping=_fixed(lam_s, gg))
        d = torch.where(fixed, dfix, -fac.solve(gg + hh.matvec(dfix)))
        lam = torch.where(fixed, gg + hh.matvec(d), torch.zeros_like(gg))
        new_lo = (lam + cc * (ll - d) > tt) & fl
        new_hi = (lam + cc * (uu - d) < -tt) & fu & ~new_lo
        stable = ((new_lo == lo_s) & (new_hi == hi_s)).all(1)
    else:  # nothing held at a bound (the common case): no multipliers, the sets are empty
        fac = hh.factor(None, start=lam_s) if ladder else hh.factor(None, damping=_fixed(lam_s, gg))
        d = -fac.solve(gg)
        new_lo = (cc * (ll - d) > tt) & fl
        new_hi = (cc * (uu - d) < -tt) & fu & ~new_lo
        stable = ~(new_lo | new_hi).any(1)
    failed = ~fac.ok if not ladder else None
    if failed is not None and bool(failed.any()):  # not positive definite at the given damping
        d = torch.where(failed[:, None], torch.zeros_like(d), d)
        stable = stable & ~failed
        fac = fac.failed_where(failed)  # a new factor: damping inf there (a Factor is never changed)
    return d, new_lo, new_hi, stable, fac, failed


def _descending(d, g, l, u, c, used_damping):
    """``d``, or where it does not descend (the cap reached on a cycling active set) a scaled
    projected gradient step, always a descent direction where the projected gradient is not zero
    (not where ``ladder=False`` gave up: damping ``inf``)."""
    bad = ~((g * d).sum(1) < 0) & torch.isfinite(used_damping)
    return torch.where(bad[:, None], clip(-g / c, l, u), d) if bool(bad.any()) else d


def _fixed(lam, g):
    """The damping to try alone: ``lam (R,)``, or none."""
    return torch.zeros(g.shape[0], dtype=g.dtype, device=g.device) if lam is None else lam


def _move(problem, p, evaluate, idx, x_to, x1, f1, g1, h1, gn=False):
    """Evaluate rows ``idx`` at ``x_to`` (``evaluate``: :func:`derivatives.evaluate` with the
    solve's method and the problem's offers) and write them into the state ``x1, f1, g1, h1``."""
    f2, g2, h2 = evaluate(take(problem, idx), x_to, p[idx], gauss_newton=gn)
    x1[idx], f1[idx], g1[idx] = x_to, f2, g2
    h1.assign(idx, h2)


@dataclass
class LineSearch:
    """The line search of the running problems: ok ``(R,)`` bool (a step was accepted), full
    ``(R,)`` bool (the whole step), and for the accepted rows, in their order, the new x, cost
    f, gradient g and Hessian h (every row where all were accepted)."""

    ok: torch.Tensor
    full: torch.Tensor
    x: torch.Tensor
    f: torch.Tensor
    g: torch.Tensor
    h: object


def _line_search(problem, x, p, f, g, d, lo, hi, evaluate, longer, predicted, gn=False) -> LineSearch:
    """Armijo search on ``x + alpha d``: a :class:`LineSearch`. ``longer (R,)``: rows whose step
    was damped; where their full step lowered the cost by at least 3/4 of ``predicted (R,)``,
    2x, 4x and 8x longer steps are tried too."""
    b = x.shape[0]
    dev, dt = x.device, x.dtype
    slope = (g * d).flatten(1).sum(1)
    slack = max(SLACK_FLOOR, SLACK_EPS * torch.finfo(dt).eps) * (1.0 + f.abs())  # round-off of f near the optimum
    x1 = clip(x + d, lo, hi)
    f1, g1, h1 = evaluate(problem, x1, p, gauss_newton=gn)
    ok = torch.isfinite(f1) & (f1 <= f + ARMIJO * slope + slack)
    full = ok.clone()
    rows = torch.nonzero(ok & longer & ((f - f1) >= EXTRAPOLATE_MODEL * predicted)).flatten()
    if rows.numel():  # damped steps the model predicted well: a longer one may be lower
        cand, fc = candidates(problem, x, d, EXTRAPOLATE.to(x), lo, hi, p, rows)
        fc = torch.where(torch.isfinite(fc), fc, torch.full_like(fc, float("inf")))
        best = fc.argmin(1)
        lower = torch.nonzero(fc.gather(1, best[:, None]).squeeze(1) < f1[rows]).flatten()
        if lower.numel():
            _move(problem, p, evaluate, rows[lower], cand[lower, best[lower]], x1, f1, g1, h1, gn)
    rej = torch.nonzero(~ok).flatten()
    # two stages of halvings, each scored in one batched cost call: 1/2 .. 1/8, then the rest
    for first_k, last_k in ((1, 3), (4, HALVINGS)):
        if rej.numel() == 0:
            break
        alpha = 0.5 ** torch.arange(first_k, last_k + 1, dtype=dt, device=dev)  # (K,)
        cand, fc = candidates(problem, x, d, alpha, lo, hi, p, rej)
        passes = torch.isfinite(fc) & (fc <= f[rej, None] + ARMIJO * alpha * slope[rej, None] + slack[rej, None])
        found = passes.any(1)
        if bool(found.any()):
            hit = torch.nonzero(found).flatten()
            first = passes[hit].to(torch.int8).argmax(1)  # the largest alpha that passes
            _move(problem, p, evaluate, rej[hit], cand[hit, first], x1, f1, g1, h1, gn)
            ok[rej[hit]] = True
        rej = rej[~found]
    acc = torch.nonzero(ok).flatten()
    if acc.numel() == b:
        return LineSearch(ok, full, x1, f1, g1, h1)
    return LineSearch(ok, full, x1[acc], f1[acc], g1[acc], h1.take(acc))


@dataclass
class Convergence:
    """The convergence test of the running problems: the projected gradient's infinity norm
    pg ``(R,)``, the median curvature ``(R,)``, the round-off floor of pg ``(R,)``, bad ``(R,)``
    (non-finite) and done ``(R,)``."""

    pg: torch.Tensor
    curvature: torch.Tensor
    floor: torch.Tensor
    bad: torch.Tensor
    done: torch.Tensor

    def take(self, rows) -> "Convergence":
        return Convergence(self.pg[rows], self.curvature[rows], self.floor[rows], self.bad[rows], self.done[rows])


def _convergence(x, f, g, h, f_prev, lo, hi, tol, eps) -> Convergence:
    """The convergence test of every running problem (a :class:`Convergence`).

    A problem whose last step no longer lowered the cost beyond round-off, with a projected
    gradient within 10x the round-off floor ``eps * curvature * (1 + max |x|)``, has converged as
    far as its dtype allows (float32 on weights up to 1e4); the median curvature, because a
    near-singular orientation can make single entries huge."""
    pg = _flat(D.projected_gradient(x, g, lo, hi)).abs().amax(1)
    curvature = h.diagonal().abs().median(1).values
    floor = eps * curvature * (1.0 + _flat(x).abs().amax(1))
    bad = ~(torch.isfinite(f) & torch.isfinite(_flat(g)).all(1))
    stalled = (f_prev - f) <= STALLED_EPS * eps * (1.0 + f.abs())
    done = ((pg <= tol) | (stalled & (pg <= 10 * floor))) & ~bad
    if callable(getattr(h, "finite", None)):  # a step needs the Hessian: non-finite there, the problem stops
        bad = bad | (~done & ~h.finite())
    return Convergence(pg, curvature, floor, bad, done)


def _ratio(ok, f, f_new, predicted):
    """Actual over predicted decrease ``(R,)`` of the accepted steps (``f_new`` holds only
    theirs, in order); zero where the step was rejected."""
    if f_new.shape[0] == f.shape[0]:
        return (f - f_new) / predicted.clamp(min=RATIO_GUARD)
    ratio = torch.zeros_like(f)
    acc = torch.nonzero(ok).flatten()
    ratio[acc] = (f[acc] - f_new) / predicted[acc].clamp(min=RATIO_GUARD)
    return ratio


def _predicted_well(ok, f, f_new, predicted, at_least: float = GN_KEEP):
    """Where the accepted step lowered the cost by at least ``at_least`` of the prediction."""
    return ok & (_ratio(ok, f, f_new, predicted) >= at_least)


def _next_damping(lam_used, ok, full, f, f_new, predicted, curvature, length, x):
    """Levenberg-Marquardt control of the damping: the next step's least damping ``(R,)`` and
    which rejected steps are retried ``(R,)``.

    Relaxed after a full step the quadratic model predicted well (to a third, as IPOPT's inertia
    correction does: where H is still indefinite that is usually enough, and where it is not the
    factorisation raises it), raised after a poor or shortened one; a positive definite,
    undamped step that the line search shortened stays undamped (in a long flat valley those
    steps make the most progress). A rejected step is retried with 100x the damping (a shorter,
    more gradient-like step) unless it was already negligible or the damping is exhausted."""
    scale = 1.0 + curvature
    grown = GROW * lam_used  # the damping grown by its factor
    grow = torch.minimum(torch.maximum(grown, POOR_FLOOR * scale), CAP * scale)
    # a damped step the line search shortened: 4x, not at once the poor-model floor (which cost
    # long runs of tiny steps in curved valleys: up to a third fewer iterations on (C))
    shorter = torch.where(lam_used == 0, lam_used, torch.minimum(torch.maximum(grown, SHORT_FLOOR * scale), CAP * scale))
    every = f_new.shape[0] == f.shape[0]  # every step accepted (the common case)
    ratio = _ratio(ok, f, f_new, predicted)
    lam = torch.where(full & (ratio > GOOD_MODEL), lam_used / RELAX,
                      torch.where(full & (ratio > FAIR_MODEL), HALVE * lam_used, torch.where(ok & ~full, shorter, grow)))
    lam = torch.where(lam < ZERO_BELOW * scale, 0.0, lam)
    if every:  # nothing to retry
        return lam, torch.zeros_like(ok)
    negligible = length <= NEGLIGIBLE * (1.0 + _flat(x).abs().amax(1))
    retry = ~ok & ~negligible & (lam_used < MAX_DAMPING * scale)
    lam = torch.where(ok, lam, torch.maximum(RETRY_GROWTH * lam_used, RETRY_FLOOR * scale))
    return lam, retry


@dataclass
class Step:
    """The Newton steps of the running problems: the box-QP result ``qp`` (its ``d`` flat
    ``(R, n)``), the model each step minimises (a BlockBanded: the exact Hessian, or the
    Gauss-Newton one where ``took``), took ``(R,)`` bool: the Gauss-Newton step was taken."""

    qp: BoxQPStep
    model: object
    took: torch.Tensor


def _steps(h, g, l, u, at_lo, at_hi, lam, gn_on) -> Step:
    """The Newton steps of the running problems: the box-QP step of the exact Hessian, and for
    the problems ``gn_on (R,)`` (Gauss-Newton allowed, see :func:`derivatives.gauss_newton_available`)
    the step of the Gauss-Newton model wherever the exact Hessian is not positive definite at
    the least damping ``lam`` (no damping ladder for them: the Gauss-Newton model is positive
    semi-definite and bounded by the joint terms)."""
    none = torch.zeros_like(gn_on)
    if not bool(gn_on.any()) or getattr(h, "gauss_newton_parts", None) is None:  # (none given: the ladder)
        return Step(box_qp(h, g, l, u, at_lo, at_hi, damping=lam), h, none)
    exact = h.with_blocks(h.blocks)  # the QP rounds need not carry the Gauss-Newton parts
    if bool(gn_on.all()):
        qp = box_qp(exact, g, l, u, at_lo, at_hi, damping=lam, ladder=False)
    else:
        qp = BoxQPStep(torch.zeros_like(g), torch.zeros_like(g, dtype=torch.bool), torch.zeros_like(g, dtype=torch.bool),
                       torch.zeros_like(lam), torch.zeros_like(gn_on), torch.zeros(g.shape[0], dtype=torch.long,
                                                                                     device=g.device))
        for rows, ladder in ((torch.nonzero(gn_on).flatten(), False), (torch.nonzero(~gn_on).flatten(), True)):
            lo_g, hi_g = (None, None) if at_lo is None else (at_lo[rows], at_hi[rows])
            part = box_qp(exact.take(rows), g[rows], l[rows], u[rows], lo_g, hi_g, damping=lam[rows], ladder=ladder)
            _write_qp(qp, rows, part)
    took = torch.isinf(qp.damping)
    rows = torch.nonzero(took).flatten()
    if rows.numel() == 0:
        return Step(qp, h, none)
    hg = h.take(rows).gauss_newton()
    part = box_qp(hg, g[rows], l[rows], u[rows], qp.at_lo[rows], qp.at_hi[rows])
    part.rounds = part.rounds + qp.rounds[rows]
    _write_qp(qp, rows, part)
    blocks = h.blocks.clone()
    blocks[rows] = hg.blocks
    return Step(qp, h.with_blocks(blocks), took)


def _write_qp(qp: BoxQPStep, rows, part: BoxQPStep) -> None:
    """Rows ``rows`` of ``qp`` from ``part`` (in place; ``exact`` as the steps report it)."""
    qp.d[rows], qp.at_lo[rows], qp.at_hi[rows], qp.damping[rows], qp.rounds[rows] = \
        part.d, part.at_lo, part.at_hi, part.damping, part.rounds


@dataclass
class NewtonState:
    """The running problems of a Newton solve, row for row: ``run (R,)`` long, their rows in the
    batch; ``problem`` (those rows, ``take``); ``p (R, m)``; the iterate ``x (R, *S)``, its cost
    ``f (R,)``, gradient ``g (R, *S)`` and Hessian ``h``; ``f_prev (R,)`` the cost before the last
    accepted step; ``lam (R,)`` the next step's least damping; ``gn_on (R,)`` bool, Gauss-Newton
    steps still allowed; ``at_lo`` / ``at_hi (R, n)`` bool, the last step's active sets (None
    before the first). Each step of the loop is a function of it."""

    run: torch.Tensor
    problem: object
    p: torch.Tensor
    x: torch.Tensor
    f: torch.Tensor
    g: torch.Tensor
    h: object
    f_prev: torch.Tensor
    lam: torch.Tensor
    gn_on: torch.Tensor
    at_lo: torch.Tensor | None = None
    at_hi: torch.Tensor | None = None

    def take(self, rows) -> "NewtonState":
        """The state of the running problems ``rows`` (positions in ``run``)."""
        sets = (None, None) if self.at_lo is None else (self.at_lo[rows], self.at_hi[rows])
        return NewtonState(self.run[rows], take(self.problem, rows), self.p[rows], self.x[rows], self.f[rows],
                           self.g[rows], self.h.take(rows), self.f_prev[rows], self.lam[rows], self.gn_on[rows], *sets)

    def merge(self, ls: LineSearch) -> None:
        """Where ``ls`` accepted a step, its iterate (copies: the rejected rows keep theirs)."""
        acc = torch.nonzero(ls.ok).flatten()
        self.f_prev = torch.where(ls.ok, self.f, self.f_prev)
        self.x, self.f, self.g = self.x.clone(), self.f.clone(), self.g.clone()
        self.x[acc], self.f[acc], self.g[acc] = ls.x, ls.f, ls.g
        self.h.assign(acc, ls.h)

    def advance(self, ls: LineSearch) -> None:
        """Every row accepted its step: the line search's iterate is the state's."""
        self.f_prev = self.f
        self.x, self.f, self.g, self.h = ls.x, ls.f, ls.g, ls.h


def _store(out: NewtonOutput, st: NewtonState) -> None:
    """The running problems' iterates into the output (the state of the problems that leave)."""
    out.cost[st.run], out.gradient[st.run], out.xi[st.run] = st.f, st.g, st.x


def _start(problem, p, xi, evaluate, gn: bool) -> NewtonState:
    b = xi.shape[0]
    dev, dt = xi.device, xi.dtype
    x = xi.clone()
    f, g, h = evaluate(problem, x, p, gauss_newton=gn)
    return NewtonState(torch.arange(b, device=dev), problem, p, x, f, g, h,
                       torch.full((b,), float("inf"), dtype=dt, device=dev),
                       torch.zeros(b, dtype=dt, device=dev), torch.full((b,), gn, dtype=torch.bool, device=dev))


def _mark_stopped(out: NewtonOutput, st, cv) -> int:
    """The running problems that stop here (non-finite, converged) get their status; how many."""
    for i in st.run[cv.bad].tolist():
        out.status[i] = "nonfinite"
    for i in st.run[cv.done].tolist():
        out.status[i] = "converged"
    return int((cv.bad | cv.done).sum())


def _count_step(out: NewtonOutput, run, whole: bool, modified, rounds) -> None:
    """Add a step's damping flags and box-QP rounds to the running problems ``run`` (all of them,
    in order, where ``whole``)."""
    if whole:
        out.damped |= modified
        out.qp_rounds += rounds
    else:
        out.damped[run] |= modified
        out.qp_rounds[run] += rounds


def newton(problem, p, xi, lo, hi, tol: float, max_iters: int, method: str = "auto", offers=None) -> NewtonOutput:
    """Minimise every problem of the batch from ``xi (B, *S)`` (inside ``[lo, hi]``); ``offers``:
    the problem's :class:`~torch_argmin.protocols.Offers` (asked here when None)."""
    b = xi.shape[0]
    dev, dt = xi.device, xi.dtype
    eps = torch.finfo(dt).eps
    out = NewtonOutput(xi.clone(), torch.zeros(b, dtype=dt, device=dev), torch.zeros_like(xi),
                       torch.zeros(b, dtype=torch.long, device=dev), ["max_iters"] * b,
                       torch.zeros(b, dtype=torch.bool, device=dev), torch.zeros(b, dtype=torch.long, device=dev))
    offers = P.offers(problem) if offers is None else offers
    evaluate = functools.partial(D.evaluate, method=method, offers=offers)
    gn = D.gauss_newton_available(problem, method, offers)
    st = _start(problem, p, xi, evaluate, gn)
    for it in range(max_iters + 1):
        # -- convergence test -------------------------------------------------------------------
        cv = _convergence(st.x, st.f, st.g, st.h, st.f_prev, lo, hi, tol, eps)
        stop = cv.bad | cv.done
        n_stop = _mark_stopped(out, st, cv)
        if n_stop or it == max_iters:  # the state of the problems that leave
            _store(out, st)
        if it == max_iters or n_stop == st.run.numel():
            break
        if n_stop:
            rows = torch.nonzero(~stop).flatten()
            st, cv = st.take(rows), cv.take(rows)
        # -- Newton step: the box-constrained quadratic model ---------------------------------------
        l, u = _flat(lo - st.x), _flat(hi - st.x)
        gf = _flat(st.g)
        step = _steps(st.h, gf, l, u, st.at_lo, st.at_hi, st.lam, st.gn_on)
        qp = step.qp
        st.at_lo, st.at_hi = qp.at_lo, qp.at_hi
        modified = step.took | (qp.damping > 0)
        whole = st.run.numel() == b  # no problem has left the batch yet: ``run`` is every problem, in order
        _count_step(out, st.run, whole, modified, qp.rounds)
        slope, curv = (gf * qp.d).sum(1), (qp.d * step.model.matvec(qp.d)).sum(1)
        predicted = -(slope + 0.5 * curv)
        length = qp.d.abs().amax(1)
        # -- line search -------------------------------------------------------------------------------
        # longer steps are worth scoring where the step was damped and the undamped model's best
        # step along it, -slope / curv, is at least 1.5x as long
        longer = (qp.damping > 0) & ((curv <= 0) | (-slope >= LONGER_STEP * curv))
        ls = _line_search(st.problem, st.x, st.p, st.f, st.g, qp.d.reshape(st.x.shape), lo, hi, evaluate,
                          longer=longer, predicted=predicted, gn=gn and bool(st.gn_on.any()))
        # -- the next step's damping ---------------------------------------------------------------
        if bool(step.took.any()):
            # a full Gauss-Newton step the model over-predicted: its slow, linear regime near a
            # solution (the residual curvature it leaves out matters there); a rejected one would
            # only be repeated: exact, damped steps from now on
            well = _predicted_well(ls.ok, st.f, ls.f, predicted)
            st.gn_on = st.gn_on & ~(step.took & ((ls.full & ~well) | ~ls.ok))
        st.lam, retry = _next_damping(qp.damping, ls.ok, ls.full, st.f, ls.f, predicted, cv.curvature, length, st.x)
        if ls.x.shape[0] == st.run.numel():  # every step accepted (the common case)
            if whole:
                out.iterations += 1
            else:
                out.iterations[st.run] += 1
            st.advance(ls)
            continue
        for j in torch.nonzero(~ls.ok & ~retry).flatten().tolist():
            out.status[int(st.run[j])] = "converged" if float(cv.pg[j]) <= 10 * float(cv.floor[j]) else \
                "line_search_failed"
        out.iterations[st.run[torch.nonzero(ls.ok).flatten()]] += 1
        st.merge(ls)
        rows = torch.nonzero(ls.ok | retry).flatten()
        if rows.numel() < st.run.numel():
            _store(out, st)  # the state of the problems that leave
            if rows.numel() == 0:
                break
            st = st.take(rows)
    return out
