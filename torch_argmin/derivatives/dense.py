"""Generic derivatives of any problem ``f(xi, p)`` by autograd: what a user-defined problem gets.

A problem here is anything with ``cost(xi (B, *S), p (B, m)) -> (B,)``; problems in a batch are
independent. Hessians are assembled row by row from vectorised vector-Jacobian products of the
gradient (reverse over reverse; each row given to every problem of the batch at once: their
costs are independent, so one product gives a row of every problem's Hessian). ``via("func")``
computes them by ``torch.func`` instead (forward over reverse: ``jvp`` of ``grad``, ``vmap``-ed
over the basis vectors); measured by ``python -m experiments bench-generic``, it is 1.3x faster
at n = 1000, B = 1 and 2-3x slower at n <= 200, so it is not the default.
"""
from __future__ import annotations

import contextlib

import torch

_CHUNK = 64  # Hessian rows per vectorised backward
VIA = "vjp"  # "vjp": the batched products; "func": torch.func; "auto": torch.func, else the products
_FUNC_ELEMENTS = 2 ** 24  # basis vectors per vmap chunk: at most this many (B, n) entries at once


@contextlib.contextmanager
def via(method: str):
    """Within: :func:`hessian` computed by ``method``: ``"vjp"`` (the default), ``"func"``, or
    ``"auto"`` (torch.func, falling back to the products where it cannot transform the cost)."""
    global VIA
    if method not in ("auto", "func", "vjp"):
        raise ValueError(f"via: expected 'auto', 'func' or 'vjp', got {method!r}")
    old, VIA = VIA, method
    try:
        yield
    finally:
        VIA = old


def _flat(problem, xi, p):
    shape = xi.shape
    x = xi.detach().reshape(shape[0], -1).requires_grad_(True)
    pp = p.detach().requires_grad_(True)
    return x, pp, (lambda x_: problem.cost(x_.reshape(shape), pp))


def gradient(problem, xi: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """``grad_xi f``: ``(B, *S)``."""
    with torch.enable_grad():
        x = xi.detach().requires_grad_(True)
        (g,) = torch.autograd.grad(problem.cost(x, p.detach()).sum(), x)
    return g


def batched_vjp(out: torch.Tensor, inputs: tuple, vs: torch.Tensor) -> tuple:
    """``K`` vector-Jacobian products of ``out`` at once: ``vs (K, *out.shape)`` ->
    one ``(K, *input.shape)`` tensor per input (zeros for an input ``out`` does not use).

    Vectorised over K with ``is_grads_batched``; an op without a batching rule falls back to
    one product at a time. The graph of ``out`` is kept."""
    try:
        grads = torch.autograd.grad(out, inputs, grad_outputs=vs, retain_graph=True,
                                    is_grads_batched=True, allow_unused=True)
    except RuntimeError:
        each = [torch.autograd.grad(out, inputs, grad_outputs=v, retain_graph=True, allow_unused=True)
                for v in vs]
        grads = [None if any(e[i] is None for e in each) else torch.stack([e[i] for e in each])
                 for i in range(len(inputs))]
    return tuple(torch.zeros(vs.shape[0], *x.shape, dtype=x.dtype, device=x.device) if g is None else g
                 for g, x in zip(grads, inputs))


def _rows(out: torch.Tensor, wrt: torch.Tensor, count: int) -> torch.Tensor:
    """Jacobian rows of ``out (B, count)`` with respect to ``wrt (B, k)``: ``(B, count, k)``."""
    b = out.shape[0]
    eye = torch.eye(count, dtype=out.dtype, device=out.device)
    pieces = []
    for start in range(0, count, _CHUNK):
        e = eye[start:start + _CHUNK]
        (rows,) = batched_vjp(out, (wrt,), e[:, None, :].expand(e.shape[0], b, count))
        pieces.append(rows.transpose(0, 1))
    return torch.cat(pieces, dim=1)


def hessian(problem, xi: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Dense ``d2f/dxi2`` of each problem: ``(B, n, n)``, ``n = prod(S)``."""
    if VIA != "vjp":
        try:
            return _func_hessian(problem, xi, p)
        except Exception:  # noqa: BLE001 - a cost torch.func cannot transform: the batched products
            if VIA == "func":
                raise
    with torch.enable_grad():
        x, _, f = _flat(problem, xi, p)
        (g,) = torch.autograd.grad(f(x).sum(), x, create_graph=True)
        return _rows(g, x, x.shape[1]).detach()


def _func_hessian(problem, xi: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """:func:`hessian` by ``torch.func``: ``jvp`` of ``grad`` along each basis vector, ``vmap``-ed."""
    b, n = xi.shape[0], xi[0].numel()
    shape = xi.shape
    x, pd = xi.detach().reshape(b, n), p.detach()
    grad_f = torch.func.grad(lambda xx: problem.cost(xx.reshape(shape), pd).sum())
    basis = torch.eye(n, dtype=xi.dtype, device=xi.device)[:, None, :].expand(n, b, n)
    chunk = max(1, min(n, _FUNC_ELEMENTS // max(b * n, 1)))
    with torch.enable_grad():
        cols = torch.func.vmap(lambda v: torch.func.jvp(grad_f, (x,), (v,))[1], chunk_size=chunk)(basis)
    return cols.permute(1, 2, 0).detach()  # (B, n, n): column j of every problem's Hessian


def cross_hessian(problem, xi: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Dense ``C = d2f/(dxi dp)``: ``(B, n, m)``."""
    with torch.enable_grad():
        x, pp, f = _flat(problem, xi, p)
        (gp,) = torch.autograd.grad(f(x).sum(), pp, create_graph=True)
        if not gp.requires_grad:
            return torch.zeros(x.shape[0], x.shape[1], pp.shape[1], dtype=x.dtype, device=x.device)
        return _rows(gp, x, pp.shape[1]).transpose(1, 2).detach()


def cross_jvp(problem, xi: torch.Tensor, p: torch.Tensor, dp: torch.Tensor) -> torch.Tensor:
    """``C dp`` without forming C: ``grad_xi <grad_p f, dp>``; ``dp (B, m)`` -> ``(B, *S)``."""
    with torch.enable_grad():
        x = xi.detach().requires_grad_(True)
        pp = p.detach().requires_grad_(True)
        (gp,) = torch.autograd.grad(problem.cost(x, pp).sum(), pp, create_graph=True)
        if not gp.requires_grad:
            return torch.zeros_like(xi)
        (out,) = torch.autograd.grad((gp * dp.detach()).sum(), x, allow_unused=True)
    return torch.zeros_like(xi) if out is None else out
