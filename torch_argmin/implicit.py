"""Implicit differentiation of ``xi*(p) = argmin f(xi, p)`` within bounds (docs/design.md, section 2).

At a solution, the active variables A (at a bound, gradient pushing outward) do not move:
``d xi_A / dp = 0``, and the free ones follow ``H_FF d xi_F / dp = -C_F``. Everything here is
generic in the problem: it only needs ``cost`` and the derivatives of :mod:`torch_argmin.derivatives`.
"""
from __future__ import annotations

import math
import warnings

import numpy as np
import torch

from . import _checks, modes
from . import derivatives as D
from . import engine as _engine
from . import protocols as P
from ._problem import box




def free_mask(problem, xi: torch.Tensor, p: torch.Tensor, bounds: str = "active",
              tol: float = 1e-9, gradient: torch.Tensor | None = None) -> torch.Tensor | None:
    """``(B, n)`` bool of free variables, or None (all free) for ``bounds="ignore"``.
    ``gradient``: ``grad_xi f`` at ``(xi, p)`` where the caller has it already."""
    _checks.choice("bounds", bounds, modes.BOUNDS)
    if bounds == "ignore":
        return None
    g = D.gradient(problem, xi, p) if gradient is None else gradient
    lo, hi = box(problem, xi)
    return ~D.active_set(xi, g, lo, hi, tol).reshape(xi.shape[0], -1)


def factor(problem, xi, p, bounds="active", hessian="auto", warn: bool = True, offers=None):
    """Factor ``H_FF`` at ``(xi, p)``: a :class:`~torch_argmin.derivatives.Factor`. Warns about
    damped problems."""
    free = free_mask(problem, xi, p, bounds)
    fac = D.hessian(problem, xi, p, method=hessian, offers=offers).factor(free)
    _warn_damped(fac, warn, stacklevel=4)
    return fac


def _warn_damped(fac, warn: bool, stacklevel: int = 4) -> None:
    if warn and bool(fac.damped.any()):
        idx = torch.nonzero(fac.damped).flatten().tolist()
        warnings.warn(f"the Hessian is not positive definite for problems {idx[:10]}"
                      f"{'...' if len(idx) > 10 else ''}: a damped solve was used (damping "
                      f"{fac.damping[fac.damped].max().item():.3g}); is xi a local minimum?",
                      RuntimeWarning, stacklevel=stacklevel)


def _hessian_solve(problem, xi, p, rhs, bounds, hessian, engine, warn=True, offers=None, resolved=None):
    """``H_FF^{-1} rhs_F`` ``(B, n, K)`` (zero on the active variables) on the engine ``engine``
    resolves to (:func:`torch_argmin.engine.resolve`; ``offers``: the problem's, ``resolved`` its
    ``(engine, form)``, where the caller has them); warns about damped problems."""
    if hessian == "matrix-free":  # CG with Hessian-vector products: no Hessian formed
        from ._newton_cg import free_solve

        free = free_mask(problem, xi, p, bounds)
        free = torch.ones(xi.shape[0], xi[0].numel(), dtype=torch.bool, device=xi.device) if free is None else free
        return free_solve(problem, xi, p, rhs, free)
    which, form = _engine.resolve(problem, p, engine, hessian, offers) if resolved is None else resolved
    if which == "compiled":
        sol, damping, ok = _engine.hessian_solve(form, xi, rhs, bounds, D.ACTIVE_TOL)
        _warn_damped(D.Factor(damping, ok, None), warn, stacklevel=5)
        return sol
    return factor(problem, xi, p, bounds, hessian, warn, offers).solve(rhs)


def sensitivity(problem, xi: torch.Tensor, p: torch.Tensor, bounds: str = "active",
                hessian: str = "auto", engine: str = "auto") -> torch.Tensor:
    """``d xi* / d p`` at a solution: ``xi (B, T, d)``, ``p (B, m)`` -> ``(B, n, m)``, ``n = T d``.

    ``bounds="active"``: rows of active variables are zero and the free block solves with
    ``H_FF``; ``bounds="ignore"``: the paper's ``-H^{-1} C`` with the full Hessian. ``engine``:
    where the Hessian is built, factored and solved (see :mod:`torch_argmin.engine`).
    """
    _checks.choice("bounds", bounds, modes.BOUNDS)
    _checks.choice("hessian", hessian, modes.HESSIANS)
    _checks.choice("engine", engine, modes.ENGINES)
    offers = P.offers(problem)  # what the problem offers, asked once and passed down
    _checks.contract(problem, xi, p, ("xi", "p"), offers=offers)
    if xi.shape[0] == 0:  # an empty batch
        return torch.zeros(0, math.prod(xi.shape[1:]), p.shape[1], dtype=xi.dtype, device=xi.device)
    with torch.no_grad():
        xi, p = xi.detach(), p.detach()
        c = D.cross_hessian(problem, xi, p, method=hessian, offers=offers).to_dense()
        return -_hessian_solve(problem, xi, p, c, bounds, hessian, engine, offers=offers)


def direction(problem, xi: torch.Tensor, p: torch.Tensor, dp: torch.Tensor, bounds: modes.Bounds,
              hessian: modes.Hessian, linear_solver: modes.LinearSolver, warn: bool = False, offers=None):
    """``(d xi*/dp) dp`` with one solve and one right-hand side: ``(B, n)``; also the damping
    used ``(B,)`` and which problems had a singular matrix ``(B,)``. ``bounds``, ``hessian`` and
    ``linear_solver`` have no defaults here: the caller's (``adapt``'s variant) is the one source.

    ``linear_solver="lu"``: LU with partial pivoting and no damping (the paper's authors' solve;
    an indefinite ``H`` is used as it is); ``"damped"``: Cholesky, damped where ``H`` is not
    positive definite (ours)."""
    _checks.choice("linear_solver", linear_solver, modes.LINEAR_SOLVERS)
    grad, hess, rhs = D.linearisation(problem, xi, p, dp, method=hessian, offers=offers)
    free = free_mask(problem, xi, p, bounds, gradient=grad)
    if linear_solver == "lu":
        x, singular = hess.solve_lu(rhs, free)
        return -x, torch.zeros(xi.shape[0], dtype=xi.dtype, device=xi.device), singular.to(xi.device)
    fac = hess.factor(free)
    _warn_damped(fac, warn)
    return -fac.solve(rhs), fac.damping, ~fac.ok


def input_gradients(problem, xi: torch.Tensor, p: torch.Tensor, v: torch.Tensor, bounds: str, hessian: str,
                    engine: str, want_p: bool, tensors) -> tuple:
    """The first-order implicit backward for the incoming gradient ``v (B, T, d)`` at the solution
    ``xi``: ``(grad_p (B, m) | None, [grad of each of tensors])``, ``d/d(p, theta) <grad_xi f, u>``
    with ``u = -H_FF^{-1} v_F`` (:func:`vjp`). On the compiled engine, where every tensor is a target
    or weight of a compiled term (``KernelForm.owners``), the Hessian solve and those partials are one
    kernel call (:func:`torch_argmin.engine.vjp`); else ``u`` is solved for and the partials are
    torch autograd of the cost's gradient."""
    tensors = list(tensors)
    resolved = None
    if hessian != "matrix-free" and xi.shape[0] > 0:
        resolved = which, form = _engine.resolve(problem, p, engine, hessian)
        if which == "compiled":
            owned = _owned(problem, form, tensors)
            if owned is not None:
                out = _engine.vjp(form, xi, v, bounds, D.ACTIVE_TOL)
                _warn_damped(D.Factor(torch.from_numpy(out.damping), torch.from_numpy(out.ok), None), True,
                             stacklevel=5)
                return _assembled(form, out, p, want_p, tensors, owned)
    u = vjp(problem, xi, p, v, bounds, hessian, engine, resolved)  # (the engine resolved once)
    return autograd_partials(problem, xi, p, u, want_p, tensors)


def autograd_partials(problem, xi: torch.Tensor, p: torch.Tensor, u: torch.Tensor, want_p: bool, tensors) -> tuple:
    """``d/d(p, theta) <grad_xi f, u>`` by torch autograd of the cost's gradient (any problem):
    ``(grad_p | None, [grad of each of tensors])``."""
    tensors = list(tensors)
    with torch.enable_grad():
        x = xi.detach().requires_grad_(True)
        pp = p.detach().requires_grad_(want_p)
        (g,) = torch.autograd.grad(problem.cost(x, pp).sum(), x, create_graph=True)
        inputs = ([pp] if want_p else []) + tensors
        grads = list(torch.autograd.grad((g * u).sum(), inputs, allow_unused=True,
                                         materialize_grads=True)) if inputs else []
    return (grads.pop(0) if want_p else None), grads


def _owned(problem, form, tensors) -> list | None:
    """For each tensor, where it sits in the form's table: ``[(field, start, stop, target), ...]``
    (``target``: the term's constant target, whose rows a batch may broadcast); None where one of them
    is held by a term attribute the kernels give no partial of (or by none)."""
    out = []
    terms = problem.terms.values()
    for t in tensors:
        places = []
        for term in terms:
            for attr, value in vars(term).items():
                if value is t:
                    where = form.owners.get(term.name, {}).get(attr)
                    if where is None:
                        return None
                    places.append(where)
        if not places:
            return None
        out.append(places)
    return out


def _assembled(form, out, p, want_p, tensors, owned) -> tuple:
    """The kernels' partials (:class:`~torch_argmin.kernels.layout.VjpOut`) as the gradients of ``p``
    (through the form's ``maps``) and of each tensor (the rows its term lowered, summed over the
    batch where the tensor broadcasts)."""
    grad_p = None
    if want_p:
        g = sum(np.einsum("brw,rwm->bm", getattr(out, slot), getattr(form.maps, slot)) for slot in ("a", "p", "o"))
        grad_p = torch.from_numpy(np.ascontiguousarray(g)).to(dtype=p.dtype, device=p.device)
    grads = []
    for t, places in zip(tensors, owned):
        acc = None
        for field, start, stop in places:
            part = getattr(out, field)[:, start:stop]  # (B, rows) weights, (B, rows, width) targets
            if t.ndim == 0:
                part = part.sum()
            else:  # a target (1 | B, rows * width)
                part = part.reshape(part.shape[0], -1)
                if t.shape[0] == 1:
                    part = part.sum(0, keepdims=True)
            acc = part if acc is None else acc + part
        grads.append(torch.as_tensor(np.asarray(acc)).to(dtype=t.dtype, device=t.device).reshape(t.shape))
    return grad_p, grads


def vjp(problem, xi: torch.Tensor, p: torch.Tensor, v: torch.Tensor, bounds: str = "active",
        hessian: str = "auto", engine: str = "auto", resolved=None) -> torch.Tensor:
    """``u = -H_FF^{-1} v_F`` (``u_A = 0``), so that ``v^T d xi*/d theta = d/d theta <grad_xi f, u>``
    (``resolved``: the engine's ``(engine, form)`` where the caller has resolved it)."""
    if xi.shape[0] == 0:  # an empty batch
        return torch.zeros_like(v).reshape(xi.shape)
    rhs = v.reshape(xi.shape[0], -1, 1)
    return -_hessian_solve(problem, xi, p, rhs, bounds, hessian, engine, resolved=resolved).reshape(xi.shape)
