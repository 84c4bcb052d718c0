"""Batched bound-constrained solvers: projected Newton (ours) and SciPy backends (baselines).

``solve(problem, p, xi0)`` minimises ``f(xi, p)`` subject to ``lower <= xi <= upper`` for each of
the B problems of a batch. The solve never builds an autograd graph; differentiate the solution
with :func:`torch_argmin.sensitivity` or :class:`torch_argmin.ArgminLayer`.
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field

import torch

from . import _checks
from . import derivatives as D
from ._problem import box, clip, take

METHODS = ("newton", "slsqp", "lbfgsb")
STATUSES = ("converged", "max_iters", "line_search_failed", "nonfinite", "failed")
_ARMIJO = 1e-4
_MAX_HALVINGS = 30
_EPS_ACTIVE = 1e-3  # Bertsekas' epsilon cap: variables this close to a bound, pushed outward, are held


@dataclass
class SolveResult:
    """Per problem of the batch (leading dimension B).

    xi (B, T, d): solution; cost (B,); iterations (B,) long; converged (B,) bool;
    status: list of B strings, one of ``STATUSES``; projected_gradient (B,): infinity norm of
    ``xi - clip(xi - grad)``; active (B, T, d) bool: variables held at a bound; clipped_start (B,)
    bool: the start was outside the bounds and was clipped; damped (B,) bool: some Newton step
    needed a damped Hessian; seconds: wall time of the whole call.
    """

    xi: torch.Tensor
    cost: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    status: list
    projected_gradient: torch.Tensor
    active: torch.Tensor
    clipped_start: torch.Tensor
    damped: torch.Tensor
    seconds: float = 0.0
    info: dict = field(default_factory=dict)


def default_tol(dtype) -> float:
    """Default tolerance on the projected gradient: 1e-8 in float64, 1e-3 otherwise.

    Where the gradient's own round-off is larger (float32 on the paper's problems: measured
    0.02-0.1, from weights up to 1e4), Newton goes on while its line search still lowers the cost
    and reports ``converged`` once it stops at a projected gradient below the round-off floor
    ``eps * max_i |H_ii| * (1 + max |xi|)``."""
    return 1e-8 if dtype == torch.float64 else 1e-3


def check_inputs(problem, p, xi0):
    """Validate ``p (B, m)`` and ``xi0 (B, T, d)`` (or None: ``problem.initial_guess``)."""
    if hasattr(problem, "check"):
        problem.check(None, p)
    else:
        _checks.tensor("p", p, ndim=2)
    if xi0 is None:
        if not hasattr(problem, "initial_guess"):
            raise ValueError("xi0: expected a start (the problem has no initial_guess)")
        xi0 = problem.initial_guess(p)
    _checks.tensor("xi0", xi0, finite=False)
    if xi0.shape[:1] != p.shape[:1]:
        raise ValueError(f"xi0: expected batch size {p.shape[0]} (that of p), got {tuple(xi0.shape)}")
    _checks.problem_check(problem, xi0, p if not hasattr(problem, "check") else None, ("xi0", "p"))
    return xi0


def solve(problem, p: torch.Tensor, xi0: torch.Tensor | None = None, method: str = "newton",
          tol: float | None = None, max_iters: int | None = None, hessian: str = "auto",
          options: dict | None = None) -> SolveResult:
    """Minimise ``problem.cost(xi, p)`` within ``problem.lower/upper`` for every problem of the batch.

    p: (B, m); xi0: (B, T, d) start (default ``problem.initial_guess(p)``; clipped into the bounds
    and reported). ``method``: ``"newton"`` (batched projected Newton with the exact, structured
    Hessian), ``"slsqp"`` or ``"lbfgsb"`` (SciPy, one problem at a time, exact gradient).
    ``tol``: tolerance on the infinity norm of the projected gradient (default 1e-8 in float64,
    1e-3 in float32); the SciPy methods use their own criteria (``options``) and report the
    projected gradient reached. ``max_iters``: default 100 (Newton), 600 (SciPy).
    """
    _checks.choice("method", method, METHODS)
    _checks.choice("hessian", hessian, ("auto", "structured", "dense"))
    xi0 = check_inputs(problem, p, xi0)
    if tol is None:
        tol = default_tol(xi0.dtype)
    if max_iters is None:
        max_iters = 100 if method == "newton" else 600
    if not (isinstance(max_iters, int) and not isinstance(max_iters, bool) and max_iters >= 0):
        raise ValueError(f"max_iters: expected an int >= 0, got {max_iters!r}")
    if not (isinstance(tol, (int, float)) and tol == tol and tol >= 0):
        raise ValueError(f"tol: expected a number >= 0, got {tol!r}")
    t0 = time.perf_counter()
    with torch.no_grad():
        p = p.detach()
        lo, hi = box(problem, xi0)
        xi = clip(xi0.detach(), lo, hi)
        clipped = (xi != xi0.detach()).flatten(1).any(1)
        if method == "newton":
            res = _newton(problem, p, xi, lo, hi, tol, max_iters, hessian)
        else:
            res = _scipy(problem, p, xi, lo, hi, method, max_iters, options or {})
    res.clipped_start = clipped
    res.seconds = time.perf_counter() - t0
    return res


def _finish(problem, p, xi, lo, hi, iterations, status, damped):
    g = D.gradient(problem, xi, p)
    pg = D.projected_gradient(xi, g, lo, hi).flatten(1).abs().amax(1)
    active = D.active_set(xi, g, lo, hi)
    cost = problem.cost(xi, p)
    converged = torch.tensor([s == "converged" for s in status], device=xi.device)
    return SolveResult(xi, cost, iterations, converged, list(status), pg, active,
                       torch.zeros_like(converged), damped)


def _newton(problem, p, xi, lo, hi, tol, max_iters, hessian_method):
    b = xi.shape[0]
    dev = xi.device
    status = ["max_iters"] * b
    iterations = torch.zeros(b, dtype=torch.long, device=dev)
    damped = torch.zeros(b, dtype=torch.bool, device=dev)
    run = torch.arange(b, device=dev)
    eps_dt = torch.finfo(xi.dtype).eps
    slack_rel = max(1e-13, 10 * eps_dt)
    # round-off floor of the projected gradient and the cost before the last step, per problem:
    # a problem whose steps no longer lower the cost beyond round-off, with a projected gradient
    # within 10x its floor, has converged as far as its dtype allows
    floor_all = torch.zeros(b, dtype=xi.dtype, device=dev)
    f_prev = torch.full((b,), float("inf"), dtype=xi.dtype, device=dev)
    for it in range(max_iters + 1):
        if run.numel() == 0:
            break
        prob = take(problem, run)
        x, pr = xi[run], p[run]
        f = prob.cost(x, pr)
        g = D.gradient(prob, x, pr)
        pg = D.projected_gradient(x, g, lo, hi)
        pgn = pg.flatten(1).abs().amax(1)
        bad = ~(torch.isfinite(f) & torch.isfinite(g).flatten(1).all(1))
        stalled = (f_prev[run] - f) <= 10 * eps_dt * (1.0 + f.abs())
        done = ((pgn <= tol) | (stalled & (pgn <= 10 * floor_all[run]))) & ~bad
        for i in run[bad].tolist():
            status[i] = "nonfinite"
        for i in run[done].tolist():
            status[i] = "converged"
        keep = ~(bad | done)
        if it == max_iters or not bool(keep.any()):
            run = run[keep]
            break
        run, prob = run[keep], take(prob, torch.nonzero(keep).flatten())
        x, pr, f, g, pgn = x[keep], pr[keep], f[keep], g[keep], pgn[keep]
        # Bertsekas' projected Newton: variables within eps of a bound that the gradient pushes
        # against are held; Newton on the rest.
        eps = torch.clamp(pgn, max=_EPS_ACTIVE).reshape(-1, *[1] * (x.dim() - 1))
        active = ((x <= lo + eps) & (g > 0)) | ((x >= hi - eps) & (g < 0))
        free = ~active
        h = D.hessian(prob, x, pr, method=hessian_method)
        step, fac_damped = _newton_step(h, x, g, free, lo, hi)
        damped[run] |= fac_damped
        # held variables move by a diagonally scaled gradient step (Bertsekas' projected Newton
        # allows any positive diagonal scaling there): -g / H_ii, so that variables merely near a
        # bound are not stuck with a step 1e6 times too small
        hdiag = h.diagonal().reshape(x.shape)
        hdiag = torch.where(hdiag > 0, hdiag, torch.ones_like(hdiag))
        step = torch.where(active, -g / hdiag, step)
        # projected backtracking line search, problem by problem until each accepts
        alpha = torch.ones(run.numel(), dtype=x.dtype, device=dev)
        accepted = torch.zeros(run.numel(), dtype=torch.bool, device=dev)
        new_x = x.clone()
        pending = torch.arange(run.numel(), device=dev)
        sub = prob
        for _ in range(_MAX_HALVINGS):
            a = alpha[pending].reshape(-1, *[1] * (x.dim() - 1))
            cand = clip(x[pending] + a * step[pending], lo, hi)
            fc = sub.cost(cand, pr[pending])
            decrease = (g[pending] * (cand - x[pending])).flatten(1).sum(1)
            slack = slack_rel * (1.0 + f[pending].abs())  # round-off of f near the optimum
            ok = torch.isfinite(fc) & (fc <= f[pending] + _ARMIJO * decrease + slack)
            new_x[pending[ok]] = cand[ok]
            accepted[pending[ok]] = True
            pending = pending[~ok]
            if pending.numel() == 0:
                break
            alpha[pending] *= 0.5
            sub = take(prob, pending)
        # no decrease left: converged if the projected gradient is down to its round-off floor
        floor = eps_dt * hdiag.flatten(1).abs().amax(1) * (1.0 + x.flatten(1).abs().amax(1))
        floor_all[run] = floor
        f_prev[run] = f
        for j in torch.nonzero(~accepted).flatten().tolist():
            status[int(run[j])] = "converged" if float(pgn[j]) <= float(floor[j]) else "line_search_failed"
        xi[run] = new_x
        iterations[run] += accepted.long()
        run = run[accepted]
    return _finish(problem, p, xi, lo, hi, iterations, status, damped)


def _newton_step(h, x, g, free, lo, hi, rounds: int = 3):
    """Newton step on the free variables that stops exactly at the bounds it would cross.

    A free variable whose full step leaves the box is fixed *at* that bound and the step of the
    others is recomputed with its displacement known (``H_FF d_F = -(g_F + H_FR delta_R)``), so
    that the step stays consistent through the strong smoothness coupling (clipping it instead
    leaves the other variables answering a move that did not happen, and the line search then
    accepts only tiny steps). Returns the step ``(B, *S)`` and which problems needed damping."""
    b = x.shape[0]
    plain = None
    fixed = torch.zeros_like(x)  # displacement of the variables fixed at a bound
    hit = torch.zeros_like(free)
    damped = torch.zeros(b, dtype=torch.bool, device=x.device)
    for r in range(rounds + 1):
        fac = h.factor(free.flatten(1))
        damped |= fac.damped
        rhs = g.flatten(1) + (h.matvec(fixed.flatten(1)) if r else 0.0)
        d = -fac.solve(rhs).reshape(x.shape)
        if plain is None:
            plain = d
        cand = x + d
        cross = free & ((cand < lo) | (cand > hi))
        if r == rounds or not bool(cross.any()):
            break
        fixed = torch.where(cross, clip(cand, lo, hi) - x, fixed)
        hit |= cross
        free = free & ~cross
    step = torch.where(hit, fixed, d)
    # keep the bound-stopped step only where it is a descent direction
    descent = (g * step).flatten(1).sum(1) < 0
    return torch.where(descent.reshape(-1, *[1] * (x.dim() - 1)), step, plain), damped


@contextlib.contextmanager
def _one_thread():
    """SciPy's optimisers call torch from Python: keep torch to one thread to avoid oversubscribing."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def _scipy(problem, p, xi, lo, hi, method, max_iters, options):
    from scipy.optimize import minimize

    b = xi.shape[0]
    shape = xi.shape[1:]
    status, iters = [], torch.zeros(b, dtype=torch.long, device=xi.device)
    out = xi.clone()
    lo_np = lo.expand(shape).reshape(-1).cpu().double().numpy()
    hi_np = hi.expand(shape).reshape(-1).cpu().double().numpy()
    bounds = list(zip(lo_np, hi_np))
    info = {"messages": []}
    with _one_thread():
        for i in range(b):
            idx = torch.tensor([i], device=xi.device)
            prob = take(problem, idx)
            pi = p[i:i + 1]

            def fun(z):
                x = torch.as_tensor(z, dtype=xi.dtype, device=xi.device).reshape(1, *shape)
                with torch.enable_grad():
                    x.requires_grad_(True)
                    f = prob.cost(x, pi).sum()
                    (g,) = torch.autograd.grad(f, x)
                return float(f), g.reshape(-1).double().cpu().numpy()

            opts = {"maxiter": max_iters, **options}
            res = minimize(fun, xi[i].reshape(-1).double().cpu().numpy(), jac=True,
                           method="SLSQP" if method == "slsqp" else "L-BFGS-B", bounds=bounds,
                           options=opts)
            out[i] = torch.as_tensor(res.x, dtype=xi.dtype, device=xi.device).reshape(shape)
            iters[i] = int(res.nit)
            if res.success:
                status.append("converged")
            elif res.nit >= opts["maxiter"]:
                status.append("max_iters")
            else:
                status.append("failed")
            info["messages"].append(str(res.message))
    out = clip(out, lo, hi)
    r = _finish(problem, p, out, lo, hi, iters, status, torch.zeros(b, dtype=torch.bool, device=xi.device))
    r.info = info
    return r
