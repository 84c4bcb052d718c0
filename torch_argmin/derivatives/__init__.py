"""Derivatives of ``f(xi, p)``: gradient, Hessian, cross-Hessian, active sets, safe solves.

``method="auto"`` uses the structured path for trajectory problems (block-banded Hessian,
block-sparse cross-Hessian) and the dense torch.func/autograd path for any other problem. One
function, ``_path``, decides which path a problem takes (``"own"``, ``"closed-form"``,
``"structured"``, ``"dense"``); every function here asks it.

The matrices and their factorisations: :mod:`.dense_matrix`, :mod:`.banded` (with :mod:`.lapack`
and :mod:`.block_cholesky`), the damping policy :mod:`.damping`; :mod:`.linalg` re-exports them.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .. import modes
from .. import protocols as P
from .._problem import clip
from . import dense as _dense
from . import structured as _structured
from .banded import BlockBanded
from .dense_matrix import DenseSymmetric
from .factor import Factor
from .structured import BlockSparseCross



@dataclass
class DenseCross:
    """A dense cross-Hessian ``(B, n, m)`` with the same interface as :class:`BlockSparseCross`."""

    matrix: torch.Tensor

    def matmul(self, dp):
        return (self.matrix @ dp.unsqueeze(-1)).squeeze(-1)

    def rmatmul(self, u):
        return (self.matrix.transpose(1, 2) @ u.unsqueeze(-1)).squeeze(-1)

    def to_dense(self):
        return self.matrix


def _path(problem, method: str, own: bool = True, offers: P.Offers | None = None) -> str:
    """Which derivatives serve ``problem`` under ``method``, decided here once for every function
    of this module:

    - ``"own"``: the problem's own ``derivatives(xi, p)`` (``method="auto"`` and the problem has
      them; cost, gradient and Hessian only);
    - ``"closed-form"``: the structured path with closed-form derivatives (a trajectory problem
      that has them: one kinematics pass, no autograd);
    - ``"structured"``: the structured path by autograd (block-banded Hessian, block-sparse
      cross-Hessian);
    - ``"dense"``: torch.func / autograd, dense matrices;
    - ``"matrix-free"`` (``method="matrix-free"``): Hessian-vector products only; the functions
      that return a Hessian matrix refuse it (the cross-Hessian and its products are dense ones).

    ``own=False``: the path as if the problem had no derivatives of its own, which
    :func:`hessian`, :func:`cross_hessian` and :func:`cross_jvp` take, and :func:`linearisation`
    before it falls back to :func:`evaluate` (which asks with them). Raises ValueError for an unknown ``method`` and for ``"structured"`` on a
    problem without the trajectory structure. ``offers``: the problem's :class:`~torch_argmin.protocols.Offers`
    where the caller has them (else asked here)."""
    if method not in modes.HESSIANS:
        raise ValueError(f"method: expected one of {list(modes.HESSIANS)}, got {method!r}")
    if method == "matrix-free":
        return "matrix-free"
    o = P.offers(problem) if offers is None else offers
    if method == "structured" and not o.structured:
        raise ValueError("hessian: 'structured' needs a trajectory problem whose cost is the sum of its "
                         "structured parts (band, joint_cost, waypoint_cost; a subclass that redefines cost "
                         f"without them is not), got {type(problem).__name__}")
    if own and method == "auto" and o.derivatives:
        return "own"
    if method == "structured" or (method == "auto" and o.structured):
        return "closed-form" if o.closed_form else "structured"
    return "dense"


def autograd_free(problem, method: str = "auto", offers: P.Offers | None = None) -> bool:
    """Whether :func:`evaluate`, :func:`linearisation` and the problem's cost need no autograd at
    all for ``problem`` (the structured path with closed-form derivatives; a problem's own
    ``derivatives`` may use autograd, so it does not count)."""
    return _path(problem, method, offers=offers) == "closed-form" and not getattr(problem, "knot_terms", ())


def gauss_newton_available(problem, method: str = "auto", offers: P.Offers | None = None) -> bool:
    """Whether :func:`evaluate` can give ``problem`` a Gauss-Newton model that its joint terms
    alone keep strongly convex (:func:`structured.joints_strongly_convex`): the closed-form
    trajectory path with an anchored smoothness. The Newton solver takes that model's step where
    the exact Hessian needs damping."""
    return (autograd_free(problem, method, offers) and _structured.gauss_newton_model(problem)
            and _structured.joints_strongly_convex(problem))


def gradient(problem, xi: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """``grad_xi f``, same shape as ``xi``."""
    return _dense.gradient(problem, xi, p)


def hessian(problem, xi: torch.Tensor, p: torch.Tensor, method: str = "auto", offers: P.Offers | None = None):
    """``d2f/dxi2`` at ``xi (B, T, d)``: a :class:`BlockBanded` (structured) or
    :class:`DenseSymmetric` ``(B, n, n)``; both have ``matvec``, ``factor``, ``to_dense``.

    A trajectory problem with closed-form derivatives gets its blocks from them (one kinematics
    pass, no autograd; equal to the autograd blocks to rounding)."""
    path = _path(problem, method, own=False, offers=offers)
    if path == "matrix-free":
        raise ValueError("hessian: 'matrix-free' forms no Hessian matrix (it is for solve's Newton-CG and the "
                         "layer's CG solves); use 'auto' or 'dense' here")
    if path == "closed-form":
        h = _structured.evaluate(problem, xi.detach(), p.detach())[2]
        return BlockBanded(h.band, 0.5 * (h.blocks + h.blocks.transpose(-1, -2)), h.q)
    if path == "structured":
        return _structured.hessian(problem, xi, p)
    return DenseSymmetric(_dense.hessian(problem, xi, p))


def evaluate(problem, xi: torch.Tensor, p: torch.Tensor, method: str = "auto", gauss_newton: bool = False,
             offers: P.Offers | None = None):
    """Cost ``(B,)``, gradient (shape of ``xi``) and Hessian (as :func:`hessian`) at once.

    Trajectory problems with closed-form derivatives take one kinematics pass and no autograd
    (:func:`torch_argmin.derivatives.structured.evaluate`; ``gauss_newton``: their Hessian also
    carries what its Gauss-Newton model is made of, see ``BlockBanded.gauss_newton``); a problem
    with its own
    ``derivatives(xi, p) -> (cost (B,), gradient (B, *S), hessian (B, n, n))`` uses those (with
    ``method`` "auto"); other problems get autograd."""
    path = _path(problem, method, offers=offers)
    if path == "own":
        cost, grad, hess = problem.derivatives(xi, p)
        return cost, grad, DenseSymmetric(hess)
    if path == "closed-form":
        return _structured.evaluate(problem, xi, p, gauss_newton=gauss_newton)
    return problem.cost(xi, p), gradient(problem, xi, p), hessian(problem, xi, p, method, offers)


def cross_hessian(problem, xi: torch.Tensor, p: torch.Tensor, method: str = "auto", offers: P.Offers | None = None):
    """``C = d2f/(dxi dp)``: a :class:`BlockSparseCross` or :class:`DenseCross` ``(B, n, m)``."""
    if _path(problem, method, own=False, offers=offers) in ("closed-form", "structured"):
        return _structured.cross_hessian(problem, xi, p)
    return DenseCross(_dense.cross_hessian(problem, xi, p))


def cross_jvp(problem, xi: torch.Tensor, p: torch.Tensor, dp: torch.Tensor, method: str = "auto",
              offers: P.Offers | None = None) -> torch.Tensor:
    """``C dp`` (flat ``(B, n)``) without forming ``C`` (in closed form for trajectory problems
    that have it, else by autograd)."""
    if _path(problem, method, own=False, offers=offers) == "closed-form":
        return _structured.cross_jvp(problem, xi.detach(), p.detach(), dp.detach()).reshape(xi.shape[0], -1)
    return _dense.cross_jvp(problem, xi, p, dp).reshape(xi.shape[0], -1)


def linearisation(problem, xi: torch.Tensor, p: torch.Tensor, dp: torch.Tensor, method: str = "auto",
                  offers: P.Offers | None = None):
    """Gradient (shape of ``xi``), Hessian (as :func:`hessian`) and ``C dp`` (flat ``(B, n)``) at
    once: what a predictor step ``H delta = -C dp`` needs (one kinematics pass for trajectory
    problems with closed-form derivatives)."""
    if _path(problem, method, own=False, offers=offers) == "closed-form":
        xi, p = xi.detach(), p.detach()
        exp = problem.robot.fk_second_order(xi)
        _, grad, hess = _structured.evaluate(problem, xi, p, exp)
        cdp = _structured.cross_jvp(problem, xi, p, dp.detach(), exp)
        return grad, hess, cdp.reshape(xi.shape[0], -1)
    _, grad, hess = evaluate(problem, xi, p, method, offers=offers)
    return grad, hess, cross_jvp(problem, xi, p, dp, method, offers)


ACTIVE_TOL = 1e-9  # how near a bound a variable counts as at it


def active_set(xi: torch.Tensor, grad: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor,
               tol: float = ACTIVE_TOL) -> torch.Tensor:
    """Variables at a bound with the gradient pushing outward: bool, same shape as ``xi``.

    A variable within ``tol`` of its lower bound with ``grad > 0`` (descent would leave the box), or
    within ``tol`` of its upper bound with ``grad < 0``, is active.
    """
    at_lower = (xi <= lower + tol) & (grad > 0)
    at_upper = (xi >= upper - tol) & (grad < 0)
    return at_lower | at_upper


def projected_gradient(xi, grad, lower, upper) -> torch.Tensor:
    """``xi - clip(xi - grad)``: zero exactly at a first-order point of the box problem."""
    return xi - clip(xi - grad, lower, upper)


__all__ = ["autograd_free", "gauss_newton_available", "evaluate", "linearisation", "gradient", "hessian", "cross_hessian", "cross_jvp", "active_set", "projected_gradient",
           "BlockBanded", "DenseSymmetric", "BlockSparseCross", "DenseCross", "Factor"]
