"""The implicit backward pass built from differentiable operations, for higher-order gradients.

When the backward runs with ``create_graph=True`` (gradient penalties, bilevel and meta-learning
loops), its result must itself be a differentiable function of the solution ``xi``, of ``p``, of
the problem's tensors ``theta`` and of the incoming gradient ``v``:

    u = -(H_FF + lambda I)^{-1} v_F   (u_A = 0),    grad_q = (d grad_xi f / d q)^T u   for q in (p, theta)

with the partial derivative in ``q`` (``xi`` held), evaluated at ``xi``, which depends on ``p`` and
``theta`` through the layer itself: differentiating ``grad_q`` again follows that dependence
through the same implicit backward. The partial derivatives are taken by ``torch.func`` (whose
transforms compose with ordinary autograd around them) on the problem seen with ``theta`` as
arguments (:func:`torch_argmin._tensors.with_tensors`); the Hessian is the dense autograd Hessian
of each problem's cost, its damping ``lambda`` the one the first-order backward uses (none at a
strict local minimum); the active set is held (piecewise constant: no derivative).
"""
from __future__ import annotations

import torch

from . import _tensors, implicit
from . import derivatives as D


def vjp(problem, names: list, xi: torch.Tensor, p: torch.Tensor, tensors: list, v: torch.Tensor, bounds: str,
        hessian: str, want_p: bool) -> tuple:
    """``(grad_p or None, *grad_theta)``, each a differentiable function of ``xi``, ``p``, ``tensors``
    (the problem's tensors ``names``) and ``v`` (see the module's docstring)."""
    if hessian == "matrix-free":
        raise ValueError("hessian: a backward with create_graph=True (second-order gradients) needs the Hessian "
                         "matrix; under 'matrix-free' only first-order gradients are available (use 'auto' or 'dense')")
    b, n = xi.shape[0], xi[0].numel()
    with torch.no_grad():
        free = implicit.free_mask(problem, xi.detach(), p.detach(), bounds)
        free = torch.ones(b, n, dtype=torch.bool, device=xi.device) if free is None else free
        damping = D.hessian(problem, xi.detach(), p.detach(), method=hessian).factor(free).damping
    f_mask = free.to(xi.dtype)

    def grad_x(x, pp, *theta):
        prob = _tensors.with_tensors(problem, dict(zip(names, theta)))
        return torch.func.grad(lambda xx: prob.cost(xx, pp).sum())(x)

    try:
        hess = torch.func.jacrev(grad_x)(xi, p, *tensors)  # (B, T, d, B, T, d): block diagonal
    except Exception as exc:  # noqa: BLE001 - a cost torch.func cannot transform
        shown = type(getattr(problem, "_module", problem)).__name__  # (the user's class, not a view of it)
        raise RuntimeError(f"torch_argmin: a second-order backward (create_graph=True) needs the cost of "
                           f"{shown} to run under torch.func ({type(exc).__name__}: {exc})") from exc
    rows = torch.arange(b, device=xi.device)
    h = hess.reshape(b, n, b, n)[rows, :, rows, :]  # (B, n, n)
    eye = torch.eye(n, dtype=xi.dtype, device=xi.device)
    h_ff = h * (f_mask[:, :, None] * f_mask[:, None, :]) + torch.diag_embed(1.0 - f_mask)
    h_ff = h_ff + damping.to(xi.dtype).reshape(b, 1, 1) * eye * f_mask[:, :, None]
    rhs = (v.reshape(b, n) * f_mask)[..., None]
    u = -torch.linalg.solve(h_ff, rhs)[..., 0].reshape(xi.shape) * f_mask.reshape(xi.shape)
    _, pull = torch.func.vjp(lambda pp, *theta: grad_x(xi, pp, *theta), p, *tensors)
    grads = list(pull(u))
    grad_p = grads.pop(0)
    return (grad_p if want_p else None, *grads)
