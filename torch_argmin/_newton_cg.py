"""A matrix-free projected Newton-CG (truncated Newton) for problems of a user's own at large n.

``solve(problem, p, xi0, hessian="matrix-free")``: no Hessian is ever formed (and the layer's
backward under ``hessian="matrix-free"`` solves with CG too: :func:`free_solve`). Each
iteration, for every running problem of the batch at once:

1. the gradient ``g`` by autograd (with its graph: Hessian-vector products differentiate it);
2. the binding set: variables at a bound whose gradient pushes outward
   (:func:`torch_argmin.derivatives.active_set`) are held; the others are free;
3. conjugate gradients on ``H_FF d_F = -g_F`` with Hessian-vector products ``H v = d(g . v)/dxi``
   (one backward through the gradient's graph each; the batch's problems are independent, so
   one product serves all of them), stopped at the relative residual ``min(FORCING, sqrt|g_F|)``
   (superlinear near the solution), at ``cg_max_iters``, or at a direction of non-positive
   curvature (then the CG iterate so far, or ``-g_F`` at the first CG step: a descent direction
   in every case);
4. a projected Armijo search on ``clip(x + alpha d)``, ``alpha = 1, 1/2, ..., 1/4096`` (the
   first alpha for all, the halvings of the rejected ones in two batched cost calls), with the
   Newton solver's allowance for the cost's round-off near the optimum;
5. converged where the projected gradient's infinity norm is at most ``tol`` (statuses as
   :func:`torch_argmin.solve`'s: ``line_search_failed`` where no alpha lowers the cost,
   ``nonfinite`` on a NaN or inf cost or gradient).

Its cost per iteration is a few backward passes per CG step instead of ``n`` for a dense
Hessian, and no factorisation; ``python -m experiments bench-generic`` measures it against the
dense Newton. ``info["hessian_products"]`` counts the products per problem.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from . import derivatives as D
from ._newton import ARMIJO, HALVINGS, SLACK_EPS, SLACK_FLOOR  # (the Newton solver's line search's)
from ._problem import candidates, clip, take

FORCING = 0.5  # the CG's relative residual target is min(FORCING, sqrt(|g_F|)) of |g_F|
CG_MAX_ITERS = 250  # CG steps per Newton iteration at most (and at most n)
CURVATURE_FLOOR = 1e-14  # p^T H p at most this x |p|^2 counts as non-positive curvature


@dataclass
class NewtonCGOutput:
    """Per problem: xi (B, n), cost (B,), gradient (B, n), iterations (B,), status (B strings),
    hessian_products (B,) long: the Hessian-vector products its CG steps took."""

    xi: torch.Tensor
    cost: torch.Tensor
    gradient: torch.Tensor
    iterations: torch.Tensor
    status: list
    hessian_products: torch.Tensor


def _value_and_gradient(problem, x, p, shape):
    """Cost ``(R,)`` and gradient ``(R, n)`` at the flat ``x (R, n)``, the gradient with its graph
    (for the Hessian-vector products) and ``x`` the leaf they differentiate."""
    x = x.detach().requires_grad_(True)
    f = problem.cost(x.reshape(x.shape[0], *shape), p)
    (g,) = torch.autograd.grad(f.sum(), x, create_graph=True)
    return x, f.detach(), g


def _hvp(x, g, v):
    """``H v`` for every row (the rows' costs are independent): ``(R, n)``."""
    (hv,) = torch.autograd.grad(g, x, grad_outputs=v, retain_graph=True, allow_unused=True)
    return torch.zeros_like(v) if hv is None else hv.detach()


def cg(x, g, rhs, free, max_iters: int, target):
    """Truncated CG on ``H_FF d_F = rhs_F`` (``free (R, n)`` bool; ``H v`` by :func:`_hvp` through
    the graph of ``g`` at the leaf ``x``): the solution ``(R, n)`` (zero on held variables) and the
    products taken ``(R,)``. A row stops once its residual is at most ``target (R,)``, at
    non-positive curvature (keeping the iterate so far, or ``rhs_F`` itself at the first step),
    or after ``max_iters`` steps."""
    mask = free.to(rhs.dtype)
    r = rhs * mask
    d = torch.zeros_like(r)
    s = r.clone()
    rr = (r * r).sum(1)
    running = rr.sqrt() > target
    products = torch.zeros(r.shape[0], dtype=torch.long, device=r.device)
    for k in range(max_iters):
        if not bool(running.any()):
            break
        hs = _hvp(x, g, s * running[:, None].to(s.dtype)) * mask
        products += running.long()
        curv = (s * hs).sum(1)
        flat = running & (curv <= CURVATURE_FLOOR * (s * s).sum(1))
        if k == 0:  # non-positive curvature at once: the right-hand side itself (for -g: steepest descent)
            d = torch.where(flat[:, None], r, d)
        running = running & ~flat
        alpha = torch.where(running, rr / torch.where(running, curv, torch.ones_like(curv)), torch.zeros_like(rr))
        d = d + alpha[:, None] * s
        r = r - alpha[:, None] * hs
        rr_new = (r * r).sum(1)
        running = running & (rr_new.sqrt() > target)
        beta = torch.where(running, rr_new / torch.where(rr > 0, rr, torch.ones_like(rr)), torch.zeros_like(rr))
        s = r + beta[:, None] * s
        rr = rr_new
    return d, products


def newton_direction(x, g, free, max_iters: int):
    """The truncated Newton step ``(R, n)`` and its products ``(R,)``: CG on ``H_FF d = -g_F`` to
    the relative residual ``min(FORCING, sqrt(|g_F|))``."""
    gd = g.detach()
    norm = (gd * free.to(gd.dtype)).norm(dim=1)
    return cg(x, g, -gd, free, max_iters, torch.minimum(torch.full_like(norm, FORCING), norm.sqrt()) * norm)


SOLVE_RTOL = 1e-12  # the implicit backward's CG: residual at most this x |rhs| (its Hessian is positive definite)


def free_solve(problem, xi: torch.Tensor, p: torch.Tensor, rhs: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
    """``H_FF^{-1} rhs_F`` ``(B, n, K)`` (zero on held variables) by CG with Hessian-vector
    products, no Hessian formed: the implicit derivative's solve under ``hessian="matrix-free"``
    (``free (B, n)`` bool). A column whose CG does not reach :data:`SOLVE_RTOL` within ``n``
    steps warns."""
    import warnings

    b, n = xi.shape[0], xi[0].numel()
    out = torch.zeros_like(rhs)
    with torch.enable_grad():
        x, _, g = _value_and_gradient(problem, xi.reshape(b, n), p.detach(), xi.shape[1:])
        for k in range(rhs.shape[-1]):
            col = rhs[..., k].detach()
            rtol = max(SOLVE_RTOL, 100 * torch.finfo(col.dtype).eps)
            target = rtol * (col * free.to(col.dtype)).norm(dim=1)
            sol, _ = cg(x, g, col, free, n + 10, target)
            res = ((col - _hvp(x, g, sol)) * free.to(col.dtype)).norm(dim=1)
            if bool((res > 1e3 * target + 1e-300).any()):
                warnings.warn("hessian='matrix-free': the implicit derivative's CG did not converge for "
                              f"{int((res > 1e3 * target).sum())} problem(s) (an ill-conditioned or indefinite "
                              "Hessian at the solution)", RuntimeWarning, stacklevel=4)
            out[..., k] = sol
    return out


def _line_search(problem, x, f, g, d, lo, hi, p, shape):
    """The largest ``alpha`` of ``1, 1/2, ...`` whose projected step passes Armijo, per row: the
    new ``x (R, n)`` and which rows found one ``(R,)``."""
    flat_problem = _Flat(problem, shape)
    slack = max(SLACK_FLOOR, SLACK_EPS * torch.finfo(x.dtype).eps) * (1.0 + f.abs())  # round-off of f near the optimum
    x1 = clip(x + d, lo, hi)
    f1 = problem.cost(x1.reshape(x.shape[0], *shape), p)
    ok = torch.isfinite(f1) & (f1 <= f + ARMIJO * (g * (x1 - x)).sum(-1) + slack)
    new = x1.clone()
    rej = torch.nonzero(~ok).flatten()
    for first, last in ((1, 3), (4, HALVINGS)):
        if rej.numel() == 0:
            break
        alpha = 0.5 ** torch.arange(first, last + 1, dtype=x.dtype, device=x.device)
        cand, fc = candidates(flat_problem, x, d, alpha, lo, hi, p, rej)  # (R', K, n), (R', K)
        gain = (g[rej, None] * (cand - x[rej, None])).sum(-1)
        passes = torch.isfinite(fc) & (fc <= f[rej, None] + ARMIJO * gain + slack[rej, None])
        found = passes.any(1)
        hit = torch.nonzero(found).flatten()
        if hit.numel():
            new[rej[hit]] = cand[hit, passes[hit].to(torch.int8).argmax(1)]
            ok[rej[hit]] = True
        rej = rej[~found]
    return new, ok


class _Flat:
    """The problem on flat ``(R, n)`` iterates (its cost reshapes them to ``(R, *S)``)."""

    def __init__(self, problem, shape):
        self.problem, self.shape = problem, shape

    def cost(self, x, p):
        return self.problem.cost(x.reshape(x.shape[0], *self.shape), p)

    def take(self, index):
        return _Flat(take(self.problem, index), self.shape)


def newton_cg(problem, p, xi, lo, hi, tol: float, max_iters: int, cg_max_iters: int = CG_MAX_ITERS) -> NewtonCGOutput:
    """Minimise every problem of the batch from ``xi (B, *S)`` (inside ``[lo, hi]``) by projected
    Newton-CG; the box ``lo``, ``hi`` broadcast to ``xi``."""
    b, shape = xi.shape[0], xi.shape[1:]
    n = xi[0].numel()
    lo_f = lo.expand(shape).reshape(1, n)
    hi_f = hi.expand(shape).reshape(1, n)
    out = NewtonCGOutput(xi.clone(), torch.zeros(b, dtype=xi.dtype, device=xi.device), torch.zeros_like(xi),
                         torch.zeros(b, dtype=torch.long, device=xi.device), ["max_iters"] * b,
                         torch.zeros(b, dtype=torch.long, device=xi.device))
    run = torch.arange(b, device=xi.device)
    x = xi.reshape(b, n).clone()
    with torch.enable_grad():
        for it in range(max_iters + 1):
            prob, pr = take(problem, run), p[run]
            xl, f, g = _value_and_gradient(prob, x, pr, shape)
            gd = g.detach()
            pg = D.projected_gradient(x, gd, lo_f, hi_f).abs().amax(1)
            bad = ~(torch.isfinite(f) & torch.isfinite(gd).all(1))
            done = ~bad & (pg <= tol)
            leaving = bad | done | (it == max_iters)
            if bool(leaving.any()):
                idx = run[leaving]
                out.xi[idx] = x[leaving].reshape(-1, *shape)
                out.cost[idx], out.gradient[idx] = f[leaving], gd[leaving].reshape(-1, *shape)
                for i, is_bad, is_done in zip(idx.tolist(), bad[leaving].tolist(), done[leaving].tolist()):
                    out.status[i] = "nonfinite" if is_bad else "converged" if is_done else "max_iters"
            keep = ~leaving
            if not bool(keep.any()):
                break
            if not bool(keep.all()):  # the graph of the rows that stay
                run, x, pr = run[keep], x[keep], pr[keep]
                prob = take(problem, run)
                xl, f, g = _value_and_gradient(prob, x, pr, shape)
                gd = g.detach()
            free = ~D.active_set(x, gd, lo_f, hi_f)
            d, products = newton_direction(xl, g, free, min(cg_max_iters, n))
            out.hessian_products[run] += products
            with torch.no_grad():
                x_new, ok = _line_search(prob, x, f, gd, d, lo_f, hi_f, pr, shape)
            out.iterations[run] += ok.long()
            failed = ~ok
            if bool(failed.any()):  # no alpha lowers the cost: the problem stops where it is
                idx = run[failed]
                out.xi[idx], out.cost[idx] = x[failed].reshape(-1, *shape), f[failed]
                out.gradient[idx] = gd[failed].reshape(-1, *shape)
                for i in idx.tolist():
                    out.status[i] = "line_search_failed"
                run, x_new = run[ok], x_new[ok]
                if run.numel() == 0:
                    break
            x = x_new.detach()
    return out
