"""``ArgminLayer``: the solution of a bound-constrained problem as a differentiable torch layer."""
from __future__ import annotations

import warnings

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from . import _checks, implicit
from .solve import METHODS, SolveResult, solve


class _Argmin(torch.autograd.Function):
    @staticmethod
    def forward(ctx, layer, p, xi0, *tensors):
        res = solve(layer.problem, p, xi0, **layer.solver_options)  # validates; builds no graph
        layer.last_result = res
        if not bool(res.converged.all()):
            bad = torch.nonzero(~res.converged).flatten().tolist()
            warnings.warn(f"ArgminLayer: problems {bad[:10]}{'...' if len(bad) > 10 else ''} did not "
                          f"converge ({sorted(set(res.status[i] for i in bad))}); their gradients are "
                          "computed at the returned point", RuntimeWarning, stacklevel=3)
        ctx.layer = layer
        ctx.tensors = tensors  # exactly those given to apply: one gradient each
        ctx.save_for_backward(res.xi, p.detach())
        return res.xi.clone()

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_xi):
        layer = ctx.layer
        xi, p = ctx.saved_tensors
        problem = layer.problem
        u = implicit.vjp(problem, xi, p, grad_xi, layer.bounds, layer.hessian)
        tensors = ctx.tensors
        want_p = ctx.needs_input_grad[1]
        with torch.enable_grad():
            x = xi.detach().requires_grad_(True)
            pp = p.detach().requires_grad_(want_p)
            (g,) = torch.autograd.grad(problem.cost(x, pp).sum(), x, create_graph=True)
            inputs = ([pp] if want_p else []) + list(tensors)
            grads = torch.autograd.grad((g * u).sum(), inputs, allow_unused=True,
                                        materialize_grads=True) if inputs else []
        grads = list(grads)
        grad_p = grads.pop(0) if want_p else None
        return (None, grad_p, None, *grads)


class ArgminLayer(nn.Module):
    """``xi*(p) = argmin_xi f(xi, p)`` s.t. ``lower <= xi <= upper``, differentiable.

    ``forward(p (B, m), xi0 (B, T, d) | None) -> xi* (B, T, d)``. Gradients flow to ``p`` and to
    every tensor of ``problem.tensors()`` that requires grad (cost weights, targets, context),
    by the implicit function theorem: one Hessian solve on the free variables and one autograd call
    (``bounds="active"``, the default; ``"ignore"`` uses the full Hessian as the paper does).
    The solve itself builds no graph. A second-order backward raises an error.
    The problem's tensors stay the caller's: to learn a cost weight, create it with
    ``requires_grad=True`` (or as an ``nn.Parameter`` owned by your model) and give it to the
    optimizer yourself; ``layer.parameters()`` does not list it.
    ``solver_options`` go to :func:`torch_argmin.solve` (``method``, ``tol``, ``max_iters``, ...);
    the last :class:`SolveResult` is kept in ``last_result``.
    """

    def __init__(self, problem, bounds: str = "active", hessian: str = "auto", **solver_options):
        super().__init__()
        _checks.choice("bounds", bounds, implicit.BOUNDS)
        _checks.choice("hessian", hessian, _checks.HESSIANS)
        _solver_options(solver_options)
        missing = [a for a in ("cost", "lower", "upper") if not hasattr(problem, a)]
        if missing:
            raise ValueError(f"problem: expected an object with cost(xi, p) -> (B,), lower and upper, "
                             f"got a {type(problem).__name__} without {missing}")
        self.problem = problem
        self.bounds = bounds
        self.hessian = hessian
        self.solver_options = dict(solver_options, hessian=hessian)
        self.last_result: SolveResult | None = None

    @property
    def _grad_tensors(self):
        if not hasattr(self.problem, "tensors"):
            return []
        seen, out = set(), []
        for t in self.problem.tensors().values():
            if isinstance(t, torch.Tensor) and t.requires_grad and id(t) not in seen:
                seen.add(id(t))
                out.append(t)
        return out

    def forward(self, p: torch.Tensor, xi0: torch.Tensor | None = None) -> torch.Tensor:
        """``p (B, m)``, optional start ``xi0 (B, T, d)`` -> ``xi* (B, T, d)``."""
        return _Argmin.apply(self, p, xi0, *self._grad_tensors)


def _solver_options(opts: dict) -> None:
    """The options :func:`torch_argmin.solve` takes, checked as it checks them (at construction)."""
    known = ("method", "tol", "max_iters", "options")
    unknown = sorted(set(opts) - set(known))
    if unknown:
        raise ValueError(f"solver_options: expected some of {list(known)} (options of torch_argmin.solve), "
                         f"got {unknown}")
    if "method" in opts:
        _checks.choice("method", opts["method"], METHODS)
    if opts.get("tol") is not None:
        _checks.tolerance("tol", opts["tol"])
    if opts.get("max_iters") is not None:
        _checks.count("max_iters", opts["max_iters"])
    if opts.get("options") is not None and not isinstance(opts["options"], dict):
        raise ValueError(f"options: expected a dict of solver options, got {type(opts['options']).__name__}")


def sensitivity(problem, xi: torch.Tensor, p: torch.Tensor, bounds: str = "active",
                hessian: str = "auto") -> torch.Tensor:
    """``d xi*/d p (B, T*d, m)`` at a solution ``xi (B, T, d)``; see :func:`implicit.sensitivity`."""
    return implicit.sensitivity(problem, xi, p, bounds, hessian)
