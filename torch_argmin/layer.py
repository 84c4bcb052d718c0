"""``ArgminLayer``: the solution of a bound-constrained problem as a differentiable torch layer.

The layer is :func:`torch_argmin.solve` followed by :func:`implicit_grad`, which attaches the
implicit-function gradient to a solution computed anywhere (by ``solve``, ``adapt`` or IPOPT):
the backward pass is written once and knows nothing of the solver.
"""
from __future__ import annotations

import copy
import warnings

import torch
from torch import nn

from . import _checks, _options, _tensors, implicit, modes
from . import protocols as P
from .solve import SolveResult, solve


class _ImplicitGrad(torch.autograd.Function):
    @staticmethod
    def forward(ctx, problem, bounds, hessian, engine, names, xi, p, *tensors):
        # the problem, the options and the tensors' names as they are now: the backward never reads
        # a live object; the tensors themselves travel through save_for_backward only
        ctx.problem, ctx.bounds, ctx.hessian, ctx.engine, ctx.names = problem, bounds, hessian, engine, names
        out = xi.detach().clone()
        ctx.save_for_backward(out, p, *tensors)  # out: the output, so a second order follows it
        return out

    @staticmethod
    def backward(ctx, grad_xi):
        xi, p, *tensors = ctx.saved_tensors
        problem = ctx.problem
        want_p = ctx.needs_input_grad[6]
        if torch.is_grad_enabled():  # create_graph=True: a backward that is itself differentiable
            from . import _higher_order

            grads = list(_higher_order.vjp(problem, list(ctx.names), xi, p, tensors, grad_xi, ctx.bounds, ctx.hessian,
                                           want_p))
            grad_p = grads.pop(0)
            return (None, None, None, None, None, None, grad_p, *grads)
        grad_p, grads = implicit.input_gradients(problem, xi.detach(), p.detach(), grad_xi, ctx.bounds, ctx.hessian,
                                                 ctx.engine, want_p, tensors)
        return (None, None, None, None, None, None, grad_p, *grads)


def implicit_grad(problem, xi: torch.Tensor, p: torch.Tensor, bounds: modes.Bounds = "active",
                  hessian: modes.Hessian = "auto", engine: modes.Engine = "auto") -> torch.Tensor:
    """``xi (B, T, d)``, a solution of ``problem`` at ``p (B, m)`` computed anywhere, as a tensor
    whose gradient flows to ``p`` and to the tensors of ``problem.tensors()`` that require grad,
    by the implicit function theorem (no re-solve, no unrolled iterations).

    With ``u = -H_FF^{-1} v_F`` for an incoming gradient ``v`` (``u = 0`` on the active variables
    with ``bounds="active"``; the full Hessian with ``"ignore"``), the gradient with respect to
    any ``theta`` is ``d/d theta <grad_xi f(xi, p; theta), u>``. Only as exact as ``xi`` is a
    solution: at a point that is not optimal (an unconverged solve, an approximate adaptation)
    it is the gradient of the linearised optimality condition there. ``theta``: the tensors of
    the problem that require grad, found as ``nn.Module`` finds its parameters (``tensors()``
    where the problem defines it, an ``nn.Module`` problem's parameters, else its tensor
    attributes, containers and sub-objects: :mod:`torch_argmin._tensors`). Higher orders: a
    backward with ``create_graph=True`` is built from differentiable operations (the dense
    Hessian by ``torch.func``, a differentiable solve), so gradient penalties and bilevel loops
    get exact second derivatives (checked by ``gradgradcheck``); it needs a cost that
    ``torch.func`` can transform and says so where it cannot. ``engine``: where the first-order
    backward's Hessian solve runs (the compiled kernels for the library's trajectory problems on
    the CPU, see :mod:`torch_argmin.engine`); the final autograd call is torch's.
    """
    _checks.choice("bounds", bounds, modes.BOUNDS)
    _checks.choice("hessian", hessian, modes.HESSIANS)
    _checks.choice("engine", engine, modes.ENGINES)
    _checks.tensor("xi", xi)
    _checks.contract(problem, xi, p, ("xi", "p"))
    return _attach(problem, xi, p, bounds, hessian, engine)


def _attach(problem, xi, p, bounds, hessian, engine="auto"):
    """:func:`implicit_grad` on inputs already checked (the layer's, after ``solve``)."""
    try:  # a shallow copy: reassigning the caller's attributes later does not change the backward
        snapshot = copy.copy(problem)
    except Exception:  # noqa: BLE001 - an object that cannot be copied is used as it is
        snapshot = problem
    tensors = _tensors.requiring_grad_named(problem)
    return _ImplicitGrad.apply(snapshot, bounds, hessian, engine, tuple(tensors), xi, p, *tensors.values())


def _solver_options(opts: dict, hessian) -> None:
    """The options :func:`torch_argmin.solve` takes, checked as it checks them (at construction)."""
    known = ("method", "tol", "max_iters", "options", "engine")
    unknown = sorted(set(opts) - set(known))
    if unknown:
        raise ValueError(f"solver_options: expected some of {list(known)} (options of torch_argmin.solve), "
                         f"got {unknown}")
    _options.check(opts.get("method", "newton"), opts.get("tol"), opts.get("max_iters"), opts.get("options"),
                   opts.get("engine", "auto"), hessian)


class ArgminLayer(nn.Module):
    """``xi*(p) = argmin_xi f(xi, p)`` s.t. ``lower <= xi <= upper``, differentiable.

    ``forward(p (B, m), xi0 (B, T, d) | None) -> xi* (B, T, d)`` (with ``return_info=True``:
    ``(xi*, SolveResult)``). It is :func:`torch_argmin.solve` then :func:`implicit_grad`:
    gradients flow to ``p`` and to every tensor the problem holds that requires grad (cost
    weights, targets, context: found as ``nn.Module`` finds its parameters, see
    :func:`implicit_grad`), and to tensors given with the call (``params``), by the implicit
    function theorem: one Hessian solve on the free variables and one autograd call
    (``bounds="active"``, the default; ``"ignore"`` uses the full Hessian as the paper does).
    The solve itself builds no graph; a backward with ``create_graph=True`` gives exact second
    derivatives. A problem that is an ``nn.Module`` is a submodule: ``layer.parameters()`` lists
    its parameters. Other problems' tensors stay the caller's: to learn one, create it with
    ``requires_grad=True`` (or as an ``nn.Parameter`` of your model) and give it to the
    optimizer, or pass it with each call (``layer(p, params={"lam": lam})``).
    ``layer.to(dtype/device)`` converts the problem as well (``problem.to``, or its tensors,
    with a warning naming those that require grad: the converted copies are not your
    optimizer's).
    ``solver_options`` go to :func:`torch_argmin.solve` (``method``, ``tol``, ``max_iters``,
    ``options``, ``engine``: also the backward's Hessian solve's) and are checked here, at
    construction; the last :class:`SolveResult` is kept in
    ``last_result``.
    """

    def __init__(self, problem, bounds: modes.Bounds = "active", hessian: modes.Hessian = "auto",
                 **solver_options):
        super().__init__()
        _checks.choice("bounds", bounds, modes.BOUNDS)
        # the backward's hessian is the layer's; the solve's is the Newton solver's only
        _solver_options(solver_options, hessian if solver_options.get("method", "newton") == "newton" else "auto")
        _checks.members(problem)
        self.problem = problem
        self.bounds = bounds
        self.hessian = hessian
        self.solver_options = (dict(solver_options, hessian=hessian)
                               if solver_options.get("method", "newton") == "newton" else dict(solver_options))
        self.last_result: SolveResult | None = None

    def extra_repr(self) -> str:
        shown = repr(self.problem) if not isinstance(self.problem, nn.Module) else type(self.problem).__name__
        opts = ", ".join(f"{k}={v!r}" for k, v in self.solver_options.items() if k != "hessian")
        return f"problem={shown}, bounds={self.bounds!r}, hessian={self.hessian!r}" + (f", {opts}" if opts else "")

    def forward(self, p: torch.Tensor, xi0: torch.Tensor | None = None, return_info: bool = False,
                params: dict | None = None):
        """``p (B, m)``, optional start ``xi0 (B, T, d)`` -> ``xi* (B, T, d)``, and the
        :class:`SolveResult` with ``return_info=True``. ``params``: tensors by name (the names of
        the problem's tensors: ``problem.tensors()``, an ``nn.Module``'s parameter names, also as
        the layer names them (``"problem.<name>"``), or attribute paths such as ``"lam"``) used in place of the problem's own
        for this call only (the problem is not changed); gradients flow to them."""
        if not isinstance(return_info, bool):
            raise ValueError(f"return_info: expected True or False, got {return_info!r}")
        problem = self.problem
        if params is not None:
            if not isinstance(params, dict):
                raise ValueError(f"params: expected a dict of tensors by name, got {type(params).__name__}")
            problem = _tensors.with_tensors(problem, _own_names(problem, params))
        res = solve(problem, p, xi0, **self.solver_options)  # validates; builds no graph
        self.last_result = res
        if not bool(res.converged.all()):
            bad = torch.nonzero(~res.converged).flatten().tolist()
            warnings.warn(f"ArgminLayer: problems {bad[:10]}{'...' if len(bad) > 10 else ''} did not "
                          f"converge ({sorted(set(res.status[i] for i in bad))}); their gradients are "
                          "computed at the returned point", RuntimeWarning, stacklevel=3)
        engine = self.solver_options.get("engine", "auto")
        xi = _attach(problem, res.xi, p, self.bounds, self.hessian, engine)  # solve checked the inputs
        return (xi, res) if return_info else xi

    def _apply(self, fn, *args, **kwargs):
        # nn.Module.to / .double() / .cuda() call _apply: convert the problem's tensors too (an
        # nn.Module problem is a submodule: nn.Module converts it)
        out = super()._apply(fn, *args, **kwargs)
        if isinstance(self.problem, nn.Module):
            return out
        if P.provides(self.problem, "to"):
            probe = fn(torch.zeros((), dtype=getattr(self.problem, "dtype", torch.float64),
                                   device=getattr(self.problem, "device", "cpu")))
            self.problem = self.problem.to(dtype=probe.dtype, device=probe.device)
            return out
        held = _tensors.walk(self.problem)
        with torch.no_grad():
            converted = {k: fn(t).requires_grad_(t.requires_grad) for k, t in held.items()}
        changed = {k: t for k, t in converted.items() if t is not held[k]}
        learnable = sorted(k for k in changed if held[k].requires_grad)
        if learnable:
            warnings.warn(f"ArgminLayer.to: the {type(self.problem).__name__} problem's {learnable} require grad; "
                          "they are converted to new tensors, which your optimizer does not hold (create them in "
                          "the new dtype/device, or give them with the call: layer(p, params={...}))",
                          RuntimeWarning, stacklevel=3)
        self.problem = _tensors.with_tensors(self.problem, changed) if changed else self.problem
        return out


def _own_names(problem, params: dict) -> dict:
    """``params`` by the problem's names: the layer's parameter names (``"problem.<name>"``, as
    ``layer.named_parameters()`` gives them) are the problem's ``<name>``."""
    if not isinstance(problem, nn.Module):
        return params
    own = set(_tensors.named(problem))
    return {(k[len("problem."):] if isinstance(k, str) and k.startswith("problem.") and k not in own else k): v
            for k, v in params.items()}


def sensitivity(problem, xi: torch.Tensor, p: torch.Tensor, bounds: modes.Bounds = "active",
                hessian: modes.Hessian = "auto", engine: modes.Engine = "auto") -> torch.Tensor:
    """``d xi*/d p (B, T*d, m)`` at a solution ``xi (B, T, d)``; see :func:`implicit.sensitivity`."""
    return implicit.sensitivity(problem, xi, p, bounds, hessian, engine)
