"""Batched bound-constrained solvers: projected Newton (ours) and SciPy backends (baselines).

``solve(problem, p, xi0)`` minimises ``f(xi, p)`` subject to ``lower <= xi <= upper`` for each of
the B problems of a batch. The solve never builds an autograd graph; differentiate the solution
with :func:`torch_argmin.sensitivity` or :class:`torch_argmin.ArgminLayer`.
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from . import _checks, _options, _repr, modes
from . import engine as _engine
from ._numeric import numeric, ordinary
from . import protocols as P
from . import derivatives as D
from ._newton import newton
from ._problem import box, clip, take



@dataclass
class SolveResult:
    """Per problem of the batch (leading dimension B).

    xi (B, T, d): solution; cost (B,); iterations (B,) long; converged (B,) bool;
    status: list of B strings, one of ``STATUSES``; projected_gradient (B,): infinity norm of
    ``xi - clip(xi - grad)``; active (B, T, d) bool: variables held at a bound; clipped_start (B,)
    bool: the start was outside the bounds and was clipped; damped (B,) bool: some Newton step
    needed a damped Hessian or, where the exact one was not positive definite, took the
    Gauss-Newton model's step; seconds: wall time of the whole call.
    """

    xi: torch.Tensor
    cost: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    status: list[modes.Status]
    projected_gradient: torch.Tensor
    active: torch.Tensor
    clipped_start: torch.Tensor
    damped: torch.Tensor
    seconds: float = 0.0
    info: dict = field(default_factory=dict)

    def __repr__(self) -> str:
        return _repr.line("SolveResult", xi=_repr.shape(self.xi), status=_repr.counts(self.status),
                          iterations=_repr.spread(self.iterations), seconds=f"{self.seconds:.3g}",
                          engine=self.info.get("engine", "-"))


def default_tol(dtype) -> float:
    """Default tolerance on the projected gradient: 1e-8 in float64, 1e-3 otherwise.

    Where the gradient's own round-off is larger (float32 on the paper's problems: measured
    0.02-0.1, from weights up to 1e4), Newton goes on while its line search still lowers the cost
    and reports ``converged`` once it stops at a projected gradient below the round-off floor
    ``eps * max_i |H_ii| * (1 + max |xi|)``."""
    return 1e-8 if dtype == torch.float64 else 1e-3


def check_inputs(problem, p, xi0, offers: P.Offers | None = None):
    """Validate ``p (B, m)`` and ``xi0 (B, T, d)`` (or None: ``problem.initial_guess``);
    ``offers``: the problem's :class:`~torch_argmin.protocols.Offers` (asked here when None)."""
    o = P.offers(problem) if offers is None else offers
    if o.check:
        problem.check(None, p)
    else:
        _checks.tensor("p", p, ndim=2)
    if xi0 is None:
        if not o.initial_guess:
            raise ValueError("xi0: expected a start (the problem has no initial_guess)")
        xi0 = problem.initial_guess(p)
    _checks.tensor("xi0", xi0, finite=False)
    if xi0.shape[:1] != p.shape[:1]:
        raise ValueError(f"xi0: expected batch size {p.shape[0]} (that of p), got {tuple(xi0.shape)}")
    _checks.contract(problem, xi0, p if not o.check else None, ("xi0", "p"), offers=o)
    return xi0


def solve(problem, p: torch.Tensor, xi0: torch.Tensor | None = None, method: modes.Method = "newton",
          tol: float | None = None, max_iters: int | None = None, hessian: modes.Hessian = "auto",
          options: dict | None = None, engine: modes.Engine = "auto") -> SolveResult:
    """Minimise ``problem.cost(xi, p)`` within ``problem.lower/upper`` for every problem of the batch.

    p: (B, m); xi0: (B, T, d) start (default ``problem.initial_guess(p)``; clipped into the bounds
    and reported). ``method``: ``"newton"`` (batched Newton with exact, structured Hessians and
    box-QP steps, see :mod:`torch_argmin._newton`), ``"ipopt"`` (IPOPT through CasADi, exact
    Hessian, warm start; the optional ``baselines`` extra, see :mod:`torch_argmin.ipopt`),
    ``"slsqp"`` or ``"lbfgsb"`` (SciPy, one problem at a time, exact gradient; a non-finite cost
    or gradient stops the problem at once with status ``nonfinite`` at its last finite point, its
    ``iterations`` then the evaluations before it).
    ``options``: the method's own options, checked before any work (:mod:`torch_argmin._options`):
    for ``"ipopt"`` IPOPT's in CasADi's naming (``{"ipopt.tol": 1e-8}``; ``info["solver_seconds"]``
    holds IPOPT's own time per problem), for ``"slsqp"`` / ``"lbfgsb"`` SciPy's, none for
    ``"newton"``; the user's value overrides the baseline's default.
    ``tol``: tolerance on the infinity norm of the projected gradient (default 1e-8 in float64,
    1e-3 in float32); IPOPT and the SciPy methods use their own criteria (``options``) and report
    the projected gradient reached. ``max_iters``: default 100 (Newton), 3000 (IPOPT), 600 (SciPy);
    ``options["ipopt.max_iter"]`` / ``options["maxiter"]`` is its other name.
    ``hessian="matrix-free"`` (Newton only) runs a projected Newton-CG that forms no Hessian
    (Hessian-vector products by autograd; for a user's problem at large n, see
    :mod:`torch_argmin._newton_cg`; ``options={"cg_max_iters": k}``; ``info["hessian_products"]``).
    ``engine`` (Newton only): ``"compiled"`` runs the whole solve in compiled CPU kernels (the
    library's trajectory problems; see :mod:`torch_argmin.engine`), ``"torch"`` in torch
    operations, ``"auto"`` compiled where it applies; ``info["engine"]`` says which ran.
    """
    max_iters, options = _options.check(method, tol, max_iters, options, engine, hessian)
    offers = P.offers(problem)  # what the problem offers, asked once and passed down
    if hessian == "matrix-free" and method == "newton" and offers.structured:
        raise ValueError("hessian: 'matrix-free' (Newton-CG without a preconditioner) does not converge on the "
                         "trajectory problems (their Hessians' condition numbers reach ~1e6: measured 125 s to "
                         "max_iters at B=4, T=50); use 'auto', which exploits their banded structure")
    xi0 = check_inputs(problem, p, xi0, offers)
    if tol is None:
        tol = default_tol(xi0.dtype)
    t0 = time.perf_counter()
    if xi0.shape[0] == 0:  # an empty batch: an empty result, every field with its shape
        res = _empty(xi0)
        res.seconds = time.perf_counter() - t0
        return res
    which, form = _engine.resolve(problem, p, engine, hessian, offers) if method == "newton" else ("torch", None)
    offers = offers.with_engine(which)
    # the torch engine's Newton arithmetic of closed-form problems runs in inference mode (see _numeric)
    with numeric(problem, hessian, offers) if which == "torch" and method == "newton" else torch.no_grad():
        p = p.detach()
        lo, hi = box(problem, xi0)
        xi = clip(xi0.detach(), lo, hi)
        clipped = (xi != xi0.detach()).flatten(1).any(1)
        if method == "newton":
            res = (_newton_cg(problem, p, xi, lo, hi, tol, max_iters, options) if hessian == "matrix-free" else
                   _newton_solve(problem, p, xi, lo, hi, tol, max_iters, hessian, offers, form))
        elif method == "ipopt":
            res = _ipopt(problem, p, xi, lo, hi, max_iters, options, offers)
        else:
            res = _scipy(problem, p, xi, lo, hi, method, max_iters, options)
    res.clipped_start = clipped
    res = ordinary(res) if which == "torch" else res  # (the compiled engine makes no inference tensors)
    res.seconds = time.perf_counter() - t0
    return res


def _empty(xi0: torch.Tensor) -> SolveResult:
    none = torch.zeros(0, dtype=torch.bool, device=xi0.device)
    return SolveResult(xi0.detach().clone(), torch.zeros(0, dtype=xi0.dtype, device=xi0.device),
                       torch.zeros(0, dtype=torch.long, device=xi0.device), none, [],
                       torch.zeros(0, dtype=xi0.dtype, device=xi0.device),
                       torch.zeros_like(xi0, dtype=torch.bool), none.clone(), none.clone())


def _result(xi, cost, iterations, status, pg, active, damped, info=None) -> SolveResult:
    """A result whose ``converged`` is read from ``status`` (the start's clipping is set by the caller)."""
    converged = torch.tensor([s == "converged" for s in status], device=xi.device)
    return SolveResult(xi, cost, iterations, converged, list(status), pg, active, torch.zeros_like(converged),
                       damped, info=info or {})


def _finish(problem, p, xi, lo, hi, iterations, status, damped):
    """The result of a baseline's solution ``xi``: its cost, projected gradient and active set computed here."""
    g = D.gradient(problem, xi, p)
    pg = D.projected_gradient(xi, g, lo, hi).flatten(1).abs().amax(1)
    return _result(xi, problem.cost(xi, p), iterations, status, pg, D.active_set(xi, g, lo, hi), damped)


def _newton_solve(problem, p, xi, lo, hi, tol, max_iters, hessian_method, offers: P.Offers, form=None):
    """Newton on the engine ``offers.engine`` (``form``: the problem's KernelForm for the compiled one)."""
    which = offers.engine
    if which == "compiled":
        gn = _engine.gauss_newton(problem, form, hessian_method, offers)
        out, pg, active = _engine.newton(form, xi, tol, max_iters, gn, D.ACTIVE_TOL)
    else:
        out = newton(problem, p, xi, lo, hi, tol, max_iters, hessian_method, offers)
        pg = D.projected_gradient(out.xi, out.gradient, lo, hi).flatten(1).abs().amax(1)
        active = D.active_set(out.xi, out.gradient, lo, hi)
    return _result(out.xi, out.cost, out.iterations, out.status, pg, active, out.damped,
                   info={"factorisations": out.qp_rounds, "engine": which})


def _newton_cg(problem, p, xi, lo, hi, tol, max_iters, options):
    """The matrix-free Newton-CG (:mod:`torch_argmin._newton_cg`): no Hessian formed."""
    from ._newton_cg import CG_MAX_ITERS, newton_cg

    out = newton_cg(problem, p, xi, lo, hi, tol, max_iters, options.get("cg_max_iters", CG_MAX_ITERS))
    pg = D.projected_gradient(out.xi, out.gradient, lo, hi).flatten(1).abs().amax(1)
    none = torch.zeros(xi.shape[0], dtype=torch.bool, device=xi.device)
    return _result(out.xi, out.cost, out.iterations, out.status, pg, D.active_set(out.xi, out.gradient, lo, hi), none,
                   info={"hessian_products": out.hessian_products, "engine": "torch"})


def _ipopt(problem, p, xi, lo, hi, max_iters, options, offers: P.Offers):
    from . import ipopt

    ipopt.check_problem(problem, offers)  # a clear error for problems without a CasADi form
    with _one_thread():
        out, iters, status, seconds, messages, cost, g = ipopt.solve_batch(problem, p, xi, lo, hi, max_iters, options)
    b = xi.shape[0]
    pg = D.projected_gradient(out, g, lo, hi).flatten(1).abs().amax(1)  # (the CasADi form's gradient: no autograd)
    r = _result(out, cost, torch.tensor(iters, dtype=torch.long, device=xi.device), status, pg,
                D.active_set(out, g, lo, hi), torch.zeros(b, dtype=torch.bool, device=xi.device))
    r.info = {"solver_seconds": seconds, "messages": messages}
    return r


@contextlib.contextmanager
def _one_thread():
    """SciPy's optimisers call torch from Python: keep torch to one thread to avoid oversubscribing."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


class _NonFinite(Exception):
    """A SciPy objective met a non-finite cost or gradient."""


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

            seen = {"finite": xi[i].reshape(-1).double().cpu().numpy(), "evaluations": 0}

            def fun(z):
                x = torch.as_tensor(z, dtype=xi.dtype, device=xi.device).reshape(1, *shape)
                with torch.enable_grad():
                    x.requires_grad_(True)
                    f = prob.cost(x, pi).sum()
                    (g,) = torch.autograd.grad(f, x)
                f, g = float(f), g.reshape(-1).double().cpu().numpy()
                if not (np.isfinite(f) and np.isfinite(g).all()):
                    raise _NonFinite  # stop at once, as Newton does (SciPy would run all its iterations)
                seen["finite"], seen["evaluations"] = np.array(z, dtype=np.float64), seen["evaluations"] + 1
                return f, g

            opts = {**options, "maxiter": max_iters}  # (the options' own maxiter is max_iters by now)
            try:
                res = minimize(fun, xi[i].reshape(-1).double().cpu().numpy(), jac=True,
                               method="SLSQP" if method == "slsqp" else "L-BFGS-B", bounds=bounds,
                               options=opts)
            except _NonFinite:
                out[i] = torch.as_tensor(seen["finite"], dtype=xi.dtype, device=xi.device).reshape(shape)
                iters[i] = seen["evaluations"]
                status.append("nonfinite")
                info["messages"].append("a non-finite cost or gradient: stopped at the last finite point")
                continue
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
