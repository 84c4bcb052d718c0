"""The implicit backward of a batch on the compiled engine: ``u = -H_FF^{-1} v`` and, at once,
``<d/d theta grad_x f, u>`` for the table's constants (:func:`.evaluate.cross_vjp`), which the
layer's backward turns into the gradients of ``p``, the targets and the weights
(:func:`torch_argmin.implicit.input_gradients`) without an autograd pass through the cost."""
from __future__ import annotations

import numpy as np
from ._cache import entry  # (first: numba's cache keyed on all the kernels' sources)

from .evaluate import cross_vjp, row_targets
from .layout import Partials, Targets
from .newton import free_solve, solve_scratch


@entry
def vjp_batch(x0, tg, v, pr, ignore_bounds, active_tol, lc, out):
    """At every solution ``x0 (B, T, d)`` (targets ``tg``: a batch), for the incoming gradient ``v
    (B, T, d)``: ``out.u = -H_FF^{-1} v_F`` (zero on the active variables; the damping ladder where
    ``H_FF`` is not positive definite, ``out.damping``, ``out.ok``), then the constants' partials of
    ``<grad_x f, u>`` (``out``'s other fields, :func:`.evaluate.cross_vjp`)."""
    b, T, d = x0.shape
    n = T * d
    grad, blocks, gnb, free, ab, col = solve_scratch(T, d, pr.band.shape[1])
    rhs = np.empty((n, 1))
    for i in range(b):
        vf = v[i].reshape(n)
        for m in range(n):
            rhs[m, 0] = vf[m]
        tg_i = row_targets(tg, i)
        out.ok[i], out.damping[i] = free_solve(x0[i], tg_i, pr, ignore_bounds, active_tol, lc, rhs, grad, blocks,
                                               gnb, free, ab, col)
        u = out.u[i]
        uf = u.reshape(n)
        for m in range(n):
            uf[m] = -rhs[m, 0]
        cross_vjp(x0[i], pr.chain, pr.table, tg_i, u, Targets(out.a[i], out.p[i], out.o[i]),
                  Partials(out.rho_s[i], out.a_rho[i], out.orient[i], out.p_rho[i], out.o_rho[i]))
