"""Every mode and status of the library, named once: a ``Literal`` type for annotations and the
tuple of its values (``get_args``) that the argument checks use.

=================  =====================================================================
``Method``         solver of :func:`torch_argmin.solve`
``Hessian``        how second derivatives are computed (``auto``: structured where it can;
                   ``matrix-free``: Hessian-vector products only, Newton-CG and CG solves)
``Bounds``         ``active``: active variables held fixed (ours); ``ignore``: the paper
``Select``         Algorithm 1's candidate rule: least cost (authors' code) / largest eta
``LinearSolver``   Algorithm 1's direction solve: undamped exact (authors') / damped
``Engine``         what runs the arithmetic: compiled kernels where they apply, or torch
``Variant``        a named option set of :func:`torch_argmin.adapt` (``adapt.VARIANTS``)
``Status``         per-problem result of :func:`torch_argmin.solve`
``StopReason``     per-problem result of :func:`torch_argmin.adapt`
=================  =====================================================================
"""
from __future__ import annotations

from typing import Literal, get_args

Method = Literal["newton", "ipopt", "slsqp", "lbfgsb"]
Hessian = Literal["auto", "structured", "dense", "matrix-free"]
Bounds = Literal["active", "ignore"]
Select = Literal["min-cost", "max-eta"]
LinearSolver = Literal["lu", "damped"]
Engine = Literal["auto", "compiled", "torch"]
Variant = Literal["paper", "damped", "active", "active-polish1", "active-maxeta", "exact"]
Status = Literal["converged", "max_iters", "line_search_failed", "nonfinite", "failed"]
StopReason = Literal["no_decrease", "reached", "max_iters", "nonfinite", "singular", "converged"]

METHODS: tuple = get_args(Method)
HESSIANS: tuple = get_args(Hessian)
BOUNDS: tuple = get_args(Bounds)
SELECT: tuple = get_args(Select)
LINEAR_SOLVERS: tuple = get_args(LinearSolver)
ENGINES: tuple = get_args(Engine)
VARIANT_NAMES: tuple = get_args(Variant)
STATUSES: tuple = get_args(Status)
STOP_REASONS: tuple = get_args(StopReason)

__all__ = ["Method", "Hessian", "Bounds", "Select", "LinearSolver", "Engine", "Variant", "Status", "StopReason", "METHODS",
           "HESSIANS", "BOUNDS", "SELECT", "LINEAR_SOLVERS", "ENGINES", "VARIANT_NAMES", "STATUSES", "STOP_REASONS"]
